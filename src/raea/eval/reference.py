"""Reference policies that check the evaluation harness: the suite's scripted expert and random actions.

Both satisfy :class:`raea.run.Policy`. The expert (run kind ``expert``) should succeed on nearly every
start; random actions (kind ``random``) on nearly none, so a harness that reports otherwise is broken.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from raea.errors import UserError


class ExpertPolicy:
    """A suite's scripted expert behind the :class:`~raea.run.Policy` contract.

    It reads the task from ``observation["task"]`` and acts on the raw state ``observation["state"]``.

    Args:
        suite: the suite's name (``metaworld``).
    """

    def __init__(self, suite: str = "metaworld") -> None:
        from raea.sim.base import get_suite

        self.spec = get_suite(suite)
        self._experts: dict[str, Any] = {}

    def reset(self) -> None:
        """Starts a new episode: every task's expert is reset."""
        for expert in self._experts.values():
            expert.reset()

    def needs_observation(self) -> bool:
        """Never: the experts act on ``observation["state"]``."""
        return False

    def select_action(self, observation: dict) -> np.ndarray:
        task = str(observation["task"])
        if task not in self._experts:
            self._experts[task] = self.spec.make_expert(self.spec.check_task(task))
        return np.asarray(self._experts[task].act(observation), np.float32)


class RandomPolicy:
    """Uniform random actions in [-1, 1]^action_dim: the harness's known-zero reference."""

    def __init__(self, action_dim: int = 4, seed: int = 0) -> None:
        if action_dim < 1:
            raise UserError(f"action_dim must be >= 1, got {action_dim}")
        self.action_dim = action_dim
        self._rng = np.random.default_rng(seed)

    def reset(self) -> None:
        """Random actions carry no episode state."""

    def needs_observation(self) -> bool:
        """Never: the actions ignore the observation."""
        return False

    def select_action(self, observation: dict) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, self.action_dim).astype(np.float32)
