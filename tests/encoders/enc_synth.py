"""Synthetic inputs with known structure for the encoder tests."""

from __future__ import annotations

import numpy as np


def make_scene(
    size: int = 128, square: tuple[int, int] = (40, 40), side: int = 40, colour=(220, 30, 30), seed: int = 0
) -> np.ndarray:
    """A synthetic RGB image: a coloured square on a light, slightly textured background."""
    rng = np.random.default_rng(seed)
    img = np.full((size, size, 3), 235, np.uint8)
    img = np.clip(img.astype(int) + rng.integers(-5, 6, img.shape), 0, 255).astype(np.uint8)
    y, x = square
    img[y : y + side, x : x + side] = colour
    return img


def stripes(size: int = 128, period: int = 8, seed: int = 0) -> np.ndarray:
    """A synthetic RGB image: blue/yellow vertical stripes."""
    img = np.zeros((size, size, 3), np.uint8)
    cols = (np.arange(size) // (period // 2)) % 2 == 0
    img[:, cols] = (30, 60, 200)
    img[:, ~cols] = (240, 220, 40)
    return img
