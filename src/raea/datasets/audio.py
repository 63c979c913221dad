"""Spoken instructions as WAV files (paper §3.2: audio is one of the instruction modalities).

Written as 32-bit IEEE-float mono WAV so a float32 waveform round-trips bit-exactly; read back from
float32 or 16-bit PCM WAV (what espeak-ng and most tools write).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from raea.atomic import write_bytes_atomic
from raea.datasets.format import DatasetError

_FLOAT = 3
_PCM = 1


def write_wav(path: Path, sample_rate: int, wave: np.ndarray, atomic: bool = True) -> None:
    """Writes a mono float32 waveform to ``path`` as a float WAV (atomically when ``atomic``)."""
    x = np.asarray(wave)
    if x.ndim != 1 or not np.issubdtype(x.dtype, np.floating):
        raise DatasetError(f"{path}: audio must be a mono float waveform (N,), got {x.dtype} {x.shape}")
    if sample_rate <= 0:
        raise DatasetError(f"{path}: audio sample rate must be positive, got {sample_rate}")
    data = x.astype("<f4").tobytes()
    fmt = struct.pack("<HHIIHHH", _FLOAT, 1, sample_rate, sample_rate * 4, 4, 32, 0)
    fact = struct.pack("<I", x.size)
    body = b"WAVE" + b"fmt " + struct.pack("<I", len(fmt)) + fmt + b"fact" + struct.pack("<I", 4) + fact
    body += b"data" + struct.pack("<I", len(data)) + data
    raw = b"RIFF" + struct.pack("<I", len(body)) + body
    if atomic:
        write_bytes_atomic(path, raw, fsync_parent=True)
    else:
        path.write_bytes(raw)


def _chunks(raw: bytes, path: Path) -> dict[bytes, bytes]:
    if len(raw) < 12 or raw[:4] != b"RIFF" or raw[8:12] != b"WAVE":
        raise DatasetError(f"{path}: not a RIFF/WAVE file (first bytes {raw[:12]!r})")
    out: dict[bytes, bytes] = {}
    pos = 12
    while pos + 8 <= len(raw):
        cid, size = raw[pos : pos + 4], struct.unpack("<I", raw[pos + 4 : pos + 8])[0]
        out[cid] = raw[pos + 8 : pos + 8 + size]
        pos += 8 + size + (size & 1)
    return out


def read_wav(path: Path) -> tuple[int, np.ndarray]:
    """Reads a WAV file (32-bit float, or 8-, 16- or 32-bit PCM; several channels are averaged) as
    (sample rate, mono float32 waveform in [-1, 1]).

    Raises:
        DatasetError: missing file, not a WAV, or an unsupported encoding (each named).
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: audio file not found")
    chunks = _chunks(path.read_bytes(), path)
    if b"fmt " not in chunks or b"data" not in chunks or len(chunks[b"fmt "]) < 16:
        raise DatasetError(f"{path}: WAV without a valid 'fmt ' or 'data' chunk (found {sorted(chunks)})")
    tag, channels, rate, _, _, bits = struct.unpack("<HHIIHH", chunks[b"fmt "][:16])
    data = chunks[b"data"]
    if channels < 1 or rate < 1:
        raise DatasetError(f"{path}: WAV with {channels} channels at {rate} Hz")
    pcm: dict[int, tuple[str, float, float]] = {
        8: ("u1", 128.0, 128.0),
        16: ("<i2", 0.0, 32768.0),
        32: ("<i4", 0.0, 2147483648.0),
    }
    if tag == _FLOAT and bits == 32:
        wave = np.frombuffer(data[: len(data) // 4 * 4], dtype="<f4").astype(np.float32)
    elif tag == _PCM and bits in pcm:
        dtype, offset, scale = pcm[bits]
        width = bits // 8
        raw = np.frombuffer(data[: len(data) // width * width], dtype=dtype).astype(np.float64)
        wave = ((raw - offset) / scale).astype(np.float32)
    else:
        raise DatasetError(f"{path}: unsupported WAV encoding (format tag {tag}, {bits} bits)")
    frames = len(wave) // channels
    return int(rate), wave[: frames * channels].reshape(frames, channels).mean(axis=1).astype(np.float32)
