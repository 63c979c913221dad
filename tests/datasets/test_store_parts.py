"""The store's parts on known answers: lossless video with seeking, stats aggregation, WAV files."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from store_synth import color_frames, frame_ids, write_mp4

from raea.datasets import DatasetError
from raea.datasets.audio import read_wav, write_wav
from raea.datasets.stats import aggregate, image_stats, vector_stats
from raea.datasets.video import decode_video, encode_video, probe_video


def test_video_is_lossless_and_frame_accurate(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (30, 16, 24, 3), dtype=np.uint8)
    path = tmp_path / "v.mp4"
    encode_video(path, frames, fps=30.0)
    assert np.array_equal(decode_video(path, np.arange(30) / 30, 30.0), frames)
    assert np.array_equal(decode_video(path, [17 / 30, 3 / 30], 30.0), frames[[17, 3]])
    info = probe_video(path)
    assert (info["codec"], info["pix_fmt"], info["frames"], info["height"], info["width"]) == (
        "h264",
        "gbrp",
        30,
        16,
        24,
    )
    assert not list(tmp_path.glob(".*.tmp"))


def test_seeking_in_a_file_with_many_keyframes(tmp_path: Path) -> None:
    path = tmp_path / "gop.mp4"
    write_mp4(path, color_frames(25, 32, 32, 0), fps=25, gop=3)
    got = decode_video(path, np.arange(11, 20) / 25, 25.0)  # starts between keyframes
    assert frame_ids(got, 0) == list(range(11, 20))


def test_missing_frame_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "short.mp4"
    encode_video(path, np.zeros((5, 8, 8, 3), np.uint8), fps=10.0)
    with pytest.raises(
        DatasetError,
        match=r"short.mp4: no frame at 0.5000s \(nearest 0.4000s\); 5 of 10 wanted frames missing",
    ):
        decode_video(path, np.arange(10) / 10, 10.0)


def test_aggregated_stats_equal_stats_of_all_frames() -> None:
    rng = np.random.default_rng(3)
    parts = [rng.normal(k, 1 + k, (n, 3)) for k, n in enumerate([5, 40, 17])]
    agg = aggregate([{"x": vector_stats(p)} for p in parts])["x"]
    ref = vector_stats(np.concatenate(parts))
    for k in ("min", "max", "mean", "std"):
        np.testing.assert_allclose(agg[k], ref[k], rtol=1e-12)
    assert agg["count"].tolist() == [62]
    assert np.all(agg["q01"] <= agg["q50"]) and np.all(agg["q50"] <= agg["q99"])


def test_image_stats_are_per_channel_in_unit_range() -> None:
    frames = np.zeros((4, 5, 6, 3), np.uint8)
    frames[..., 1] = 255
    s = image_stats(frames)
    assert s["mean"].shape == (3, 1, 1)
    assert s["mean"].ravel().tolist() == [0.0, 1.0, 0.0] and s["count"].tolist() == [4]


def test_wav_round_trip_and_pcm16(tmp_path: Path) -> None:
    wave = np.random.default_rng(0).uniform(-1, 1, 999).astype(np.float32)
    write_wav(tmp_path / "a.wav", 22050, wave)
    rate, back = read_wav(tmp_path / "a.wav")
    assert rate == 22050 and back.dtype == np.float32 and np.array_equal(back, wave)
    pcm = np.array([0, 16384, -32768], "<i2").tobytes()
    fmt = struct.pack("<HHIIHH", 1, 1, 8000, 16000, 2, 16)
    body = b"WAVEfmt " + struct.pack("<I", 16) + fmt + b"data" + struct.pack("<I", len(pcm)) + pcm
    (tmp_path / "p.wav").write_bytes(b"RIFF" + struct.pack("<I", len(body)) + body)
    assert read_wav(tmp_path / "p.wav")[1].tolist() == [0.0, 0.5, -1.0]
    (tmp_path / "bad.wav").write_bytes(b"OggS....")
    with pytest.raises(DatasetError, match=r"bad.wav: not a RIFF/WAVE file"):
        read_wav(tmp_path / "bad.wav")


def test_image_stats_match_numpy_on_all_pixels() -> None:
    frames = np.random.default_rng(5).integers(0, 200, (7, 6, 5, 3), dtype=np.uint8)
    s = image_stats(frames)
    x = frames[:, ::2, ::2].reshape(-1, 3).astype(np.float64) / 255
    np.testing.assert_allclose(s["mean"].ravel(), x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(s["std"].ravel(), x.std(0), rtol=1e-9)
    np.testing.assert_array_equal(s["min"].ravel(), x.min(0))
    np.testing.assert_array_equal(s["max"].ravel(), x.max(0))
    np.testing.assert_array_equal(s["q50"].ravel(), np.quantile(x, 0.5, axis=0, method="inverted_cdf"))
