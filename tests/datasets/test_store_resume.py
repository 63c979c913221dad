"""Appending after reopening, crashes in the middle of add_episode, and refusing other datasets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from store_synth import EMB, make_episode, writer_kwargs

from raea.datasets import DatasetError, LeRobotDataset, LeRobotWriter
from raea.datasets import writer as writer_mod
from raea.datasets.verify import verify_dataset
from raea.schema import EmbodimentSpec


def test_append_after_reopen_continues_indices(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    with LeRobotWriter(root, **writer_kwargs()) as w:
        w.add_episode(make_episode(0))
        w.add_episode(make_episode(1, T=7))
    with LeRobotWriter(root, **writer_kwargs()) as w:
        assert w.committed_episode_ids == {"drawer-open-v3/000000", "drawer-open-v3/000001"}
        assert w.add_episode(make_episode(2, T=5)) == 2
        with pytest.raises(DatasetError, match=r"'drawer-open-v3/000001' is already in the dataset"):
            w.add_episode(make_episode(1, T=7))
    ds = LeRobotDataset(root)
    assert len(ds) == 3 and [ds.episode_meta(i)["length"] for i in range(3)] == [12, 7, 5]
    assert np.array_equal(ds[2].actions, make_episode(2, T=5).actions)
    info = json.loads((root / "meta/info.json").read_text())
    assert (info["total_episodes"], info["total_frames"]) == (3, 24)
    assert verify_dataset(root, progress=False) == []


def test_meta_files_roll_over_and_resume(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(writer_mod, "EPISODES_PER_META_FILE", 2)
    root = tmp_path / "ds"
    kw = writer_kwargs(extras=False)
    with LeRobotWriter(root, **kw) as w:
        for k in range(3):
            w.add_episode(make_episode(k, T=4, extras=False))
    with LeRobotWriter(root, **kw) as w:
        w.add_episode(make_episode(3, T=4, extras=False))
        w.add_episode(make_episode(4, T=4, extras=False))
    assert sorted(p.name for p in (root / "meta/episodes/chunk-000").iterdir()) == [
        "file-000.parquet",
        "file-001.parquet",
        "file-002.parquet",
    ]
    ds = LeRobotDataset(root)
    assert [ds.episode_meta(i)["episode_id"] for i in range(5)] == [
        f"drawer-open-v3/{k:06d}" for k in range(5)
    ]
    assert verify_dataset(root, progress=False) == []


class Crash(RuntimeError):
    pass


def test_crash_after_data_before_meta_leaves_dataset_as_before(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "ds"
    w = LeRobotWriter(root, **writer_kwargs())
    w.add_episode(make_episode(0))

    def boom(self: LeRobotWriter, tmp: Path, final: Path) -> None:
        raise Crash("killed before the metadata commit")

    monkeypatch.setattr(LeRobotWriter, "_commit_meta", boom)
    with pytest.raises(Crash):
        w.add_episode(make_episode(1, task="new-task-v3"))  # data, videos, audio, tasks already written
    assert (root / "data/chunk-000/file-001.parquet").exists()  # the orphan the crash left
    ds = LeRobotDataset(root)  # readable, without the partial episode
    assert len(ds) == 1 and ds.tasks[:1] == ["drawer-open-v3 instruction"]
    assert np.array_equal(ds[0].actions, make_episode(0).actions)
    assert any("no episode references" in p for p in verify_dataset(root, progress=False))
    w._unlock()  # the "dead" process releases its lock
    monkeypatch.undo()
    with LeRobotWriter(root, **writer_kwargs()) as w2:  # reopening repairs and continues
        assert w2.committed_episode_ids == {"drawer-open-v3/000000"}
        assert not (root / "data/chunk-000/file-001.parquet").exists()
        assert w2.add_episode(make_episode(1)) == 1
    ds = LeRobotDataset(root)
    assert len(ds) == 2 and ds.tasks == ["drawer-open-v3 instruction"]
    assert np.array_equal(ds[1].images["corner"], make_episode(1).images["corner"])
    assert verify_dataset(root, progress=False) == []


def test_crash_while_encoding_video_leaves_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root = tmp_path / "ds"
    with LeRobotWriter(root, **writer_kwargs(extras=False)) as w:
        w.add_episode(make_episode(0, extras=False))
        real = writer_mod.encode_video

        def half(path: Path, frames: np.ndarray, fps: float, atomic: bool = True) -> None:
            real(path, frames[:2], fps, atomic)
            raise Crash("killed while encoding")

        monkeypatch.setattr(writer_mod, "encode_video", half)
        with pytest.raises(Crash):
            w.add_episode(make_episode(1, extras=False))
        assert not list(root.rglob(".*.tmp")) and not list(root.rglob("file-001.*"))  # nothing published
        assert verify_dataset(root, progress=False) == []
        monkeypatch.undo()
        assert w.add_episode(make_episode(1, extras=False)) == 1  # the same writer carries on
    assert verify_dataset(root, progress=False) == []
    assert np.array_equal(LeRobotDataset(root)[1].images["topview"], make_episode(1).images["topview"])


def test_refuses_a_folder_holding_a_different_dataset(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    with LeRobotWriter(root, **writer_kwargs()) as w:
        w.add_episode(make_episode(0))
    with pytest.raises(
        DatasetError, match=r"different dataset.*observation\.images\.corner.*\[24, 32, 3\].*\[48, 64, 3\]"
    ):
        LeRobotWriter(root, **writer_kwargs(cameras={"corner": (48, 64), "topview": (24, 32)}))
    with pytest.raises(DatasetError, match=r"fingerprint\.version: 1 on disk, 2 requested"):
        LeRobotWriter(root, **writer_kwargs(fingerprint={"simulator": "test", "version": 2}))
    other = EmbodimentSpec("franka", EMB.action_names, EMB.proprio_names)
    with pytest.raises(DatasetError, match=r"embodiment\.name: 'sawyer-test' on disk, 'franka' requested"):
        LeRobotWriter(root, **writer_kwargs(embodiment=other))
    with LeRobotWriter(root, **writer_kwargs()) as w:  # the same settings still open it
        assert w.num_episodes == 1


def test_refuses_non_raea_and_non_dataset_folders(tmp_path: Path) -> None:
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk/notes.txt").write_text("hello")
    with pytest.raises(DatasetError, match=r"not empty \(\['notes.txt'\]\) and holds no meta/info.json"):
        LeRobotWriter(tmp_path / "junk", **writer_kwargs())
    (tmp_path / "user/meta").mkdir(parents=True)
    (tmp_path / "user/meta/info.json").write_text(json.dumps({"codebase_version": "v3.0", "features": {}}))
    with pytest.raises(DatasetError, match=r"raea did not write \(no meta/raea.json\)"):
        LeRobotWriter(tmp_path / "user", **writer_kwargs())


def test_second_writer_on_the_same_folder_is_refused(tmp_path: Path) -> None:
    with (
        LeRobotWriter(tmp_path / "ds", **writer_kwargs()),
        pytest.raises(DatasetError, match="another LeRobotWriter"),
    ):
        LeRobotWriter(tmp_path / "ds", **writer_kwargs())
    with LeRobotWriter(tmp_path / "ds", **writer_kwargs()) as w:  # released on close
        assert w.num_episodes == 0


_KILLED_WRITER = """
import sys
sys.path.insert(0, {here!r})
from store_synth import make_episode, writer_kwargs
from raea.datasets import LeRobotWriter
w = LeRobotWriter({root!r}, **writer_kwargs())
for k in range(len(w.committed_episode_ids), 10_000):
    w.add_episode(make_episode(k, T=6))
"""


@pytest.mark.parametrize("kill_after", [0.0, 0.37])
def test_sigkill_during_collection_then_resume(tmp_path: Path, kill_after: float) -> None:
    """A writer process killed with SIGKILL at an arbitrary moment leaves a dataset that reopens cleanly."""
    import subprocess
    import sys
    import time

    root = tmp_path / "ds"
    code = _KILLED_WRITER.format(here=str(Path(__file__).parent), root=str(root))
    proc = subprocess.Popen([sys.executable, "-c", code])
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(list(root.glob("data/chunk-000/*.parquet"))) < 3:
            time.sleep(0.01)
        time.sleep(kill_after)
    finally:
        proc.kill()
        proc.wait()
    n = len(LeRobotDataset(root))
    assert n >= 2
    with LeRobotWriter(root, **writer_kwargs()) as w:  # repairs whatever the kill left
        assert w.committed_episode_ids == {f"drawer-open-v3/{k:06d}" for k in range(n)}
        w.add_episode(make_episode(n, T=6))
    ds = LeRobotDataset(root)
    assert len(ds) == n + 1
    assert np.array_equal(ds[n].images["corner"], make_episode(n, T=6).images["corner"])
    assert verify_dataset(root, progress=False) == []
