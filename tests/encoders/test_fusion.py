"""Fusion (paper §3.2): fixed seeded projections, mean of present modalities, L2 norm, identity."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from raea.encoders import EncoderError, MultiModalEncoder, identity_digest, load_encoders, projection_matrix
from raea.encoders.base import l2_normalize


@dataclass
class FakeEncoder:
    """Looks up fixed vectors by integer id: a stand-in with a known answer."""

    modality: str
    dim: int
    identity: str
    table: np.ndarray

    def encode(self, ids: list[int]) -> np.ndarray:
        return l2_normalize(self.table[np.asarray(ids)])


def fakes(n: int = 300, seed: int = 0, tag: str = "a") -> dict[str, FakeEncoder]:
    rng = np.random.default_rng(seed)
    text = rng.standard_normal((n, 384))
    image = np.abs(rng.standard_normal((n, 1280))) + 0.5  # all-positive, like post-ReLU pooled CNN features
    return {
        "text": FakeEncoder("text", 384, f"text:fake:{tag}", text),
        "audio": FakeEncoder("audio", 384, f"audio:fake:{tag}", text),
        "image": FakeEncoder("image", 1280, f"image:fake:{tag}", image),
    }


def test_projections_are_seeded_semi_orthogonal_and_deterministic() -> None:
    up = projection_matrix("text", 384, 512, seed=0)
    down = projection_matrix("image", 1280, 512, seed=0)
    assert up.shape == (384, 512) and down.shape == (1280, 512) and up.dtype == np.float32
    np.testing.assert_allclose(up @ up.T, np.eye(384), atol=1e-5)  # rows orthonormal: an isometry
    np.testing.assert_allclose(down.T @ down, np.eye(512), atol=1e-5)  # columns orthonormal
    np.testing.assert_array_equal(up, projection_matrix("text", 384, 512, seed=0))
    assert not np.allclose(up, projection_matrix("text", 384, 512, seed=1))
    assert not np.allclose(up, projection_matrix("image", 384, 512, seed=0))


def test_project_keeps_text_inner_products_and_masks_missing_rows() -> None:
    mm = MultiModalEncoder(fakes(), dim=512)
    x = l2_normalize(np.random.default_rng(1).standard_normal((4, 384)))
    x[2] = 0.0
    x[3, 5] = np.nan
    p = mm.project("text", x)
    assert p.shape == (4, 512)
    np.testing.assert_allclose(p[:2] @ p[:2].T, x[:2] @ x[:2].T, atol=1e-5)
    assert np.all(p[2:] == 0)
    np.testing.assert_array_equal(mm.project("audio", x), p)  # audio shares the text projection
    with pytest.raises(EncoderError, match=r"\(B, 1280\)"):
        mm.project("image", x)


def test_fuse_averages_present_modalities_and_normalises() -> None:
    mm = MultiModalEncoder(fakes(), dim=8)
    a = np.eye(8, dtype=np.float32)[:3]
    b = np.eye(8, dtype=np.float32)[[1, 1, 2]]
    b[2] = np.nan  # row 2 has no second modality
    fused = mm.fuse({"text": a, "image": b})
    s = 1 / np.sqrt(2)
    np.testing.assert_allclose(fused[0], [s, s, 0, 0, 0, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(fused[1], np.eye(8)[1], atol=1e-6)
    np.testing.assert_allclose(fused[2], np.eye(8)[2], atol=1e-6)
    assert np.all(mm.fuse({"text": np.zeros((1, 8), np.float32)}) == 0)
    with pytest.raises(EncoderError, match="one B"):
        mm.fuse({"text": a, "image": b[:2]})


def test_text_only_query_ranks_text_image_memories_by_their_text_part() -> None:
    n, rng = 200, np.random.default_rng(5)
    enc = fakes(n)
    q = l2_normalize(rng.standard_normal((1, 384)))[0]
    cos = rng.permutation(np.linspace(0.0, 0.95, n))  # known text similarity of each memory to the query
    other = l2_normalize(rng.standard_normal((n, 384)))
    other = l2_normalize(other - np.outer(other @ q, q))  # orthogonal to q
    enc["text"].table = (cos[:, None] * q + np.sqrt(1 - cos[:, None] ** 2) * other).astype(np.float32)
    mm = MultiModalEncoder(enc, dim=512)
    ids = list(range(n))
    memory = mm.embed({"text": ids, "image": ids})  # (n, 512): text + image per memory
    scores = (mm.fuse({"text": mm.project("text", q[None])}) @ memory.T)[0]
    assert scores.argmax() == cos.argmax()
    rank_corr = np.corrcoef(np.argsort(np.argsort(scores)), np.argsort(np.argsort(cos)))[0, 1]
    assert rank_corr > 0.98, rank_corr
    top10 = set(np.argsort(-scores)[:10])
    assert len(top10 & set(np.argsort(-cos)[:10])) >= 8


def test_embed_equals_encode_project_fuse_and_refuses_unknown_modalities() -> None:
    mm = MultiModalEncoder(fakes(), dim=64, seed=3)
    e = mm.embed({"text": [0, 1], "image": [2, 3]})
    manual = mm.fuse(
        {
            "text": mm.project("text", mm.encode("text", [0, 1])),
            "image": mm.project("image", mm.encode("image", [2, 3])),
        }
    )
    np.testing.assert_array_equal(e, manual)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    with pytest.raises(EncoderError, match="Did you mean 'image'"):
        mm.embed({"imgae": [0]})
    with pytest.raises(EncoderError, match="says its modality"):
        MultiModalEncoder({"image": fakes()["text"]})


def test_identity_changes_iff_encoder_dim_or_seed_changes() -> None:
    base = MultiModalEncoder(fakes(), dim=512, seed=0).identity()
    assert base == MultiModalEncoder(fakes(), dim=512, seed=0).identity()
    assert identity_digest(base) == identity_digest(MultiModalEncoder(fakes(), dim=512, seed=0).identity())
    variants = [
        MultiModalEncoder(fakes(tag="b"), dim=512, seed=0).identity(),
        MultiModalEncoder(fakes(), dim=256, seed=0).identity(),
        MultiModalEncoder(fakes(), dim=512, seed=1).identity(),
    ]
    for v in variants:
        assert v != base and identity_digest(v) != identity_digest(base)
    assert base["encoders"]["audio"]["space"] == base["encoders"]["text"]["space"] == "text"
    assert variants[2]["projection_checksum"] != base["projection_checksum"]


def test_load_encoders_validates_names_and_shares_models(tmp_path) -> None:
    with pytest.raises(EncoderError, match="Did you mean 'pointcloud'"):
        load_encoders(("text", "pointclod"), cache_dir=tmp_path)
    mm = load_encoders(("text", "audio", "image", "video"), dim=128, seed=2, cache_dir=tmp_path)
    assert mm.modalities == ["text", "audio", "image", "video"] and mm.dim == 128
    assert mm.encoders["audio"].text is mm.encoders["text"]  # type: ignore[attr-defined]
    assert mm.encoders["video"].image is mm.encoders["image"]  # type: ignore[attr-defined]
    assert mm.identity()["encoders"]["video"]["space"] == "image"


def test_audio_and_video_inherit_the_space_of_the_encoder_they_wrap() -> None:
    from raea.encoders import AudioEncoder, VideoEncoder

    enc = fakes()
    text, image = enc["text"], enc["image"]
    text.space = image.space = "joint:abc"  # type: ignore[attr-defined]
    image.dim = text.dim = 384
    mm = MultiModalEncoder({"text": text, "audio": AudioEncoder(text), "video": VideoEncoder(image)}, dim=64)
    spaces = {m: e["space"] for m, e in mm.identity()["encoders"].items()}
    assert spaces == {"audio": "joint:abc", "text": "joint:abc", "video": "joint:abc"}
    x = l2_normalize(np.random.default_rng(0).standard_normal((2, 384)))
    np.testing.assert_array_equal(mm.project("video", x), mm.project("text", x))


def test_real_encoders_text_query_finds_its_text_image_memory(text_encoder, image_encoder) -> None:
    from enc_synth import make_scene

    tasks = [
        "push the button down from above",
        "open the drawer",
        "hammer the nail into the wall",
        "turn the faucet to the right",
        "slide the window closed",
        "pick up the peg and insert it into the hole",
    ]
    paraphrases = [
        "press the button from the top",
        "pull the drawer open",
        "use the hammer to drive in the nail",
        "rotate the tap clockwise",
        "close the window by sliding it",
        "put the peg into the hole",
    ]
    mm = MultiModalEncoder({"text": text_encoder, "image": image_encoder}, dim=512)
    rng = np.random.default_rng(0)
    images = np.stack(
        [make_scene(size=64, square=tuple(rng.integers(0, 30, 2)), seed=i) for i in range(len(tasks))]
    )
    memory = mm.embed({"text": tasks, "image": images})
    query = mm.embed({"text": paraphrases})
    assert (query @ memory.T).argmax(axis=1).tolist() == list(range(len(tasks)))
