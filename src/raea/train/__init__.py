"""Behaviour-cloning training of the policy generator (paper §4).

- :mod:`raea.train.trainer`: :class:`Trainer`, :class:`TrainConfig`, optimiser presets, exact resume.
- :mod:`raea.train.features`: frozen-encoder features of demos, cached on disk; normalisation stats.
- :mod:`raea.train.batches`: per-sample retrieval and batches from the cached features.
- :mod:`raea.train.validate`: held-out action-chunk error and validation rollouts.
- :mod:`raea.train.commands`: the ``raea train`` command.
"""
