"""The frozen-encoder interface and the helpers every encoder shares (paper §3.2, "multi-modal encoders").

Each modality has one pretrained, frozen encoder ``P(.)`` that turns a batch of raw inputs into pooled,
L2-normalised vectors. An encoder's ``identity`` string names the model, the backend and a hash of the
weights, so cached features and memory banks can refuse vectors made by another encoder.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from functools import lru_cache
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from raea.errors import UserError, suggest

MODALITIES: tuple[str, ...] = ("text", "audio", "image", "video", "pointcloud", "state")
"""Every modality an encoder can serve."""

TORCH_THREADS = 2
"""Threads for torch and onnxruntime (the project's machines have two cores)."""


class EncoderError(UserError):
    """A user-facing encoder problem (bad input, unknown name, missing model); the message names the value."""


@runtime_checkable
class Encoder(Protocol):
    """A frozen, pretrained CPU encoder for one modality.

    Attributes:
        modality: one of :data:`MODALITIES`.
        dim: size of the pooled output vectors.
        identity: names model, backend and weights hash; changes if and only if the outputs change.
    """

    modality: str
    dim: int
    identity: str

    def encode(self, inputs: Any) -> np.ndarray:
        """Encodes a batch; returns ``(B, dim)`` float32 with L2-normalised rows."""
        ...


def l2_normalize(x: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Returns float32 rows scaled to unit L2 norm; all-zero rows stay zero.

    Args:
        x: ``(B, d)`` array.
        eps: norms below this are treated as zero.
    """
    x = np.asarray(x, dtype=np.float32)
    norms = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.where(norms > eps, x / np.maximum(norms, eps), 0.0).astype(np.float32)


def check_modality(name: str, allowed: Iterable[str] = MODALITIES) -> str:
    """Returns ``name`` if it is an allowed modality, else raises with a close-match suggestion."""
    allowed = list(allowed)
    if name not in allowed:
        raise EncoderError(f"unknown modality {name!r}.{suggest(name, allowed)} Known: {allowed}")
    return name


@lru_cache(maxsize=64)
def _sha256_cached(path: str, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_sha256(path: Path | str) -> str:
    """Hex sha256 of a file's bytes (memoised on path, size and mtime)."""
    p = Path(path)
    if not p.is_file():
        raise EncoderError(f"weights file {str(p)!r} does not exist")
    st = p.stat()
    return _sha256_cached(str(p.resolve()), st.st_size, st.st_mtime_ns)


def array_sha256(*arrays: np.ndarray) -> str:
    """Hex sha256 over the bytes, dtypes and shapes of ``arrays`` (a checksum for projections)."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def set_torch_threads(n: int = TORCH_THREADS) -> None:
    """Pins torch to ``n`` intra-op threads (a no-op if torch is not installed)."""
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency
        return
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


def batches(n: int, size: int) -> Iterable[slice]:
    """Slices ``[0, n)`` into consecutive chunks of at most ``size``."""
    for start in range(0, n, size):
        yield slice(start, min(start + size, n))
