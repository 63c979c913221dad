"""all-MiniLM-L6-v2: shapes, norms, paraphrases vs unrelated, int8 vs fp32 agreement, identity."""

from __future__ import annotations

import numpy as np
import pytest

from raea.encoders import EncoderError, TextConfig, TextEncoder

PARAPHRASES = ["push the button down from above", "press the button from the top"]
UNRELATED = "the weather in Paris is sunny today"


def test_shapes_norms_and_known_similarities(text_encoder: TextEncoder) -> None:
    v = text_encoder.encode([*PARAPHRASES, UNRELATED])
    assert v.shape == (3, 384) and v.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-5)
    assert v[0] @ v[1] > 0.6
    assert v[0] @ v[2] < 0.3
    assert v[0] @ v[1] > v[0] @ v[2] + 0.3


def test_deterministic_and_batch_independent(text_encoder: TextEncoder) -> None:
    many = [f"open drawer number {i}" for i in range(70)]  # > one batch of 64
    a = text_encoder.encode(many)
    b = text_encoder.encode(many[:3])
    np.testing.assert_allclose(a[:3], b, atol=1e-5)
    np.testing.assert_array_equal(a, text_encoder.encode(many))


def test_int8_agrees_with_fp32_and_identities_differ(text_encoder: TextEncoder) -> None:
    fp32 = TextEncoder(TextConfig(backend="fp32"))
    texts = [*PARAPHRASES, UNRELATED, "pick up the hammer and drive the nail into the board"]
    cos = np.sum(text_encoder.encode(texts) * fp32.encode(texts), axis=1)
    assert cos.min() > 0.99, cos
    assert fp32.identity != text_encoder.identity
    assert text_encoder.identity.startswith("text:all-minilm-l6-v2:int8:")
    assert TextEncoder(TextConfig(backend="int8")).identity == text_encoder.identity


def test_bad_inputs_are_refused(text_encoder: TextEncoder) -> None:
    with pytest.raises(EncoderError, match="single string"):
        text_encoder.encode("open the drawer")  # type: ignore[arg-type]
    with pytest.raises(EncoderError, match="item 1 is int"):
        text_encoder.encode(["ok", 3])  # type: ignore[list-item]
    with pytest.raises(EncoderError, match="empty"):
        text_encoder.encode([])
    with pytest.raises(EncoderError, match="Did you mean 'int8'"):
        TextConfig(backend="int")
