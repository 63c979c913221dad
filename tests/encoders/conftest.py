"""Shared, session-scoped encoders so every model loads once per test run."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from raea.encoders import ImageConfig, ImageEncoder, TextConfig, TextEncoder  # noqa: E402


@pytest.fixture(scope="session")
def enc_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh encoder cache folder for the session (ONNX exports land here)."""
    return tmp_path_factory.mktemp("raea-cache")


@pytest.fixture(scope="session")
def image_encoder(enc_cache: Path) -> ImageEncoder:
    return ImageEncoder(ImageConfig(cache_dir=enc_cache))


@pytest.fixture(scope="session")
def text_encoder() -> TextEncoder:
    return TextEncoder(TextConfig(backend="int8"))
