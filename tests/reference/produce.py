"""A small fixed run at one thread whose outputs are stored as references (``reference.json``).

The run: a 2-episode Meta-World collection (frames), a memory bank built from a second 2-episode
collection (vectors), 20 training steps of RAEA on the first (weights), and 2 rollouts of the trained
policy from fixed evaluation seeds (actions). ``python tests/reference/produce.py`` rewrites the stored
values; ``tests/test_reference.py`` recomputes them and compares. Rewrite them only when a change is
meant to move an output, and say which one moved and why in the commit.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import sys
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).parent
REFERENCE = HERE / "reference.json"
TASK, BANK_TASK = "drawer-open-v3", "drawer-close-v3"
CAMERAS, SIZE = "corner,topview", 64
ROLLOUT_STEPS = 30


def machine() -> dict[str, str]:
    """What the outputs depend on besides the code: CPU model and flags, and the numeric libraries."""
    import mujoco
    import onnxruntime
    import torch

    cpu = flags = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and not cpu:
                cpu = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                flags = hashlib.sha256(line.split(":", 1)[1].strip().encode()).hexdigest()[:16]
    except OSError:
        pass
    return {
        "cpu": cpu or platform.processor(),
        "cpu_flags": flags,
        "machine": platform.machine(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "onnxruntime": onnxruntime.__version__,
        "mujoco": mujoco.__version__,
    }


def _sha(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


class _Recorder:
    """Wraps a policy and keeps every action it returns."""

    def __init__(self, policy: Any) -> None:
        self.policy, self.actions = policy, []

    def reset(self) -> None:
        self.policy.reset()

    def needs_observation(self) -> bool:
        return self.policy.needs_observation()

    def select_action(self, observation: dict) -> np.ndarray:
        action = np.asarray(self.policy.select_action(observation), np.float32)
        self.actions.append(action)
        return action


def run(root: Path) -> dict[str, Any]:
    """Runs the fixed pipeline under ``root`` and returns its outputs (checksums and small summaries)."""
    import torch

    torch.set_num_threads(1)
    from raea.bank.build import BuildConfig, build_bank
    from raea.datasets import open_dataset
    from raea.encoders import load_encoders
    from raea.eval.rollout import run_episode
    from raea.run import load_policy
    from raea.sim.base import get_suite
    from raea.sim.collect import CollectCmd, collect
    from raea.train.commands import TrainCmd, run_training

    suite = get_suite("metaworld")
    demos, bank_demos, bank = root / "demos", root / "bank-demos", root / "bank"
    common: dict[str, Any] = {
        "episodes": 2,
        "cameras": CAMERAS,
        "size": SIZE,
        "workers": 1,
        "progress": False,
    }
    collect(CollectCmd("metaworld", TASK, demos, seed=0, **common))
    collect(CollectCmd("metaworld", BANK_TASK, bank_demos, seed=1, **common))
    ds = open_dataset(demos)
    frames, means = [], []
    for ep in ds:
        frames += [ep.images[c] for c in sorted(ep.images)] + [ep.actions, ep.proprio]
        means.append([float(ep.images[c].astype(np.float64).mean()) for c in sorted(ep.images)])
    encoder = load_encoders(("text", "image"))
    build_bank(bank, [(str(bank_demos), open_dataset(bank_demos))], encoder, BuildConfig(), progress=False)
    from raea.bank.store import MemoryBank

    vectors = np.asarray(MemoryBank.open(bank).vectors)
    run_dir = root / "run"
    run_training(
        TrainCmd(
            demos=demos,
            out=run_dir,
            bank=bank,
            steps=20,
            batch_size=8,
            threads=1,
            checkpoint_every=10,
            cache_dir=root / "cache",
            progress=False,
        ),
        encoder=encoder,
    )
    from safetensors.numpy import load_file

    weights = load_file(str(run_dir / "model.safetensors"))
    policy = _Recorder(load_policy(run_dir))
    env = suite.make_env(TASK, cameras=CAMERAS.split(","), size=SIZE)
    rollouts = []
    for r in range(2):
        policy.actions = []
        run_episode(policy, env, TASK, suite.eval_env_seed(0, r), suite.instructions(TASK)[r], ROLLOUT_STEPS)
        rollouts.append(np.stack(policy.actions))
    env.close()
    names = sorted(weights)
    return {
        "frames": {"sha256": _sha(*frames), "episodes": ds.lengths, "mean_pixel": means},
        "bank_vectors": {
            "sha256": _sha(vectors),
            "shape": list(vectors.shape),
            "sum": float(vectors.astype(np.float64).sum()),
            "first": vectors[0, :8].astype(np.float64).tolist(),
        },
        "weights": {
            "sha256": _sha(*(weights[n] for n in names)),
            "norms": {n: float(np.linalg.norm(weights[n].astype(np.float64))) for n in names},
        },
        "rollout_actions": {
            "sha256": _sha(*rollouts),
            "actions": [a.astype(np.float64).tolist() for a in rollouts],
        },
    }


def main() -> int:
    import tempfile

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with tempfile.TemporaryDirectory() as tmp:
        out = run(Path(tmp))
    out["machine"] = machine()
    REFERENCE.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {REFERENCE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
