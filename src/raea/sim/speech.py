"""Spoken instructions: espeak-ng text-to-speech to mono float32 waveforms.

Paper §3.2: the retriever's instruction query can be speech as well as text (the multi-modal encoders
map audio into the same space). Demonstrations collected with ``--audio`` carry one spoken version of
each instruction paraphrase, in varied voices and speaking rates, made here with the espeak-ng binary.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from raea.datasets.audio import read_wav
from raea.errors import UserError, suggest

VOICES: tuple[str, ...] = ("en-us", "en-gb", "en-gb-scotland", "en-029", "en-gb-x-rp")
"""English espeak-ng voices that ship with espeak-ng-data (no MBROLA needed)."""

SPEEDS: tuple[int, ...] = (165, 140, 190, 155, 210)
"""Speaking rates in words per minute, cycled together with :data:`VOICES`."""


class SpeechError(UserError):
    """espeak-ng is missing or failed; the message says what to do."""


def espeak_binary() -> str:
    """Path of the espeak-ng executable; raises :class:`SpeechError` naming the fix if it is missing."""
    path = shutil.which("espeak-ng")
    if path is None:
        raise SpeechError(
            "espeak-ng is not installed (no 'espeak-ng' on PATH); install it with "
            "'apt-get install espeak-ng' (scripts/install.sh does this) or collect without --audio"
        )
    return path


def synthesize(text: str, voice: str = "en-us", speed: int = 165, pitch: int = 50) -> tuple[int, np.ndarray]:
    """Speaks ``text`` with espeak-ng.

    Args:
        text: what to say (non-empty).
        voice: an espeak-ng voice from :data:`VOICES`.
        speed: words per minute, 80..450.
        pitch: 0..99.

    Returns:
        ``(sample_rate, waveform)``: the waveform is mono float32 in [-1, 1].

    Raises:
        ValueError: empty text, unknown voice or an out-of-range speed/pitch.
        SpeechError: espeak-ng is missing or fails.
    """
    if not text.strip():
        raise ValueError(f"cannot speak empty text {text!r}")
    if voice not in VOICES:
        raise ValueError(
            f"unknown espeak-ng voice {voice!r}.{suggest(voice, VOICES)} Known: {', '.join(VOICES)}"
        )
    if not 80 <= speed <= 450:
        raise ValueError(f"speed must be 80..450 words per minute, got {speed}")
    if not 0 <= pitch <= 99:
        raise ValueError(f"pitch must be 0..99, got {pitch}")
    binary = espeak_binary()
    fd, path = tempfile.mkstemp(suffix=".wav")
    os.close(fd)
    try:
        cmd = [binary, "-v", voice, "-s", str(speed), "-p", str(pitch), "-w", path, "--", text]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        if proc.returncode != 0:
            raise SpeechError(
                f"espeak-ng failed (exit {proc.returncode}) for voice {voice!r}: {proc.stderr.strip()}"
            )
        return read_wav(Path(path))
    finally:
        os.unlink(path)


def speak_all(texts: Sequence[str], offset: int = 0) -> list[tuple[int, np.ndarray]]:
    """Speaks each text, cycling through :data:`VOICES` and :data:`SPEEDS` (starting at ``offset``).

    Deterministic: the same texts and offset give the same voices, rates and samples.
    """
    out = []
    for i, text in enumerate(texts):
        k = (i + offset) % len(VOICES)
        out.append(synthesize(text, voice=VOICES[k], speed=SPEEDS[k]))
    return out
