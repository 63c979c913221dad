"""InstructionEncoder: the three instruction modalities on stand-in encoders whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from raea.encoders import EncoderError
from raea.encoders.spoken import InstructionEncoder


class Lookup:
    """An encoder returning fixed unit vectors per string; counts its calls."""

    def __init__(self, table: dict[str, list[float]]) -> None:
        self.table, self.dim, self.calls = table, 2, 0

    def encode(self, items) -> np.ndarray:
        self.calls += 1
        keys = [i if isinstance(i, str) else i[1] for i in items]  # audio items: (rate, "wave")
        return np.asarray([self.table[k] for k in keys], np.float32)


def _encoders():
    text = Lookup({"a": [1.0, 0.0], "b": [0.0, 1.0]})
    audio = Lookup({"a": [0.0, 1.0], "b": [0.0, 0.0]})  # "b" is not heard: a zero row
    spoken: list[str] = []

    def speak(t: str):
        spoken.append(t)
        return (16000, t)

    return text, audio, speak, spoken


def test_text_audio_and_both_have_the_known_vectors():
    text, audio, speak, spoken = _encoders()
    np.testing.assert_array_equal(InstructionEncoder("text", text).encode(["a", "b"]), [[1, 0], [0, 1]])
    assert not spoken
    got = InstructionEncoder("audio", text, audio, speak).encode(["a", "b"])
    np.testing.assert_array_equal(got, [[0, 1], [0, 0]])
    both = InstructionEncoder("text+audio", text, audio, speak).encode(["a", "b", "a"])
    r = 1 / np.sqrt(2)
    np.testing.assert_allclose(both, [[r, r], [0, 1], [r, r]], atol=1e-6)


def test_each_instruction_is_spoken_once():
    text, audio, speak, spoken = _encoders()
    enc = InstructionEncoder("audio", text, audio, speak)
    enc.encode(["a", "b", "a"])
    enc.encode(["b", "a"])
    assert sorted(spoken) == ["a", "b"] and audio.calls == 1
    assert enc.encode([]).shape == (0, 2)


def test_unknown_modality_is_named():
    with pytest.raises(EncoderError, match="'speech'"):
        InstructionEncoder("speech", Lookup({}))
