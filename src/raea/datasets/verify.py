"""Whole-dataset checks for ``raea data verify`` (the store behind paper §3.2's memory bank must be sound).

Every episode is loaded in full (data parquet, every video frame, audio), and the metadata is checked
against the files: totals in ``meta/info.json``, global frame indices, task indices, and files that
no episode references (e.g. left by a killed writer; LeRobot's own reader would load them). The metadata
digests the writer records (:func:`raea.datasets.checksums.check_meta`: episode rows, what readers take
from ``meta/info.json`` and ``meta/raea.json``, the task list) are checked, and ``meta/stats.json`` must
parse (LeRobot's loader reads it).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from tqdm import tqdm

from raea.datasets import format as fmt
from raea.datasets.checksums import check_files, check_meta
from raea.datasets.format import DatasetError
from raea.datasets.reader import LeRobotDataset
from raea.schema import MAX_DIM, EmbodimentSpec


def summary(ds: Any) -> dict[str, Any]:
    """What ``raea data info`` prints: version, fps, counts, tasks, cameras and features."""
    lengths = ds.lengths
    return {
        "root": str(ds.root),
        "version": getattr(ds, "version", "unknown"),
        "fps": ds.fps,
        "robot_type": ds.robot_type,
        "source": ds.source,
        "episodes": len(ds),
        "frames": int(sum(lengths)),
        "tasks": list(ds.tasks),
        "cameras": list(ds.cameras),
        "features": {k: {"dtype": f.get("dtype"), "shape": f.get("shape")} for k, f in ds.features.items()},
        "raea": ds.raea is not None,
    }


def verify_dataset(root: str | Path, progress: bool = True, notes: list[str] | None = None) -> list[str]:
    """Checks every file of the dataset at ``root``; returns the problems found (empty: all good).

    What verify cannot check is no problem: it is appended to ``notes`` when a list is given (e.g. a
    dataset written before raea recorded metadata digests), else printed to stderr as ``note: ...``.

    Raises:
        DatasetError: ``root`` is not a folder holding a dataset at all (nothing to verify).
    """
    from raea.datasets.reader import is_lerobot

    root = Path(root)
    if not root.is_dir() or not is_lerobot(root):
        raise DatasetError(f"{root}: holds no dataset (no {fmt.INFO_PATH}); nothing to verify")
    try:
        ds = LeRobotDataset(root, check="none")
        try:
            _ = ds.embodiment
        except DatasetError:  # > 9 dims without a map: not a file problem; check the files anyway
            ds = LeRobotDataset(root, embodiment=_keep_first_slots(ds), check="none")
    except DatasetError as e:
        return [str(e)]
    meta_problems, unrecorded = check_meta(ds)
    found = []
    if unrecorded:
        why = "written before raea recorded them" if ds.raea is not None else "not written by raea"
        also = "" if unrecorded < len(ds) else ", and what readers take from the other meta files,"
        found.append(
            f"{ds.root / fmt.EPISODES_DIR}: {unrecorded} of {len(ds)} episode rows record no metadata digests "
            f"({why}): those rows{also} cannot be checked against them"
        )
    if notes is not None:
        notes += found
    else:
        for note in found:
            print(f"note: {note}", file=sys.stderr)
    problems = meta_problems + _check_totals(ds) + _check_stats(ds)
    problems += check_files(ds, full=True, progress=progress)
    referenced: set[Path] = set()
    start = 0
    for i in tqdm(range(len(ds)), desc="verify", unit="episode", disable=not progress):
        length = ds.lengths[i]
        referenced.add(ds.data_path(i))
        referenced.update(
            ds.video_path(i, c) for c in ds.cameras if ds.features[_key(ds, c)]["dtype"] == "video"
        )
        try:
            ep = ds.load_episode(i)
            table, path = ds._frames(i, length)
        except DatasetError as e:
            problems.append(f"episode {i}: {e}")
            start += length
            continue
        problems += _check_frames(table, path, i, start, len(ds.tasks))
        if not np.isfinite(ep.actions).all():
            problems.append(f"{path}: episode {i} has non-finite actions")
        start += length
    problems += _check_orphans(ds, referenced)
    return problems


def _keep_first_slots(ds: LeRobotDataset) -> EmbodimentSpec:
    """An embodiment that keeps the first 9 action/proprio dims: lets verify read a wide robot's files."""
    a = tuple(fmt.feature_names(ds.features[fmt.ACTION], "action"))
    state = ds.features.get(fmt.STATE)
    p = tuple(fmt.feature_names(state, "state")) if state else ()

    def slots(n: int) -> tuple[int, ...]:
        return tuple(k if k < MAX_DIM else -1 for k in range(n))

    return EmbodimentSpec(ds.robot_type, a, p, action_map=slots(len(a)), proprio_map=slots(len(p)))


def _key(ds: LeRobotDataset, camera: str) -> str:
    return ds._camera_keys[camera]


def _check_totals(ds: LeRobotDataset) -> list[str]:
    info_path = ds.root / fmt.INFO_PATH
    frames = sum(ds.lengths)
    out = []
    for key, value in (("total_episodes", len(ds)), ("total_frames", frames), ("total_tasks", len(ds.tasks))):
        if key in ds.info and ds.info[key] != value:
            out.append(f"{info_path}: {key} is {ds.info[key]} but the metadata holds {value}")
    return out


def _check_stats(ds: LeRobotDataset) -> list[str]:
    """``meta/stats.json`` must be a JSON object (raea never reads it; LeRobot's loader does)."""
    path = ds.root / fmt.STATS_PATH
    if not path.is_file():
        if ds.raea is not None and ds.version == fmt.V30 and len(ds):
            return [f"{path}: missing (reopening the dataset with LeRobotWriter and closing it rewrites it)"]
        return []
    try:
        data = fmt.read_json(path)
    except DatasetError as e:
        return [f"{e} (reopening the dataset with LeRobotWriter and closing it rewrites it)"]
    if not isinstance(data, dict):
        return [f"{path}: not a JSON object of per-feature statistics (corrupt)"]
    return []


def _check_frames(table: pa.Table, path: Path, i: int, start: int, n_tasks: int) -> list[str]:
    out = []
    names = table.column_names
    if "frame_index" in names:
        fi = table.column("frame_index").to_numpy()
        if not np.array_equal(fi, np.arange(len(fi))):
            out.append(f"{path}: episode {i} frame_index is not 0..{len(fi) - 1}")
    if "index" in names:
        idx = table.column("index").to_numpy()
        if not np.array_equal(idx, np.arange(start, start + len(idx))):
            out.append(
                f"{path}: episode {i} index runs {idx[:1]}..{idx[-1:]}, expected {start}..{start + len(idx) - 1}"
            )
    if "task_index" in names:
        ti = table.column("task_index")
        if len(ti) and (pc.min(ti).as_py() < 0 or pc.max(ti).as_py() >= n_tasks):
            out.append(f"{path}: episode {i} task_index outside 0..{n_tasks - 1}")
    return out


def _check_orphans(ds: LeRobotDataset, referenced: set[Path]) -> list[str]:
    out = []
    if ds.version == fmt.V30:
        files = list(ds.root.glob("data/*/*.parquet")) + list(ds.root.glob("videos/*/*/*.mp4"))
        for p in sorted(set(files) - referenced):
            out.append(
                f"{p}: no episode references this file (left by an interrupted write? reopening the "
                f"dataset with LeRobotWriter removes it)"
            )
    for p in sorted(ds.root.rglob(".*.tmp")):
        out.append(f"{p}: leftover temp file of an interrupted write")
    return out
