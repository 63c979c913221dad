"""Writing episodes as a LeRobot v3.0 dataset, one durable episode at a time (paper §3.2, the memory
bank's source data; §4, the demonstrations).

Layout (see :mod:`raea.datasets.lerobot` for the whole format): episode ``n`` gets its own data file
``data/chunk-{n//1000:03d}/file-{n%1000:03d}.parquet`` and, per camera, its own mp4 at the same chunk
and file index; rows of ``meta/episodes`` are grouped :data:`EPISODES_PER_META_FILE` to a file.

Crash safety: :meth:`LeRobotWriter.add_episode` writes every new file, including the new version of
the current ``meta/episodes`` file, under a hidden temp name (``.NAME.XXXX.tmp``, which LeRobot's
globs ignore) and fsyncs it; then it renames the data, video and audio files into place and, last,
the ``meta/episodes`` file. That rename is the commit point: an episode is in the dataset iff its
row is. ``meta/tasks.parquet`` (new tasks only) is written before, ``meta/info.json`` and
``meta/stats.json`` after the commit. A process killed at any moment leaves a dataset that raea reads
correctly; reopening it with a writer repairs what the kill left behind (temp files, files of an
uncommitted episode if it died between the renames, a trailing unused task, stale totals in
``info.json``), and ``raea data verify`` reports those leftovers until then.
"""

from __future__ import annotations

import fcntl
import json
import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from raea.datasets import format as fmt
from raea.datasets import stats as st
from raea.datasets.audio import write_wav
from raea.datasets.format import DatasetError
from raea.datasets.layout import (
    EPISODES_PER_META_FILE,
    build_features,
    data_table,
    diff,
    meta_schema,
)
from raea.datasets.video import encode_video
from raea.schema import EmbodimentSpec, Episode, SchemaError

LOCK_NAME = ".raea-writer.lock"


class LeRobotWriter:
    """Writes :class:`~raea.schema.Episode` objects as a LeRobot v3.0 dataset; a context manager.

    An empty or missing folder becomes a new dataset. A folder holding a raea dataset with the same
    features, embodiment and fingerprint is opened for appending (resume). Anything else raises
    :class:`DatasetError` naming the difference.

    Args:
        root: dataset folder.
        embodiment: what the action/proprio dims mean; every episode must use it.
        fps: control frequency; every episode must use it.
        robot_type: LeRobot's ``robot_type`` string.
        source: dataset name; every episode's ``source``.
        cameras: camera name -> (H, W) of its frames.
        depth: store ``episode.depth`` (float32 metres) for every camera as ``observation.depth.<cam>``.
        pointcloud_points: store ``episode.pointcloud`` with this many points as ``observation.pointcloud``.
        audio: store ``episode.audio`` as WAV files under ``meta/raea/audio/``.
        environment_state_dim: store ``episode.extra["environment_state"]`` ``(T, n)`` float32.
        fingerprint: JSON-serialisable description of what produced the data (simulator version, ...);
            a resumed run must give the same.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        embodiment: EmbodimentSpec,
        fps: float,
        robot_type: str,
        source: str,
        cameras: Mapping[str, tuple[int, int]],
        depth: bool = False,
        pointcloud_points: int | None = None,
        audio: bool = False,
        environment_state_dim: int | None = None,
        fingerprint: Mapping[str, Any] | None = None,
    ) -> None:
        if not fps > 0:
            raise DatasetError(f"fps must be positive, got {fps}")
        if not source:
            raise DatasetError(f"source must be a non-empty string, got {source!r}")
        if pointcloud_points is not None and pointcloud_points < 1:
            raise DatasetError(f"pointcloud_points must be >= 1, got {pointcloud_points}")
        if environment_state_dim is not None and environment_state_dim < 1:
            raise DatasetError(f"environment_state_dim must be >= 1, got {environment_state_dim}")
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise DatasetError(f"{self.root}: exists and is not a folder")
        self.embodiment = embodiment
        self.fps = float(fps)
        self.source = source
        self.cameras = {c: (int(h), int(w)) for c, (h, w) in cameras.items()}
        self.depth = depth
        self.pointcloud_points = pointcloud_points
        self.audio = audio
        self.environment_state_dim = environment_state_dim
        self.features = build_features(
            embodiment, self.fps, self.cameras, depth, pointcloud_points, environment_state_dim
        )
        self._schema = meta_schema(self.features)
        self._raea = self._raea_meta(fingerprint)
        self._info = fmt.empty_info(self.features, self.fps, robot_type)
        self._tasks: list[str] = []
        self._ids: dict[str, int] = {}
        self._ep_stats: list[dict[str, st.Stats]] = []
        self._agg: dict[str, st.Stats] = {}
        self._last_meta: pa.Table = self._schema.empty_table()
        self._n_frames = 0
        self._closed = False
        self._warned: set[str] = set()
        self._lock_fd = self._lock()
        try:
            if self._is_existing():
                self._resume()
            else:
                self._create()
        except BaseException:
            self._unlock()
            raise

    def _raea_meta(self, fingerprint: Mapping[str, Any] | None) -> dict[str, Any]:
        """The contents of ``meta/raea.json``: what a resumed writer must match."""
        try:
            fp = json.loads(json.dumps(dict(fingerprint or {}), sort_keys=True))
        except (TypeError, ValueError) as e:
            raise DatasetError(f"fingerprint must be JSON-serialisable, got {fingerprint!r}: {e}") from e
        return {
            "format": fmt.RAEA_FORMAT,
            "format_version": fmt.RAEA_FORMAT_VERSION,
            "source": self.source,
            "embodiment": self.embodiment.to_dict(),
            "fingerprint": fp,
            "cameras": {c: list(hw) for c, hw in self.cameras.items()},
            "depth": self.depth,
            "pointcloud_points": self.pointcloud_points,
            "audio": self.audio,
            "environment_state_dim": self.environment_state_dim,
        }

    # ------------------------------------------------------------------------------------- public API
    @property
    def committed_episode_ids(self) -> set[str]:
        """``Episode.episode_id`` values already safely on disk."""
        return set(self._ids)

    @property
    def num_episodes(self) -> int:
        """Number of committed episodes."""
        return len(self._ids)

    def add_episode(self, episode: Episode) -> int:
        """Appends ``episode`` durably and returns its episode index.

        Atomic: when it returns the episode is on disk (fsynced); if it fails or the process dies
        during it, the dataset is as before (reopening removes any leftover files).

        Raises:
            DatasetError: the episode does not fit the dataset (cameras, shapes, embodiment, ...) or
                its ``episode_id`` is already committed.
        """
        if self._closed:
            raise DatasetError(f"{self.root}: writer is closed; open a new LeRobotWriter to append")
        self._check_episode(episode)
        index = len(self._ids)
        tasks = list(self._tasks)
        if episode.instructions[0] not in tasks:
            tasks.append(episode.instructions[0])
            fmt.write_parquet_atomic(self.root / fmt.TASKS_PATH, fmt.tasks_table(tasks))
        task_index = tasks.index(episode.instructions[0])
        staged: list[tuple[Path, Path]] = []
        try:
            row, ep_stats = self._write_payload(episode, index, task_index, staged)
            meta, meta_file = self._stage_meta(row)
            for tmp, _ in [*staged, meta_file]:
                fmt.fsync_file(tmp)
            fmt.publish(staged)  # the episode's files appear together, just before ...
            self._commit_meta(*meta_file)  # ... the commit point
        finally:
            for tmp, _ in staged:
                tmp.unlink(missing_ok=True)
            if "meta_file" in locals():
                meta_file[0].unlink(missing_ok=True)
        self._tasks = tasks
        self._ids[episode.episode_id] = index
        self._ep_stats.append(ep_stats)
        self._n_frames += episode.length
        self._last_meta = meta
        self._write_info()
        self._agg = st.aggregate([self._agg, ep_stats]) if self._agg else ep_stats
        fmt.write_json_atomic(self.root / fmt.STATS_PATH, st.to_json(self._agg), sync=False)
        return index

    def close(self) -> None:
        """Recomputes ``meta/stats.json`` from all episodes and rewrites ``meta/info.json``; idempotent."""
        if self._closed:
            return
        try:
            self._write_info(sync=True)
            fmt.write_json_atomic(self.root / fmt.STATS_PATH, st.to_json(st.aggregate(self._ep_stats)))
        finally:
            self._closed = True
            self._unlock()

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ---------------------------------------------------------------------------------- open / resume
    def _lock(self) -> int:
        self.root.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.root / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as e:
            os.close(fd)
            raise DatasetError(f"{self.root}: another LeRobotWriter has this dataset open") from e
        return fd

    def _unlock(self) -> None:
        if self._lock_fd >= 0:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = -1

    def _is_existing(self) -> bool:
        if (self.root / fmt.INFO_PATH).exists():
            return True
        others = sorted(p.name for p in self.root.iterdir() if p.name not in (LOCK_NAME, "meta"))
        meta = self.root / "meta"
        meta_files = sorted(p.name for p in meta.iterdir()) if meta.is_dir() else []
        if others or [m for m in meta_files if m != Path(fmt.RAEA_PATH).name and not m.endswith(".tmp")]:
            raise DatasetError(
                f"{self.root}: folder is not empty ({(others + meta_files)[:5]}) and holds no "
                f"{fmt.INFO_PATH}; give an empty or new folder"
            )
        return False

    def _create(self) -> None:
        fmt.remove_temp_files(self.root)
        fmt.write_json_atomic(self.root / fmt.RAEA_PATH, self._raea)
        fmt.write_json_atomic(self.root / fmt.INFO_PATH, self._info)

    def _resume(self) -> None:
        info = fmt.read_json(self.root / fmt.INFO_PATH)
        if not (self.root / fmt.RAEA_PATH).is_file():
            raise DatasetError(
                f"{self.root}: holds a LeRobot dataset ({info.get('codebase_version')!r}) that raea did not "
                f"write (no {fmt.RAEA_PATH}); refusing to append to it"
            )
        raea = fmt.read_json(self.root / fmt.RAEA_PATH)
        problems = diff(info.get("features", {}), self.features, "features")
        problems += diff(raea, self._raea, "meta/raea.json")
        if info.get("codebase_version") != fmt.V30:
            problems.append(
                f"codebase_version: {info.get('codebase_version')!r} on disk, {fmt.V30!r} requested"
            )
        if info.get("fps") != self.fps:
            problems.append(f"fps: {info.get('fps')!r} on disk, {self.fps!r} requested")
        if info.get("robot_type") != self._info["robot_type"]:
            problems.append(
                f"robot_type: {info.get('robot_type')!r} on disk, {self._info['robot_type']!r} requested"
            )
        if problems:
            raise DatasetError(
                f"{self.root}: holds a different dataset; refusing to append. Differences (on disk vs "
                f"requested): " + "; ".join(problems[:8])
            )
        self._load_committed()
        self._agg = st.aggregate(self._ep_stats)
        self._repair()

    def _load_committed(self) -> None:
        files = sorted((self.root / fmt.EPISODES_DIR).glob("*/*.parquet"))
        tables = [fmt.read_parquet(p) for p in files]
        for p, t in zip(files, tables, strict=True):
            for row in t.to_pylist():
                want = len(self._ids)
                if row["episode_index"] != want:
                    raise DatasetError(f"{p}: episode_index {row['episode_index']} where {want} was expected")
                self._ids[row["raea/episode_id"]] = want
                self._ep_stats.append(st.from_columns(row))
                self._n_frames += int(row["length"])
        if tables:
            try:
                self._last_meta = tables[-1].select(self._schema.names).cast(self._schema)
            except (pa.ArrowException, KeyError) as e:
                raise DatasetError(f"{files[-1]}: episode metadata does not match this writer: {e}") from e
        tasks_path = self.root / fmt.TASKS_PATH
        self._tasks = fmt.read_tasks(tasks_path) if tasks_path.exists() else []

    def _repair(self) -> None:
        """Removes what an interrupted :meth:`add_episode` left behind; rewrites tasks/info if stale."""
        fmt.remove_temp_files(self.root)
        n = len(self._ids)
        for pattern in ["data/chunk-*/file-*.parquet", "videos/*/chunk-*/file-*.mp4"]:
            for p in self.root.glob(pattern):
                number = _file_number(p)
                if number is not None and number >= n:
                    p.unlink()
        for p in (self.root / fmt.AUDIO_DIR).glob("episode_*_*.wav"):
            index = p.stem.split("_")[1]
            if index.isdigit() and int(index) >= n:
                p.unlink()
        used = [t for tasks in self._all_tasks() for t in tasks]
        keep = max((self._tasks.index(t) for t in used if t in self._tasks), default=-1) + 1
        if keep < len(self._tasks):
            self._tasks = self._tasks[:keep]
            fmt.write_parquet_atomic(self.root / fmt.TASKS_PATH, fmt.tasks_table(self._tasks))
        self._write_info()

    def _all_tasks(self) -> list[list[str]]:
        files = sorted((self.root / fmt.EPISODES_DIR).glob("*/*.parquet"))
        return [t for p in files for t in fmt.read_parquet(p, columns=["tasks"]).column("tasks").to_pylist()]

    # --------------------------------------------------------------------------------------- writing
    def _check_episode(self, ep: Episode) -> None:
        name = f"{self.root}: episode {ep.episode_id!r}"
        try:
            ep.validate()
        except SchemaError as e:
            raise DatasetError(f"{self.root}: {e}") from e
        if ep.episode_id in self._ids:
            raise DatasetError(f"{name} is already in the dataset (episode index {self._ids[ep.episode_id]})")
        if ep.source != self.source:
            raise DatasetError(f"{name} has source {ep.source!r}, the dataset holds {self.source!r}")
        if ep.embodiment != self.embodiment:
            raise DatasetError(
                f"{name} has embodiment {ep.embodiment.to_dict()}, the dataset holds {self.embodiment.to_dict()}"
            )
        if abs(ep.fps - self.fps) > 1e-9:
            raise DatasetError(f"{name} has fps {ep.fps}, the dataset holds {self.fps}")
        if set(ep.images) != set(self.cameras):
            raise DatasetError(
                f"{name} has cameras {sorted(ep.images)}, the dataset holds {sorted(self.cameras)}"
            )
        T = ep.length
        for cam, (h, w) in self.cameras.items():
            if ep.images[cam].shape != (T, h, w, 3):
                raise DatasetError(
                    f"{name}: images[{cam!r}] has shape {ep.images[cam].shape}, expected {(T, h, w, 3)}"
                )
        self._check_extras(ep, name)
        dropped = sorted(set(ep.extra) - {"environment_state"} - self._warned)
        if dropped:
            self._warned.update(dropped)
            warnings.warn(
                f"{name}: extra keys {dropped} are not stored (only 'environment_state' is)", stacklevel=3
            )

    def _check_extras(self, ep: Episode, name: str) -> None:
        T = ep.length
        if self.depth:
            depth = ep.depth or {}
            if set(depth) != set(self.cameras):
                raise DatasetError(
                    f"{name} has depth for {sorted(depth)}, the dataset needs {sorted(self.cameras)}"
                )
            for cam, (h, w) in self.cameras.items():
                if depth[cam].shape != (T, h, w):
                    raise DatasetError(
                        f"{name}: depth[{cam!r}] has shape {depth[cam].shape}, expected {(T, h, w)}"
                    )
        elif ep.depth:
            raise DatasetError(f"{name} has depth but the dataset was opened with depth=False")
        if self.pointcloud_points is not None:
            want = (T, self.pointcloud_points, 3)
            if ep.pointcloud is None or ep.pointcloud.shape != want:
                got = None if ep.pointcloud is None else ep.pointcloud.shape
                raise DatasetError(f"{name}: pointcloud has shape {got}, expected {want}")
        elif ep.pointcloud is not None:
            raise DatasetError(
                f"{name} has a pointcloud but the dataset was opened with pointcloud_points=None"
            )
        if ep.audio and not self.audio:
            raise DatasetError(f"{name} has audio but the dataset was opened with audio=False")
        env = ep.extra.get("environment_state")
        if self.environment_state_dim is not None:
            want_env = (T, self.environment_state_dim)
            got_env = None if env is None else np.shape(env)
            if got_env != want_env:
                raise DatasetError(
                    f"{name}: extra['environment_state'] has shape {got_env}, expected {want_env}"
                )
        elif env is not None:
            raise DatasetError(f"{name} has extra['environment_state'] but environment_state_dim is None")

    def _write_payload(
        self, ep: Episode, index: int, task_index: int, staged: list[tuple[Path, Path]]
    ) -> tuple[dict, dict[str, st.Stats]]:
        """Writes episode ``index``'s data parquet, mp4s and WAVs under temp names (appended to
        ``staged`` as (temp, final) pairs); returns its ``meta/episodes`` row and its stats."""

        def stage(rel: str) -> Path:
            final = self.root / rel
            staged.append((fmt.temp_path(final), final))
            return staged[-1][0]

        chunk, file = fmt.chunk_file(index)
        start = self._n_frames
        table = data_table(ep, self.features, index, start, task_index)
        pq.write_table(
            table, stage(fmt.DATA_PATH.format(chunk_index=chunk, file_index=file)), compression="snappy"
        )
        ep_stats = {k: st.vector_stats(table.column(k).to_numpy()) for k in fmt.DEFAULT_FEATURES}
        for key in (fmt.ACTION, fmt.STATE, fmt.ENV_STATE):
            if key in self.features:
                ep_stats[key] = st.vector_stats(_column_array(table, key))
        row: dict[str, Any] = {
            "episode_index": index,
            "tasks": [ep.instructions[0]],
            "length": ep.length,
            "data/chunk_index": chunk,
            "data/file_index": file,
            "dataset_from_index": start,
            "dataset_to_index": start + ep.length,
        }
        for cam, frames in ep.images.items():
            key = fmt.IMAGE_PREFIX + cam
            encode_video(
                stage(fmt.VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)),
                frames,
                self.fps,
                atomic=False,
            )
            row[f"videos/{key}/chunk_index"], row[f"videos/{key}/file_index"] = chunk, file
            row[f"videos/{key}/from_timestamp"], row[f"videos/{key}/to_timestamp"] = 0.0, ep.length / self.fps
            ep_stats[key] = st.image_stats(frames)
        audio = [f"{fmt.AUDIO_DIR}/episode_{index:06d}_{k}.wav" for k in range(len(ep.audio or []))]
        for rel, (rate, wave) in zip(audio, ep.audio or [], strict=True):
            write_wav(stage(rel), int(rate), wave, atomic=False)
        for feature, stats in ep_stats.items():
            row.update({f"stats/{feature}/{name}": np.asarray(v).tolist() for name, v in stats.items()})
        return {**row, **_raea_columns(ep, audio)}, ep_stats

    def _stage_meta(self, row: dict) -> tuple[pa.Table, tuple[Path, Path]]:
        """Writes the new version of the ``meta/episodes`` file ``row`` belongs to under a temp name.

        Returns the file's table and (temp, final) paths.
        """
        index = int(row["episode_index"])
        m_chunk, m_file = fmt.chunk_file(index // EPISODES_PER_META_FILE)
        row = {**row, "meta/episodes/chunk_index": m_chunk, "meta/episodes/file_index": m_file}
        new = pa.Table.from_pylist([row], schema=self._schema)
        table = pa.concat_tables([self._last_meta, new]) if index % EPISODES_PER_META_FILE else new
        final = self.root / fmt.EPISODES_PATH.format(chunk_index=m_chunk, file_index=m_file)
        tmp = fmt.temp_path(final)
        pq.write_table(table, tmp, compression="snappy")
        return table, (tmp, final)

    def _commit_meta(self, tmp: Path, final: Path) -> None:
        """Renames the staged ``meta/episodes`` file into place: the episode is now committed."""
        fmt.publish([(tmp, final)])

    def _write_info(self, sync: bool = False) -> None:
        """Rewrites ``meta/info.json``; not fsynced by default (reopening recomputes it anyway)."""
        n = len(self._ids)
        self._info.update(
            total_episodes=n,
            total_frames=self._n_frames,
            total_tasks=len(self._tasks),
            splits={"train": f"0:{n}"} if n else {},
        )
        fmt.write_json_atomic(self.root / fmt.INFO_PATH, self._info, sync=sync)


def _raea_columns(ep: Episode, audio: list[str]) -> dict[str, Any]:
    """The ``raea/...`` columns of an episode's ``meta/episodes`` row."""
    return {
        "raea/episode_id": ep.episode_id,
        "raea/source": ep.source,
        "raea/task": ep.task,
        "raea/instructions": list(ep.instructions),
        "raea/seed": ep.seed,
        "raea/success": None if ep.success is None else [bool(x) for x in ep.success],
        "raea/audio": audio,
    }


def _file_number(path: Path) -> int | None:
    """``chunk * CHUNKS_SIZE + file`` for ``.../chunk-CCC/file-FFF.ext``, or None for other names."""
    chunk, file = path.parent.name.removeprefix("chunk-"), path.stem.removeprefix("file-")
    return int(chunk) * fmt.CHUNKS_SIZE + int(file) if chunk.isdigit() and file.isdigit() else None


def _column_array(table: pa.Table, key: str) -> np.ndarray:
    """A fixed-size-list column as a ``(rows, dim)`` numpy array."""
    col = table.column(key).combine_chunks()
    dim = col.type.list_size
    return col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), dim)
