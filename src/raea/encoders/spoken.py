"""Instruction modalities of paper Table 2: the instruction as text, as speech, or both.

``text``: the written instruction through the text encoder (the default everywhere). ``audio``: the
instruction spoken by espeak-ng (:func:`raea.sim.speech.synthesize`), heard by whisper and text-encoded
(:class:`raea.encoders.AudioEncoder`); that is what a robot told its task out loud receives, including the
recogniser's mistakes (espeak + tiny.en hears "open the drawer" as "open the door"). ``text+audio``: both
vectors (they share the text space) summed and L2-normalised, the paper's "Text+Audio" instruction.
Vectors are cached per instruction string, so each paraphrase is spoken and transcribed once.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from raea.errors import suggest

INSTRUCTION_MODES: tuple[str, ...] = ("text", "audio", "text+audio")
"""How an instruction string becomes the instruction vector (``raea train --instruction``)."""


def check_instruction_mode(mode: str, name: str = "instruction modality") -> str:
    """``mode`` if it is one of :data:`INSTRUCTION_MODES`, else a :class:`~raea.encoders.EncoderError`."""
    if mode not in INSTRUCTION_MODES:
        from raea.encoders.base import EncoderError

        raise EncoderError(
            f"{name} must be one of {list(INSTRUCTION_MODES)}, got {mode!r}.{suggest(mode, INSTRUCTION_MODES)}"
        )
    return mode


class InstructionEncoder:
    """Instruction strings -> ``(n, dim)`` unit vectors in the text space, for one modality.

    Args:
        mode: one of :data:`INSTRUCTION_MODES`.
        text: the text encoder (``encoders["text"]`` of the run's ``MultiModalEncoder``).
        audio: an encoder of ``(sample_rate, wave)`` clips into the text space; default a whisper
            :class:`~raea.encoders.AudioEncoder` over ``text`` (loaded only for the audio modes).
        speak: ``text -> (sample_rate, wave)``; default espeak-ng with its standard voice.

    Raises:
        ValueError: unknown ``mode``.
    """

    def __init__(self, mode: str, text: Any, audio: Any | None = None, speak: Any | None = None) -> None:
        check_instruction_mode(mode)
        self.mode, self.text = mode, text
        self._audio, self._speak = audio, speak
        self._cache: dict[str, np.ndarray] = {}

    def _spoken(self, texts: Sequence[str]) -> np.ndarray:
        if self._audio is None:
            from raea.encoders.audio import AudioEncoder

            self._audio = AudioEncoder(self.text)
        if self._speak is None:
            from raea.sim.speech import synthesize

            self._speak = synthesize
        return np.asarray(self._audio.encode([self._speak(t) for t in texts]), np.float32)

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        """``(len(texts), dim)`` float32 rows (unit norm; an unheard spoken instruction gives zeros)."""
        todo = sorted({t for t in texts if t not in self._cache})
        if todo:
            vecs = np.asarray(self.text.encode(todo), np.float32)
            if self.mode != "text":
                spoken = self._spoken(todo)
                vecs = spoken if self.mode == "audio" else vecs + spoken
                norms = np.linalg.norm(vecs, axis=1, keepdims=True)
                vecs = np.where(norms > 0, vecs / np.maximum(norms, 1e-12), 0.0).astype(np.float32)
            self._cache.update(zip(todo, vecs, strict=True))
        dim = int(getattr(self.text, "dim", 384))
        return np.stack([self._cache[t] for t in texts]) if texts else np.zeros((0, dim), np.float32)
