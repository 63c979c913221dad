"""Reading LeRobot datasets that raea did not write, laid out here by hand with pyarrow and PyAV."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from store_synth import (
    base_features,
    color_frames,
    frame_ids,
    frames_table,
    write_json,
    write_jsonl,
    write_mp4,
    write_parquet,
)

from raea.datasets import DatasetError, LeRobotDataset
from raea.datasets.verify import summary, verify_dataset
from raea.schema import EmbodimentSpec

FPS = 20
H, W = 32, 48


def _v21(root: Path, lengths: list[int], a_dim: int = 6) -> dict[int, dict[str, np.ndarray]]:
    """A LeRobot v2.1 dataset: per-episode parquet and mp4, jsonl metadata. Returns what it wrote."""
    rng = np.random.default_rng(0)
    written = {}
    start = 0
    tasks = ["pick up the red cube", "stack the cubes"]
    for i, T in enumerate(lengths):
        a = rng.standard_normal((T, a_dim)).astype(np.float32)
        s = rng.standard_normal((T, 7)).astype(np.float32)
        write_parquet(
            root / f"data/chunk-000/episode_{i:06d}.parquet", frames_table(a, s, i, start, FPS, task=i % 2)
        )
        write_mp4(
            root / f"videos/chunk-000/observation.images.cam_high/episode_{i:06d}.mp4",
            color_frames(T, H, W, 10 * i),
            FPS,
        )
        written[i] = {"actions": a, "state": s}
        start += T
    write_json(
        root / "meta/info.json",
        {
            "codebase_version": "v2.1",
            "robot_type": "koch",
            "total_episodes": len(lengths),
            "total_frames": start,
            "total_tasks": 2,
            "total_chunks": 1,
            "chunks_size": 1000,
            "fps": FPS,
            "splits": {"train": f"0:{len(lengths)}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": base_features(a_dim, 7, {"cam_high": (H, W)}),
        },
    )
    write_jsonl(root / "meta/tasks.jsonl", [{"task_index": k, "task": t} for k, t in enumerate(tasks)])
    write_jsonl(
        root / "meta/episodes.jsonl",
        [{"episode_index": i, "tasks": [tasks[i % 2]], "length": T} for i, T in enumerate(lengths)],
    )
    write_jsonl(
        root / "meta/episodes_stats.jsonl", [{"episode_index": i, "stats": {}} for i in range(len(lengths))]
    )
    return written


def test_v21_dataset_reads_correctly(tmp_path: Path) -> None:
    root = tmp_path / "koch_pick"
    written = _v21(root, [10, 14])
    ds = LeRobotDataset(root)
    assert (ds.version, ds.fps, ds.robot_type, len(ds)) == ("v2.1", 20.0, "koch", 2)
    assert ds.cameras == ["cam_high"]
    assert ds.tasks == ["pick up the red cube", "stack the cubes"]
    ep = ds[1]
    assert np.array_equal(ep.actions, written[1]["actions"])
    assert np.array_equal(ep.proprio, written[1]["state"])
    assert ep.images["cam_high"].shape == (14, H, W, 3)
    assert frame_ids(ep.images["cam_high"], 10) == list(range(14))
    assert ep.instructions == ["stack the cubes"] and ep.task == "stack the cubes"
    assert ep.episode_id == "koch_pick/000001" and ep.source == "koch_pick" and ep.seed is None
    assert ep.embodiment.name == "koch"
    assert ep.embodiment.action_names == tuple(f"j{i}" for i in range(6))
    assert ep.embodiment.proprio_names == tuple(f"m{i}" for i in range(7))  # from {"motors": [...]}
    assert ds.episode_meta(0)["length"] == 10


def _v30_shared(root: Path, lengths: list[int], codec: str, task_col: str) -> dict[int, np.ndarray]:
    """A v3.0 dataset with all episodes in ONE data parquet and ONE mp4 per camera."""
    rng = np.random.default_rng(1)
    tables, frames, rows, acts = [], [], [], {}
    start = 0
    for i, T in enumerate(lengths):
        a = rng.standard_normal((T, 3)).astype(np.float32)
        acts[i] = a
        tables.append(frames_table(a, rng.standard_normal((T, 2)).astype(np.float32), i, start, FPS))
        frames.append(color_frames(T, 64, 64, 7 * i))
        key = "observation.images.front"
        rows.append(
            {
                "episode_index": i,
                "tasks": ["push the block"],
                "length": T,
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": start,
                "dataset_to_index": start + T,
                f"videos/{key}/chunk_index": 0,
                f"videos/{key}/file_index": 0,
                f"videos/{key}/from_timestamp": start / FPS,
                f"videos/{key}/to_timestamp": (start + T) / FPS,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
                "stats/action/mean": a.mean(axis=0).astype(np.float64).tolist(),
            }
        )
        start += T
    write_parquet(root / "data/chunk-000/file-000.parquet", pa.concat_tables(tables))
    write_mp4(
        root / "videos/observation.images.front/chunk-000/file-000.mp4",
        np.concatenate(frames),
        FPS,
        codec,
        gop=4,
    )
    write_parquet(root / "meta/episodes/chunk-000/file-000.parquet", pa.Table.from_pylist(rows))
    write_parquet(root / "meta/tasks.parquet", pa.table({task_col: ["push the block"], "task_index": [0]}))
    feats = base_features(3, 2, {"front": (64, 64)}, names=False)
    write_json(
        root / "meta/info.json",
        {
            "codebase_version": "v3.0",
            "robot_type": None,
            "total_episodes": len(lengths),
            "total_frames": start,
            "total_tasks": 1,
            "chunks_size": 1000,
            "fps": FPS,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": feats,
        },
    )
    return acts


@pytest.mark.parametrize(("codec", "task_col"), [("libx264", "task"), ("libsvtav1", "__index_level_0__")])
def test_v30_episodes_sharing_one_parquet_and_one_mp4(tmp_path: Path, codec: str, task_col: str) -> None:
    lengths = [10, 13, 7]
    acts = _v30_shared(tmp_path / "pusht", lengths, codec, task_col)
    ds = LeRobotDataset(tmp_path / "pusht", source="user/pusht")
    assert len(ds) == 3 and ds.cameras == ["front"] and ds.tasks == ["push the block"]
    for i in (2, 0, 1):  # out of order: every episode seeks in the shared file
        ep = ds.load_episode(i)
        assert np.array_equal(ep.actions, acts[i])
        assert ep.images["front"].shape == (lengths[i], 64, 64, 3)
        assert frame_ids(ep.images["front"], 7 * i) == list(range(lengths[i])), f"episode {i}"
        assert ep.episode_id == f"user/pusht/{i:06d}"
    assert ds.embodiment.name == "unknown"
    assert ds.embodiment.action_names == ("action_0", "action_1", "action_2")  # names: None
    assert ds.load_episode(1, images=False).images == {}


def test_more_than_nine_dims_without_a_map_is_an_error_naming_the_dims(tmp_path: Path) -> None:
    root = tmp_path / "aloha"
    _v21(root, [5], a_dim=14)
    ds = LeRobotDataset(root)  # opening and listing work ...
    assert len(ds) == 1
    with pytest.raises(DatasetError, match=r"14 action dims .*j13.*embodiment="):
        ds.load_episode(0)  # ... but turning it into Episodes needs an explicit map
    spec = EmbodimentSpec(
        "koch",
        tuple(f"j{i}" for i in range(14)),
        tuple(f"m{i}" for i in range(7)),
        action_map=tuple(range(9)) + (-1,) * 5,
    )
    assert LeRobotDataset(root, embodiment=spec)[0].actions.shape == (5, 14)
    assert summary(ds)["frames"] == 5 and verify_dataset(root, progress=False) == []  # files are fine


def test_v21_image_features_and_info_summary(tmp_path: Path) -> None:
    """Camera frames stored as PNG bytes in the parquet (dtype "image") decode too."""
    from PIL import Image

    root = tmp_path / "imgs"
    _v21(root, [4])
    frames = color_frames(4, H, W, 50)
    cells = []
    for f in frames:
        buf = io.BytesIO()
        Image.fromarray(f).save(buf, format="PNG")
        cells.append({"bytes": buf.getvalue(), "path": None})
    path = root / "data/chunk-000/episode_000000.parquet"
    table = pq.read_table(path).append_column("observation.images.wrist", pa.array(cells))
    write_parquet(path, table)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.images.wrist"] = {"dtype": "image", "shape": [H, W, 3], "names": None}
    write_json(root / "meta/info.json", info)
    ds = LeRobotDataset(root)
    assert ds.cameras == ["cam_high", "wrist"]
    assert np.array_equal(ds.load_episode(0, cameras=["wrist"]).images["wrist"], frames)  # PNG: lossless
    s = summary(ds)
    assert (s["version"], s["episodes"], s["frames"], s["raea"]) == ("v2.1", 1, 4, False)
    assert verify_dataset(root, progress=False) == []
