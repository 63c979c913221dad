"""Simulators and demonstration collection (paper §4: Meta-World evaluation).

``raea.sim.metaworld`` wraps Meta-World v3 tasks, ``raea.sim.instructions`` holds five paraphrases per
task, ``raea.sim.speech`` speaks them with espeak-ng, and ``raea.sim.collect`` runs the scripted experts
into a LeRobot v3.0 dataset (``raea collect metaworld``). Submodules are imported on demand so that
importing :mod:`raea.sim` does not load MuJoCo.
"""
