"""``raea baseline``: train/build the paper §4 baselines on the same demonstrations as RAEA.

Examples::

    raea baseline mlp --demos DS --out RUN     # pretrained-feature MLP (R3M-style)
    raea baseline vinn --demos DS --out RUN    # nearest-neighbour action retrieval (VINN-style)
    raea baseline play --bank BANK --demos DS --out RUN   # play the nearest retrieved fragment's actions

Each writes a RUN dir that ``raea eval SUITE --policy RUN`` rolls out.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from raea.baselines.mlp import MLPConfig, train_mlp
from raea.baselines.vinn import VINNConfig, build_vinn
from raea.errors import UserError


def _split(spec: str | None) -> list[str] | None:
    return None if spec is None else [s.strip() for s in spec.split(",") if s.strip()]


@dataclass(frozen=True)
class _Data:
    """Which demonstrations a baseline learns from."""

    demos: Path
    """LeRobot dataset folder."""
    out: Path
    """RUN dir to write."""
    cameras: str | None = None
    """Comma-separated cameras (default: all of the dataset's)."""
    tasks: str | None = None
    """Comma-separated tasks (default: all of the dataset's)."""
    demos_per_task: int | None = None
    """Use the first N episodes of each task (default: all)."""
    cache_dir: Path | None = None
    """Demo feature cache (default: $RAEA_CACHE/baseline-features)."""
    progress: bool = True
    """Show progress bars."""

    def __post_init__(self) -> None:
        if not self.demos.is_dir():
            raise UserError(
                f"--demos {str(self.demos)!r} {'is not a folder' if self.demos.exists() else 'does not exist'}"
            )
        if self.out.exists() and not self.out.is_dir():
            raise UserError(f"--out {str(self.out)!r} exists and is not a folder")
        if self.demos_per_task is not None and not 1 <= self.demos_per_task <= 100_000:
            raise UserError(f"--demos-per-task must be in 1..100000, got {self.demos_per_task}")
        for flag, spec in (("--cameras", self.cameras), ("--tasks", self.tasks)):
            if spec is not None and not _split(spec):
                raise UserError(f"{flag} names nothing: {spec!r}")


@dataclass(frozen=True)
class MLPCommand(_Data):
    """Train the pretrained-feature MLP policy (frozen EfficientNet-Lite0 + proprio -> MLP -> action)."""

    steps: int = MLPConfig.steps
    """Optimiser steps."""
    batch_size: int = MLPConfig.batch_size
    """Frames per step."""
    lr: float = MLPConfig.lr
    """AdamW learning rate."""
    weight_decay: float = MLPConfig.weight_decay
    """AdamW weight decay."""
    hidden: int = MLPConfig.hidden
    """Hidden layer width."""
    layers: int = MLPConfig.layers
    """Hidden layers."""
    no_proprio: bool = False
    """Do not feed proprioception."""
    observation: str = "image"
    """What the MLP sees besides the proprioception: "image" or "image+pointcloud" (the frame's point cloud
    as the frozen depth-view vectors of RAEA's point-cloud branch; needs demos collected with --pointcloud)."""
    pointcloud_bounds: str | None = None
    """The workspace box the point-cloud encoder renders, "xmin,ymin,zmin,xmax,ymax,zmax" in metres (default:
    the demos' suite's)."""
    seed: int = 0
    """Training seed."""

    def run(self) -> Path:
        from raea.train.commands import parse_bounds

        bounds = parse_bounds(self.pointcloud_bounds) if self.pointcloud_bounds is not None else None
        cfg = MLPConfig(
            hidden=self.hidden,
            layers=self.layers,
            steps=self.steps,
            batch_size=self.batch_size,
            lr=self.lr,
            weight_decay=self.weight_decay,
            use_proprio=not self.no_proprio,
            seed=self.seed,
            observation=self.observation,
        )
        return train_mlp(
            self.demos,
            self.out,
            config=cfg,
            cameras=_split(self.cameras),
            tasks=_split(self.tasks),
            demos_per_task=self.demos_per_task,
            cache_dir=self.cache_dir,
            pointcloud_bounds=bounds,
            progress=self.progress,
        )


@dataclass(frozen=True)
class VINNCommand(_Data):
    """Build the VINN nearest-neighbour policy (k nearest demo frames, softmax(-distance) weights)."""

    k: int = VINNConfig.k
    """Neighbours per action."""
    temperature: float = VINNConfig.temperature
    """Softmax temperature on distances."""
    seed: int = 0
    """Recorded training seed (VINN is deterministic)."""

    def run(self) -> Path:
        return build_vinn(
            self.demos,
            self.out,
            config=VINNConfig(self.k, self.temperature),
            cameras=_split(self.cameras),
            tasks=_split(self.tasks),
            demos_per_task=self.demos_per_task,
            seed=self.seed,
            cache_dir=self.cache_dir,
            progress=self.progress,
        )


@dataclass(frozen=True)
class PlayCommand:
    """Retrieve-and-play over a memory bank: execute the nearest retrieved fragment's actions."""

    bank: Path
    """Memory bank holding the target demos (``raea bank add`` them)."""
    demos: Path
    """The target demos placed in the bank (they label the run: tasks, demo count, robot)."""
    out: Path
    """RUN dir to write."""
    scope: str = "task"
    """Retrieval scope: "task" (the observation's task), "instruction" (inferred from it) or "all"."""
    n_action_steps: int = 4
    """Actions of each retrieved fragment played before the next retrieval."""
    seed: int = 0
    """Recorded training seed (retrieve-and-play is deterministic)."""

    def __post_init__(self) -> None:
        for flag, path in (("--bank", self.bank), ("--demos", self.demos)):
            if not path.is_dir():
                raise UserError(
                    f"{flag} {str(path)!r} {'is not a folder' if path.exists() else 'does not exist'}"
                )
        if self.out.exists() and not self.out.is_dir():
            raise UserError(f"--out {str(self.out)!r} exists and is not a folder")

    def run(self) -> Path:
        from raea.baselines.play import build_play

        return build_play(
            self.bank,
            self.demos,
            self.out,
            scope=self.scope,
            n_action_steps=self.n_action_steps,
            seed=self.seed,
        )


def run_baseline(cmd: MLPCommand | VINNCommand | PlayCommand) -> int:
    """The ``raea baseline`` stage: trains (MLP) or builds (VINN) the run folder; returns 0."""
    out = cmd.run()
    print(f"wrote {out} (evaluate with: raea eval SUITE --policy {out} --tasks ...)")
    return 0
