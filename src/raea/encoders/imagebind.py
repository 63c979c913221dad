"""Optional ImageBind encoders (the paper's choice, §3.2) loaded from a local checkpoint.

ImageBind (``imagebind-unofficial``, CC-BY-NC) is not a dependency of raea: its package imports
torchvision, which does not work with the project's torch 2.13 build. This adapter imports it lazily
and fails with a clear message when it is unavailable. The checkpoint the user gives
(``imagebind_huge.pth``) is loaded with ``torch.load(weights_only=True)`` and checked against the
model's own state dict (missing keys, unexpected keys, shape mismatches) before ``load_state_dict``,
so a wrong or truncated file is refused with the names of the offending tensors. Text and image are
supported (images preprocessed with PIL/numpy as ImageBind's own data helpers do: bicubic 224 resize,
centre crop, CLIP mean/std); ImageBind's audio branch needs torchaudio's filter banks and is not wired.
Both encoders share one ``space`` so the fusion keeps ImageBind's joint embedding aligned.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from importlib import util as importlib_util
from pathlib import Path
from typing import Any

import numpy as np

from raea.encoders.base import EncoderError, batches, file_sha256, l2_normalize, set_torch_threads
from raea.encoders.clip import clip_preprocess
from raea.encoders.image import check_images
from raea.encoders.text import check_texts

IMAGEBIND_DIM = 1024
IMAGE_SIZE = 224
INSTALL_HINT = (
    "the ImageBind adapter needs the 'imagebind-unofficial' package (CC-BY-NC; pip install "
    "imagebind-unofficial) and a torchvision that works with your torch; neither is a raea dependency"
)


def _shape(v: Any) -> tuple[int, ...]:
    return tuple(int(s) for s in getattr(v, "shape", ()))


def validate_state_dict(expected: Mapping[str, Any], state: Mapping[str, Any], source: str) -> None:
    """Raises :class:`EncoderError` unless ``state`` has exactly ``expected``'s keys and tensor shapes.

    Args:
        expected: the model's ``state_dict()``.
        state: the loaded checkpoint.
        source: where ``state`` came from (named in the message).
    """
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    mismatched = [
        f"{k}: checkpoint {_shape(state[k])} vs model {_shape(expected[k])}"
        for k in sorted(set(expected) & set(state))
        if _shape(state[k]) != _shape(expected[k])
    ]
    problems = []
    for label, items in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", mismatched)):
        if items:
            more = f" (+{len(items) - 5} more)" if len(items) > 5 else ""
            problems.append(f"{len(items)} {label}: {items[:5]}{more}")
    if problems:
        raise EncoderError(f"checkpoint {source!r} does not fit the model: " + "; ".join(problems))


def load_checkpoint(module: Any, path: Path | str) -> str:
    """Loads a ``torch.save``'d state dict into ``module`` after validating it; returns the file's sha256.

    A dict wrapping the weights under ``"model"`` or ``"state_dict"`` is unwrapped.
    """
    import torch

    p = Path(path)
    sha = file_sha256(p)
    try:
        state = torch.load(str(p), map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a bad file
        raise EncoderError(f"could not read checkpoint {str(p)!r}: {e}") from e
    if isinstance(state, Mapping):
        for key in ("model", "state_dict"):
            if key in state and isinstance(state[key], Mapping):
                state = state[key]
    if not isinstance(state, Mapping):
        raise EncoderError(f"checkpoint {str(p)!r} holds a {type(state).__name__}, not a state dict")
    validate_state_dict(module.state_dict(), state, str(p))
    module.load_state_dict(state, strict=True)
    module.eval()
    for param in module.parameters():
        param.requires_grad_(False)
    return sha


def _import_imagebind() -> tuple[Any, Any, Any]:
    """Returns (imagebind_model module, ModalityType, SimpleTokenizer) or raises a clear error."""
    try:
        from imagebind.models import imagebind_model
        from imagebind.models.imagebind_model import ModalityType
        from imagebind.models.multimodal_preprocessors import SimpleTokenizer
    except Exception as e:  # ImportError, or torchvision's operator errors at import time
        raise EncoderError(f"{INSTALL_HINT}; importing it failed with: {type(e).__name__}: {e}") from e
    return imagebind_model, ModalityType, SimpleTokenizer


def _bpe_path() -> Path:
    spec = importlib_util.find_spec("imagebind")
    if spec is None or spec.origin is None:
        raise EncoderError(INSTALL_HINT)
    root = Path(spec.origin).parent
    for cand in (
        root / "bpe" / "bpe_simple_vocab_16e6.txt.gz",
        root.parent / "bpe" / "bpe_simple_vocab_16e6.txt.gz",
    ):
        if cand.is_file():
            return cand
    raise EncoderError(
        f"ImageBind's BPE vocabulary (bpe_simple_vocab_16e6.txt.gz) is not under {str(root)!r}"
    )


class ImageBindModel:
    """ImageBind-huge built without downloading and filled from a local checkpoint."""

    def __init__(self, path: Path | str) -> None:
        import torch

        set_torch_threads()
        imagebind_model, modality, tokenizer_cls = _import_imagebind()
        self.model = imagebind_model.imagebind_huge(pretrained=False)
        self.sha = load_checkpoint(self.model, path)
        self.modality = modality
        self.tokenizer = tokenizer_cls(bpe_path=str(_bpe_path()))
        self.space = f"imagebind:{self.sha[:12]}"
        self._torch = torch

    def run(self, kind: str, x: Any) -> np.ndarray:
        with self._torch.inference_mode():
            out = self.model({kind: x})[kind]
        return out.float().numpy()

    def text(self, texts: list[str]) -> np.ndarray:
        tokens = self._torch.cat([self.tokenizer(t).unsqueeze(0) for t in texts], dim=0)
        return self.run(self.modality.TEXT, tokens)

    def image(self, images: np.ndarray) -> np.ndarray:
        return self.run(self.modality.VISION, self._torch.from_numpy(clip_preprocess(images, IMAGE_SIZE)))


class ImageBindTextEncoder:
    """ImageBind's text tower: ``encode(list[str]) -> (B, 1024)`` unit rows."""

    modality = "text"
    dim = IMAGEBIND_DIM

    def __init__(self, model: ImageBindModel, batch_size: int = 16) -> None:
        self.model, self.space, self.batch_size = model, model.space, batch_size
        self.identity = f"text:imagebind-huge:{model.sha[:12]}"

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        items = check_texts(texts)
        return l2_normalize(
            np.concatenate([self.model.text(items[s]) for s in batches(len(items), self.batch_size)])
        )


class ImageBindImageEncoder:
    """ImageBind's vision tower: ``encode(uint8 (B, H, W, 3)) -> (B, 1024)`` unit rows."""

    modality = "image"
    dim = IMAGEBIND_DIM

    def __init__(self, model: ImageBindModel, batch_size: int = 4) -> None:
        self.model, self.space, self.batch_size = model, model.space, batch_size
        self.identity = f"image:imagebind-huge:{model.sha[:12]}"

    def encode(self, images: np.ndarray) -> np.ndarray:
        arr = check_images(images)
        return l2_normalize(
            np.concatenate([self.model.image(arr[s]) for s in batches(len(arr), self.batch_size)])
        )


def load_imagebind(path: Path | str) -> tuple[ImageBindTextEncoder, ImageBindImageEncoder]:
    """Loads ImageBind-huge from a local ``.pth``; returns its (text, image) encoders (one shared space)."""
    if not Path(path).is_file():
        raise EncoderError(f"ImageBind checkpoint {str(path)!r} does not exist")
    model = ImageBindModel(path)
    return ImageBindTextEncoder(model), ImageBindImageEncoder(model)
