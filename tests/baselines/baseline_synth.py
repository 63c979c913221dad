"""A fake frozen image encoder with a known output, that counts how many images it encoded."""

import numpy as np


class CountingEncoder:
    """``encode``: per image, the L2-normalised mean colour (+1 to avoid zeros); counts images seen."""

    modality = "image"
    dim = 3
    identity = "image:fake-mean-colour:1"

    def __init__(self) -> None:
        self.images = 0

    def encode(self, images: np.ndarray) -> np.ndarray:
        images = np.asarray(images)
        self.images += len(images)
        v = images.reshape(len(images), -1, 3).mean(1).astype(np.float32) + 1.0
        return v / np.linalg.norm(v, axis=1, keepdims=True)
