"""Frozen multi-modal encoders and their fusion (paper §3.2, "multi-modal encoders" P(.)).

One pretrained CPU encoder per modality, each behind the small :class:`Encoder` interface (``modality``,
``dim``, ``identity``, ``encode``), and :class:`MultiModalEncoder`, which projects every modality to one
size with a fixed seeded projection, averages the present modalities and L2-normalises. Importing this
package is cheap: torch, onnxruntime, sentence-transformers and faster-whisper load on first use.

Example:
    >>> enc = load_encoders(("text", "image"))
    >>> q = enc.embed({"text": ["push the button down from above"]})  # (1, 512)
"""

from raea.encoders.audio import AudioConfig, AudioEncoder
from raea.encoders.base import MODALITIES, Encoder, EncoderError, l2_normalize
from raea.encoders.fusion import (
    MultiModalEncoder,
    encoders_for,
    identity_digest,
    load_encoders,
    observation_modality,
    projection_matrix,
)
from raea.encoders.image import ImageConfig, ImageEncoder
from raea.encoders.pointcloud import PointCloudConfig, PointCloudEncoder
from raea.encoders.state import StateEncoder
from raea.encoders.text import TextConfig, TextEncoder
from raea.encoders.video import VideoConfig, VideoEncoder
from raea.integrity import default_cache_dir

__all__ = [
    "MODALITIES",
    "AudioConfig",
    "AudioEncoder",
    "Encoder",
    "EncoderError",
    "ImageConfig",
    "ImageEncoder",
    "MultiModalEncoder",
    "StateEncoder",
    "PointCloudConfig",
    "PointCloudEncoder",
    "TextConfig",
    "TextEncoder",
    "VideoConfig",
    "VideoEncoder",
    "default_cache_dir",
    "encoders_for",
    "identity_digest",
    "l2_normalize",
    "load_encoders",
    "observation_modality",
    "projection_matrix",
]
