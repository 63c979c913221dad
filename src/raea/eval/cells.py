"""Evaluation cells on disk: one JSON per finished (suite, task, demos, train-seed, method) (paper §4).

The paper's protocol is a grid (5 tasks x {10, 25} demos x 5 training seeds x methods, each cell >= 30
rollouts). Each finished cell is written atomically, so an interrupted evaluation resumes by skipping the
cells already on disk. A cell file is reused only when its parameters (rollouts, evaluation seeds, policy
checksum, step limit, cameras, image size) equal the requested ones; otherwise it is recomputed, except
that a cell asked for more rollouts than it holds, and differing in nothing else, keeps its rollouts and
runs only the new starts (:func:`kept_rollouts`).
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from raea.atomic import write_json_atomic
from raea.eval.stats import CellId, Outcome

CELL_SCHEMA_VERSION = 1
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def _safe(name: str) -> str:
    return _SAFE.sub("_", name) or "_"


@dataclass(frozen=True)
class CellKey:
    """Which cell of the evaluation grid.

    Attributes:
        suite: benchmark suite, e.g. ``"metaworld"``.
        task: evaluated task.
        demos: number of target demonstrations the policy was trained on (``None`` if not applicable).
        train_seed: the policy's training seed.
        method: method label, e.g. ``"raea"``, ``"mlp"``, ``"vinn"``, ``"expert"``.
    """

    suite: str
    task: str
    demos: int | None
    train_seed: int
    method: str

    def __post_init__(self) -> None:
        if not self.suite or not self.task or not self.method:
            raise ValueError(f"CellKey needs a non-empty suite, task and method, got {self!r}")
        if self.demos is not None and self.demos < 0:
            raise ValueError(f"CellKey.demos must be >= 0 or None, got {self.demos}")

    @property
    def stem(self) -> str:
        """File stem inside ``<out>/cells/<suite>/<task>/``."""
        demos = "na" if self.demos is None else str(self.demos)
        return f"{_safe(self.method)}__demos-{demos}__seed-{self.train_seed}"


@dataclass(frozen=True)
class CellParams:
    """What a cell's numbers depend on besides its key; a stored cell is reused only if these match.

    Attributes:
        rollouts: rollouts per evaluation seed index.
        seeds: evaluation seed indices (each gives ``rollouts`` environment seeds).
        policy_checksum: checksum of the policy's run directory (see ``policies.policy_checksum``).
        max_steps: rollout step limit.
        cameras: cameras the policy sees.
        image_size: rendered image side.
        return_steps: steps over which each rollout's return was summed (``None``: not recorded).
    """

    rollouts: int
    seeds: tuple[int, ...]
    policy_checksum: str
    max_steps: int
    cameras: tuple[str, ...]
    image_size: int
    return_steps: int | None = None

    def __post_init__(self) -> None:
        if self.rollouts < 1:
            raise ValueError(f"rollouts must be >= 1, got {self.rollouts}")
        if not self.seeds or any(s < 0 for s in self.seeds) or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(
                f"seeds must be distinct non-negative evaluation seed indices, got {list(self.seeds)}"
            )
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["seeds"], d["cameras"] = list(self.seeds), list(self.cameras)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CellParams:
        return cls(
            rollouts=int(d["rollouts"]),
            seeds=tuple(int(s) for s in d["seeds"]),
            policy_checksum=str(d["policy_checksum"]),
            max_steps=int(d["max_steps"]),
            cameras=tuple(str(c) for c in d["cameras"]),
            image_size=int(d["image_size"]),
            return_steps=None if d.get("return_steps") is None else int(d["return_steps"]),
        )

    def differences(self, other: CellParams) -> list[str]:
        """Human-readable list of fields where ``other`` differs from ``self``."""
        mine, theirs = self.to_dict(), other.to_dict()
        return [f"{k}: stored {theirs[k]!r} != requested {mine[k]!r}" for k in mine if mine[k] != theirs[k]]


@dataclass(frozen=True)
class RolloutRecord:
    """One rollout.

    Attributes:
        seed_index: evaluation seed index it belongs to.
        rollout_index: index within that seed index.
        env_seed: the environment seed actually used (always >= EVAL_SEED_BASE).
        success: the env's own success flag was set at some step.
        steps: steps taken (first success step + 1, or the step limit).
        instruction: instruction shown to the policy.
        seconds: wall time of the rollout.
        video: path of the saved mp4 relative to the output folder, or ``None``.
        retrieval_precision: for a retrieving policy, the share of its retrieved fragments that belong to
            the evaluated task (``None`` for a policy that retrieves nothing).
        episode_return: the env's rewards summed over the cell's ``return_steps`` first steps (or ``None``).
        retrieval_own_robot: for a retrieving policy, the share of its retrieved fragments that come from
            the evaluated robot (its embodiment), the rest from the bank's other robots.
    """

    seed_index: int
    rollout_index: int
    env_seed: int
    success: bool
    steps: int
    instruction: str
    seconds: float
    video: str | None = None
    retrieval_precision: float | None = None
    episode_return: float | None = None
    retrieval_own_robot: float | None = None


@dataclass(frozen=True)
class CellResult:
    """A finished cell: its key, parameters, every rollout, and which policy run produced it."""

    key: CellKey
    params: CellParams
    rollouts: tuple[RolloutRecord, ...]
    policy: str
    finished_at: str = ""

    @property
    def successes(self) -> int:
        return sum(r.success for r in self.rollouts)

    @property
    def n(self) -> int:
        return len(self.rollouts)

    @property
    def rate(self) -> float:
        return self.successes / self.n if self.rollouts else 0.0

    @property
    def retrieval_precision(self) -> float | None:
        """Mean share of retrieved fragments from the evaluated task over the rollouts (``None``: none)."""
        values = [r.retrieval_precision for r in self.rollouts if r.retrieval_precision is not None]
        return sum(values) / len(values) if values else None

    @property
    def retrieval_own_robot(self) -> float | None:
        """Mean share of retrieved fragments from the evaluated robot over the rollouts (``None``: none)."""
        values = [r.retrieval_own_robot for r in self.rollouts if r.retrieval_own_robot is not None]
        return sum(values) / len(values) if values else None

    @property
    def cell_id(self) -> CellId:
        """(method, demos, task, training seed), the key :func:`raea.eval.stats.compare` pairs cells by."""
        return (self.key.method, self.key.demos, self.key.task, self.key.train_seed)

    def by_start(self) -> dict[int, bool]:
        """Environment seed -> success, to pair these rollouts with another policy's from the same starts."""
        return {r.env_seed: r.success for r in self.rollouts}

    def outcome(self) -> Outcome:
        """The pooled counts for :func:`raea.eval.stats.summarise`."""
        k = self.key
        return Outcome(k.suite, k.task, k.demos, k.method, k.train_seed, self.successes, self.n)

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema_version": CELL_SCHEMA_VERSION,
            "key": asdict(self.key),
            "params": self.params.to_dict(),
            "policy": self.policy,
            "finished_at": self.finished_at,
            "successes": self.successes,
            "n": self.n,
            "success_rate": self.rate,
            "rollouts": [asdict(r) for r in self.rollouts],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CellResult:
        if d.get("schema_version") != CELL_SCHEMA_VERSION:
            raise ValueError(f"cell schema_version {d.get('schema_version')!r} != {CELL_SCHEMA_VERSION}")
        return cls(
            key=CellKey(**d["key"]),
            params=CellParams.from_dict(d["params"]),
            rollouts=tuple(RolloutRecord(**r) for r in d["rollouts"]),
            policy=str(d["policy"]),
            finished_at=str(d.get("finished_at", "")),
        )


def cell_path(out: str | Path, key: CellKey) -> Path:
    """Where the cell ``key`` lives under the output folder ``out``."""
    return Path(out) / "cells" / _safe(key.suite) / _safe(key.task) / f"{key.stem}.json"


def save_cell(out: str | Path, result: CellResult) -> Path:
    """Writes a finished cell atomically; returns its path."""
    if result.n != result.params.rollouts * len(result.params.seeds):
        raise ValueError(
            f"cell {result.key} has {result.n} rollouts, expected rollouts x seeds = "
            f"{result.params.rollouts} x {len(result.params.seeds)}"
        )
    if not result.finished_at:
        result = CellResult(
            result.key, result.params, result.rollouts, result.policy, datetime.now(UTC).isoformat()
        )
    path = cell_path(out, result.key)
    write_json_atomic(path, result.to_dict(), indent=1)
    return path


def load_cell(out: str | Path, key: CellKey, params: CellParams) -> tuple[CellResult | None, str]:
    """Loads the stored cell if it is finished and was computed with exactly ``params``.

    Returns:
        (result, "reused") when reusable, else (None, reason) with reason "missing", "unreadable: ..." or
        "parameters differ: ...".
    """
    path = cell_path(out, key)
    if not path.exists():
        return None, "missing"
    try:
        stored = CellResult.from_dict(json.loads(path.read_text()))
    except (ValueError, KeyError, TypeError) as e:
        return None, f"unreadable: {path}: {e}"
    if stored.key != key:
        return None, f"parameters differ: stored key {stored.key} != {key}"
    diff = params.differences(stored.params)
    if diff:
        return None, "parameters differ: " + "; ".join(diff)
    if stored.n != params.rollouts * len(params.seeds):
        return (
            None,
            f"unreadable: {path}: {stored.n} rollouts stored, expected {params.rollouts * len(params.seeds)}",
        )
    return stored, "reused"


def kept_rollouts(out: str | Path, key: CellKey, params: CellParams) -> tuple[RolloutRecord, ...]:
    """The stored rollouts of cell ``key`` that a larger cell of ``params`` keeps: all of them when the
    stored cell is complete and differs from ``params`` only by fewer rollouts per evaluation seed (rollout
    ``r`` of seed ``s`` starts from the same environment seed whatever the cell's size); otherwise none."""
    path = cell_path(out, key)
    try:
        stored = CellResult.from_dict(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError):
        return ()
    complete = stored.n == stored.params.rollouts * len(stored.params.seeds)
    if (
        stored.key != key
        or replace(stored.params, rollouts=params.rollouts) != params
        or stored.params.rollouts >= params.rollouts
        or not complete
    ):
        return ()
    return stored.rollouts


def load_cells(out: str | Path) -> list[CellResult]:
    """Every readable cell under ``out/cells`` (for reports); unreadable files are skipped."""
    results = []
    for path in sorted((Path(out) / "cells").glob("*/*/*.json")):
        try:
            results.append(CellResult.from_dict(json.loads(path.read_text())))
        except (ValueError, KeyError, TypeError):
            continue
    return results
