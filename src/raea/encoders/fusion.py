"""Mixed-modal fusion of the retriever's encoders E_Q and E_M (paper §3.2, "multi-modal encoders").

The paper: each modality's representation is "projected onto a feature plane ... through projection
layers", the modality vectors are averaged and the average is L2-normalised. Our encoders are frozen
and come from different models, so the projection is a fixed matrix drawn from a seeded RNG, never
trained: a random semi-orthogonal matrix per *embedding space*. When the encoder's size is at most
``dim`` the matrix has orthonormal rows, an exact isometry, so inner products inside one space are kept;
when it is larger (1280-d images into 512) it is an orthogonal projection onto a random subspace
(Johnson-Lindenstrauss: inner products kept up to a small error). Modalities that share a space share
a matrix: ``audio`` is transcribed to text, so it uses the ``text`` projection; ``video`` is pooled image
features, so it uses the ``image`` projection; an encoder may name its own space through a ``space``
attribute (the CLIP adapter does, so CLIP text and image stay aligned). Each projected modality vector
is L2-normalised before averaging so every present modality weighs the same. Different spaces land in
nearly orthogonal random directions, which is why a text-only query still ranks text+image memories
by their text part (tested in tests/encoders/test_fusion.py).
"""

from __future__ import annotations

import hashlib
import json
import zlib
from collections.abc import Mapping, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from raea.encoders.base import Encoder, EncoderError, check_modality, l2_normalize
from raea.errors import suggest

FUSION_VERSION = "mean-of-l2-projections/v1"
DEFAULT_SPACE: dict[str, str] = {
    "text": "text",
    "audio": "text",
    "image": "image",
    "video": "image",
    "pointcloud": "pointcloud",
    "state": "state",
}
"""Which projection each modality uses unless its encoder names a ``space``."""
CHECKSUM_DECIMALS = 5
"""The projection checksum is taken over the matrices rounded to this many decimals, so last-bit
differences between LAPACK builds do not change a bank's identity."""


@lru_cache(maxsize=32)
def projection_matrix(key: str, d_in: int, dim: int, seed: int) -> np.ndarray:
    """The fixed ``(d_in, dim)`` float32 semi-orthogonal projection for space ``key`` (read-only).

    Rows are orthonormal when ``d_in <= dim`` (an isometry), columns otherwise. Deterministic in
    ``(key, d_in, dim, seed)``. The QR runs on one BLAS thread: on a busy 2-core machine a
    multi-threaded OpenBLAS QR of this size took 5-8 s instead of 0.05 s.
    """
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng([int(seed), zlib.crc32(f"{key}:{d_in}".encode())])
    g = rng.standard_normal((max(d_in, dim), min(d_in, dim)))
    with threadpool_limits(limits=1, user_api="blas"):
        q, r = np.linalg.qr(g)
    q *= np.sign(np.diag(r))[None, :]  # make the factorisation unique
    w = q.T if d_in <= dim else q
    assert w.shape == (d_in, dim)
    out = np.ascontiguousarray(w, dtype=np.float32)
    out.setflags(write=False)
    return out


def present_rows(x: np.ndarray) -> np.ndarray:
    """``(B,)`` bool: rows that hold a value (not all-zero and free of NaN)."""
    return ~np.isnan(x).any(axis=1) & (np.abs(np.nan_to_num(x)).sum(axis=1) > 0)


class MultiModalEncoder:
    """Frozen per-modality encoders + fixed seeded projections + mean fusion -> ``(B, dim)`` unit vectors.

    Args:
        encoders: modality name -> encoder (its ``modality`` must equal the key).
        dim: the common size every modality is projected to.
        seed: seeds the projection matrices.
    """

    def __init__(self, encoders: Mapping[str, Encoder], dim: int = 512, seed: int = 0) -> None:
        if not encoders:
            raise EncoderError("MultiModalEncoder needs at least one encoder")
        if int(dim) < 1:
            raise EncoderError(f"dim must be >= 1, got {dim!r}")
        for name, enc in encoders.items():
            check_modality(name)
            if enc.modality != name:
                raise EncoderError(f"encoder under key {name!r} says its modality is {enc.modality!r}")
        self.encoders = dict(encoders)
        self.dim = int(dim)
        self.seed = int(seed)
        self.spaces = {m: str(getattr(e, "space", DEFAULT_SPACE[m])) for m, e in self.encoders.items()}
        self._matrices: dict[tuple[str, int], np.ndarray] = {}
        for m, e in self.encoders.items():
            key = (self.spaces[m], int(e.dim))
            if key not in self._matrices:
                self._matrices[key] = projection_matrix(key[0], key[1], self.dim, self.seed)

    @property
    def modalities(self) -> list[str]:
        """The modalities this encoder can embed."""
        return list(self.encoders)

    def _encoder(self, modality: str) -> Encoder:
        if modality not in self.encoders:
            raise EncoderError(
                f"modality {modality!r} has no encoder here.{suggest(modality, self.encoders)} "
                f"loaded: {self.modalities}"
            )
        return self.encoders[modality]

    def project(self, modality: str, vectors: np.ndarray) -> np.ndarray:
        """``(B, d_mod)`` encoder vectors -> ``(B, dim)`` L2-normalised projections.

        Rows that are all-zero or hold a NaN (a missing value) come back all-zero, so :meth:`fuse`
        skips them.
        """
        enc = self._encoder(modality)
        x = np.asarray(vectors, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != enc.dim:
            raise EncoderError(f"{modality} vectors must be (B, {enc.dim}), got shape {x.shape}")
        ok = present_rows(x)
        w = self._matrices[(self.spaces[modality], int(enc.dim))]
        out = np.zeros((len(x), self.dim), np.float32)
        if ok.any():
            out[ok] = x[ok] @ w
        return l2_normalize(out)

    def fuse(self, projected: Mapping[str, np.ndarray]) -> np.ndarray:
        """Averages the present modalities row by row and L2-normalises: ``(B, dim)``.

        A row's modality counts as present unless it is all-zero or holds a NaN. A row with no present
        modality comes back all-zero.
        """
        if not projected:
            raise EncoderError("fuse needs at least one modality, got none")
        shapes = {m: np.shape(v) for m, v in projected.items()}
        rows = {s[0] if len(s) == 2 else -1 for s in shapes.values()}
        if len(rows) != 1 or any(len(s) != 2 or s[1] != self.dim for s in shapes.values()):
            raise EncoderError(
                f"fuse wants (B, {self.dim}) arrays with one B for all modalities, got {shapes}"
            )
        total = np.zeros((rows.pop(), self.dim), np.float64)
        count = np.zeros(len(total), np.int64)
        for v in projected.values():
            x = np.asarray(v, dtype=np.float64)
            ok = present_rows(x)
            total[ok] += x[ok]
            count += ok
        return l2_normalize(total / np.maximum(count, 1)[:, None])

    def encode(self, modality: str, inputs: Any) -> np.ndarray:
        """Runs one modality's encoder: ``(B, d_mod)`` unit rows (cache these; project later)."""
        return self._encoder(modality).encode(inputs)

    def embed(self, inputs: Mapping[str, Any]) -> np.ndarray:
        """Encodes, projects and fuses a batch given as modality -> raw inputs: ``(B, dim)`` unit rows."""
        if not inputs:
            raise EncoderError(f"embed needs at least one modality among {self.modalities}, got none")
        projected = {m: self.project(m, self.encode(m, x)) for m, x in inputs.items()}
        return self.fuse(projected)

    def identity(self) -> dict:
        """What a bank manifest or checkpoint stores: encoder identities and dims, spaces, dim, seed,
        and a checksum of the projection matrices. Equal dicts mean equal embeddings."""
        h = hashlib.sha256()
        for (space, d_in), w in sorted(self._matrices.items()):
            h.update(f"{space}:{d_in}:{self.dim}".encode())
            h.update(np.round(w.astype(np.float64), CHECKSUM_DECIMALS).tobytes())
        return {
            "fusion": FUSION_VERSION,
            "dim": self.dim,
            "seed": self.seed,
            "encoders": {
                m: {"identity": e.identity, "dim": int(e.dim), "space": self.spaces[m]}
                for m, e in sorted(self.encoders.items())
            },
            "projection_checksum": h.hexdigest(),
        }


def identity_digest(identity: Mapping[str, Any]) -> str:
    """A short stable hash of an :meth:`MultiModalEncoder.identity` dict (for cache keys and file names)."""
    blob = json.dumps(identity, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def load_encoders(
    modalities: Sequence[str] = ("text", "image"),
    *,
    dim: int = 512,
    seed: int = 0,
    cache_dir: Path | None = None,
    pointcloud_bounds: Any = None,
    state_dim: int | None = None,
) -> MultiModalEncoder:
    """Builds the default frozen encoders for ``modalities`` and their fusion.

    Text is all-MiniLM-L6-v2 (int8 ONNX), image EfficientNet-Lite0 (ONNX); audio reuses the text
    encoder, video and point clouds reuse the image encoder. Models load lazily on first use.

    Args:
        modalities: any of ``"text"``, ``"audio"``, ``"image"``, ``"video"``, ``"pointcloud"``,
            ``"state"``.
        dim: the fused vector size.
        seed: seeds the projections.
        cache_dir: where the ONNX exports are cached (default ``$RAEA_CACHE`` or ``~/.cache/raea``).
        pointcloud_bounds: the workspace box of the ``"pointcloud"`` encoder (a suite's
            ``pointcloud_bounds``); required with that modality.
        state_dim: the state vector's size for the ``"state"`` encoder
            (:class:`raea.encoders.state.StateEncoder`); required with that modality.
    """
    from raea.encoders.audio import AudioEncoder
    from raea.encoders.image import ImageConfig, ImageEncoder
    from raea.encoders.pointcloud import PointCloudConfig, PointCloudEncoder
    from raea.encoders.state import StateEncoder
    from raea.encoders.text import TextEncoder
    from raea.encoders.video import VideoEncoder

    wanted = [check_modality(m) for m in modalities]
    if not wanted:
        raise EncoderError("load_encoders needs at least one modality")
    if "pointcloud" in wanted and pointcloud_bounds is None:
        raise EncoderError("the pointcloud encoder needs pointcloud_bounds (the suite's workspace box)")
    if "state" in wanted and state_dim is None:
        raise EncoderError("the state encoder needs state_dim (the size of the environment state vector)")
    needs_text = {"text", "audio"} & set(wanted)
    needs_image = {"image", "video", "pointcloud"} & set(wanted)
    text = TextEncoder() if needs_text else None
    image = ImageEncoder(ImageConfig(cache_dir=cache_dir)) if needs_image else None
    makers: dict[str, Any] = {
        "text": lambda: text,
        "audio": lambda: AudioEncoder(text),  # type: ignore[arg-type]
        "image": lambda: image,
        "video": lambda: VideoEncoder(image),  # type: ignore[arg-type]
        "pointcloud": lambda: PointCloudEncoder(image, PointCloudConfig(pointcloud_bounds)),  # type: ignore[arg-type]
        "state": lambda: StateEncoder(int(state_dim)),  # type: ignore[arg-type]
    }
    return MultiModalEncoder({m: makers[m]() for m in dict.fromkeys(wanted)}, dim=dim, seed=seed)


def observation_modality(encoder: Any) -> str:
    """The modality that encodes an observation for ``encoder``: ``"state"`` when it holds a state encoder
    (a run or bank of the ``"state"`` view, :data:`raea.schema.STATE_VIEW`), else ``"image"``."""
    return "state" if "state" in (getattr(encoder, "encoders", None) or {}) else "image"


def encoders_for(identity: Mapping[str, Any] | None, state_dim: int | None = None) -> MultiModalEncoder:
    """The default text and observation encoders with the fusion of ``identity`` (a bank's or a run's
    encoder identity: its ``dim``, projection ``seed`` and, for the ``"state"`` view, its state encoder);
    the defaults (512, 0) for ``None``, with a state encoder of ``state_dim`` if it is given.

    Raises:
        EncoderError: the encoders on this machine do not give that identity (other weights or versions).
    """
    if not identity:
        if state_dim is not None:
            return load_encoders(("text", "state"), state_dim=state_dim)
        return load_encoders(("text", "image"))
    try:
        dim, seed = int(identity["dim"]), int(identity["seed"])
        state = (identity.get("encoders") or {}).get("state")
        if state is not None:
            from raea.encoders.state import StateEncoder
            from raea.encoders.text import TextEncoder

            encoder = MultiModalEncoder(
                {"text": TextEncoder(), "state": StateEncoder.from_identity(state["identity"])},
                dim=dim,
                seed=seed,
            )
        else:
            encoder = load_encoders(("text", "image"), dim=dim, seed=seed)
    except (KeyError, TypeError, ValueError) as e:
        raise EncoderError(f"malformed encoder identity {dict(identity)!r}: {e}") from e
    mine = json.loads(json.dumps(encoder.identity(), sort_keys=True))
    if mine != json.loads(json.dumps(dict(identity), sort_keys=True)):
        raise EncoderError(
            f"this machine's encoders give identity {mine}, not the recorded {dict(identity)}; the bank or run "
            "was built with other encoder weights or versions"
        )
    return encoder
