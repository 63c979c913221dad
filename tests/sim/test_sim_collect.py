"""Tests for ``raea collect metaworld``: round trip through the store, determinism, resume, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from raea.cli import main
from raea.datasets import DatasetError, LeRobotDataset
from raea.sim.base import SimError
from raea.sim.collect import (
    MAX_TRIES,
    CollectCmd,
    EpisodeResult,
    collect,
    episode_id,
    episode_seed,
    render_snapshots,
    rollout,
)
from raea.sim.metaworld import EVAL_SEED_BASE, MetaWorldEnv
from raea.sim.metaworld.paraphrases import instructions

TASK = "drawer-open-v3"


def _cfg(out: Path, **kw: object) -> CollectCmd:
    base: dict = dict(tasks=TASK, out=out, episodes=2, cameras="corner,topview", size=64, seed=0, workers=1)
    base.update(kw)
    return CollectCmd("metaworld", **base)


@pytest.fixture(scope="module")
def in_process(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The interface run's dataset, collected in this process (workers=1)."""
    out = tmp_path_factory.mktemp("collect") / "ds"
    summary = collect(_cfg(out))
    assert summary[TASK].collected == 2 and summary[TASK].skipped == 0
    return out


def test_episode_seeds() -> None:
    seeds = {episode_seed(0, TASK, j, k, EVAL_SEED_BASE) for j in range(20) for k in range(MAX_TRIES)}
    assert len(seeds) == 20 * MAX_TRIES  # no collisions within a task
    assert all(0 <= s < EVAL_SEED_BASE for s in seeds)
    assert episode_seed(0, TASK, 3, 1, EVAL_SEED_BASE) == episode_seed(0, TASK, 3, 1, EVAL_SEED_BASE)
    assert episode_seed(0, TASK, 3, 1, EVAL_SEED_BASE) != episode_seed(1, TASK, 3, 1, EVAL_SEED_BASE)
    assert episode_seed(0, TASK, 3, 1, EVAL_SEED_BASE) != episode_seed(0, "hammer-v3", 3, 1, EVAL_SEED_BASE)
    assert episode_id(TASK, 7) == "drawer-open-v3/000007"


def test_round_trip_through_the_store(in_process: Path) -> None:
    info = json.loads((in_process / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 2
    for key in ("action", "observation.state", "observation.images.corner", "observation.images.topview"):
        assert key in info["features"]
    ds = LeRobotDataset(in_process)
    assert len(ds) == 2 and ds.version == "v3.0" and sorted(ds.cameras) == ["corner", "topview"]
    for j in range(2):
        ep = ds[j]
        assert ep.episode_id == f"{TASK}/{j:06d}" and ep.task == TASK and ep.source == "metaworld"
        assert ep.seed in {episode_seed(0, TASK, j, k, EVAL_SEED_BASE) for k in range(MAX_TRIES)}
        assert list(ep.instructions) == list(instructions(TASK))
        assert ep.images["corner"].shape == (ep.length, 64, 64, 3)
        assert ep.extra["environment_state"].shape == (ep.length, 39)
        # known answer: replaying the recorded seed reproduces the episode exactly
        with MetaWorldEnv(TASK, cameras=("corner", "topview"), size=64, render=j == 0) as env:
            obs, actions, success, first = rollout(env, int(ep.seed), stop_after=10)
        assert first is not None and len(actions) == ep.length == first + 11
        np.testing.assert_array_equal(ep.actions, actions.astype(np.float32))
        np.testing.assert_array_equal(ep.proprio, np.stack([o["proprio"] for o in obs]))
        if j == 0:  # lossless video: frames come back bit-exact
            np.testing.assert_array_equal(ep.images["corner"], np.stack([o["images"]["corner"] for o in obs]))
        assert ep.success is None or (np.array_equal(ep.success, success) and ep.success[-1])


def test_cli_interface_is_deterministic_across_worker_counts(tmp_path: Path, in_process: Path) -> None:
    out = tmp_path / "cli"
    argv = ["collect", "metaworld", "--tasks", TASK, "--episodes", "2", "--cameras", "corner,topview"]
    argv += ["--size", "64", "--out", str(out), "--seed", "0"]  # default --workers 2: a process pool
    assert main(argv) == 0
    a, b = LeRobotDataset(out), LeRobotDataset(in_process)
    assert len(a) == len(b) == 2
    for j in range(2):
        ea, eb = a[j], b[j]
        assert ea.episode_id == eb.episode_id and ea.seed == eb.seed
        np.testing.assert_array_equal(ea.actions, eb.actions)
        np.testing.assert_array_equal(ea.images["topview"], eb.images["topview"])


def _ids(path: Path) -> list[str]:
    ds = LeRobotDataset(path)
    return [ds.episode_meta(i)["episode_id"] for i in range(len(ds))]


def test_resume_after_a_smaller_run_and_after_an_interruption(tmp_path: Path) -> None:
    out = tmp_path / "resume"
    small = dict(cameras="corner", size=32)
    first = collect(_cfg(out, episodes=1, **small))
    assert first[TASK].collected == 1
    seed0 = LeRobotDataset(out)[0].seed

    def interrupt(res: EpisodeResult) -> None:
        if res.index == 1:
            raise KeyboardInterrupt  # as if Ctrl-C arrived right after episode 1 was written

    with pytest.raises(KeyboardInterrupt):
        collect(_cfg(out, episodes=3, **small), on_episode=interrupt)
    assert _ids(out) == [f"{TASK}/000000", f"{TASK}/000001"]
    again = collect(_cfg(out, episodes=3, **small))
    assert again[TASK].skipped == 2 and again[TASK].collected == 1
    assert _ids(out) == [f"{TASK}/{j:06d}" for j in range(3)]
    ds = LeRobotDataset(out)
    assert ds[0].seed == seed0 and len({ds.episode_meta(i)["seed"] for i in range(3)}) == 3
    # a complete dataset: rerunning does nothing
    assert collect(_cfg(out, episodes=3, **small))[TASK].collected == 0


def test_a_folder_with_a_different_dataset_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "other"
    collect(_cfg(out, episodes=1, cameras="corner", size=32))
    with pytest.raises(DatasetError, match="different dataset"):
        collect(_cfg(out, episodes=1, cameras="corner", size=40))
    argv = ["collect", "metaworld", "--tasks", TASK, "--episodes", "1", "--cameras", "topview"]
    assert main([*argv, "--size", "32", "--out", str(out), "--workers", "1"]) == 2
    assert "different dataset" in capsys.readouterr().err
    assert _ids(out) == [f"{TASK}/000000"]


def test_bad_flags(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    base = ["collect", "metaworld", "--out", str(tmp_path / "x")]
    assert main([*base, "--tasks", "drawer-opn-v3"]) == 2
    err = capsys.readouterr().err
    assert "'drawer-opn-v3'." in err and "'drawer-open-v3'?" in err and len(err.splitlines()) <= 2
    assert main([*base, "--tasks", TASK, "--cameras", "corner,cornr2"]) == 2
    err = capsys.readouterr().err
    assert "'cornr2'." in err and "'corner2'" in err
    assert main([*base, "--tasks", TASK, "--episodes", "0"]) == 2
    err = capsys.readouterr().err
    assert "--episodes" in err and "got 0" in err
    assert not (tmp_path / "x").exists()
    with pytest.raises(SimError, match="--size"):
        CollectCmd("metaworld", tasks=TASK, out=tmp_path, size=4)


@pytest.mark.slow
def test_depth_pointcloud_audio_collection(tmp_path: Path) -> None:
    out = tmp_path / "full"
    collect(
        _cfg(
            out,
            episodes=1,
            cameras="corner",
            size=32,
            depth=True,
            pointcloud=True,
            pointcloud_points=256,
            audio=True,
        )
    )
    ep = LeRobotDataset(out)[0]
    assert ep.depth is not None and ep.depth["corner"].shape == (ep.length, 32, 32)
    assert ep.pointcloud is not None and ep.pointcloud.shape == (ep.length, 256, 3)
    assert ep.audio is not None and len(ep.audio) == 5 and ep.audio[0][1].dtype == np.float32


@pytest.mark.slow
def test_resume_after_the_process_is_killed(tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "killed"
    argv = [sys.executable, "-m", "raea.cli", "collect", "metaworld", "--tasks", TASK, "--episodes", "4"]
    argv += ["--cameras", "corner", "--size", "32", "--out", str(out), "--workers", "1"]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=os.environ.copy())
    second = out / "data" / "chunk-000" / "file-001.parquet"  # episode 1 is being written: 0 is committed
    deadline = time.monotonic() + 240
    while not second.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = _ids(out)
    assert 1 <= len(done) <= 4 and done == [f"{TASK}/{j:06d}" for j in range(len(done))]
    collect(_cfg(out, episodes=4, cameras="corner", size=32))
    assert _ids(out) == [f"{TASK}/{j:06d}" for j in range(4)]


def test_a_replayed_rollout_takes_the_same_steps_without_asking_the_expert() -> None:
    from toy_suite import ToyEnv

    env = ToyEnv("reach-right")
    env.set_rendering(False)
    obs, actions, success, first = rollout(env, 7, stop_after=3)
    assert first is not None and len(actions) == first + 4 and success[first]
    asked = []
    env.expert_action = lambda o: asked.append(o)  # type: ignore[method-assign]
    env.set_rendering(True)
    seen, again, flags, first_again = rollout(env, 7, stop_after=3, replay=actions)
    assert asked == [] and first_again == first
    np.testing.assert_array_equal(again, actions)
    np.testing.assert_array_equal(flags, success)
    np.testing.assert_array_equal(
        np.stack([o["proprio"] for o in seen]), np.stack([o["proprio"] for o in obs])
    )
    assert seen[0]["images"] and not obs[0]["images"]


def test_a_dry_run_s_saved_states_are_drawn_without_stepping_again() -> None:
    from toy_suite import GOALS, ToyEnv

    class SnapshotToy(ToyEnv):
        renders_snapshots = True

        def snapshot(self) -> tuple[np.ndarray, int]:
            return self._pos.copy(), self._steps

        def render_snapshot(self, snap: tuple[np.ndarray, int], step: int) -> dict:
            self._pos = snap[0].copy()
            assert snap[1] == step
            return {"images": {c: self._draw(c, np.asarray(GOALS[self.task])) for c in self.cameras}}

    env = SnapshotToy("reach-up", cameras=("above", "tilted"))
    env.set_rendering(True)
    seen, *_ = rollout(env, 9, stop_after=2)
    env.set_rendering(False)
    snaps: list = []
    obs, _, _, first = rollout(env, 9, stop_after=2, snapshots=snaps)
    assert first is not None and len(snaps) == len(obs) == len(seen) and not obs[0]["images"]
    env.step = None  # type: ignore[assignment,method-assign]  (drawing must not step)
    render_snapshots(env, obs, snaps)
    for a, b in zip(seen, obs, strict=True):
        for cam in ("above", "tilted"):
            np.testing.assert_array_equal(a["images"][cam], b["images"][cam])
        np.testing.assert_array_equal(a["proprio"], b["proprio"])
