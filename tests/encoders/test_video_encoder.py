"""Video: evenly sampled frames through the image encoder, mean-pooled over time."""

from __future__ import annotations

import numpy as np
import pytest
from enc_synth import make_scene, stripes

from raea.encoders import EncoderError, ImageEncoder, VideoConfig, VideoEncoder
from raea.encoders.base import l2_normalize
from raea.encoders.video import sample_indices


def test_sample_indices_known_answers() -> None:
    assert sample_indices(5, 8).tolist() == [0, 1, 2, 3, 4]
    assert sample_indices(9, 3).tolist() == [0, 4, 8]
    assert sample_indices(100, 2).tolist() == [0, 99]
    assert sample_indices(1, 4).tolist() == [0]
    with pytest.raises(EncoderError, match="length 0"):
        sample_indices(0, 4)


def test_video_is_the_pooled_mean_of_its_sampled_frames(image_encoder: ImageEncoder) -> None:
    enc = VideoEncoder(image_encoder, VideoConfig(n_frames=3))
    frames = np.stack([make_scene(square=(10 + 4 * t, 20), seed=t) for t in range(9)])
    v = enc.encode([frames])
    expect = l2_normalize(image_encoder.encode(frames[[0, 4, 8]]).mean(axis=0, keepdims=True))
    np.testing.assert_allclose(v, expect, atol=1e-5)
    assert v.shape == (1, 1280) and enc.identity == f"video:mean-n3+{image_encoder.identity}"


def test_a_still_clip_equals_its_frame_and_different_clips_differ(image_encoder: ImageEncoder) -> None:
    enc = VideoEncoder(image_encoder)
    still = np.repeat(make_scene()[None], 5, axis=0)
    moving = np.stack([make_scene(square=(40 + t, 40), seed=t) for t in range(6)])
    other = np.repeat(stripes()[None], 4, axis=0)
    v = enc.encode([still, moving, other])
    np.testing.assert_allclose(v[0], image_encoder.encode(still[:1])[0], atol=1e-5)
    assert v[0] @ v[1] > v[0] @ v[2] + 0.1
    with pytest.raises(EncoderError, match="video 0"):
        enc.encode([np.zeros((3, 64, 64), np.uint8)])


def test_clips_of_mixed_sizes_and_lengths_match_one_by_one(image_encoder: ImageEncoder) -> None:
    enc = VideoEncoder(image_encoder, VideoConfig(n_frames=4))
    clips = [
        np.stack([make_scene(size=64, square=(5 + t, 5), seed=t) for t in range(7)]),
        np.stack([make_scene(size=128, seed=t) for t in range(3)]),
        np.stack([make_scene(size=64, square=(20, 20 + t), seed=t) for t in range(2)]),
    ]
    together = enc.encode(clips)
    alone = np.concatenate([enc.encode([c]) for c in clips])
    np.testing.assert_allclose(together, alone, atol=1e-5)
