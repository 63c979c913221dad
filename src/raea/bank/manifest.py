"""The memory bank's manifest and the crash-safe file primitives behind it (paper §3.2, policy memory bank M).

A bank is a directory::

    manifest.json              what the bank holds; the single commit point of every change
    segments/seg-000000.parquet  fragment payloads + metadata, one Parquet file per committed batch
    vectors.npy                (N, dim) float32 memory vectors, row = fragment id, appended in place
    index-<rows>.faiss         FAISS index over the first <rows> rows

Everything that the manifest does not reference is uncommitted and is discarded when a build resumes; so a
process killed at any moment leaves the committed state intact. The manifest carries a checksum of itself,
each segment's file and vector rows, and the index file (``raea bank verify`` checks them all).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from raea.atomic import write_bytes_atomic
from raea.errors import UserError
from raea.integrity import sha256_strings

SCHEMA_VERSION = 2
"""2: fragments carry their episode's content identity (``episode_key``); the manifest says whether the bank
is ``complete`` (a finished build or add) and records the vectors' ``digest``."""
FORMAT_NAME = "raea-memory-bank"
MANIFEST = "manifest.json"
VECTORS = "vectors.npy"
SEGMENTS_DIR = "segments"


class BankError(UserError):
    """A bank directory is missing, corrupt or incompatible; the message names the file and the value."""


def sha256_rows(vectors: np.ndarray, lo: int, hi: int, chunk: int = 65_536) -> str:
    """Hex sha256 of the raw bytes of rows ``[lo, hi)`` of a C-contiguous array."""
    h = hashlib.sha256()
    for a in range(lo, hi, chunk):
        h.update(np.ascontiguousarray(vectors[a : min(a + chunk, hi)]).tobytes())
    return h.hexdigest()


def _canonical(manifest: Mapping[str, Any]) -> bytes:
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return json.dumps(body, sort_keys=True, separators=(",", ":")).encode()


def write_manifest(root: Path, manifest: dict[str, Any]) -> None:
    """Stamps the manifest's self-checksum and writes it atomically (this is the commit point)."""
    manifest["manifest_sha256"] = hashlib.sha256(_canonical(manifest)).hexdigest()
    write_bytes_atomic(root / MANIFEST, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())


def read_manifest(root: Path) -> dict[str, Any]:
    """Reads and checks ``root/manifest.json``; raises :class:`BankError` naming what is wrong."""
    path = root / MANIFEST
    if not path.is_file():
        raise BankError(f"{root} is not a memory bank: {path} does not exist")
    try:
        manifest = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BankError(f"{path} is not valid JSON ({e}); the manifest is corrupt") from e
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        raise BankError(f"{path} is not a {FORMAT_NAME} manifest (format={manifest.get('format')!r})")
    want = hashlib.sha256(_canonical(manifest)).hexdigest()
    if manifest.get("manifest_sha256") != want:
        raise BankError(
            f"{path}: checksum mismatch (stored {manifest.get('manifest_sha256')!r}, content hashes to "
            f"{want!r}); the manifest was edited or corrupted"
        )
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise BankError(
            f"{path}: schema_version {manifest.get('schema_version')!r} is not supported (this raea reads "
            f"{SCHEMA_VERSION}); rebuild the bank with raea bank build"
        )
    return manifest


def new_manifest(
    *,
    encoder: Mapping[str, Any],
    dim: int,
    instr_dim: int,
    obs_dim: int,
    fragment_length: int,
    stride: int,
    cameras: list[str],
    modalities: list[str],
) -> dict[str, Any]:
    """An empty bank's manifest."""
    return {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "encoder": dict(encoder),
        "dim": dim,
        "instr_dim": instr_dim,
        "obs_dim": obs_dim,
        "fragment_length": fragment_length,
        "stride": stride,
        "cameras": list(cameras),
        "modalities": list(modalities),
        "sources": {},
        "tasks": {},
        "embodiments": {},
        "counts": {"fragments": 0, "episodes": 0, "segments": 0},
        "segments": [],
        "vectors": {"file": VECTORS, "rows": 0},
        "index": None,
        "complete": False,
    }


def vectors_digest(manifest: Mapping[str, Any]) -> str:
    """The vectors file's content identity: the hash of its segments' row checksums, in order."""
    return sha256_strings(seg["vectors_sha256"] for seg in manifest["segments"])


# ---- vectors.npy, appended in place ------------------------------------------------------------------
# numpy pads .npy headers so that the first axis can grow without moving the data (GROWTH_AXIS_MAX_DIGITS);
# appending = write rows after the committed ones, fsync, then rewrite the header's shape in place.


def _header(rows: int, dim: int) -> bytes:
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": (rows, dim)})
    return buf.getvalue()


def vectors_create(path: Path, dim: int) -> None:
    """Creates an empty ``(0, dim)`` float32 .npy file atomically."""
    write_bytes_atomic(path, _header(0, dim))


def vectors_shape(path: Path) -> tuple[tuple[int, int], int]:
    """``((rows, dim), data_offset)`` from a vectors file's header."""
    with open(path, "rb") as f:
        try:
            version = np.lib.format.read_magic(f)
            read = (
                np.lib.format.read_array_header_1_0
                if version == (1, 0)
                else np.lib.format.read_array_header_2_0
            )
            shape, fortran, dtype = read(f)
        except ValueError as e:
            raise BankError(f"{path}: not a valid .npy file ({e})") from e
        if dtype != np.dtype("<f4") or fortran or len(shape) != 2:
            raise BankError(f"{path}: expected a C-order float32 (N, dim) array, got {dtype} {shape}")
        return (int(shape[0]), int(shape[1])), f.tell()


def vectors_set_rows(path: Path, rows: int) -> None:
    """Truncates or declares the file to hold exactly ``rows`` rows (data must already be there)."""
    (_, dim), offset = vectors_shape(path)
    header = _header(rows, dim)
    assert len(header) == offset, "npy header size changed; cannot update it in place"
    with open(path, "r+b") as f:
        f.truncate(offset + rows * dim * 4)
        f.seek(0)
        f.write(header)
        f.flush()
        os.fsync(f.fileno())


def vectors_append(path: Path, committed_rows: int, block: np.ndarray) -> None:
    """Writes ``block`` after the first ``committed_rows`` rows, then updates the header (not the manifest)."""
    (_, dim), offset = vectors_shape(path)
    block = np.ascontiguousarray(block, dtype="<f4")
    assert block.ndim == 2 and block.shape[1] == dim, f"block {block.shape} does not match dim {dim}"
    with open(path, "r+b") as f:
        f.truncate(offset + committed_rows * dim * 4)
        f.seek(offset + committed_rows * dim * 4)
        f.write(block.tobytes())
        f.flush()
        os.fsync(f.fileno())
    vectors_set_rows(path, committed_rows + block.shape[0])


def vectors_open(path: Path, rows: int) -> np.ndarray:
    """Memory-maps the first ``rows`` committed rows read-only; raises :class:`BankError` if they are missing."""
    if not path.is_file():
        raise BankError(f"vectors file {path} is missing")
    (n, dim), offset = vectors_shape(path)
    size = path.stat().st_size
    if n < rows or size < offset + rows * dim * 4:
        raise BankError(
            f"{path} holds {min(n, (size - offset) // (4 * dim))} rows but the manifest commits {rows}; "
            f"the vectors file is truncated or corrupt"
        )
    if rows == 0:
        return np.zeros((0, dim), np.float32)
    return np.memmap(path, dtype="<f4", mode="r", offset=offset, shape=(rows, dim))
