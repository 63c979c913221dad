"""Writing episodes as a LeRobot v3.0 dataset, one durable episode at a time (paper §3.2, the memory
bank's source data; §4, the demonstrations).

Layout (see :mod:`raea.datasets.format` for the whole format): episode ``n`` gets its own data file
``data/chunk-{n//1000:03d}/file-{n%1000:03d}.parquet`` and, per camera, its own mp4 at the same chunk
and file index; rows of ``meta/episodes`` are grouped :data:`EPISODES_PER_META_FILE` to a file.

Crash safety: :meth:`LeRobotWriter.add_episode` writes every new file, including the new version of
the current ``meta/episodes`` file, under a hidden temp name (``.NAME.XXXX.tmp``, which LeRobot's
globs ignore) and fsyncs it; then it renames the data, video and audio files into place and, last,
the ``meta/episodes`` file. That rename is the commit point: an episode is in the dataset iff its
row is. The row records its files' checksums and the digests of its own fields and of the metadata
readers use (:mod:`raea.datasets.checksums`), so the commit also protects the metadata. ``meta/tasks.parquet`` (new tasks only) is written before, ``meta/info.json`` and
``meta/stats.json`` after the commit. A process killed at any moment leaves a dataset that raea reads
correctly; reopening it with a writer repairs what the kill left behind (temp files, files of an
uncommitted episode if it died between the renames, a trailing unused task, stale totals in
``info.json``), and ``raea data verify`` reports those leftovers until then.

The writer's parts: :mod:`raea.datasets.checks` (does an episode fit the dataset),
:mod:`raea.datasets.resume` (lock, reopen, repair), :mod:`raea.datasets.layout` (features and tables)
and, here, the class and the commit protocol.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from raea.atomic import fsync_file, publish, release_lock, remove_temp_files, temp_path
from raea.datasets import format as fmt
from raea.datasets import resume
from raea.datasets import stats as st
from raea.datasets.audio import write_wav
from raea.datasets.checks import DatasetSpec, check_fits
from raea.datasets.checksums import INFO_SHA256, RAEA_SHA256, ROW_SHA256, info_digest, raea_digest, row_digest
from raea.datasets.format import DatasetError
from raea.datasets.layout import EPISODES_PER_META_FILE, build_features, data_table, meta_schema
from raea.datasets.video import encode_video
from raea.integrity import Stamps, sha256_file
from raea.schema import EmbodimentSpec, Episode, SchemaError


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
        self._spec = DatasetSpec(
            source=source,
            embodiment=embodiment,
            fps=self.fps,
            cameras=self.cameras,
            depth=depth,
            pointcloud_points=pointcloud_points,
            audio=audio,
            environment_state_dim=environment_state_dim,
        )
        self.features = build_features(
            embodiment, self.fps, self.cameras, depth, pointcloud_points, environment_state_dim
        )
        self._schema = meta_schema(self.features)
        self._raea = self._raea_meta(fingerprint)
        self._info = fmt.empty_info(self.features, self.fps, robot_type)
        self._digests = {  # of the metadata as it is written (and read back) as JSON
            INFO_SHA256: info_digest(json.loads(json.dumps(self._info))),
            RAEA_SHA256: raea_digest(json.loads(json.dumps(self._raea))),
        }
        self._tasks: list[str] = []
        self._ids: dict[str, int] = {}
        self._ep_stats: list[dict[str, st.Stats]] = []
        self._agg: dict[str, st.Stats] = {}
        self._last_meta: pa.Table = self._schema.empty_table()
        self._n_frames = 0
        self._closed = False
        self._warned: set[str] = set()
        self._lock_fd = resume.lock_folder(self.root)
        self._stamps = Stamps(self.root)
        try:
            if resume.holds_dataset(self.root):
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
            fmt.write_parquet(self.root / fmt.TASKS_PATH, fmt.tasks_table(tasks))
        task_index = tasks.index(episode.instructions[0])
        staged: list[tuple[Path, Path]] = []
        try:
            row, ep_stats = self._write_payload(episode, index, task_index, staged)
            row.update(self._checksums(staged))
            meta, meta_file = self._stage_meta(row)
            for tmp, _ in [*staged, meta_file]:
                fsync_file(tmp)
            publish(staged)  # the episode's files appear together, just before ...
            self._commit_meta(*meta_file)  # ... the commit point
            for (_, final), sha in zip(staged, row["raea/sha256"], strict=True):
                self._stamps.record(final, sha)
            self._stamps.save()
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
        fmt.write_json(self.root / fmt.STATS_PATH, st.to_json(self._agg), sync=False)
        return index

    def close(self) -> None:
        """Recomputes ``meta/stats.json`` from all episodes and rewrites ``meta/info.json``; idempotent."""
        if self._closed:
            return
        try:
            self._write_info(sync=True)
            fmt.write_json(self.root / fmt.STATS_PATH, st.to_json(st.aggregate(self._ep_stats)))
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
    def _unlock(self) -> None:
        if self._lock_fd >= 0:
            release_lock(self._lock_fd)
            self._lock_fd = -1

    def _create(self) -> None:
        remove_temp_files(self.root)
        fmt.write_json(self.root / fmt.RAEA_PATH, self._raea)
        fmt.write_json(self.root / fmt.INFO_PATH, self._info)

    def _resume(self) -> None:
        """Checks the folder holds this dataset, loads what is committed and repairs the leftovers."""
        resume.check_same_dataset(self.root, self.features, self._raea, self.fps, self._info["robot_type"])
        committed = resume.load_committed(self.root, self._schema)
        resume.check_committed(self.root, committed, self._stamps)
        self._ids, self._ep_stats = committed.ids, committed.ep_stats
        self._n_frames, self._last_meta = committed.n_frames, committed.last_meta
        self._agg = st.aggregate(self._ep_stats)
        self._tasks = resume.repair(self.root, len(self._ids), committed.tasks)
        self._write_info()

    # --------------------------------------------------------------------------------------- writing
    def _check_episode(self, ep: Episode) -> None:
        name = f"{self.root}: episode {ep.episode_id!r}"
        try:
            ep.validate()
        except SchemaError as e:
            raise DatasetError(f"{self.root}: {e}") from e
        if ep.episode_id in self._ids:
            raise DatasetError(f"{name} is already in the dataset (episode index {self._ids[ep.episode_id]})")
        check_fits(ep, self._spec, name)
        dropped = sorted(set(ep.extra) - {"environment_state"} - self._warned)
        if dropped:
            self._warned.update(dropped)
            warnings.warn(
                f"{name}: extra keys {dropped} are not stored (only 'environment_state' is)", stacklevel=3
            )

    def _write_payload(
        self, ep: Episode, index: int, task_index: int, staged: list[tuple[Path, Path]]
    ) -> tuple[dict, dict[str, st.Stats]]:
        """Writes episode ``index``'s data parquet, mp4s and WAVs under temp names (appended to
        ``staged`` as (temp, final) pairs); returns its ``meta/episodes`` row and its stats."""

        def stage(rel: str) -> Path:
            final = self.root / rel
            staged.append((temp_path(final), final))
            return staged[-1][0]

        chunk, file = fmt.chunk_file(index)
        start = self._n_frames
        table = data_table(ep, self.features, index, start, task_index)
        pq.write_table(table, stage(fmt.DATA_PATH.format(chunk_index=chunk, file_index=file)), **fmt.PARQUET)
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

    def _checksums(self, staged: list[tuple[Path, Path]]) -> dict[str, list]:
        """The ``raea/files``, ``raea/sha256`` and ``raea/sizes`` columns of an episode's staged files."""
        return {
            "raea/files": [str(final.relative_to(self.root)) for _, final in staged],
            "raea/sha256": [sha256_file(tmp) for tmp, _ in staged],
            "raea/sizes": [tmp.stat().st_size for tmp, _ in staged],
        }

    def _stage_meta(self, row: dict) -> tuple[pa.Table, tuple[Path, Path]]:
        """Writes the new version of the ``meta/episodes`` file ``row`` belongs to under a temp name.

        Returns the file's table and (temp, final) paths.
        """
        index = int(row["episode_index"])
        m_chunk, m_file = fmt.chunk_file(index // EPISODES_PER_META_FILE)
        row = {**row, "meta/episodes/chunk_index": m_chunk, "meta/episodes/file_index": m_file}
        row.update(self._digests)
        typed = pa.Table.from_pylist([row], schema=self._schema).to_pylist()[0]  # as a reader gets it
        row[ROW_SHA256] = row_digest(typed)
        new = pa.Table.from_pylist([row], schema=self._schema)
        table = pa.concat_tables([self._last_meta, new]) if index % EPISODES_PER_META_FILE else new
        final = self.root / fmt.EPISODES_PATH.format(chunk_index=m_chunk, file_index=m_file)
        tmp = temp_path(final)
        pq.write_table(table, tmp, **fmt.PARQUET)
        return table, (tmp, final)

    def _commit_meta(self, tmp: Path, final: Path) -> None:
        """Renames the staged ``meta/episodes`` file into place: the episode is now committed."""
        publish([(tmp, final)])

    def _write_info(self, sync: bool = False) -> None:
        """Rewrites ``meta/info.json``; not fsynced by default (reopening recomputes it anyway)."""
        n = len(self._ids)
        self._info.update(
            total_episodes=n,
            total_frames=self._n_frames,
            total_tasks=len(self._tasks),
            splits={"train": f"0:{n}"} if n else {},
        )
        fmt.write_json(self.root / fmt.INFO_PATH, self._info, sync=sync)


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


def _column_array(table: pa.Table, key: str) -> np.ndarray:
    """A fixed-size-list column as a ``(rows, dim)`` numpy array."""
    col = table.column(key).combine_chunks()
    dim = col.type.list_size
    return col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), dim)
