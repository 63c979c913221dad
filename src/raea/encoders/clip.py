"""Optional CLIP text and image encoders loaded from a local Hugging Face checkpoint (paper §3.2).

The paper names CLIP as an alternative to ImageBind for text and images. No CLIP weights ship in a
PyPI package, so this adapter loads a folder the user gives (``CLIPModel.save_pretrained`` layout:
``config.json``, ``model.safetensors``, tokenizer files, optionally ``preprocessor_config.json``) with
``local_files_only=True``; nothing is downloaded. Images are preprocessed with PIL/numpy (resize the
short side, centre-crop, CLIP mean/std), not torchvision. Both encoders declare the same ``space``, so
the fusion gives them one projection and CLIP's text-image alignment survives it.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from raea.encoders.base import EncoderError, batches, file_sha256, l2_normalize, set_torch_threads
from raea.encoders.image import check_images
from raea.encoders.text import check_texts

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")


def clip_preprocess(
    images: np.ndarray, size: int, mean: Sequence[float] = CLIP_MEAN, std: Sequence[float] = CLIP_STD
) -> np.ndarray:
    """uint8 ``(B, H, W, 3)`` -> float32 ``(B, 3, size, size)``: bicubic short-side resize, centre crop,
    ``(x / 255 - mean) / std``."""
    from PIL import Image

    out = np.empty((len(images), size, size, 3), np.float32)
    for i, im in enumerate(images):
        h, w = im.shape[:2]
        s = size / min(h, w)
        nh, nw = max(size, round(h * s)), max(size, round(w * s))
        pil = Image.fromarray(im).resize((nw, nh), Image.Resampling.BICUBIC)
        top, left = (nh - size) // 2, (nw - size) // 2
        out[i] = np.asarray(pil, np.float32)[top : top + size, left : left + size] / 255.0
    normed = (out - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(normed.transpose(0, 3, 1, 2), dtype=np.float32)


def _weights_file(folder: Path) -> Path:
    for name in WEIGHT_FILES:
        if (folder / name).is_file():
            return folder / name
    found = sorted(p.name for p in folder.iterdir()) if folder.is_dir() else "no such folder"
    raise EncoderError(f"no CLIP weights ({' or '.join(WEIGHT_FILES)}) in {str(folder)!r}; it holds {found}")


@dataclass(frozen=True)
class ClipConfig:
    """Attributes:
    path: folder with a saved ``CLIPModel`` and its tokenizer.
    batch_size: inputs per forward pass.
    """

    path: Path
    batch_size: int = 32

    def __post_init__(self) -> None:
        if not Path(self.path).is_dir():
            raise EncoderError(f"CLIP checkpoint folder {str(self.path)!r} does not exist")
        if self.batch_size < 1:
            raise EncoderError(f"batch_size must be >= 1, got {self.batch_size}")


class ClipModel:
    """A loaded, frozen CLIP checkpoint shared by :class:`ClipTextEncoder` and :class:`ClipImageEncoder`."""

    def __init__(self, config: ClipConfig) -> None:
        import torch
        from transformers import AutoTokenizer, CLIPModel

        set_torch_threads()
        self.config = config
        folder = Path(config.path)
        self.sha = file_sha256(_weights_file(folder))
        try:
            self.model = CLIPModel.from_pretrained(str(folder), local_files_only=True).eval()
            self.tokenizer = AutoTokenizer.from_pretrained(str(folder), local_files_only=True)
        except (OSError, ValueError) as e:
            raise EncoderError(f"could not load a CLIP model and tokenizer from {str(folder)!r}: {e}") from e
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.dim = int(self.model.config.projection_dim)
        self.image_size = int(self.model.config.vision_config.image_size)
        self.max_tokens = int(self.model.config.text_config.max_position_embeddings)
        self.mean, self.std = CLIP_MEAN, CLIP_STD
        pre = folder / "preprocessor_config.json"
        if pre.is_file():
            cfg = json.loads(pre.read_text())
            self.mean = tuple(cfg.get("image_mean", CLIP_MEAN))
            self.std = tuple(cfg.get("image_std", CLIP_STD))
        self.space = f"clip:{self.sha[:12]}"
        self._torch = torch

    @staticmethod
    def _features(out: Any) -> Any:
        """``get_*_features`` returns a tensor in transformers 4 and an output object in 5."""
        return out if hasattr(out, "shape") else out.pooler_output

    def text(self, texts: list[str]) -> np.ndarray:
        tok = self.tokenizer(
            texts, padding=True, truncation=True, max_length=self.max_tokens, return_tensors="pt"
        )
        with self._torch.inference_mode():
            out = self.model.get_text_features(
                input_ids=tok["input_ids"], attention_mask=tok["attention_mask"]
            )
        return self._features(out).float().numpy()

    def image(self, images: np.ndarray) -> np.ndarray:
        x = self._torch.from_numpy(clip_preprocess(images, self.image_size, self.mean, self.std))
        with self._torch.inference_mode():
            out = self.model.get_image_features(pixel_values=x)
        return self._features(out).float().numpy()


class ClipTextEncoder:
    """CLIP's text tower: ``encode(list[str]) -> (B, projection_dim)`` unit rows."""

    modality = "text"

    def __init__(self, clip: ClipModel) -> None:
        self.clip, self.dim, self.space = clip, clip.dim, clip.space
        self.identity = f"text:clip:{clip.sha[:12]}"

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        items = check_texts(texts)
        n = self.clip.config.batch_size
        return l2_normalize(np.concatenate([self.clip.text(items[s]) for s in batches(len(items), n)]))


class ClipImageEncoder:
    """CLIP's image tower: ``encode(uint8 (B, H, W, 3)) -> (B, projection_dim)`` unit rows."""

    modality = "image"

    def __init__(self, clip: ClipModel) -> None:
        self.clip, self.dim, self.space = clip, clip.dim, clip.space
        self.identity = f"image:clip:{clip.sha[:12]}:{clip.image_size}"

    def encode(self, images: np.ndarray) -> np.ndarray:
        arr = check_images(images)
        n = self.clip.config.batch_size
        return l2_normalize(np.concatenate([self.clip.image(arr[s]) for s in batches(len(arr), n)]))


def load_clip(path: Path | str, batch_size: int = 32) -> tuple[ClipTextEncoder, ClipImageEncoder]:
    """Loads a local CLIP checkpoint folder; returns its (text, image) encoders, which share one space."""
    clip = ClipModel(ClipConfig(Path(path), batch_size))
    return ClipTextEncoder(clip), ClipImageEncoder(clip)
