"""A tiny trained RAEA run of the toy suite's robot (a 2-D point, cameras "above" and "tilted", 32 px) for
the server tests, with the stand-in encoders of the training tests (tests only)."""

from __future__ import annotations

import sys
import zlib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "sim"))

from train_synth import fake_encoder, train_cmd  # noqa: E402

from raea.schema import EmbodimentSpec, Episode  # noqa: E402

EMB = EmbodimentSpec("toy-point", ("vx", "vy"), ("x", "y"))  # the toy suite's robot
CAMS = {"above": (32, 32), "tilted": (32, 32)}
TASK = "reach-left"


def episode(task: str, k: int, T: int = 10, emb: EmbodimentSpec = EMB, cams: dict = CAMS) -> Episode:
    rng = np.random.default_rng(zlib.crc32(f"{task}/{k}".encode()))
    return Episode(
        source="toy",
        embodiment=emb,
        episode_id=f"{task}/{k:06d}",
        task=task,
        instructions=[f"move the point {task.split('-')[1]}"],
        images={c: rng.integers(0, 256, (T, h, w, 3), dtype=np.uint8) for c, (h, w) in cams.items()},
        proprio=rng.uniform(-0.5, 0.5, (T, emb.proprio_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, (T, emb.action_dim)).astype(np.float32),
        seed=k,
        fps=10.0,
    )


def write(root: Path, tasks: tuple[str, ...], n: int, emb: EmbodimentSpec = EMB, cams: dict = CAMS) -> Path:
    from raea.datasets import LeRobotWriter

    with LeRobotWriter(root, embodiment=emb, fps=10.0, robot_type="point", source="toy", cameras=cams) as w:
        for task in tasks:
            for k in range(n):
                w.add_episode(episode(task, k, emb=emb, cams=cams))
    return root


def make_run(
    root: Path, k: int = 2, emb: EmbodimentSpec = EMB, cams: dict = CAMS, task: str = TASK
) -> tuple[Path, object]:
    """Trains the tiny run (1 step; retrieval k from a bank of two other tasks); returns (RUN, encoder).

    The default robot is the toy suite's; ``emb`` and ``cams`` give another (e.g. Meta-World's)."""
    from raea.bank import BuildConfig, build_bank
    from raea.datasets import open_dataset
    from raea.train.commands import run_training

    enc = fake_encoder()
    demos = write(root / "demos", (task,), 3, emb, cams)
    bank = None
    if k:
        other = write(root / "bank-demos", ("reach-right", "reach-up"), 2, emb, cams)
        bank = root / "bank"
        build_bank(
            bank,
            [("toy", open_dataset(other))],
            enc,
            BuildConfig(fragment_length=4, stride=2),
            progress=False,
        )
    cmd = train_cmd(root, demos, bank, f"run-k{k}", k=k, steps=1, batch_size=2, chunk=2)
    run_training(cmd, encoder=enc)
    return cmd.out, enc


def observation(t: int, size: tuple[int, int] = (32, 32), instruction: str = "move the point left") -> dict:
    """A request in the default key map: cameras by name, "proprio", "prompt"."""
    rng = np.random.default_rng(t)
    return {
        "above": rng.integers(0, 256, (*size, 3), dtype=np.uint8),
        "tilted": rng.integers(0, 256, (*size, 3), dtype=np.uint8),
        "proprio": rng.uniform(-0.5, 0.5, 2).astype(np.float32),
        "prompt": instruction,
    }
