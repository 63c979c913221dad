"""The optional CLIP adapter, tested with a tiny random CLIP checkpoint the test saves itself."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from enc_synth import make_scene, stripes

from raea.encoders import EncoderError, MultiModalEncoder
from raea.encoders.clip import clip_preprocess, load_clip

WORDS = ["push", "the", "button", "down", "from", "above", "open", "drawer", "red", "block"]


def save_tiny_clip(folder: Path, seed: int) -> Path:
    """Saves a randomly initialised tiny CLIPModel and a word-level tokenizer into ``folder``."""
    import torch
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import CLIPConfig, CLIPModel, PreTrainedTokenizerFast

    vocab = {"[PAD]": 0, "[UNK]": 1, "[BOS]": 2, "[EOS]": 3} | {w: i + 4 for i, w in enumerate(WORDS)}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(
        single="[BOS] $A [EOS]", special_tokens=[("[BOS]", 2), ("[EOS]", 3)]
    )
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="[PAD]", unk_token="[UNK]", bos_token="[BOS]", eos_token="[EOS]"
    )
    text = {
        "vocab_size": len(vocab),
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "max_position_embeddings": 16,
        "eos_token_id": 3,
        "bos_token_id": 2,
        "pad_token_id": 0,
    }
    vision = {
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "image_size": 32,
        "patch_size": 8,
    }
    torch.manual_seed(seed)
    model = CLIPModel(CLIPConfig(text_config=text, vision_config=vision, projection_dim=24)).eval()
    model.save_pretrained(folder)
    fast.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_clip(tmp_path_factory.mktemp("clip-a"), seed=0)


def test_clip_encoders_load_offline_and_match_the_model(tiny_clip: Path) -> None:
    import torch
    from transformers import CLIPModel

    text, image = load_clip(tiny_clip)
    assert text.dim == image.dim == 24 and text.space == image.space
    t = text.encode(["push the button down", "open the drawer"])
    imgs = np.stack([make_scene(size=48), stripes(size=48)])
    v = image.encode(imgs)
    assert t.shape == (2, 24) and v.shape == (2, 24)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0, atol=1e-5)

    ref = CLIPModel.from_pretrained(str(tiny_clip), local_files_only=True).eval()
    with torch.inference_mode():
        out = ref.get_image_features(pixel_values=torch.from_numpy(clip_preprocess(imgs, 32)))
    ref_v = (out if hasattr(out, "shape") else out.pooler_output).numpy()
    np.testing.assert_allclose(v, ref_v / np.linalg.norm(ref_v, axis=1, keepdims=True), atol=1e-5)
    np.testing.assert_array_equal(t, text.encode(["push the button down", "open the drawer"]))


def test_clip_text_and_image_share_one_projection(tiny_clip: Path) -> None:
    text, image = load_clip(tiny_clip)
    mm = MultiModalEncoder({"text": text, "image": image}, dim=64)
    x = np.random.default_rng(0).standard_normal((3, 24)).astype(np.float32)
    np.testing.assert_array_equal(mm.project("text", x), mm.project("image", x))
    assert mm.identity()["encoders"]["text"]["space"].startswith("clip:")


def test_other_weights_give_another_identity(tiny_clip: Path, tmp_path: Path) -> None:
    other = save_tiny_clip(tmp_path / "clip-b", seed=1)
    assert load_clip(tiny_clip)[0].identity != load_clip(other)[0].identity
    assert load_clip(tiny_clip)[1].identity == load_clip(tiny_clip)[1].identity


def test_missing_or_incomplete_checkpoints_are_refused(tmp_path: Path) -> None:
    with pytest.raises(EncoderError, match="does not exist"):
        load_clip(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(EncoderError, match="no CLIP weights"):
        load_clip(tmp_path / "empty")
