"""Parquet segments: the memory bank's fragment payloads and metadata (paper §3.1-3.2, m = {i, o, a, p}).

One segment per commit; row ``j`` of a segment is fragment id ``first_id + j``. Parquet segments are the
lighter alternative to a LanceDB table (LanceDB is not a dependency): append-only,
columnar, readable by any Arrow tool.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from raea.atomic import write_bytes_atomic
from raea.bank.manifest import BankError
from raea.schema import MAX_DIM, Fragment

META_COLUMNS = (
    "fragment_id",
    "source",
    "episode_id",
    "episode_key",
    "task",
    "embodiment",
    "start",
    "length",
    "instruction",
)
STRING_COLUMNS = ("source", "episode_id", "episode_key", "task", "embodiment", "instruction")


def _fixed(values: np.ndarray, width: int, dtype: pa.DataType) -> pa.FixedSizeListArray:
    flat = np.ascontiguousarray(values).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=dtype), width)


def fragments_table(
    fragments: Sequence[Fragment],
    first_id: int,
    instr_vec: np.ndarray,
    obs_vec: np.ndarray,
    keys: Sequence[str],
) -> pa.Table:
    """The Arrow table of one segment: metadata (with each fragment's episode key), padded action/proprio
    chunks and raw encoder features."""
    n = len(fragments)
    assert instr_vec.shape[0] == n and obs_vec.shape[0] == n and len(keys) == n, "one row per fragment"
    length = fragments[0].actions.shape[0]
    cols: dict[str, pa.Array] = {
        "fragment_id": pa.array(np.arange(first_id, first_id + n, dtype=np.int64)),
        "source": pa.array([f.source for f in fragments], pa.string()),
        "episode_id": pa.array([f.episode_id for f in fragments], pa.string()),
        "episode_key": pa.array(list(keys), pa.string()),
        "task": pa.array([f.task for f in fragments], pa.string()),
        "embodiment": pa.array([f.embodiment for f in fragments], pa.string()),
        "start": pa.array([f.start for f in fragments], pa.int64()),
        "length": pa.array([f.length for f in fragments], pa.int32()),
        "instruction": pa.array([f.instruction for f in fragments], pa.string()),
        "actions": _fixed(np.stack([f.actions for f in fragments]), length * MAX_DIM, pa.float32()),
        "action_mask": _fixed(np.stack([f.action_mask for f in fragments]), MAX_DIM, pa.bool_()),
        "proprio": _fixed(np.stack([f.proprio for f in fragments]), length * MAX_DIM, pa.float32()),
        "proprio_mask": _fixed(np.stack([f.proprio_mask for f in fragments]), MAX_DIM, pa.bool_()),
        "step_mask": _fixed(np.stack([f.step_mask for f in fragments]), length, pa.bool_()),
        "instr_vec": _fixed(instr_vec.astype(np.float32), instr_vec.shape[1], pa.float32()),
        "obs_vec": _fixed(obs_vec.astype(np.float32), obs_vec.shape[1], pa.float32()),
    }
    return pa.table(cols)


def write_segment(path: Path, table: pa.Table) -> None:
    """Writes a segment atomically."""
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd", write_page_checksum=True)
    write_bytes_atomic(path, buf.getvalue())


def read_segment(
    path: Path, columns: Sequence[str] | None = None, expect_rows: int | None = None
) -> pa.Table:
    """Reads a segment (optionally only ``columns``); raises :class:`BankError` naming the file if unreadable."""
    if not path.is_file():
        raise BankError(f"segment {path} is missing")
    try:
        table = pq.read_table(
            path, columns=list(columns) if columns is not None else None, page_checksum_verification=True
        )
    except (pa.ArrowException, OSError) as e:
        raise BankError(f"segment {path} is unreadable ({e}); it is corrupt") from e
    if expect_rows is not None and table.num_rows != expect_rows:
        raise BankError(f"segment {path} has {table.num_rows} rows but the manifest says {expect_rows}")
    return table


def fixed_column(table: pa.Table, name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
    """A fixed-size-list column as a numpy array of ``(rows, *shape)``."""
    col = table.column(name).combine_chunks()
    flat = col.flatten().to_numpy(zero_copy_only=False)
    return np.asarray(flat, dtype=dtype).reshape((table.num_rows, *shape))
