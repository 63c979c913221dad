"""Behaviour-cloning training of the policy generator (paper §4).

- :mod:`raea.train.trainer`: :class:`Trainer`, :class:`TrainConfig`, optimiser presets, exact resume.
- :mod:`raea.train.data`: cached demo features, per-sample retrieval, batches; the synthetic copy task.
- :mod:`raea.train.commands`: the ``raea train`` command.
"""
