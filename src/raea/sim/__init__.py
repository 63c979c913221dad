"""Simulators and demonstration collection (paper §4), behind one registry.

:mod:`raea.sim.base` holds the :class:`Env` protocol, the frozen :class:`SuiteSpec` of a simulator and the
registry (:func:`get_suite`); each simulator lives in its own module (``raea.sim.metaworld``), imported
only when its suite is first asked for, so importing :mod:`raea.sim` loads no simulator.
:mod:`raea.sim.collect` runs a suite's scripted experts into a LeRobot v3.0 dataset (``raea collect``);
:mod:`raea.sim.speech` speaks instructions with espeak-ng.
"""

from raea.sim.base import REGISTRY, Env, SimError, SuiteSpec, get_suite, register_suite, suite_names

__all__ = ["REGISTRY", "Env", "SimError", "SuiteSpec", "get_suite", "register_suite", "suite_names"]
