"""How an :class:`~raea.schema.Episode` maps onto LeRobot features and parquet columns (paper §3.1's
m = {i, o, a, p}: instruction, observation, action, proprioception).

=========================================  ====================================================
Episode field                              LeRobot feature / column
=========================================  ====================================================
``actions``                                ``action`` float32 [A] (names: ``action_names``)
``proprio``                                ``observation.state`` float32 [P] (names: ``proprio_names``)
``images[cam]``                            ``observation.images.<cam>`` video [H, W, 3]
``extra["environment_state"]``             ``observation.environment_state`` float32 [n]
``depth[cam]``                             ``observation.depth.<cam>`` float32 [H, W] (parquet)
``pointcloud``                             ``observation.pointcloud`` float32 [N, 3] (parquet)
``instructions[0]``                        the LeRobot task (``meta/tasks.parquet``)
instructions, task, seed, id, success      ``raea/...`` columns of ``meta/episodes``
metadata digests                           ``raea/row_sha256``, ``raea/info_sha256``, ``raea/raea_sha256``
``audio``                                  WAVs in ``meta/raea/audio/``, listed in ``raea/audio``
``embodiment``, fingerprint                ``meta/raea.json``
=========================================  ====================================================

Depth and point clouds are plain float32 parquet features rather than depth videos: they round-trip
bit-exactly, and LeRobot's reader loads them as ``Array2D`` features (storage ``list<list<float>>``),
so they do not break it. They get no entries in ``stats.json`` (a per-pixel statistic is useless).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pyarrow as pa

from raea.datasets import format as fmt
from raea.datasets import stats as st
from raea.datasets.checksums import DIGEST_COLUMNS
from raea.datasets.video import PIX_FMT, STREAM_CODEC
from raea.schema import EmbodimentSpec, Episode

EPISODES_PER_META_FILE = 200
"""Rows per ``meta/episodes`` file; only the last file is rewritten when an episode is added."""


def build_features(
    embodiment: EmbodimentSpec,
    fps: float,
    cameras: Mapping[str, tuple[int, int]],
    depth: bool,
    pointcloud_points: int | None,
    environment_state_dim: int | None,
) -> dict[str, dict[str, Any]]:
    """The ``features`` block of ``meta/info.json`` for a raea dataset."""
    features: dict[str, dict[str, Any]] = {
        fmt.ACTION: fmt.vector_feature(embodiment.action_names, embodiment.action_dim),
    }
    if embodiment.proprio_dim:
        features[fmt.STATE] = fmt.vector_feature(embodiment.proprio_names, embodiment.proprio_dim)
    if environment_state_dim is not None:
        features[fmt.ENV_STATE] = fmt.vector_feature(None, environment_state_dim)
    for cam, (h, w) in cameras.items():
        features[fmt.IMAGE_PREFIX + cam] = fmt.video_feature(h, w, fps, STREAM_CODEC, PIX_FMT)
    if depth:
        for cam, (h, w) in cameras.items():
            features[fmt.DEPTH_PREFIX + cam] = {
                "dtype": "float32",
                "shape": [h, w],
                "names": ["height", "width"],
            }
    if pointcloud_points is not None:
        features[fmt.POINTCLOUD] = {
            "dtype": "float32",
            "shape": [pointcloud_points, 3],
            "names": ["points", "xyz"],
        }
    features.update({k: dict(v) for k, v in fmt.DEFAULT_FEATURES.items()})
    return features


def _fixed(x: np.ndarray) -> pa.FixedSizeListArray:
    x = np.ascontiguousarray(x, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1])


def _nested(x: np.ndarray) -> pa.ListArray:
    """``(T, A, B)`` float32 -> ``list<list<float>>`` (the storage of HF datasets' ``Array2D``)."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    t, a, b = x.shape
    inner = pa.ListArray.from_arrays(
        pa.array(np.arange(0, t * a * b + 1, b, dtype=np.int32)), pa.array(x.reshape(-1))
    )
    return pa.ListArray.from_arrays(pa.array(np.arange(0, t * a + 1, a, dtype=np.int32)), inner)


def data_table(
    ep: Episode, features: Mapping[str, Any], episode_index: int, start: int, task_index: int
) -> pa.Table:
    """One episode's frames as a data parquet table (one row per step)."""
    T = ep.length
    cols: dict[str, pa.Array] = {fmt.ACTION: _fixed(ep.actions)}
    if fmt.STATE in features:
        cols[fmt.STATE] = _fixed(ep.proprio)
    if fmt.ENV_STATE in features:
        cols[fmt.ENV_STATE] = _fixed(np.asarray(ep.extra["environment_state"]))
    for key in features:
        if key.startswith(fmt.DEPTH_PREFIX):
            assert ep.depth is not None
            cols[key] = _nested(ep.depth[key[len(fmt.DEPTH_PREFIX) :]])
    if fmt.POINTCLOUD in features:
        assert ep.pointcloud is not None
        cols[fmt.POINTCLOUD] = _nested(ep.pointcloud)
    frame = np.arange(T, dtype=np.int64)
    cols["timestamp"] = pa.array((frame / ep.fps).astype(np.float32))
    cols["frame_index"] = pa.array(frame)
    cols["episode_index"] = pa.array(np.full(T, episode_index, dtype=np.int64))
    cols["index"] = pa.array(frame + start)
    cols["task_index"] = pa.array(np.full(T, task_index, dtype=np.int64))
    return pa.table(cols)


def meta_schema(features: Mapping[str, Any]) -> pa.Schema:
    """The column schema of a raea dataset's ``meta/episodes`` files (LeRobot's columns + ``raea/``)."""
    i64, f64 = pa.int64(), pa.float64()
    fields: list[tuple[str, pa.DataType]] = [
        ("episode_index", i64),
        ("tasks", pa.list_(pa.string())),
        ("length", i64),
        ("data/chunk_index", i64),
        ("data/file_index", i64),
        ("dataset_from_index", i64),
        ("dataset_to_index", i64),
    ]
    for key, ft in features.items():
        if ft["dtype"] == "video":
            fields += [(f"videos/{key}/chunk_index", i64), (f"videos/{key}/file_index", i64)]
            fields += [(f"videos/{key}/from_timestamp", f64), (f"videos/{key}/to_timestamp", f64)]
    for key, ft in features.items():
        if ft["dtype"] == "video":
            value: pa.DataType = pa.list_(pa.list_(pa.list_(f64)))
        elif len(ft["shape"]) == 1:
            value = pa.list_(f64)
        else:
            continue
        fields += [(f"stats/{key}/{s}", pa.list_(i64) if s == "count" else value) for s in st.STAT_NAMES]
    fields += [("meta/episodes/chunk_index", i64), ("meta/episodes/file_index", i64)]
    fields += [
        ("raea/episode_id", pa.string()),
        ("raea/source", pa.string()),
        ("raea/task", pa.string()),
        ("raea/instructions", pa.list_(pa.string())),
        ("raea/seed", i64),
        ("raea/success", pa.list_(pa.bool_())),
        ("raea/audio", pa.list_(pa.string())),
        ("raea/files", pa.list_(pa.string())),
        ("raea/sha256", pa.list_(pa.string())),
        ("raea/sizes", pa.list_(pa.int64())),
    ]
    fields += [(name, pa.string()) for name in DIGEST_COLUMNS]  # written last: see raea.datasets.checksums
    return pa.schema(fields)
