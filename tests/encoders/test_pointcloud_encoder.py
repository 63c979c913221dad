"""Point clouds: multi-view depth images through the image encoder; similar clouds, similar vectors."""

from __future__ import annotations

import numpy as np
import pytest

from raea.encoders import EncoderError, ImageEncoder, PointCloudConfig, PointCloudEncoder
from raea.encoders.pointcloud import render_views

UNIT = PointCloudConfig(bounds=((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)))


def sphere(n: int, rng: np.random.Generator, radius: float = 0.5) -> np.ndarray:
    p = rng.standard_normal((n, 3))
    return (radius * p / np.linalg.norm(p, axis=1, keepdims=True)).astype(np.float32)


def box(n: int, rng: np.random.Generator, half: tuple[float, float, float] = (0.6, 0.2, 0.4)) -> np.ndarray:
    p = rng.uniform(-1, 1, (n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.sign(p[np.arange(n), axis])  # push each point onto a face
    return (p * np.asarray(half)).astype(np.float32)


def torus(n: int, rng: np.random.Generator) -> np.ndarray:
    u, v = rng.uniform(0, 2 * np.pi, (2, n))
    r = 0.55 + 0.15 * np.cos(v)
    return np.stack([r * np.cos(u), r * np.sin(u), 0.15 * np.sin(v)], axis=1).astype(np.float32)


@pytest.fixture(scope="module")
def pc_encoder(image_encoder: ImageEncoder) -> PointCloudEncoder:
    return PointCloudEncoder(image_encoder, UNIT)


def test_render_places_a_point_where_expected() -> None:
    cfg = PointCloudConfig(bounds=UNIT.bounds, resolution=64, splat=0)
    views = render_views(np.array([[0.5, -0.5, 0.9]], np.float32), cfg)  # x=0.75, y=0.25, z=0.95 of the box
    assert views.shape == (3, 64, 64, 3) and views.dtype == np.uint8
    top, front, side = views[..., 0]
    assert np.argwhere(top).tolist() == [[64 - 1 - 16, 48]]  # row from y (up = +y), column from x
    assert np.argwhere(front).tolist() == [[64 - 1 - 60, 48]]  # row from z, column from x
    assert np.argwhere(side).tolist() == [[64 - 1 - 60, 16]]  # row from z, column from y
    assert top.max() > front.max()  # z is near the top camera, y far from the front one


def test_similar_clouds_score_higher_than_different_shapes(pc_encoder: PointCloudEncoder) -> None:
    rng = np.random.default_rng(0)
    base = sphere(3000, rng)
    jittered = base + rng.normal(0, 0.01, base.shape).astype(np.float32)
    subsampled = base[rng.choice(len(base), 1200, replace=False)]
    v = pc_encoder.encode([base, jittered, subsampled, box(3000, rng), torus(3000, rng)])
    assert v.shape == (5, 1280)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-5)
    sims = v @ v[0]
    assert min(sims[1], sims[2]) > max(sims[3], sims[4]), sims


def test_identity_names_renderer_and_image_encoder(
    pc_encoder: PointCloudEncoder, image_encoder: ImageEncoder
) -> None:
    other = PointCloudEncoder(image_encoder, PointCloudConfig(bounds=UNIT.bounds, resolution=64))
    assert pc_encoder.identity != other.identity
    assert pc_encoder.identity.endswith("+" + image_encoder.identity)


def test_bad_clouds_and_configs_are_refused(pc_encoder: PointCloudEncoder) -> None:
    with pytest.raises(EncoderError, match="no point inside bounds"):
        pc_encoder.encode([np.full((10, 3), 5.0, np.float32)])
    with pytest.raises(EncoderError, match=r"\(10, 2\)"):
        pc_encoder.encode([np.zeros((10, 2), np.float32)])
    with pytest.raises(EncoderError, match="views"):
        PointCloudConfig(bounds=UNIT.bounds, views=("top", "bottom"))
    with pytest.raises(EncoderError, match="max > min"):
        PointCloudConfig(bounds=((0, 0, 0), (1, -1, 1)))
