"""Shared pieces of the baseline run folders: the config both write, and re-opening their frozen encoder.

Paper §4 compares RAEA with pretrained-feature policies (R3M). Our baselines write a run folder that
:func:`raea.run.load_policy` reads: ``config.json`` (written last, so a folder with a config is
complete) plus weights.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from raea.baselines.features import DemoFeatures, make_image_encoder
from raea.errors import UserError
from raea.run import CONFIG_NAME, RunConfig, RunError, read_run_config, write_run_config


def run_config(
    policy_type: str, demos: str | Path, feats: DemoFeatures, seed: int, extra: Mapping[str, Any]
) -> RunConfig:
    """The ``config.json`` of a baseline trained/built on ``feats`` from the dataset ``demos``."""
    from raea.sim.base import suite_names

    return RunConfig(
        policy_type,
        method=policy_type,
        suite=feats.source if feats.source in suite_names() else None,
        cameras=tuple(feats.cameras),
        image_size=feats.image_size,
        pointcloud_points=feats.pointcloud_points,
        train_tasks=tuple(feats.tasks),
        num_demos=feats.num_demos,
        seed=seed,
        demos_path=Path(demos).resolve(),
        extra={
            "episodes_per_task": dict(feats.episodes_per_task),
            "encoder_identity": feats.encoder_identity,
            "action_dim": int(feats.actions.shape[1]),
            "proprio_dim": int(feats.proprio.shape[1]),
            "embodiment": feats.embodiment,
            **extra,
        },
    )


def fingerprint(demos: str | Path, feats: DemoFeatures, params: Mapping[str, Any]) -> str:
    """Stable short hash of what a run was built from (to skip rebuilding a finished identical run).

    Args:
        demos: the dataset folder.
        feats: the demo features the run uses.
        params: the method's own settings, e.g. ``{"mlp": asdict(config)}``.
    """
    parts = {
        **params,
        "demos": str(Path(demos).resolve()),
        "eps": feats.episodes_per_task,
        "cams": feats.cameras,
        "enc": feats.encoder_identity,
        "n": len(feats.actions),
    }
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def finished_run(out: Path, fp: str) -> bool:
    """True if ``out`` already holds a complete run with fingerprint ``fp``."""
    if not (out / CONFIG_NAME).is_file():
        return False
    try:
        return read_run_config(out).get("build_fingerprint") == fp
    except RunError:
        return False


def finish_run(out: Path, config: RunConfig) -> Path:
    """Writes ``config.json`` (atomically, after the weights) and returns the run folder."""
    write_run_config(out, config)
    return out


def load_config(run_dir: Path, policy_type: str) -> RunConfig:
    """Reads a baseline's config.json and checks its ``policy_type``."""
    cfg = read_run_config(run_dir)
    if cfg.policy_type != policy_type:
        raise RunError(f"{cfg.path}: policy_type is {cfg.policy_type!r}, expected {policy_type!r}")
    return cfg


class FrozenImageFeatures:
    """Encodes one observation's cameras with the encoder the run was built with (identity checked)."""

    def __init__(self, cfg: RunConfig) -> None:
        self.cameras = cfg.cameras
        self.image_size = cfg.image_size
        self.encoder = make_image_encoder()
        if self.encoder.identity != cfg.require("encoder_identity"):
            raise RunError(
                f"{cfg.path}: built with image encoder {cfg.get('encoder_identity')!r}, but this machine's "
                f"encoder is {self.encoder.identity!r}; rebuild the run"
            )

    def __call__(self, observation: Mapping[str, Any]) -> np.ndarray:
        """``observation["images"]`` -> ``(C * dim,)`` float32."""
        images = observation["images"]
        for c in self.cameras:
            if c not in images:
                raise UserError(
                    f"observation lacks camera {c!r} (has {sorted(images)}); the policy needs {list(self.cameras)}"
                )
            if images[c].shape[0] != self.image_size:
                raise UserError(
                    f"camera {c!r} image is {images[c].shape[:2]}, the policy was trained at {self.image_size}²"
                )
        batch = np.stack([np.asarray(images[c], dtype=np.uint8) for c in self.cameras])  # (C, H, W, 3)
        return np.asarray(self.encoder.encode(batch), np.float32).reshape(-1)  # same order as frame_features
