"""Rollout videos: H.264 mp4 via PyAV, written atomically (paper §4, qualitative rollouts).

A few rollouts per evaluation cell are kept as videos so a reader can see what a success rate means.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from raea.atomic import atomic_path


def tile_cameras(images: Mapping[str, np.ndarray], cameras: Sequence[str]) -> np.ndarray:
    """Places the cameras' (H, W, 3) uint8 frames side by side, in ``cameras`` order."""
    missing = [c for c in cameras if c not in images]
    if missing:
        raise KeyError(f"observation has no image for camera(s) {missing}; it has {sorted(images)}")
    return np.concatenate([np.asarray(images[c], dtype=np.uint8) for c in cameras], axis=1)


def _even(frame: np.ndarray) -> np.ndarray:
    """H.264 with yuv420p needs even sides: pad one edge row/column if needed."""
    h, w = frame.shape[:2]
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")


def write_mp4(frames: Sequence[np.ndarray], path: str | Path, fps: float = 30.0) -> Path:
    """Encodes (H, W, 3) uint8 RGB frames as an H.264 mp4 at ``path`` (atomic: temp file + rename).

    Raises:
        ValueError: no frames, or frames of different shapes / not RGB.
    """
    if len(frames) == 0:
        raise ValueError(f"write_mp4({str(path)!r}): no frames to write")
    shape = np.asarray(frames[0]).shape
    if len(shape) != 3 or shape[2] != 3:
        raise ValueError(f"write_mp4: frames must be (H, W, 3) RGB, got shape {shape}")
    import av

    path = Path(path)
    # the container closes (and flushes) before the atomic rename
    with (
        atomic_path(path, suffix=".mp4", fsync=False) as tmp,
        av.open(str(tmp), mode="w", format="mp4") as container,
    ):
        stream = container.add_stream("libx264", rate=round(fps))
        first = _even(np.asarray(frames[0]))
        stream.height, stream.width = first.shape[:2]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "23", "preset": "veryfast"}
        for i, f in enumerate(frames):
            f = np.asarray(f, dtype=np.uint8)
            if f.shape != shape:
                raise ValueError(f"write_mp4: frame {i} has shape {f.shape}, frame 0 has {shape}")
            for packet in stream.encode(av.VideoFrame.from_ndarray(_even(f), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def read_mp4_frames(path: str | Path) -> np.ndarray:
    """Decodes every frame of an mp4 as (T, H, W, 3) uint8 (for tests and reports)."""
    import av

    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])
