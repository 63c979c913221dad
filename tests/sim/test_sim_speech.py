"""Tests for espeak-ng speech synthesis of instructions."""

from __future__ import annotations

import numpy as np
import pytest

from raea.sim import speech
from raea.sim.speech import SPEEDS, VOICES, SpeechError, speak_all, synthesize

pytestmark = pytest.mark.skipif(speech.shutil.which("espeak-ng") is None, reason="espeak-ng not installed")


def test_synthesize_gives_mono_float32_speech() -> None:
    rate, wave = synthesize("Open the drawer.", voice="en-us", speed=165)
    assert rate == 22050
    assert wave.ndim == 1 and wave.dtype == np.float32
    assert 0.4 < len(wave) / rate < 4.0
    assert np.abs(wave).max() <= 1.0 and np.abs(wave).max() > 0.05  # not silence
    # deterministic
    assert np.array_equal(wave, synthesize("Open the drawer.", voice="en-us", speed=165)[1])


def test_speed_and_voice_change_the_audio() -> None:
    text = "Pick up the hammer and hammer the nail in."
    slow = synthesize(text, speed=120)[1]
    fast = synthesize(text, speed=300)[1]
    assert len(fast) < 0.7 * len(slow)
    us = synthesize(text, voice="en-us")[1]
    gb = synthesize(text, voice="en-gb")[1]
    assert len(us) != len(gb) or not np.array_equal(us, gb)
    longer = synthesize(text + " Then open the window and close the drawer.")[1]
    assert len(longer) > 1.5 * len(us)


def test_speak_all_cycles_voices_and_speeds() -> None:
    texts = ["Open the drawer.", "Close the drawer.", "Turn the faucet on."]
    out = speak_all(texts, offset=1)
    assert len(out) == 3
    for (rate, wave), text, k in zip(out, texts, (1, 2, 3), strict=True):
        assert np.array_equal(wave, synthesize(text, voice=VOICES[k], speed=SPEEDS[k])[1]) and rate == 22050


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match=r"'en-uk'.*Did you mean"):
        synthesize("hello", voice="en-uk")
    with pytest.raises(ValueError, match="empty"):
        synthesize("  ")
    with pytest.raises(ValueError, match="words per minute, got 20"):
        synthesize("hello", speed=20)


def test_missing_espeak_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(speech.shutil, "which", lambda name: None)
    with pytest.raises(SpeechError, match="espeak-ng is not installed"):
        synthesize("hello")
