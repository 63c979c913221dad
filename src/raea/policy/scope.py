"""Which part of the memory a policy retrieves from, and how a prediction leans on what it retrieved.

- **Retrieval scope** (:data:`SCOPES`): ``"all"`` searches the whole bank (the paper's rule); ``"task"``
  only the fragments of the observation's own task (the evaluation harness passes ``observation["task"]``);
  ``"instruction"`` only the fragments of the bank's task whose stored instruction is most similar to the
  current one (cosine of text-encoder vectors): the task is inferred from language, never given. A
  generalist trained across many tasks retrieves its own task's other demonstrations, and at test time the
  demonstrations of a new task placed in its memory.
- **Output anchoring** (:func:`anchor_chunk`): REGENT's rule, ``a = w * a_NN + (1 - w) * a_pred`` with
  ``w = exp(-lambda * d / scale)``: the closer the observation is to the nearest retrieved fragment's, the
  more the predicted action follows that fragment's action. ``d = 1 - cos`` of the current and the
  fragment's observation vectors (the image encoder's pooled vectors, camera mean), and ``scale`` is the
  bank's own distance scale (:func:`distance_scale`: the 95th percentile of the distances from a
  fragment's observation to its nearest fragment of another episode, as REGENT normalises by a 95th
  percentile), so ``lambda`` means the same on any bank.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from raea.errors import UserError, suggest

SCOPES: tuple[str, ...] = ("all", "task", "instruction")
MAX_ANCHOR = 1000.0
"""The largest anchoring lambda accepted (beyond it the rule is plain retrieve-and-play)."""


def check_scope(scope: str, name: str = "retrieval scope") -> str:
    """``scope`` if it is one of :data:`SCOPES`, else a :class:`~raea.errors.UserError` naming ``name``."""
    if scope not in SCOPES:
        raise UserError(f"{name} must be one of {list(SCOPES)}, got {scope!r}.{suggest(scope, SCOPES)}")
    return scope


def check_anchor(value: float | None, name: str = "--anchor") -> float | None:
    """``value`` if it is ``None`` (off) or a lambda in ``[0, MAX_ANCHOR]``, else a UserError."""
    if value is not None and not 0.0 <= value <= MAX_ANCHOR:  # NaN fails too
        raise UserError(f"{name} must be in 0..{MAX_ANCHOR:g} (or off), got {value}")
    return value


class TaskScope:
    """The include filter of one policy's retrievals under a :data:`SCOPES` mode.

    Args:
        mode: ``"all"``, ``"task"`` or ``"instruction"``.
        bank: the memory bank searched.
        text_encoder: the bank's text encoder (``"instruction"`` mode compares its vectors).
        base: an include filter every retrieval must also satisfy (e.g. the leakage guard), or ``None``.
    """

    def __init__(self, mode: str, bank: Any, text_encoder: Any = None, base: Any | None = None) -> None:
        self.mode, self.bank, self.text_encoder, self.base = check_scope(mode), bank, text_encoder, base
        self._tasks: np.ndarray | None = None  # instruction mode: (U,) task of each distinct instruction
        self._vectors: np.ndarray | None = None  # (U, 384) unit vectors
        self._inferred: dict[str, str] = {}

    def task_for(self, observation: Mapping[str, Any], instruction: str) -> str | None:
        """The task the retrieval is restricted to (``None`` in ``"all"`` mode)."""
        if self.mode == "all":
            return None
        if self.mode == "task":
            task = observation.get("task")
            if not task:
                raise UserError(
                    "retrieval scope 'task' needs observation['task'] (the task being performed); "
                    f"the observation has {sorted(observation)}; use scope 'instruction' to infer it"
                )
            return str(task)
        return self.infer(instruction)

    def infer(self, instruction: str) -> str:
        """The bank's task whose stored instruction is most similar to ``instruction`` (cached)."""
        if instruction in self._inferred:
            return self._inferred[instruction]
        if self._vectors is None:
            self._index_instructions()
        assert self._vectors is not None and self._tasks is not None
        if not len(self._tasks):
            raise UserError(f"the memory bank {str(self.bank.root)!r} is empty: no task to retrieve from")
        q = np.asarray(self.text_encoder.encode([instruction]), np.float32)[0]
        q = q / max(float(np.linalg.norm(q)), 1e-12)
        task = str(self._tasks[int(np.argmax(self._vectors @ q))])
        self._inferred[instruction] = task
        return task

    def _index_instructions(self) -> None:
        if self.text_encoder is None:
            raise UserError("retrieval scope 'instruction' needs the bank's text encoder")
        pay = self.bank.payload(np.arange(len(self.bank)))
        _, first = np.unique(pay["instruction"], return_index=True)
        vecs = np.asarray(pay["instr_vec"][first], np.float32)
        self._vectors = vecs / np.maximum(np.linalg.norm(vecs, axis=1, keepdims=True), 1e-12)
        self._tasks = pay["task"][first]

    def include(self, observation: Mapping[str, Any], instruction: str) -> Any | None:
        """The include :class:`~raea.bank.Filter` for this step: ``base`` narrowed to the scope's task."""
        task = self.task_for(observation, instruction)
        if task is None:
            return self.base
        from raea.bank import Filter

        if self.base is None:
            return Filter(tasks=frozenset({task}))
        allowed = self.base.tasks
        tasks = frozenset({task}) if allowed is None else frozenset({task}) & allowed
        return replace(self.base, tasks=tasks)


def distance_scale(bank: Any, samples: int = 256, pool: int = 20_000, seed: int = 0) -> float:
    """The bank's distance scale: the 95th percentile of ``1 - cos`` between a fragment's observation
    vector and that of its nearest fragment of another episode, for up to ``samples`` fragments against up
    to ``pool`` others drawn with ``seed`` (``1.0`` for a bank too small)."""
    n = len(bank)
    if n < 2:
        return 1.0
    rng = np.random.default_rng(seed)
    rows = rng.choice(n, size=min(samples, n), replace=False)
    others = rng.choice(n, size=min(pool, n), replace=False)
    pay = bank.payload(np.concatenate([rows, others]))
    obs = pay["obs_vec"] / np.maximum(np.linalg.norm(pay["obs_vec"], axis=1, keepdims=True), 1e-12)
    sims = obs[: len(rows)] @ obs[len(rows) :].T  # (samples, pool)
    episodes = pay["episode_id"]
    sims[episodes[: len(rows), None] == episodes[None, len(rows) :]] = -np.inf
    best = sims.max(axis=1)
    dists = 1.0 - best[np.isfinite(best)]
    scale = float(np.percentile(dists, 95)) if len(dists) else 1.0
    return max(scale, 1e-6)


def anchor_weight(distance: float, lam: float, scale: float) -> float:
    """``exp(-lambda * distance / scale)``; ``0`` for a non-finite distance (nothing retrieved)."""
    if not np.isfinite(distance):
        return 0.0
    return float(np.exp(-lam * max(0.0, distance) / scale))


def anchor_chunk(pred: np.ndarray, nearest: np.ndarray, valid: np.ndarray, weight: float) -> np.ndarray:
    """``pred`` ``(H, A)`` pulled toward the nearest fragment's raw actions ``nearest`` ``(L, A)``.

    Step ``h`` of the chunk takes the fragment's step ``h`` (where ``valid[h]``); steps past the fragment's
    end or its valid steps stay as predicted.
    """
    out = np.array(pred, np.float32, copy=True)
    h = min(len(out), len(nearest))
    use = np.asarray(valid[:h], bool)
    out[:h][use] = weight * nearest[:h][use] + (1.0 - weight) * out[:h][use]
    return out
