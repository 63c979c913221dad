"""VINN-style nearest-neighbour action retrieval (Pari et al. 2021), a non-parametric baseline for paper §4.

Every demo frame is embedded once with the frozen ImageNet encoder (per-camera pooled features,
concatenated). At run time the observation is embedded the same way; the actions of its ``k`` nearest
demo frames (Euclidean distance) are averaged with weights ``softmax(-distance / temperature)``. When the
demos cover several tasks, neighbours are drawn from the frames of the observation's task.
"""

from __future__ import annotations

import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from raea.atomic import save_npz_atomic
from raea.baselines.common import (
    FrozenImageFeatures,
    fingerprint,
    finish_run,
    finished_run,
    load_config,
    run_config,
)
from raea.baselines.features import load_demo_features
from raea.errors import UserError
from raea.run import RunConfig, RunError

MEMORY_NAME = "vinn.npz"


@dataclass(frozen=True)
class VINNConfig:
    """VINN hyper-parameters.

    Attributes:
        k: neighbours averaged per action.
        temperature: softmax temperature on distances (VINN: 1).
    """

    k: int = 16
    temperature: float = 1.0

    def __post_init__(self) -> None:
        if self.k < 1:
            raise UserError(f"VINNConfig.k must be >= 1, got {self.k}")
        if self.temperature <= 0:
            raise UserError(f"VINNConfig.temperature must be > 0, got {self.temperature}")


def knn_action(
    query: np.ndarray, features: np.ndarray, actions: np.ndarray, k: int, temperature: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Softmax(-distance)-weighted mean of the actions of the ``k`` nearest rows of ``features``.

    Args:
        query: ``(D,)`` embedding.
        features: ``(N, D)`` demo embeddings.
        actions: ``(N, A)`` demo actions.
        k: neighbours (capped at N).
        temperature: softmax temperature.

    Returns:
        (action ``(A,)``, neighbour indices ``(k,)`` nearest first, weights ``(k,)``).
    """
    d = np.linalg.norm(features - query[None], axis=1)  # (N,)
    k = min(k, len(d))
    idx = np.argpartition(d, k - 1)[:k] if k < len(d) else np.arange(len(d))
    idx = idx[np.argsort(d[idx], kind="stable")]
    logits = -d[idx] / temperature
    w = np.exp(logits - logits.max())
    w /= w.sum()
    return (w[:, None] * actions[idx]).sum(0).astype(np.float32), idx, w.astype(np.float32)


def build_vinn(
    demos: str | Path,
    out: str | Path,
    *,
    config: VINNConfig | None = None,
    cameras: list[str] | None = None,
    tasks: list[str] | None = None,
    demos_per_task: int | None = None,
    seed: int = 0,
    encoder: Any = None,
    cache_dir: str | Path | None = None,
    progress: bool = True,
) -> Path:
    """Embeds the demo frames and writes a VINN RUN dir (``config.json`` + ``vinn.npz``).

    Args:
        demos: LeRobot dataset folder.
        out: RUN dir; an identical finished run is kept.
        config: k and temperature.
        cameras, tasks, demos_per_task: which part of the dataset to use (default: all).
        seed: recorded as the run's training seed (VINN itself is deterministic).
        encoder: frozen image encoder (default: the bundled EfficientNet-Lite0).
        cache_dir: demo feature cache folder.
        progress: show a progress bar.
    """
    config = config or VINNConfig()
    feats = load_demo_features(
        demos,
        cameras=cameras,
        tasks=tasks,
        demos_per_task=demos_per_task,
        encoder=encoder,
        cache_dir=cache_dir,
        progress=progress,
    )
    out = Path(out)
    fp = fingerprint(demos, feats, {"vinn": asdict(config), "seed": seed})
    if finished_run(out, fp):
        return out
    out.mkdir(parents=True, exist_ok=True)
    save_npz_atomic(
        out / MEMORY_NAME, features=feats.features, actions=feats.actions, task_index=feats.task_index
    )
    extra = {"vinn": asdict(config), "frames": len(feats.actions), "build_fingerprint": fp}
    return finish_run(out, run_config("vinn", demos, feats, seed, extra))


class VINNPolicy:
    """Nearest-neighbour action retrieval behind the :class:`~raea.run.Policy` contract."""

    def __init__(self, memory: dict[str, np.ndarray], cfg: RunConfig) -> None:
        self.cfg = cfg
        self.config = VINNConfig(**cfg.require("vinn"))
        self.tasks = cfg.train_tasks
        self.features, self.actions = memory["features"], memory["actions"]
        self.by_task = {t: np.flatnonzero(memory["task_index"] == i) for i, t in enumerate(self.tasks)}
        self.embed = FrozenImageFeatures(cfg)

    @classmethod
    def from_pretrained(cls, run_dir: str | Path) -> VINNPolicy:
        """Loads a run folder written by :func:`build_vinn`."""
        return cls.from_run(load_config(Path(run_dir), "vinn"))

    @classmethod
    def from_run(cls, cfg: RunConfig) -> VINNPolicy:
        """Loads the VINN memory of a run (:func:`raea.run.load_policy` calls this)."""
        path = (cfg.run_dir or Path(".")) / MEMORY_NAME
        if not path.is_file():
            raise RunError(f"VINN run {str(cfg.run_dir)!r} has no {MEMORY_NAME}")
        try:
            with np.load(path, allow_pickle=False) as z:
                memory = {k: z[k] for k in ("features", "actions", "task_index")}
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
            raise RunError(f"{path}: unreadable VINN memory (truncated or corrupt?): {e}") from e
        return cls(memory, cfg)

    def reset(self) -> None:
        """VINN is memoryless between steps; nothing to clear."""

    def select_action(self, observation: dict) -> np.ndarray:
        """Observation dict -> raw action (float32, clipped to [-1, 1])."""
        rows = self.by_task.get(str(observation.get("task", "")))
        feats, acts = (
            (self.features, self.actions) if rows is None else (self.features[rows], self.actions[rows])
        )
        action, _, _ = knn_action(
            self.embed(observation), feats, acts, self.config.k, self.config.temperature
        )
        return np.clip(action, -1.0, 1.0)
