"""Pretrained-feature MLP policy: the R3M-style baseline of paper §4 (Fig. 5-6), with the bundled encoder.

Frozen EfficientNet-Lite0 pooled features of each camera, concatenated with the proprioception (and a
task one-hot when trained on several tasks), standardised, go through an MLP that predicts the
standardised action. With ``observation="image+pointcloud"`` the frame's point cloud joins them, as the
frozen depth-view vectors RAEA's point-cloud branch sees (paper Table 1's baselines add a point-cloud
feature to their image branch). It is trained by behaviour cloning (MSE) with AdamW, as R3M trains its
policy head on frozen features. Demo features are cached once (:mod:`raea.baselines.features`).
"""

from __future__ import annotations

import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn
from tqdm import tqdm

from raea.atomic import atomic_path
from raea.baselines.common import (
    FrozenImageFeatures,
    fingerprint,
    finish_run,
    finished_run,
    load_config,
    run_config,
)
from raea.baselines.features import DemoFeatures, load_demo_features, pointcloud_encoder
from raea.errors import UserError, suggest
from raea.run import MODEL_NAME, RunConfig, RunError, read_safetensors

STAT_KEYS = ("x_mean", "x_std", "a_mean", "a_std")
STD_FLOOR = 1e-3
OBSERVATIONS = ("image", "image+pointcloud")
"""What the MLP sees besides the proprioception."""


@dataclass(frozen=True)
class MLPConfig:
    """MLP baseline hyper-parameters.

    Attributes:
        hidden: width of each hidden layer.
        layers: number of hidden layers.
        steps: optimiser steps.
        batch_size: frames per step.
        lr: AdamW learning rate.
        weight_decay: AdamW weight decay.
        use_proprio: feed proprioception next to the image features.
        seed: training seed (weights init and batch sampling).
        observation: one of :data:`OBSERVATIONS`.
        threads: torch threads while training. One is the default: for a net this small, a second thread
            only adds synchronisation (BENCHMARKS.md, "Baselines").
    """

    hidden: int = 256
    layers: int = 2
    steps: int = 5000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    use_proprio: bool = True
    seed: int = 0
    threads: int = 1
    observation: str = "image"

    def __post_init__(self) -> None:
        if self.observation not in OBSERVATIONS:
            raise UserError(
                f"the MLP's observation must be one of {list(OBSERVATIONS)}, got {self.observation!r}"
                f"{suggest(self.observation, OBSERVATIONS)}"
            )
        for name in ("hidden", "layers", "steps", "batch_size", "threads"):
            if getattr(self, name) < 1:
                raise UserError(f"MLPConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or self.weight_decay < 0:
            raise UserError(
                f"need lr > 0 and weight_decay >= 0, got lr={self.lr}, weight_decay={self.weight_decay}"
            )


class MLPNet(nn.Module):
    """``(B, in_dim)`` standardised inputs -> ``(B, action_dim)`` standardised actions."""

    def __init__(self, in_dim: int, action_dim: int, hidden: int, layers: int) -> None:
        super().__init__()
        dims = [in_dim] + [hidden] * layers
        blocks: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            blocks += [nn.Linear(a, b), nn.ReLU()]
        self.net = nn.Sequential(*blocks, nn.Linear(dims[-1], action_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def _inputs(
    features: np.ndarray, proprio: np.ndarray | None, task_index: np.ndarray, n_tasks: int
) -> np.ndarray:
    """Concatenates image features, proprio (optional) and a task one-hot (only for > 1 task)."""
    parts = [features]
    if proprio is not None:
        parts.append(proprio)
    if n_tasks > 1:
        parts.append(np.eye(n_tasks, dtype=np.float32)[task_index])
    return np.concatenate(parts, axis=1).astype(np.float32)


def fit_mlp(
    feats: DemoFeatures, config: MLPConfig, progress: bool = True
) -> tuple[MLPNet, dict[str, np.ndarray], float]:
    """Trains the MLP on cached demo features; returns (net, normalisation stats, final mean loss)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return _fit(feats, config, progress)
    finally:
        torch.set_num_threads(threads)


def _fit(
    feats: DemoFeatures, config: MLPConfig, progress: bool
) -> tuple[MLPNet, dict[str, np.ndarray], float]:
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    if (config.observation == "image+pointcloud") != (feats.pointcloud is not None):
        has = "no point clouds" if feats.pointcloud is None else "point clouds"
        raise UserError(f"the MLP's observation is {config.observation!r}, but the demo features hold {has}")
    f = feats.features if feats.pointcloud is None else np.concatenate([feats.features, feats.pointcloud], 1)
    x = _inputs(f, feats.proprio if config.use_proprio else None, feats.task_index, len(feats.tasks))
    stats = {
        "x_mean": x.mean(0),
        "x_std": np.maximum(x.std(0), STD_FLOOR),
        "a_mean": feats.actions.mean(0),
        "a_std": np.maximum(feats.actions.std(0), STD_FLOOR),
    }
    xt = torch.from_numpy((x - stats["x_mean"]) / stats["x_std"])
    yt = torch.from_numpy((feats.actions - stats["a_mean"]) / stats["a_std"]).float()
    net = MLPNet(x.shape[1], yt.shape[1], config.hidden, config.layers)
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    recent: list[float] = []
    for _ in tqdm(
        range(config.steps), desc="mlp", unit="step", disable=not progress, file=sys.stderr, mininterval=1.0
    ):
        idx = torch.from_numpy(rng.integers(0, len(xt), size=min(config.batch_size, len(xt))))
        loss = nn.functional.mse_loss(net(xt[idx]), yt[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        recent = (recent + [loss.item()])[-50:]
    net.eval()
    return net, {k: v.astype(np.float32) for k, v in stats.items()}, float(np.mean(recent))


def _save_weights(path: Path, net: MLPNet, stats: dict[str, np.ndarray]) -> None:
    tensors = {f"net.{k}": v.detach().contiguous() for k, v in net.state_dict().items()}
    tensors.update({f"stats.{k}": torch.from_numpy(np.ascontiguousarray(stats[k])) for k in STAT_KEYS})
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp))


def train_mlp(
    demos: str | Path,
    out: str | Path,
    *,
    config: MLPConfig | None = None,
    cameras: list[str] | None = None,
    tasks: list[str] | None = None,
    demos_per_task: int | None = None,
    encoder: Any = None,
    cache_dir: str | Path | None = None,
    pointcloud_bounds: Any = None,
    progress: bool = True,
) -> Path:
    """Trains the pretrained-feature MLP baseline on a LeRobot dataset and writes a RUN dir.

    Args:
        demos: LeRobot dataset folder.
        out: RUN dir to write (``config.json`` + ``model.safetensors``); an identical finished run is kept.
        config: hyper-parameters.
        cameras, tasks, demos_per_task: which part of the dataset to use (default: all).
        encoder: frozen image encoder (default: the bundled EfficientNet-Lite0).
        cache_dir: demo feature cache folder.
        pointcloud_bounds: the workspace box the point-cloud encoder renders with
            ``observation="image+pointcloud"`` (default: the demos' suite's).
        progress: show progress bars.

    Returns:
        The RUN dir.
    """
    config = config or MLPConfig()
    if config.observation == "image+pointcloud" and pointcloud_bounds is None:
        pointcloud_bounds = suite_pointcloud_bounds(demos)
    feats = load_demo_features(
        demos,
        cameras=cameras,
        tasks=tasks,
        demos_per_task=demos_per_task,
        encoder=encoder,
        cache_dir=cache_dir,
        pointcloud_bounds=pointcloud_bounds,
        progress=progress,
    )
    out = Path(out)
    params: dict[str, Any] = {"mlp": asdict(config)}
    if pointcloud_bounds is not None:  # the box the clouds were rendered in (image-only runs keep their key)
        params["pointcloud_bounds"] = [list(map(float, b)) for b in pointcloud_bounds]
    fp = fingerprint(demos, feats, params)
    if finished_run(out, fp):
        return out
    net, stats, loss = fit_mlp(feats, config, progress)
    out.mkdir(parents=True, exist_ok=True)
    _save_weights(out / MODEL_NAME, net, stats)
    extra = {**params, "final_loss": loss, "frames": len(feats.actions), "build_fingerprint": fp}
    return finish_run(out, run_config("mlp", demos, feats, config.seed, extra))


class MLPPolicy:
    """The trained MLP baseline behind the :class:`~raea.run.Policy` contract."""

    def __init__(self, net: MLPNet, stats: dict[str, np.ndarray], cfg: RunConfig) -> None:
        self.net, self.stats, self.cfg = net.eval(), stats, cfg
        self.tasks = cfg.train_tasks
        self.use_proprio = bool(cfg.require("mlp")["use_proprio"])
        self.features = FrozenImageFeatures(cfg)
        self.clouds = None
        if cfg.require("mlp").get("observation", "image") == "image+pointcloud":
            bounds = cfg.require("pointcloud_bounds")
            self.clouds = pointcloud_encoder(self.features.encoder, (tuple(bounds[0]), tuple(bounds[1])))

    @classmethod
    def from_pretrained(cls, run_dir: str | Path) -> MLPPolicy:
        """Loads a run folder written by :func:`train_mlp`."""
        return cls.from_run(load_config(Path(run_dir), "mlp"))

    @classmethod
    def from_run(cls, cfg: RunConfig) -> MLPPolicy:
        """Loads the MLP of a run (:func:`raea.run.load_policy` calls this)."""
        path = (cfg.run_dir or Path(".")) / MODEL_NAME
        tensors = read_safetensors(path)
        missing = [f"stats.{k}" for k in STAT_KEYS if f"stats.{k}" not in tensors]
        if missing:
            raise RunError(f"{path}: lacks the tensors {missing}")
        stats = {k: tensors[f"stats.{k}"].numpy() for k in STAT_KEYS}
        mc = cfg.require("mlp")
        net = MLPNet(len(stats["x_mean"]), len(stats["a_mean"]), int(mc["hidden"]), int(mc["layers"]))
        from raea.run import load_state_dict_checked

        load_state_dict_checked(net, path, {k[4:]: v for k, v in tensors.items() if k.startswith("net.")})
        return cls(net, stats, cfg)

    def reset(self) -> None:
        """The MLP is memoryless; nothing to clear."""

    def _task_index(self, task: str) -> int:
        if len(self.tasks) <= 1:
            return 0
        if task not in self.tasks:
            raise UserError(f"MLP policy was trained on tasks {list(self.tasks)}, not {task!r}")
        return self.tasks.index(task)

    def select_action(self, observation: dict) -> np.ndarray:
        """Observation dict -> raw action (float32, clipped to [-1, 1])."""
        f = self.features(observation)[None]
        if self.clouds is not None:
            cloud = observation.get("pointcloud")
            if cloud is None:
                raise UserError(
                    "the MLP was trained with point clouds (observation image+pointcloud) but the observation "
                    f"has no 'pointcloud'; it has {sorted(observation)}"
                )
            f = np.concatenate(
                [f, self.clouds.encode_views([np.asarray(cloud, np.float32)]).reshape(1, -1)], 1
            )
        p = np.asarray(observation["proprio"], np.float32)[None] if self.use_proprio else None
        x = _inputs(f, p, np.array([self._task_index(str(observation.get("task", "")))]), len(self.tasks))
        x = (x - self.stats["x_mean"]) / self.stats["x_std"]
        with torch.inference_mode():
            y = self.net(torch.from_numpy(x.astype(np.float32))).numpy()[0]
        return np.clip(y * self.stats["a_std"] + self.stats["a_mean"], -1.0, 1.0).astype(np.float32)


def suite_pointcloud_bounds(demos: str | Path) -> Any:
    """The point-cloud workspace box of the suite the dataset ``demos`` was collected in."""
    from raea.datasets import open_dataset
    from raea.sim.base import get_suite, suite_names

    source = open_dataset(Path(demos)).source
    bounds = get_suite(source).pointcloud_bounds if source in suite_names() else None
    if bounds is None:
        raise UserError(
            f"observation image+pointcloud: the demos {str(demos)!r} come from source {source!r}, which is no "
            "registered suite with point-cloud bounds; give --pointcloud-bounds"
        )
    return bounds
