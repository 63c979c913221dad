"""The frozen video encoder: evenly sampled frames through the image encoder, pooled over time (paper §3.2).

A clip of ``T`` frames is represented by ``n`` frames sampled evenly from its first to its last frame;
each is embedded by the :class:`ImageEncoder` (pooled, L2-normalised), the frame vectors are averaged
and the mean is L2-normalised.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from raea.encoders.base import Encoder, EncoderError, l2_normalize
from raea.encoders.image import check_images


@dataclass(frozen=True)
class VideoConfig:
    """Attributes:
    n_frames: at most this many frames are sampled evenly per clip.
    """

    n_frames: int = 8

    def __post_init__(self) -> None:
        if self.n_frames < 1:
            raise EncoderError(f"n_frames must be >= 1, got {self.n_frames}")


def sample_indices(length: int, n: int) -> np.ndarray:
    """``min(n, length)`` distinct frame indices spread evenly over ``[0, length - 1]``, first and last included."""
    if length < 1:
        raise EncoderError(f"a video needs at least one frame, got length {length}")
    if length <= n:
        return np.arange(length)
    return np.unique(np.round(np.linspace(0, length - 1, n)).astype(np.int64))


class VideoEncoder:
    """Clips ``(T, H, W, 3)`` uint8 -> mean of sampled frames' image vectors, ``(B, 1280)`` unit rows.

    Attributes:
        modality: ``"video"``.
        dim: the image encoder's dim (1280).
        identity: ``"video:mean-n<n_frames>+<image identity>"``.
    """

    modality = "video"

    def __init__(self, image: Encoder, config: VideoConfig | None = None) -> None:
        self.config = config or VideoConfig()
        self.image = image
        self.dim = image.dim
        self.space = str(getattr(image, "space", "image"))  # pooled frames live in the image space
        self.identity = f"video:mean-n{self.config.n_frames}+{image.identity}"

    def encode(self, videos: Sequence[np.ndarray]) -> np.ndarray:
        """Encodes a list of uint8 ``(T, H, W, 3)`` clips (sizes may differ between clips).

        The sampled frames of all clips of one size go through the image encoder together.
        """
        clips = list(videos)
        if not clips:
            raise EncoderError("video encoder got an empty list of clips")
        picked = []
        for i, clip in enumerate(clips):
            frames = check_images(clip, what=f"video {i}")
            picked.append(frames[sample_indices(len(frames), self.config.n_frames)])
        out = np.empty((len(clips), self.dim), np.float32)
        by_size: dict[tuple[int, ...], list[int]] = {}
        for i, frames in enumerate(picked):
            by_size.setdefault(frames.shape[1:], []).append(i)
        for members in by_size.values():
            vecs = self.image.encode(np.concatenate([picked[i] for i in members]))
            bounds = np.cumsum([0] + [len(picked[i]) for i in members])
            for i, lo, hi in zip(members, bounds[:-1], bounds[1:], strict=True):
                out[i] = vecs[lo:hi].mean(axis=0)
        return l2_normalize(out)
