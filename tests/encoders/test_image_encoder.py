"""EfficientNet-Lite0 through onnxruntime: shapes, ONNX == torch, similarity, caching, identity."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from enc_synth import make_scene, stripes

from raea.encoders import EncoderError, ImageConfig, ImageEncoder
from raea.encoders.image import resize_images


def test_shapes_norms_and_tokens_at_128_and_non_square(image_encoder: ImageEncoder) -> None:
    imgs = np.stack([make_scene(seed=s) for s in range(3)])
    v = image_encoder.encode(imgs)
    assert v.shape == (3, 1280) and v.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-5)
    pooled, tokens = image_encoder.encode_tokens(imgs)
    assert tokens.shape == (3, 16, 1280) and tokens.dtype == np.float32  # 128 / 32 = 4 -> 4x4
    np.testing.assert_allclose(pooled, v, atol=1e-6)
    mean = tokens.mean(axis=1)
    np.testing.assert_allclose(mean / np.linalg.norm(mean, axis=1, keepdims=True), v, atol=1e-5)
    rect = np.zeros((2, 64, 96, 3), np.uint8)
    _, t2 = image_encoder.encode_tokens(rect)
    assert t2.shape == (2, 2 * 3, 1280)


def test_onnx_matches_torch_eager(image_encoder: ImageEncoder, enc_cache: Path) -> None:
    imgs = np.stack([make_scene(seed=1), stripes()])
    eager = ImageEncoder(ImageConfig(backend="torch", cache_dir=enc_cache))
    diff = np.abs(image_encoder.feature_maps(imgs) - eager.feature_maps(imgs)).max()
    assert diff < 1e-3, f"ONNX vs torch max abs diff {diff}"
    assert eager.identity != image_encoder.identity


def test_similar_images_score_higher_than_different_ones(image_encoder: ImageEncoder) -> None:
    base = make_scene(square=(40, 40), seed=0)
    shifted = make_scene(square=(43, 42), seed=1)  # same scene, moved 3 px, other noise
    other = stripes()
    v = image_encoder.encode(np.stack([base, shifted, other]))
    assert v[0] @ v[1] > v[0] @ v[2] + 0.1


def test_deterministic_and_batch_independent(image_encoder: ImageEncoder) -> None:
    imgs = np.stack([make_scene(seed=s) for s in range(4)])
    a = image_encoder.encode(imgs)
    b = image_encoder.encode(imgs[:2])
    np.testing.assert_allclose(a[:2], b, atol=1e-5)
    np.testing.assert_array_equal(a, image_encoder.encode(imgs))


def test_onnx_export_is_cached_and_reused(enc_cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    first = ImageEncoder(ImageConfig(cache_dir=enc_cache))
    first.encode(np.zeros((1, 128, 128, 3), np.uint8))
    files = sorted((enc_cache / "onnx").glob("*.onnx"))
    sha = first.identity.split(":")[3]
    assert any("128x128" in f.name and sha in f.name for f in files)
    assert not list((enc_cache / "onnx").glob("*.tmp")), "temporary export files left behind"

    import torch

    def no_export(*a: object, **k: object) -> None:
        raise AssertionError("exported again although the cache holds the file")

    monkeypatch.setattr(torch.onnx, "export", no_export)
    again = ImageEncoder(ImageConfig(cache_dir=enc_cache))
    np.testing.assert_array_equal(
        again.encode(np.zeros((1, 128, 128, 3), np.uint8)), first.encode(np.zeros((1, 128, 128, 3), np.uint8))
    )


def test_a_damaged_cache_file_is_exported_again(tmp_path: Path) -> None:
    x = np.stack([make_scene(size=64)])
    good = ImageEncoder(ImageConfig(cache_dir=tmp_path)).encode(x)
    (cached,) = (tmp_path / "onnx").glob("*64x64.onnx")
    cached.write_bytes(b"truncated")
    np.testing.assert_array_equal(ImageEncoder(ImageConfig(cache_dir=tmp_path)).encode(x), good)
    assert cached.stat().st_size > 1_000_000


def test_resize_option_equals_resizing_first(image_encoder: ImageEncoder, enc_cache: Path) -> None:
    big = np.stack([make_scene(size=200, square=(60, 60), side=60)])
    resized = ImageEncoder(ImageConfig(resize=(128, 128), cache_dir=enc_cache))
    np.testing.assert_allclose(
        resized.encode(big), image_encoder.encode(resize_images(big, (128, 128))), atol=1e-6
    )
    assert resized.identity.endswith(":128x128") and image_encoder.identity.endswith(":native")


def test_bad_inputs_and_configs_are_refused(image_encoder: ImageEncoder) -> None:
    with pytest.raises(EncoderError, match="float32"):
        image_encoder.encode(np.zeros((1, 64, 64, 3), np.float32))
    with pytest.raises(EncoderError, match=r"\(1, 64, 64, 2\)"):
        image_encoder.encode(np.zeros((1, 64, 64, 2), np.uint8))
    with pytest.raises(EncoderError, match="at least 32"):
        image_encoder.encode(np.zeros((1, 16, 16, 3), np.uint8))
    with pytest.raises(EncoderError, match="Did you mean 'onnx'"):
        ImageConfig(backend="onx")
    with pytest.raises(EncoderError, match="resize"):
        ImageConfig(resize=(8, 8))
