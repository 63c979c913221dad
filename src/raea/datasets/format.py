"""The LeRobot on-disk layout: paths, feature dicts, atomic JSON/parquet writes and checked reads (paper
§3.2: the memory bank is built from episodes stored in this layout). Nothing here knows about
:class:`raea.schema.Episode`.

raea writes LeRobot **v3.0** and reads **v3.0** and **v2.1**, so that a user's LeRobot dataset opens in
raea and ours opens in LeRobot. The files, as LeRobot 0.4 lays them out::

    meta/info.json                  codebase_version "v3.0", fps, robot_type, totals, path templates,
                                    features {name: {dtype, shape, names[, info]}}
    meta/stats.json                 per feature: min, max, mean, std, count, q01, q10, q50, q90, q99
    meta/tasks.parquet              task strings (pandas index "task") -> task_index
    meta/episodes/chunk-CCC/file-FFF.parquet   one row per episode: tasks, length, file indices,
                                    dataset_from/to_index, videos/<key>/{..., from/to_timestamp},
                                    stats/<feature>/<stat>, and raea's extra columns raea/...
    data/chunk-CCC/file-FFF.parquet one row per frame: action, observation.state, ..., timestamp,
                                    frame_index, episode_index, index, task_index
    videos/<key>/chunk-CCC/file-FFF.mp4        camera streams

raea's additions stay inside what the format allows: extra numeric features (depth, point cloud,
environment state) in the data files, extra ``raea/...`` columns in ``meta/episodes``,
``meta/raea.json`` (embodiment, fingerprint, what was stored) and WAV files in ``meta/raea/audio/``.
See :mod:`raea.datasets.layout` for the field mapping, :mod:`raea.datasets.video` for the codec
(lossless H.264 RGB, chosen by measurement) and :mod:`raea.datasets.writer` for crash safety.

Round trip: actions, proprio, depth, point clouds, environment state and audio are bit-exact; video
frames are bit-exact (lossless codec).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from raea.atomic import atomic_path, write_json_atomic
from raea.errors import UserError, suggest  # noqa: F401  (re-exported for the reader)


class DatasetError(UserError):
    """A dataset folder is missing, corrupt or does not match; the message names the file and value."""


V30 = "v3.0"
V21 = "v2.1"
V20 = "v2.0"
SUPPORTED_VERSIONS = (V30, V21, V20)
"""v2.0 has v2.1's layout (it lacks only ``meta/episodes_stats.jsonl``, which raea does not read)."""
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
RAEA_PATH = "meta/raea.json"
AUDIO_DIR = "meta/raea/audio"
EPISODES_DIR = "meta/episodes"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE + ".parquet"
V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
CHUNKS_SIZE = 1000
IMAGE_PREFIX = "observation.images."
DEPTH_PREFIX = "observation.depth."
STATE = "observation.state"
ACTION = "action"
ENV_STATE = "observation.environment_state"
POINTCLOUD = "observation.pointcloud"
RAEA_FORMAT = "raea-lerobot"
RAEA_FORMAT_VERSION = 2
"""2: every episode's row in ``meta/episodes`` records its files' sha256 and sizes (``raea/files``,
``raea/sha256``, ``raea/sizes``), and every parquet file carries page checksums."""
PARQUET = {"compression": "snappy", "write_page_checksum": True}
"""How raea writes parquet: snappy (as LeRobot does) with page checksums, which readers verify."""

DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def chunk_file(n: int) -> tuple[int, int]:
    """The (chunk_index, file_index) of the ``n``-th file of a kind (``CHUNKS_SIZE`` files per chunk)."""
    return n // CHUNKS_SIZE, n % CHUNKS_SIZE


# ----------------------------------------------------------------------------------------- atomic writes
def write_json(path: Path, data: Any, sync: bool = True) -> None:
    """Writes ``data`` as LeRobot writes JSON (indent 4, UTF-8) to ``path`` atomically.

    With ``sync`` the file and then its folder are fsynced (see :func:`raea.atomic.atomic_path`);
    without it the rename is still atomic but may be lost on a power cut.
    """
    write_json_atomic(path, data, indent=4, ensure_ascii=False, fsync=sync, fsync_parent=sync)


def write_parquet(path: Path, table: pa.Table) -> None:
    """Writes ``table`` to ``path`` atomically and durably (snappy, as LeRobot does)."""
    with atomic_path(path, fsync_parent=True) as tmp:
        pq.write_table(table, tmp, **PARQUET)


# ---------------------------------------------------------------------------------------- checked reads
def read_json(path: Path) -> Any:
    """Reads a JSON file; a missing or malformed file raises :class:`DatasetError` naming it."""
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e


def read_jsonl(path: Path) -> list[dict]:
    """Reads a JSON-lines file (LeRobot v2.1 metadata) into a list of dicts."""
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    rows = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: line {n} is not valid JSON ({e}): {line[:80]!r}") from e
    return rows


def read_parquet(path: Path, columns: Sequence[str] | None = None) -> pa.Table:
    """Reads a parquet file; a missing, truncated or corrupt file raises :class:`DatasetError`."""
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        if columns is not None:
            have = set(pq.read_schema(path).names)
            missing = [c for c in columns if c not in have]
            if missing:
                raise DatasetError(f"{path}: missing column(s) {missing}; it has {sorted(have)}")
        return pq.read_table(
            path, columns=list(columns) if columns is not None else None, page_checksum_verification=True
        )
    except (pa.ArrowException, OSError) as e:
        size = path.stat().st_size
        raise DatasetError(
            f"{path}: unreadable parquet file ({size} bytes; truncated or corrupt?): {e}"
        ) from e


# -------------------------------------------------------------------------------------------- features
def vector_feature(names: Sequence[str] | None, dim: int) -> dict[str, Any]:
    """A float32 vector feature of ``dim`` values."""
    return {"dtype": "float32", "shape": [dim], "names": list(names) if names is not None else None}


def video_feature(height: int, width: int, fps: float, codec: str, pix_fmt: str) -> dict[str, Any]:
    """A camera stream stored as mp4, with the ``info`` block LeRobot writes."""
    return {
        "dtype": "video",
        "shape": [height, width, 3],
        "names": ["height", "width", "channels"],
        "info": {
            "video.height": height,
            "video.width": width,
            "video.codec": codec,
            "video.pix_fmt": pix_fmt,
            "video.is_depth_map": False,
            "video.fps": json_fps(fps),
            "video.channels": 3,
            "has_audio": False,
        },
    }


def json_fps(fps: float) -> int | float:
    """``fps`` as LeRobot writes it: an int when it is integral (LeRobot's fps is an ``int``)."""
    return int(fps) if float(fps).is_integer() else float(fps)


def empty_info(features: Mapping[str, Any], fps: float, robot_type: str) -> dict[str, Any]:
    """A v3.0 ``meta/info.json`` for a dataset with no episodes yet."""
    return {
        "codebase_version": V30,
        "robot_type": robot_type,
        "total_episodes": 0,
        "total_frames": 0,
        "total_tasks": 0,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": json_fps(fps),
        "splits": {},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if any(f["dtype"] == "video" for f in features.values()) else None,
        "features": dict(features),
    }


def feature_names(feature: Mapping[str, Any], prefix: str) -> list[str]:
    """Per-dim names of a vector feature, whatever form a LeRobot dataset gives them in.

    ``names`` may be a list, a dict of lists (older datasets: ``{"motors": [...]}``) or ``None``.
    """
    dim = int(feature["shape"][0]) if feature.get("shape") else 0
    names = feature.get("names")
    if isinstance(names, Mapping):
        names = [n for v in names.values() for n in (v if isinstance(v, list) else [v])]
    if isinstance(names, list) and len(names) == dim and all(isinstance(n, str) for n in names):
        return list(names)
    return [f"{prefix}_{i}" for i in range(dim)]


# ---------------------------------------------------------------------------------------------- tasks
def tasks_table(tasks: Sequence[str]) -> pa.Table:
    """``meta/tasks.parquet`` as LeRobot writes it with pandas: index ``task``, column ``task_index``.

    The pandas metadata makes ``pandas.read_parquet`` restore ``task`` as the index, which LeRobot's
    reader needs (``tasks.iloc[i].name``); written by hand so pandas is not a dependency.
    """
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())]).with_metadata(
        {b"pandas": json.dumps(pandas_meta).encode()}
    )
    return pa.table({"task_index": list(range(len(tasks))), "task": list(tasks)}, schema=schema)


def read_tasks(path: Path) -> list[str]:
    """Task strings ordered by ``task_index`` from a v3.0 ``meta/tasks.parquet``.

    Accepts the task as a column named ``task`` or as pandas' unnamed index ``__index_level_0__``.
    """
    table = read_parquet(path)
    names = table.column_names
    col = "task" if "task" in names else "__index_level_0__" if "__index_level_0__" in names else None
    if col is None or "task_index" not in names:
        raise DatasetError(f"{path}: expected columns 'task' and 'task_index', found {names}")
    pairs = sorted(zip(table.column("task_index").to_pylist(), table.column(col).to_pylist(), strict=True))
    indices = [i for i, _ in pairs]
    if indices != list(range(len(pairs))):
        raise DatasetError(f"{path}: task_index values must be 0..{len(pairs) - 1}, got {indices}")
    return [str(t) for _, t in pairs]
