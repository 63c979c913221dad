"""Reading LeRobot v3.0 and v2.1 datasets (raea's own or any user's) into Episodes (paper §3.2: the
memory bank is built from many robots' episodes).

Random access by episode index. v3.0 data and video files may hold several episodes each (rows are
selected by ``episode_index``, video frames at ``from_timestamp + timestamp``); v2.1 has one parquet
and one mp4 per episode. Datasets without raea extras get ``instructions = [task]``,
``episode_id = f"{source}/{index:06d}"`` and an embodiment built from ``robot_type`` and the
features' ``names``.
"""

from __future__ import annotations

import io
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from raea.datasets import format as fmt
from raea.datasets.audio import read_wav
from raea.datasets.checksums import check_files, check_meta, episode_key
from raea.datasets.format import DatasetError
from raea.datasets.video import decode_video
from raea.schema import STATE_VIEW, EmbodimentSpec, Episode, SchemaError


def is_lerobot(root: Path) -> bool:
    """Whether ``root`` looks like a LeRobot dataset (it has ``meta/info.json``)."""
    return (Path(root) / fmt.INFO_PATH).is_file()


class LeRobotDataset:
    """A LeRobot dataset folder (v3.0 or v2.1) as a random-access sequence of :class:`Episode`.

    Args:
        root: dataset folder (holding ``meta/info.json``).
        embodiment: overrides the embodiment (needed for robots with more than 9 action/proprio
            dims, which must say how dims map to the 9 slots).
        source: the ``source`` of a dataset without raea extras (default: the folder name).
        check: re-check the episodes' stored checksums on opening: ``"cheap"`` (default: files unchanged
            since their last full check are trusted), ``"full"`` (hash every file) or ``"none"``; either
            of the first two also checks the metadata digests (:func:`raea.datasets.checksums.check_meta`).

    Raises:
        DatasetError: missing or malformed metadata, an unsupported ``codebase_version``, or a file whose
            checksum does not match.
    """

    def __init__(
        self,
        root: str | Path,
        embodiment: EmbodimentSpec | None = None,
        source: str | None = None,
        check: str = "cheap",
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: dataset folder not found")
        self.info: dict[str, Any] = fmt.read_json(self.root / fmt.INFO_PATH)
        self.version: str = str(self.info.get("codebase_version"))
        if self.version not in fmt.SUPPORTED_VERSIONS:
            raise DatasetError(
                f"{self.root / fmt.INFO_PATH}: unknown codebase_version {self.version!r}; raea reads "
                f"{list(fmt.SUPPORTED_VERSIONS)}"
            )
        self.features: dict[str, dict[str, Any]] = self.info.get("features") or {}
        if fmt.ACTION not in self.features:
            raise DatasetError(
                f"{self.root / fmt.INFO_PATH}: no 'action' feature; features are {sorted(self.features)}"
            )
        if not isinstance(self.info.get("fps"), int | float) or not self.info["fps"] > 0:
            raise DatasetError(
                f"{self.root / fmt.INFO_PATH}: fps must be a positive number, got {self.info.get('fps')!r}"
            )
        self.fps: float = float(self.info["fps"])
        self.robot_type: str = str(self.info.get("robot_type") or "unknown")
        raea_path = self.root / fmt.RAEA_PATH
        self.raea: dict[str, Any] | None = fmt.read_json(raea_path) if raea_path.is_file() else None
        self.source: str = source or (self.raea["source"] if self.raea else self.root.name)
        self._camera_keys = {
            _camera_name(k): k
            for k, ft in self.features.items()
            if ft.get("dtype") in ("video", "image") and not _is_depth(ft)
        }
        self.cameras: list[str] = list(self._camera_keys)
        self._embodiment_override = embodiment
        self.tasks: list[str] = []
        self._episodes: list[dict[str, Any]] = []
        self._row_files: list[Path] = []
        if self.version == fmt.V30 and self._no_episodes_yet():
            pass
        elif self.version == fmt.V30:
            self.tasks = fmt.read_tasks(self.root / fmt.TASKS_PATH)
            self._episodes = self._load_v30_episodes()
        else:
            self.tasks = [
                r["task"]
                for r in sorted(fmt.read_jsonl(self.root / "meta/tasks.jsonl"), key=lambda r: r["task_index"])
            ]
            self._episodes = sorted(
                fmt.read_jsonl(self.root / "meta/episodes.jsonl"), key=lambda r: r["episode_index"]
            )
            self._row_files = [self.root / "meta/episodes.jsonl"] * len(self._episodes)
        need = ["episode_index", "length"] + (
            ["data/chunk_index", "data/file_index"] if self.version == fmt.V30 else []
        )
        for row in self._episodes:
            missing = [k for k in need if row.get(k) is None]
            if missing:
                raise DatasetError(
                    f"{self.root}: episode metadata row {row.get('episode_index')!r} lacks {missing}"
                )
        got = [int(r["episode_index"]) for r in self._episodes]
        if got != list(range(len(got))):
            raise DatasetError(f"{self.root}: episode indices must be 0..{len(got) - 1}, got {got[:10]}...")
        self._cache: tuple[Path, pa.Table] | None = None
        if check not in ("cheap", "full", "none"):
            raise DatasetError(f"check must be 'cheap', 'full' or 'none', got {check!r}")
        if check != "none":
            problems = check_meta(self)[0] or check_files(self, full=check == "full")
            if problems:
                more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
                raise DatasetError(f"{self.root}: {problems[0]}{more}; run 'raea data verify {self.root}'")

    def _no_episodes_yet(self) -> bool:
        """A v3.0 dataset a writer created but added no episode to: no episode metadata, total 0."""
        return self.info.get("total_episodes") == 0 and not any(
            (self.root / fmt.EPISODES_DIR).glob("*/*.parquet")
        )

    def _load_v30_episodes(self) -> list[dict[str, Any]]:
        files = sorted((self.root / fmt.EPISODES_DIR).glob("*/*.parquet"))
        if not files:
            raise DatasetError(f"{self.root / fmt.EPISODES_DIR}: no episode metadata parquet files")
        rows: list[dict[str, Any]] = []
        for p in files:
            names = _schema_names(p)
            rows += fmt.read_parquet(p, columns=[c for c in names if not c.startswith("stats/")]).to_pylist()
            self._row_files += [p] * (len(rows) - len(self._row_files))
        return rows

    # ----------------------------------------------------------------------------------------- access
    def __len__(self) -> int:
        return len(self._episodes)

    def __getitem__(self, i: int) -> Episode:
        return self.load_episode(i)

    def __iter__(self) -> Iterator[Episode]:
        return (self.load_episode(i) for i in range(len(self)))

    @property
    def lengths(self) -> list[int]:
        """Number of steps of every episode, from the metadata alone."""
        return [int(r["length"]) for r in self._episodes]

    @property
    def embodiment(self) -> EmbodimentSpec:
        """The embodiment every episode uses (from ``meta/raea.json``, the override, or the features)."""
        if self._embodiment_override is not None:
            return self._embodiment_override
        if self.raea is not None:
            return EmbodimentSpec.from_dict(self.raea["embodiment"])
        state = self.features.get(fmt.STATE)
        try:
            return EmbodimentSpec(
                name=self.robot_type,
                action_names=tuple(fmt.feature_names(self.features[fmt.ACTION], "action")),
                proprio_names=tuple(fmt.feature_names(state, "state")) if state else (),
            )
        except SchemaError as e:
            raise DatasetError(
                f"{self.root}: {e}; pass LeRobotDataset(..., embodiment=...) with a map"
            ) from e

    def _row(self, i: int) -> dict[str, Any]:
        n = len(self._episodes)
        if not isinstance(i, int | np.integer) or not -n <= i < n:
            raise IndexError(f"{self.root}: episode index {i!r} out of range 0..{n - 1}")
        return self._episodes[int(i) % n]

    def episode_key(self, i: int) -> str:
        """Episode ``i``'s identity across datasets: the hash of its files' content."""
        return episode_key(self, i)

    def episode_meta(self, i: int) -> dict[str, Any]:
        """Cheap per-episode facts (no frames): index, length, task, episode_id, seed, instructions,
        source, embodiment, tasks, success."""
        row = self._row(i)
        tasks = list(row.get("tasks") or [])
        has = "raea/episode_id" in row and row["raea/episode_id"] is not None
        return {
            "episode_index": int(row["episode_index"]),
            "length": int(row["length"]),
            "task": row["raea/task"] if has else (tasks[0] if tasks else ""),
            "tasks": tasks,
            "episode_id": row["raea/episode_id"] if has else f"{self.source}/{int(row['episode_index']):06d}",
            "seed": row.get("raea/seed") if has else None,
            "instructions": list(row["raea/instructions"]) if has else tasks[:1],
            "source": row["raea/source"] if has else self.source,
            "embodiment": self.embodiment,
            "success": row.get("raea/success") if has else None,
        }

    def load_episode(self, i: int, cameras: Sequence[str] | None = None, images: bool = True) -> Episode:
        """Episode ``i`` with the frames of ``cameras`` (default: all; none when ``images`` is False).

        Raises:
            DatasetError: unknown camera, or a missing/corrupt/inconsistent data or video file.
        """
        meta = self.episode_meta(i)
        i = meta["episode_index"]
        cams = list(cameras) if cameras is not None else list(self.cameras)
        if STATE_VIEW in cams:  # the environment state, loaded below with every episode that stores it
            if fmt.ENV_STATE not in self.features:
                raise DatasetError(
                    f"{self.root}: has no {fmt.ENV_STATE}, so no {STATE_VIEW!r} view; its cameras are {self.cameras}"
                )
            cams.remove(STATE_VIEW)
        for c in cams:
            if c not in self._camera_keys:
                raise DatasetError(
                    f"{self.root}: unknown camera {c!r}; cameras are {self.cameras}.{fmt.suggest(c, self.cameras)}"
                )
        table, path = self._frames(i, meta["length"])
        emb = meta["embodiment"]
        ep_images = {c: self._camera(i, c, table, path) for c in cams} if images else {}
        depth = {
            k[len(fmt.DEPTH_PREFIX) :]: _array(table, k, path)
            for k in self.features
            if k.startswith(fmt.DEPTH_PREFIX) and self.features[k].get("dtype") != "video"
        }
        extra: dict[str, Any] = {}
        if fmt.ENV_STATE in self.features:
            extra["environment_state"] = _array(table, fmt.ENV_STATE, path)
        success = meta["success"]
        try:
            return Episode(
                source=meta["source"],
                embodiment=emb,
                episode_id=meta["episode_id"],
                task=meta["task"],
                instructions=meta["instructions"] or [meta["task"] or "unknown task"],
                images=ep_images,
                proprio=_array(table, fmt.STATE, path)
                if fmt.STATE in self.features
                else np.zeros((meta["length"], 0), np.float32),
                actions=_array(table, fmt.ACTION, path),
                depth=depth or None,
                pointcloud=_array(table, fmt.POINTCLOUD, path) if fmt.POINTCLOUD in self.features else None,
                audio=self._audio(i) or None,
                success=None if success is None else np.asarray(success, dtype=bool),
                seed=meta["seed"],
                fps=self.fps,
                extra=extra,
            )
        except SchemaError as e:
            raise DatasetError(f"{self.root}: episode {i} does not fit the schema: {e}") from e

    # ----------------------------------------------------------------------------------------- pieces
    def data_path(self, i: int) -> Path:
        """The parquet file holding episode ``i``'s frames."""
        row = self._row(i)
        if self.version == fmt.V30:
            rel = self.info.get("data_path", fmt.DATA_PATH).format(
                chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
            )
        else:
            chunk = i // int(self.info.get("chunks_size", fmt.CHUNKS_SIZE))
            rel = self.info.get("data_path", fmt.V21_DATA_PATH).format(episode_chunk=chunk, episode_index=i)
        return self.root / rel

    def video_path(self, i: int, camera: str) -> Path:
        """The mp4 holding episode ``i``'s frames of ``camera``."""
        row, key = self._row(i), self._camera_keys[camera]
        if self.version == fmt.V30:
            rel = self.info.get("video_path", fmt.VIDEO_PATH).format(
                video_key=key,
                chunk_index=row[f"videos/{key}/chunk_index"],
                file_index=row[f"videos/{key}/file_index"],
            )
        else:
            chunk = i // int(self.info.get("chunks_size", fmt.CHUNKS_SIZE))
            rel = self.info.get("video_path", fmt.V21_VIDEO_PATH).format(
                episode_chunk=chunk, video_key=key, episode_index=i
            )
        return self.root / rel

    def _frames(self, i: int, length: int) -> tuple[pa.Table, Path]:
        path = self.data_path(i)
        if self._cache is not None and self._cache[0] == path:
            table = self._cache[1]
        else:
            table = fmt.read_parquet(path)
            self._cache = (path, table)
        if "episode_index" not in table.column_names:
            raise DatasetError(f"{path}: no 'episode_index' column; columns are {table.column_names}")
        rows = table.filter(pc.equal(table.column("episode_index"), i))
        if "frame_index" in rows.column_names:
            rows = rows.sort_by("frame_index")
        if rows.num_rows != length:
            raise DatasetError(
                f"{path}: episode {i} has {rows.num_rows} rows, its metadata says length {length}"
            )
        return rows, path

    def _camera(self, i: int, camera: str, table: pa.Table, data_path: Path) -> np.ndarray:
        key = self._camera_keys[camera]
        if self.features[key]["dtype"] == "image":
            return _decode_images(table, key, data_path)
        if "timestamp" in table.column_names:
            ts = table.column("timestamp").to_numpy().astype(np.float64)
        else:
            ts = np.arange(table.num_rows) / self.fps
        offset = (
            float(self._row(i).get(f"videos/{key}/from_timestamp") or 0.0) if self.version == fmt.V30 else 0.0
        )
        frames = decode_video(self.video_path(i, camera), ts + offset, self.fps)
        want = self.features[key].get("shape")
        if (
            want
            and len(want) == 3
            and tuple(frames.shape[1:]) not in (tuple(want), (want[1], want[2], want[0]))
        ):
            raise DatasetError(
                f"{self.video_path(i, camera)}: frames are {frames.shape[1:]}, info.json says {want}"
            )
        return frames

    def _audio(self, i: int) -> list[tuple[int, np.ndarray]]:
        rels = self._row(i).get("raea/audio") or []
        return [read_wav(self.root / r) for r in rels]


def _schema_names(path: Path) -> list[str]:
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        return list(pq.read_schema(path).names)
    except (pa.ArrowException, OSError) as e:
        raise DatasetError(f"{path}: unreadable parquet file (truncated or corrupt?): {e}") from e


def _camera_name(key: str) -> str:
    for prefix in (fmt.IMAGE_PREFIX, "observation."):
        if key.startswith(prefix):
            return key[len(prefix) :]
    return key


def _is_depth(ft: dict[str, Any]) -> bool:
    info = ft.get("info") or {}
    return bool(info.get("is_depth_map") or info.get("video.is_depth_map"))


def _array(table: pa.Table, key: str, path: Path) -> np.ndarray:
    """A (possibly nested) list column as a dense float32 array ``(rows, ...)``."""
    if key not in table.column_names:
        raise DatasetError(f"{path}: no column {key!r}; columns are {table.column_names}")
    col: pa.Array = table.column(key).combine_chunks()
    shape = [len(col)]
    while (
        pa.types.is_list(col.type)
        or pa.types.is_fixed_size_list(col.type)
        or pa.types.is_large_list(col.type)
    ):
        lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
        if lengths.size and (lengths != lengths[0]).any():
            raise DatasetError(
                f"{path}: column {key!r} has rows of different lengths {sorted(set(lengths))[:5]}"
            )
        shape.append(int(lengths[0]) if lengths.size else 0)
        col = col.flatten()
    return np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float32).reshape(shape)


def _decode_images(table: pa.Table, key: str, path: Path) -> np.ndarray:
    """Frames of an ``image`` feature (PNG/JPEG bytes in ``{bytes, path}`` structs) as uint8 RGB."""
    from PIL import Image

    out = []
    for n, cell in enumerate(table.column(key).to_pylist()):
        data = cell.get("bytes") if isinstance(cell, dict) else cell
        if not data:
            raise DatasetError(f"{path}: column {key!r} row {n} holds no image bytes")
        try:
            out.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
        except OSError as e:
            raise DatasetError(f"{path}: column {key!r} row {n}: cannot decode image ({e})") from e
    return np.stack(out)
