"""Write -> read gives identical arrays, and the files follow LeRobot v3.0's layout."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from store_synth import CAMS, EMB, make_episode, writer_kwargs

from raea.datasets import LeRobotDataset, LeRobotWriter
from raea.datasets.stats import vector_stats
from raea.schema import Episode


def _same(a: Episode, b: Episode) -> None:
    assert (a.source, a.episode_id, a.task, a.instructions, a.seed, a.fps) == (
        b.source,
        b.episode_id,
        b.task,
        b.instructions,
        b.seed,
        b.fps,
    )
    assert a.embodiment == b.embodiment
    assert np.array_equal(a.actions, b.actions) and a.actions.dtype == b.actions.dtype == np.float32
    assert np.array_equal(a.proprio, b.proprio) and b.proprio.dtype == np.float32
    assert set(a.images) == set(b.images)
    for c in a.images:
        assert np.array_equal(a.images[c], b.images[c]), f"camera {c} frames differ (lossless codec)"
    for c in a.depth or {}:
        assert b.depth is not None and np.array_equal(a.depth[c], b.depth[c])
    if a.pointcloud is not None:
        assert np.array_equal(a.pointcloud, b.pointcloud)
    for (ra, wa), (rb, wb) in zip(a.audio or [], b.audio or [], strict=True):
        assert ra == rb and np.array_equal(wa, wb)
    assert np.array_equal(a.success, b.success)
    if "environment_state" in a.extra:
        assert np.array_equal(a.extra["environment_state"], b.extra["environment_state"])


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Episode]]:
    root = tmp_path_factory.mktemp("store") / "ds"
    eps = [make_episode(k, T=10 + k) for k in range(3)]
    eps.append(make_episode(3, T=9, task="door-open-v3"))
    with LeRobotWriter(root, **writer_kwargs()) as w:
        assert [w.add_episode(e) for e in eps] == [0, 1, 2, 3]
    return root, eps


def test_round_trip_is_bit_exact_for_every_field(written: tuple[Path, list[Episode]]) -> None:
    root, eps = written
    ds = LeRobotDataset(root)
    assert len(ds) == 4
    for i in (3, 1, 0, 2):  # random access
        _same(eps[i], ds[i])


def test_camera_subset_and_no_images(written: tuple[Path, list[Episode]]) -> None:
    root, eps = written
    ds = LeRobotDataset(root)
    one = ds.load_episode(2, cameras=["topview"])
    assert list(one.images) == ["topview"] and np.array_equal(one.images["topview"], eps[2].images["topview"])
    bare = ds.load_episode(2, images=False)
    assert bare.images == {} and np.array_equal(bare.actions, eps[2].actions)


def test_episode_meta_is_cheap_and_complete(written: tuple[Path, list[Episode]]) -> None:
    root, eps = written
    m = LeRobotDataset(root).episode_meta(3)
    assert m["episode_index"] == 3 and m["length"] == 9 and m["task"] == "door-open-v3"
    assert m["episode_id"] == eps[3].episode_id and m["seed"] == 3 and m["source"] == "synthetic"
    assert m["instructions"] == eps[3].instructions and m["embodiment"] == EMB


def test_info_json_follows_lerobot_v30(written: tuple[Path, list[Episode]]) -> None:
    root, eps = written
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 80.0 and info["robot_type"] == "sawyer"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (
        4,
        sum(e.length for e in eps),
        2,
    )
    assert info["splits"] == {"train": "0:4"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    f = info["features"]
    assert f["action"] == {"dtype": "float32", "shape": [4], "names": list(EMB.action_names)}
    assert f["observation.state"]["shape"] == [9]
    cam = f["observation.images.corner"]
    assert cam["dtype"] == "video" and cam["shape"] == [*CAMS["corner"], 3]
    assert cam["names"] == ["height", "width", "channels"] and cam["info"]["video.codec"] == "h264"
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert f[k]["shape"] == [1]
    assert f["observation.depth.corner"]["shape"] == list(CAMS["corner"])
    assert f["observation.pointcloud"]["shape"] == [16, 3]


def test_data_tasks_and_episode_files(written: tuple[Path, list[Episode]]) -> None:
    root, eps = written
    data = pq.read_table(root / "data/chunk-000/file-001.parquet")
    atype = data.schema.field("action").type
    assert pa.types.is_fixed_size_list(atype) and atype.list_size == 4 and atype.value_type == pa.float32()
    assert data.column("index").to_pylist() == list(range(10, 21))  # global frame index
    assert data.column("timestamp").type == "float"
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == ["drawer-open-v3 instruction", "door-open-v3 instruction"]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    meta = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["dataset_from_index"] for r in meta] == [0, 10, 21, 33]
    assert meta[1]["videos/observation.images.corner/to_timestamp"] == pytest.approx(11 / 80)
    assert meta[3]["raea/instructions"] == eps[3].instructions
    assert (root / "videos/observation.images.topview/chunk-000/file-003.mp4").is_file()


def test_stats_json_matches_all_frames(written: tuple[Path, list[Episode]]) -> None:
    root, eps = written
    stats = json.loads((root / "meta/stats.json").read_text())
    allact = np.concatenate([e.actions for e in eps])
    ref = vector_stats(allact)
    for k in ("min", "max", "mean", "std"):
        np.testing.assert_allclose(stats["action"][k], ref[k], rtol=1e-10, atol=1e-12)
    assert stats["action"]["count"] == [len(allact)]
    assert np.array(stats["observation.images.corner"]["mean"]).shape == (3, 1, 1)
    assert 0.4 < np.mean(stats["observation.images.corner"]["mean"]) < 0.6  # uniform random pixels / 255
