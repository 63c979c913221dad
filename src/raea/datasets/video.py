"""Camera streams as mp4: lossless encoding and frame-accurate decoding with PyAV (paper §3.2, observations o).

Frames are stored as **H.264 in its RGB form** (``libx264rgb``, qp 0, preset ultrafast): the only codec
measured whose round trip is bit-exact in RGB, and the cheapest to encode; it costs 7-15x the size of an
AV1 file (BENCHMARKS.md, "Episode store", has the codec table). It is a standard H.264 stream that
FFmpeg-based readers decode; only PyAV is tested here.

Decoding is frame accurate: a seek lands on the keyframe at or before the first wanted timestamp and
decoding runs forward, so several episodes may share one file (LeRobot v3.0 ``from_timestamp``).
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import AbstractContextManager, nullcontext
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np

from raea.atomic import atomic_path
from raea.datasets.format import DatasetError

CODEC = "libx264rgb"
"""The encoder; the stream it writes is ``h264``."""
STREAM_CODEC = "h264"
PIX_FMT = "gbrp"
"""What a decoder reports for the stream (planar RGB)."""
ENCODER_OPTIONS = {"qp": "0", "preset": "ultrafast"}


def fps_fraction(fps: float) -> Fraction:
    """``fps`` as an exact fraction (e.g. 29.97 -> 2997/100), for stream rates and time bases."""
    return Fraction(fps).limit_denominator(1001)


def encode_video(path: Path, frames: np.ndarray, fps: float, atomic: bool = True) -> None:
    """Writes ``frames`` ``(T, H, W, 3)`` uint8 RGB to ``path``, frame ``t`` at time ``t / fps``.

    With ``atomic`` the file appears complete or not at all (temp file, fsync, rename); without it
    the caller writes to a temp name of its own and publishes it (see :func:`raea.atomic.publish`).
    """
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[3] != 3:
        raise DatasetError(f"{path}: frames must be uint8 (T, H, W, 3), got {frames.dtype} {frames.shape}")
    rate = fps_fraction(fps)
    target: AbstractContextManager[Path] = (
        atomic_path(path, fsync_parent=True) if atomic else nullcontext(path)
    )
    with target as tmp, av.open(str(tmp), "w", format="mp4") as container:
        stream = container.add_stream(CODEC, rate=rate)
        assert isinstance(stream, av.VideoStream)
        stream.width, stream.height = int(frames.shape[2]), int(frames.shape[1])
        stream.pix_fmt = "rgb24"
        stream.options = dict(ENCODER_OPTIONS)
        for t, img in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = t
            frame.time_base = 1 / rate
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))


def _decode_window(path: Path, start: float, stop: float, tol: float) -> tuple[list[float], list[np.ndarray]]:
    """Decodes every frame whose time lies in ``[start - tol, stop + tol]``; returns (times, RGB arrays)."""
    times: list[float] = []
    images: list[np.ndarray] = []
    with av.open(str(path)) as container:
        if not container.streams.video:
            raise DatasetError(f"{path}: no video stream in the file")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        tb = stream.time_base
        assert tb is not None
        if start > tol:
            container.seek(int((start - tol) / tb), stream=stream, backward=True, any_frame=False)
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            t = float(frame.pts * tb)
            if t > stop + tol:
                break
            if t >= start - tol:
                times.append(t)
                images.append(frame.to_ndarray(format="rgb24"))
    return times, images


def decode_video(path: Path, timestamps: Sequence[float] | np.ndarray, fps: float) -> np.ndarray:
    """Returns the frames of ``path`` at ``timestamps`` (seconds) as ``(T, H, W, 3)`` uint8 RGB.

    Each timestamp takes the decoded frame nearest to it; a timestamp with no frame within 0.4 frame
    periods raises :class:`DatasetError` (a missing frame, not a rounding difference).

    Raises:
        DatasetError: the file is missing, corrupt, or lacks a wanted frame.
    """
    ts = np.asarray(timestamps, dtype=np.float64)
    if ts.size == 0:
        raise DatasetError(f"{path}: no timestamps requested")
    if not path.is_file():
        raise DatasetError(f"{path}: video file not found")
    tol = 0.4 / fps
    try:
        times, images = _decode_window(path, float(ts.min()), float(ts.max()), tol)
    except av.FFmpegError as e:
        raise DatasetError(f"{path}: cannot decode video ({type(e).__name__}: {e}); corrupt mp4?") from e
    if not times:
        raise DatasetError(
            f"{path}: no frames between {ts.min():.4f}s and {ts.max():.4f}s (corrupt or truncated mp4?)"
        )
    t_arr = np.asarray(times)
    nearest = np.abs(t_arr[None, :] - ts[:, None]).argmin(axis=1)
    err = np.abs(t_arr[nearest] - ts)
    bad = np.flatnonzero(err > tol)
    if bad.size:
        k = int(bad[0])
        raise DatasetError(
            f"{path}: no frame at {ts[k]:.4f}s (nearest {t_arr[nearest[k]]:.4f}s); {bad.size} of {ts.size} "
            f"wanted frames missing (truncated or corrupt mp4?)"
        )
    return np.stack([images[i] for i in nearest])


def probe_video(path: Path) -> dict[str, Any]:
    """Codec, pixel format, size, frame count and duration of ``path`` (decodes every frame).

    Raises:
        DatasetError: the file is missing or cannot be decoded.
    """
    if not path.is_file():
        raise DatasetError(f"{path}: video file not found")
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise DatasetError(f"{path}: no video stream in the file")
            stream = container.streams.video[0]
            tb = stream.time_base
            assert tb is not None
            pts = [f.pts for f in container.decode(stream) if f.pts is not None]
            cc = stream.codec_context
            info: dict[str, Any] = {
                "codec": cc.name,
                "pix_fmt": cc.pix_fmt,
                "height": cc.height,
                "width": cc.width,
            }
    except av.FFmpegError as e:
        raise DatasetError(f"{path}: cannot decode video ({type(e).__name__}: {e}); corrupt mp4?") from e
    if not pts:
        raise DatasetError(f"{path}: the video holds no decodable frame")
    info["frames"] = len(pts)
    info["first_time"] = float(min(pts) * tb)
    info["last_time"] = float(max(pts) * tb)
    return info
