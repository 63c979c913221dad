"""The leakage guard against a real memory bank (raea.bank.MemoryBank), built from synthetic episodes."""

import zlib

import numpy as np
import pytest
from eval_synth import make_run

from raea.eval.leakage import LeakageError, check_leakage
from raea.run import read_run_config
from raea.schema import EmbodimentSpec, Episode

bank_mod = pytest.importorskip("raea.bank")
EMB = EmbodimentSpec("sawyer-metaworld", ("dx", "dy", "dz", "g"), ("x", "y", "z", "o"))


class _Text:
    modality, dim, identity = "text", 384, "text:test-hash:1"

    def encode(self, texts):
        v = np.stack([np.random.default_rng(zlib.crc32(t.encode())).standard_normal(384) for t in texts])
        return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


class _Image:
    modality, dim, identity = "image", 1280, "image:test-colour:1"

    def encode(self, images):
        v = np.asarray(images, np.float32).mean(axis=(1, 2)) @ np.ones((3, 1280), np.float32) + 1.0
        return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


class _Source:
    cameras = ["corner"]
    embodiment = EMB

    def __init__(self, tasks):
        rng = np.random.default_rng(0)
        self.episodes = [
            Episode(
                "metaworld",
                EMB,
                f"{t}/{k:06d}",
                t,
                [f"do {t}"],
                {"corner": rng.integers(0, 255, (6, 16, 16, 3), np.uint8)},
                rng.standard_normal((6, 4)).astype(np.float32),
                rng.standard_normal((6, 4)).astype(np.float32),
            )
            for t in tasks
            for k in range(2)
        ]

    def __len__(self):
        return len(self.episodes)

    def episode_meta(self, i):
        e = self.episodes[i]
        return {"source": e.source, "episode_id": e.episode_id, "task": e.task, "length": e.length}

    def episode_key(self, i):
        return f"toy:{self.episodes[i].episode_id}"

    def load_episode(self, i, cameras=None, images=True):
        return self.episodes[i]


@pytest.fixture(scope="module")
def bank(tmp_path_factory):
    from raea.encoders import MultiModalEncoder

    out = tmp_path_factory.mktemp("bank") / "b"
    enc = MultiModalEncoder({"text": _Text(), "image": _Image()}, dim=32, seed=0)
    cfg = bank_mod.BuildConfig(fragment_length=4, stride=2, batch_size=8, commit_every=8)
    bank_mod.build_bank(out, [("toy", _Source(["door-open-v3", "hammer-v3"]))], enc, cfg, progress=False)
    return out


def test_real_bank_with_an_evaluated_task_is_refused(bank, tmp_path):
    cfg = read_run_config(make_run(tmp_path, "p", {"policy_type": "random", "bank_path": str(bank)}))
    with pytest.raises(LeakageError, match=r"holds evaluated task\(s\) \['hammer-v3'\]"):
        check_leakage(cfg, ["drawer-open-v3", "hammer-v3"], [1_000_000_000])
    check_leakage(cfg, ["drawer-open-v3", "assembly-v3"], [1_000_000_000])  # the other tasks: allowed


def test_a_memory_of_the_runs_own_target_demos_is_allowed_up_to_its_demo_count(bank, tmp_path):
    """A generalist's memory holds the target demos of the task it is evaluated on (its memory_tasks):
    allowed with at most num_demos episodes of the task; any other evaluated task in the bank is not."""
    base = {"policy_type": "random", "bank_path": str(bank), "memory_tasks": ["hammer-v3"]}
    cfg = read_run_config(make_run(tmp_path, "m2", {**base, "num_demos": 2}))
    check_leakage(cfg, ["hammer-v3"], [1_000_000_000])
    with pytest.raises(LeakageError, match="holds evaluated task"):
        check_leakage(cfg, ["hammer-v3", "door-open-v3"], [1_000_000_000])
    few = read_run_config(make_run(tmp_path, "m1", {**base, "num_demos": 1}))
    with pytest.raises(LeakageError, match="more than the run's 1 target demonstrations"):
        check_leakage(few, ["hammer-v3"], [1_000_000_000])
