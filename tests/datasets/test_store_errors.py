"""Bad input gives a DatasetError that names the file (or episode) and the offending value."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from store_synth import make_episode, writer_kwargs

from raea.datasets import DatasetError, LeRobotDataset, LeRobotWriter


@pytest.fixture()
def ds_root(tmp_path: Path) -> Path:
    root = tmp_path / "ds"
    with LeRobotWriter(root, **writer_kwargs(extras=False)) as w:
        w.add_episode(make_episode(0, extras=False))
        w.add_episode(make_episode(1, extras=False))
    return root


def test_missing_info_json(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match=r"empty/meta/info.json: file not found"):
        LeRobotDataset(tmp_path / "empty")
    with pytest.raises(DatasetError, match=r"nowhere: dataset folder not found"):
        LeRobotDataset(tmp_path / "nowhere")


def test_unknown_codebase_version(ds_root: Path) -> None:
    info = json.loads((ds_root / "meta/info.json").read_text())
    info["codebase_version"] = "v1.6"
    (ds_root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(
        DatasetError,
        match=r"info.json: unknown codebase_version 'v1.6'; raea reads \['v3.0', 'v2.1', 'v2.0'\]",
    ):
        LeRobotDataset(ds_root)


def test_truncated_parquet(ds_root: Path) -> None:
    path = ds_root / "data/chunk-000/file-001.parquet"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(DatasetError, match=r"episode 1: .*file-001.parquet: \d+ bytes, \d+ were written"):
        LeRobotDataset(ds_root)  # the stored checksums catch it on opening
    ds = LeRobotDataset(ds_root, check="none")
    assert np.array_equal(ds[0].actions, make_episode(0, extras=False).actions)  # others still read
    with pytest.raises(
        DatasetError, match=r"file-001.parquet: unreadable parquet file \(\d+ bytes; truncated or corrupt"
    ):
        ds.load_episode(1)


def test_truncated_episode_metadata(ds_root: Path) -> None:
    path = ds_root / "meta/episodes/chunk-000/file-000.parquet"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(DatasetError, match=r"meta/episodes/chunk-000/file-000.parquet: unreadable parquet"):
        LeRobotDataset(ds_root)


def test_corrupt_mp4(ds_root: Path) -> None:
    path = ds_root / "videos/observation.images.corner/chunk-000/file-000.mp4"
    raw = bytearray(path.read_bytes())
    raw[: len(raw)] = bytes(len(raw))  # all zeros: no container left
    path.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match=r"file-000.mp4: checksum mismatch"):
        LeRobotDataset(ds_root)  # the stored checksums catch it on opening; the decoder would too:
    with pytest.raises(
        DatasetError, match=r"observation.images.corner/chunk-000/file-000.mp4: cannot decode video"
    ):
        LeRobotDataset(ds_root, check="none").load_episode(0)


def test_truncated_mp4_misses_frames(ds_root: Path) -> None:
    path = ds_root / "videos/observation.images.topview/chunk-000/file-001.mp4"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    with pytest.raises(DatasetError, match=r"file-001.mp4: \d+ bytes"):
        LeRobotDataset(ds_root)
    with pytest.raises(DatasetError, match=r"file-001.mp4: (cannot decode video|no frame|no frames)"):
        LeRobotDataset(ds_root, check="none").load_episode(1)


def test_unknown_camera_suggests_a_close_name(ds_root: Path) -> None:
    with pytest.raises(DatasetError, match=r"unknown camera 'top_view'.*Did you mean 'topview'\?"):
        LeRobotDataset(ds_root).load_episode(0, cameras=["top_view"])
    with pytest.raises(IndexError, match=r"episode index 7 out of range 0..1"):
        LeRobotDataset(ds_root)[7]


def test_writer_rejects_mismatched_cameras_and_shapes(tmp_path: Path) -> None:
    with LeRobotWriter(tmp_path / "ds", **writer_kwargs(extras=False)) as w:
        ep = make_episode(0, extras=False)
        del ep.images["topview"]
        with pytest.raises(
            DatasetError,
            match=r"'drawer-open-v3/000000' has cameras \['corner'\], the dataset holds \['corner', 'topview'\]",
        ):
            w.add_episode(ep)
        ep = make_episode(0, extras=False)
        ep.images["corner"] = np.zeros((12, 48, 64, 3), np.uint8)
        with pytest.raises(
            DatasetError, match=r"images\['corner'\] has shape \(12, 48, 64, 3\), expected \(12, 24, 32, 3\)"
        ):
            w.add_episode(ep)
        with pytest.raises(DatasetError, match=r"has depth but the dataset was opened with depth=False"):
            w.add_episode(make_episode(0))
        ep = make_episode(0, extras=False)
        ep.source = "elsewhere"
        with pytest.raises(DatasetError, match=r"has source 'elsewhere', the dataset holds 'synthetic'"):
            w.add_episode(ep)
        assert w.num_episodes == 0
    with LeRobotWriter(tmp_path / "ds2", **writer_kwargs()) as w:
        ep = make_episode(0)
        assert ep.pointcloud is not None
        ep.pointcloud = ep.pointcloud[:, :5]
        with pytest.raises(DatasetError, match=r"pointcloud has shape \(12, 5, 3\), expected \(12, 16, 3\)"):
            w.add_episode(ep)


def test_writer_argument_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"fps must be positive, got 0"):
        LeRobotWriter(tmp_path / "a", **writer_kwargs(fps=0))
    with pytest.raises(DatasetError, match=r"fingerprint must be JSON-serialisable"):
        LeRobotWriter(tmp_path / "b", **writer_kwargs(fingerprint={"f": object()}))
    w = LeRobotWriter(tmp_path / "c", **writer_kwargs(extras=False))
    w.close()
    w.close()  # idempotent
    with pytest.raises(DatasetError, match=r"writer is closed"):
        w.add_episode(make_episode(0, extras=False))


def test_unstored_extra_keys_are_reported_once(tmp_path: Path) -> None:
    with LeRobotWriter(tmp_path / "ds", **writer_kwargs(extras=False)) as w:
        ep = make_episode(0, extras=False)
        ep.extra["camera_K"] = np.eye(3)
        with pytest.warns(UserWarning, match=r"extra keys \['camera_K'\] are not stored"):
            w.add_episode(ep)
        ep = make_episode(1, extras=False)
        ep.extra["camera_K"] = np.eye(3)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a second warning for the same key would fail here
            w.add_episode(ep)
    with pytest.raises(DatasetError, match=r"exists and is not a folder"):
        LeRobotWriter(tmp_path / "ds" / "meta" / "info.json", **writer_kwargs())
