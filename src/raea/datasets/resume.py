"""Reopening a dataset folder for appending (resume): the writer's lock, the check that the folder holds
the dataset the writer was asked for, what is committed there, and the repair of what an interrupted
:meth:`~raea.datasets.writer.LeRobotWriter.add_episode` left behind.

An episode is committed iff its row is in ``meta/episodes`` (the commit protocol is described in
:mod:`raea.datasets.writer`). So :func:`repair` removes temp files, data/video/audio files numbered at
or past the number of committed episodes, and trailing tasks that no committed episode uses; the
writer then rewrites ``meta/info.json`` from what :func:`load_committed` read.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from raea.atomic import acquire_lock, remove_temp_files
from raea.datasets import format as fmt
from raea.datasets import stats as st
from raea.datasets.checksums import DIGEST_COLUMNS, ROW_SHA256, row_problem, tasks_problem
from raea.datasets.format import DatasetError
from raea.errors import differences
from raea.integrity import Stamps, check_file

LOCK_NAME = ".raea-writer.lock"
"""The file in the dataset folder a writer holds an exclusive ``flock`` on while it is open."""


def lock_folder(root: Path) -> int:
    """Creates ``root`` if needed and takes its writer lock; returns the lock file's descriptor.

    Raises:
        DatasetError: another writer (in this or another process) holds the lock.
    """
    return acquire_lock(root, LOCK_NAME, "another LeRobotWriter", DatasetError)


def holds_dataset(root: Path) -> bool:
    """Whether ``root`` holds a dataset to resume (it has ``meta/info.json``).

    Raises:
        DatasetError: ``root`` holds other files (anything but the lock, ``meta/raea.json`` and temp
            files) yet no ``meta/info.json``.
    """
    if (root / fmt.INFO_PATH).exists():
        return True
    others = sorted(p.name for p in root.iterdir() if p.name not in (LOCK_NAME, "meta"))
    meta = root / "meta"
    meta_files = sorted(p.name for p in meta.iterdir()) if meta.is_dir() else []
    if others or [m for m in meta_files if m != Path(fmt.RAEA_PATH).name and not m.endswith(".tmp")]:
        raise DatasetError(
            f"{root}: folder is not empty ({(others + meta_files)[:5]}) and holds no "
            f"{fmt.INFO_PATH}; give an empty or new folder"
        )
    return False


def check_same_dataset(
    root: Path, features: Mapping[str, Any], raea: Mapping[str, Any], fps: float, robot_type: str
) -> None:
    """Checks that the dataset in ``root`` is the one a writer with these settings would write.

    Args:
        root: dataset folder (:func:`holds_dataset` is true).
        features: the writer's ``features`` block.
        raea: the writer's ``meta/raea.json`` contents.
        fps: the writer's fps.
        robot_type: the writer's ``robot_type``.

    Raises:
        DatasetError: raea did not write the dataset, or it differs (the message lists up to eight
            differences, on disk vs requested).
    """
    info = fmt.read_json(root / fmt.INFO_PATH)
    if not (root / fmt.RAEA_PATH).is_file():
        raise DatasetError(
            f"{root}: holds a LeRobot dataset ({info.get('codebase_version')!r}) that raea did not "
            f"write (no {fmt.RAEA_PATH}); refusing to append to it"
        )
    on_disk = fmt.read_json(root / fmt.RAEA_PATH)
    problems = differences(info.get("features", {}), features, "features")
    problems += differences(on_disk, raea, "meta/raea.json")
    if info.get("codebase_version") != fmt.V30:
        problems.append(f"codebase_version: {info.get('codebase_version')!r} on disk, {fmt.V30!r} requested")
    if info.get("fps") != fps:
        problems.append(f"fps: {info.get('fps')!r} on disk, {fps!r} requested")
    if info.get("robot_type") != robot_type:
        problems.append(f"robot_type: {info.get('robot_type')!r} on disk, {robot_type!r} requested")
    if problems:
        raise DatasetError(
            f"{root}: holds a different dataset; refusing to append. Differences (on disk vs "
            f"requested): " + "; ".join(problems[:8])
        )


@dataclass
class Committed:
    """What is safely on disk in a dataset being resumed.

    Attributes:
        ids: ``episode_id`` -> episode index, for every committed episode.
        ep_stats: per-episode stats, in episode order.
        n_frames: total frames of the committed episodes.
        last_meta: the last ``meta/episodes`` file cast to the writer's schema (empty if none).
        tasks: the tasks in ``meta/tasks.parquet`` (may end with tasks no committed episode uses).
        files: ``(relative path, sha256, size)`` of every committed episode's files.
    """

    ids: dict[str, int]
    ep_stats: list[dict[str, st.Stats]]
    n_frames: int
    last_meta: pa.Table
    tasks: list[str]
    files: list[tuple[str, str, int]]


def load_committed(root: Path, schema: pa.Schema) -> Committed:
    """Reads the committed episodes' ids, stats and frame count from ``meta/episodes``.

    Raises:
        DatasetError: episode indices are not consecutive, or the last metadata file does not match
            ``schema`` (the writer's ``meta/episodes`` schema).
    """
    ids: dict[str, int] = {}
    ep_stats: list[dict[str, st.Stats]] = []
    stored: list[tuple[str, str, int]] = []
    n_frames = 0
    files = sorted((root / fmt.EPISODES_DIR).glob("*/*.parquet"))
    tables = [_with_digest_columns(fmt.read_parquet(p)) for p in files]
    rows: list[dict[str, Any]] = []
    for p, t in zip(files, tables, strict=True):
        for row in t.to_pylist():
            want = len(ids)
            if row["episode_index"] != want:
                raise DatasetError(f"{p}: episode_index {row['episode_index']} where {want} was expected")
            problem = row_problem(row, p, want)
            if problem is not None:
                raise DatasetError(f"{problem}; refusing to append")
            rows.append(row)
            ids[row["raea/episode_id"]] = want
            ep_stats.append(st.from_columns(row))
            n_frames += int(row["length"])
            stored += list(
                zip(
                    row.get("raea/files") or [],
                    row.get("raea/sha256") or [],
                    row.get("raea/sizes") or [],
                    strict=True,
                )
            )
    last_meta = schema.empty_table()
    if tables:
        try:
            last_meta = tables[-1].select(schema.names).cast(schema)
        except (pa.ArrowException, KeyError) as e:
            raise DatasetError(f"{files[-1]}: episode metadata does not match this writer: {e}") from e
    tasks_path = root / fmt.TASKS_PATH
    tasks = fmt.read_tasks(tasks_path) if tasks_path.exists() else []
    if any(row.get(ROW_SHA256) is not None for row in rows):
        problem = tasks_problem(tasks, rows, tasks_path)
        if problem is not None:
            raise DatasetError(f"{problem}; refusing to append")
    return Committed(ids, ep_stats, n_frames, last_meta, tasks, stored)


def _with_digest_columns(table: pa.Table) -> pa.Table:
    """``table`` with null digest columns added where a dataset written before them lacks them."""
    for name in DIGEST_COLUMNS:
        if name not in table.column_names:
            table = table.append_column(pa.field(name, pa.string()), pa.nulls(table.num_rows, pa.string()))
    return table


def check_committed(root: Path, committed: Committed, stamps: Stamps) -> None:
    """Refuses to append to a dataset whose committed files changed or are corrupt (checked cheaply).

    Raises:
        DatasetError: naming the first bad file; its episode and everything after it must be collected again.
    """
    problems = [
        p
        for rel, sha, size in committed.files
        if (p := check_file(root / rel, sha, size=size, stamps=stamps))
    ]
    stamps.save()
    if problems:
        raise DatasetError(
            f"{root}: a committed episode is corrupt ({problems[0]}); nothing was appended. Check it with "
            f"'raea data verify {root}', and collect into a new folder"
        )


def repair(root: Path, n_episodes: int, tasks: list[str]) -> list[str]:
    """Removes what an interrupted ``add_episode`` left behind; returns the tasks to keep.

    Deletes temp files and the data, video and audio files of episodes ``>= n_episodes``; drops
    trailing ``tasks`` no committed episode uses, rewriting ``meta/tasks.parquet`` if any were dropped.

    Args:
        root: dataset folder.
        n_episodes: number of committed episodes.
        tasks: the tasks on disk (:attr:`Committed.tasks`).
    """
    remove_temp_files(root)
    for pattern in ["data/chunk-*/file-*.parquet", "videos/*/chunk-*/file-*.mp4"]:
        for p in root.glob(pattern):
            number = _file_number(p)
            if number is not None and number >= n_episodes:
                p.unlink()
    for p in (root / fmt.AUDIO_DIR).glob("episode_*_*.wav"):
        index = p.stem.split("_")[1]
        if index.isdigit() and int(index) >= n_episodes:
            p.unlink()
    used = [t for episode_tasks in _episode_tasks(root) for t in episode_tasks]
    keep = max((tasks.index(t) for t in used if t in tasks), default=-1) + 1
    if keep < len(tasks):
        tasks = tasks[:keep]
        fmt.write_parquet(root / fmt.TASKS_PATH, fmt.tasks_table(tasks))
    return tasks


def _episode_tasks(root: Path) -> list[list[str]]:
    """The ``tasks`` list of every committed episode."""
    files = sorted((root / fmt.EPISODES_DIR).glob("*/*.parquet"))
    return [t for p in files for t in fmt.read_parquet(p, columns=["tasks"]).column("tasks").to_pylist()]


def _file_number(path: Path) -> int | None:
    """``chunk * CHUNKS_SIZE + file`` for ``.../chunk-CCC/file-FFF.ext``, or None for other names."""
    chunk, file = path.parent.name.removeprefix("chunk-"), path.stem.removeprefix("file-")
    return int(chunk) * fmt.CHUNKS_SIZE + int(file) if chunk.isdigit() and file.isdigit() else None
