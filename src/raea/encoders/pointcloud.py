"""The frozen point-cloud encoder: orthographic depth views through the image encoder (paper §3.2).

No pretrained point-cloud network ships offline, and ImageBind (the paper's encoder) has no point-cloud
branch either. We use multi-view projection (as SimpleView and PointCLIP do): the cloud is cropped to
fixed workspace bounds and rendered into three orthographic depth images (top: seen from +z; front:
seen from +y; side: seen from +x), nearer points brighter, each point splatted to a small
square so sparse clouds still give solid shapes. The views (grey, replicated to RGB) go through the
frozen :class:`ImageEncoder`; the three pooled vectors are L2-normalised, averaged and L2-normalised.
Fixed bounds (not per-cloud normalisation) keep *where* things are, which matters for manipulation;
clouds with no point inside the bounds are refused. Similar clouds (the same scene jittered or
subsampled) get similar vectors: tests/encoders/test_pointcloud.py checks this against other shapes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from raea.encoders.base import Encoder, EncoderError, l2_normalize
from raea.encoders.image import MIN_SIDE

Bounds = tuple[tuple[float, float, float], tuple[float, float, float]]
"""``((xmin, ymin, zmin), (xmax, ymax, zmax))`` in metres, world frame."""

VIEWS: dict[str, tuple[int, int, int]] = {
    # view -> (image row axis, image column axis, depth axis); depth axis points towards the camera.
    "top": (1, 0, 2),
    "front": (2, 0, 1),
    "side": (2, 1, 0),
}


@dataclass(frozen=True)
class PointCloudConfig:
    """How clouds are rendered.

    Attributes:
        bounds: ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` workspace box; points outside are dropped (a
            suite's ``SuiteSpec.pointcloud_bounds``).
        resolution: side of each square depth image (128 gives a 4x4 feature map).
        splat: each point paints a ``(2 * splat + 1)`` pixel square.
        views: which of ``"top"``, ``"front"``, ``"side"`` to render.
    """

    bounds: Bounds
    resolution: int = 128
    splat: int = 1
    views: tuple[str, ...] = ("top", "front", "side")

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.bounds[0], float), np.asarray(self.bounds[1], float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
            raise EncoderError(
                f"bounds must be ((xmin, ymin, zmin), (xmax, ymax, zmax)) with max > min, got {self.bounds!r}"
            )
        if self.resolution < MIN_SIDE:
            raise EncoderError(f"resolution must be >= {MIN_SIDE}, got {self.resolution}")
        if not 0 <= self.splat <= 8:
            raise EncoderError(f"splat must be in 0..8, got {self.splat}")
        unknown = [v for v in self.views if v not in VIEWS]
        if unknown or not self.views:
            raise EncoderError(f"views must be a non-empty subset of {list(VIEWS)}, got {list(self.views)}")


def render_views(points: np.ndarray, config: PointCloudConfig) -> np.ndarray:
    """Renders one cloud ``(N, 3)`` into uint8 depth images ``(V, R, R, 3)``, nearer = brighter, 0 = empty."""
    lo, hi = np.asarray(config.bounds[0], np.float32), np.asarray(config.bounds[1], np.float32)
    inside = np.all((points >= lo) & (points <= hi), axis=1)
    if not inside.any():
        ext = (
            (points.min(axis=0).round(3).tolist(), points.max(axis=0).round(3).tolist())
            if len(points)
            else "empty"
        )
        raise EncoderError(
            f"point cloud has no point inside bounds {config.bounds}; its extent is {ext}. "
            "Pass PointCloudConfig(bounds=...) matching your world frame"
        )
    unit = (points[inside] - lo) / (hi - lo)  # (n, 3) in [0, 1]
    r = config.resolution
    pix = np.minimum((unit * r).astype(np.int64), r - 1)
    out = np.zeros((len(config.views), r, r), np.float32)
    for v, name in enumerate(config.views):
        row_ax, col_ax, depth_ax = VIEWS[name]
        rows = r - 1 - pix[:, row_ax]  # image rows grow downwards
        near = 0.2 + 0.8 * unit[:, depth_ax]  # occupied pixels are never black
        img = np.zeros(r * r, np.float32)
        np.maximum.at(img, rows * r + pix[:, col_ax], near)
        out[v] = _dilate(img.reshape(r, r), config.splat)
    grey = np.round(out * 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=-1)


def _dilate(img: np.ndarray, k: int) -> np.ndarray:
    """Max filter with a ``(2k + 1)`` square window (zero padding)."""
    if k == 0:
        return img
    padded = np.pad(img, k)
    h, w = img.shape
    out = img.copy()
    for dy in range(2 * k + 1):
        for dx in range(2 * k + 1):
            np.maximum(out, padded[dy : dy + h, dx : dx + w], out=out)
    return out


def check_cloud(cloud: np.ndarray, i: int) -> np.ndarray:
    """Returns cloud ``i`` as float32 ``(N, 3)`` with finite values, or raises naming it."""
    pts = np.asarray(cloud, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise EncoderError(f"point cloud {i} must be (N, 3) float32, got shape {pts.shape}")
    finite = np.isfinite(pts).all(axis=1)
    return pts[finite]


class PointCloudEncoder:
    """Point clouds ``(N, 3)`` -> mean of multi-view depth-image vectors, ``(B, 1280)`` unit rows.

    Attributes:
        modality: ``"pointcloud"``.
        dim: the image encoder's dim (1280).
        identity: names the renderer's settings and the image encoder.
    """

    modality = "pointcloud"

    def __init__(self, image: Encoder, config: PointCloudConfig) -> None:
        self.config = config
        self.image = image
        self.dim = image.dim
        c = self.config
        b = ",".join(f"{v:g}" for v in (*c.bounds[0], *c.bounds[1]))
        self.identity = (
            f"pointcloud:depthviews:{'-'.join(c.views)}:r{c.resolution}:s{c.splat}:b[{b}]+{image.identity}"
        )

    def render(self, clouds: Sequence[np.ndarray]) -> np.ndarray:
        """The depth views of each cloud, ``(B, V, R, R, 3)`` uint8 (for inspection and tests)."""
        return np.stack([render_views(check_cloud(c, i), self.config) for i, c in enumerate(clouds)])

    def encode_views(self, clouds: Sequence[np.ndarray]) -> np.ndarray:
        """One unit vector per depth view: ``(B, V, 1280)`` (the generator's point-cloud tokens)."""
        items = list(clouds)
        if not items:
            raise EncoderError("point-cloud encoder got an empty list of clouds")
        views = self.render(items)  # (B, V, R, R, 3)
        b, v = views.shape[:2]
        flat = self.image.encode(views.reshape(b * v, *views.shape[2:]))  # (B*V, 1280), unit rows
        return flat.reshape(b, v, -1)

    def encode_episode(self, clouds: Sequence[np.ndarray], chunk: int = 32) -> np.ndarray:
        """:meth:`encode_views` of an episode's clouds, ``chunk`` at a time (bounded memory): ``(T, V, 1280)``
        float32."""
        items = list(clouds)
        parts = [self.encode_views(items[lo : lo + chunk]) for lo in range(0, len(items), chunk)]
        if not parts:
            raise EncoderError("point-cloud encoder got an empty episode")
        return np.concatenate(parts).astype(np.float32)

    def encode(self, clouds: Sequence[np.ndarray]) -> np.ndarray:
        """Encodes a list of ``(N, 3)`` clouds (N may differ) into ``(B, 1280)`` unit rows."""
        return l2_normalize(self.encode_views(clouds).mean(axis=1))
