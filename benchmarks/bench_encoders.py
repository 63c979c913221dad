"""Speed and agreement of the frozen encoders (paper §3.2) on this machine.

Measures, each as the median (and min..max) over repeats:
  * images/s of EfficientNet-Lite0 at 64², 128², 224², batch 32: onnxruntime vs torch eager, and their
    max abs difference on the feature map;
  * sentences/s of all-MiniLM-L6-v2, fp32 (sentence-transformers) vs int8 (onnxruntime), and the cosine
    between the two backends' vectors;
  * the real-time factor of faster-whisper tiny.en on espeak-ng speech (processing seconds / audio seconds);
  * point clouds/s of the depth-view point-cloud encoder (3 views at 128², 4096 points per cloud);
  * fused embeddings/s of text + image (what a bank build does per fragment and camera).

Run:  .venv/bin/python benchmarks/bench_encoders.py --out benchmarks/results/encoders.json
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import statistics
import subprocess
import tempfile
import time
import wave
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import tyro

os.environ.setdefault("HF_HUB_OFFLINE", "1")

TASK_WORDS = ["button", "drawer", "door", "window", "peg", "hammer", "lever", "faucet", "handle", "block"]
SECTIONS = ("image", "text", "audio", "pointcloud", "fused")
VERBS = ["push", "open", "close", "pick up", "turn", "pull", "press", "slide", "lift", "rotate"]


@dataclass(frozen=True)
class BenchConfig:
    """Attributes:
    out: where the JSON results go.
    repeats: timed repeats per measurement (after one warm-up).
    torch_repeats: repeats for the slow torch-eager image runs.
    sizes: image sides to time.
    batch: images per batch.
    n_sentences: sentences per text timing.
    sections: which measurements to run (any of image, text, audio, pointcloud, fused).
    """

    out: Path = Path("benchmarks/results/encoders.json")
    repeats: int = 5
    torch_repeats: int = 3
    sizes: tuple[int, ...] = (64, 128, 224)
    batch: int = 32
    n_sentences: int = 256
    sections: tuple[str, ...] = SECTIONS

    def __post_init__(self) -> None:
        if self.repeats < 1 or self.torch_repeats < 1 or self.batch < 1 or self.n_sentences < 1:
            raise ValueError(f"repeats, torch_repeats, batch and n_sentences must be >= 1, got {self}")
        unknown = [x for x in self.sections if x not in SECTIONS]
        if unknown:
            raise ValueError(f"unknown sections {unknown}; choose from {list(SECTIONS)}")


def timed(fn: Callable[[], object], repeats: int) -> list[tuple[float, float]]:
    """Runs ``fn`` once to warm up, then ``repeats`` times; returns (wall, process CPU) seconds per run."""
    fn()
    out = []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        out.append((time.perf_counter() - t, time.process_time() - c))
    return out


def rate(items: int, times: list[tuple[float, float]]) -> dict:
    """Items per wall second (median, min..max over repeats) and per CPU second.

    Other jobs share this machine's two cores, so wall-clock rates vary with their load. Items per CPU
    second measures the work itself; ``idle_2core_estimate`` = 2 x that is what an otherwise idle 2-core
    machine would reach with perfect two-thread scaling (an upper bound).
    """
    rates = sorted(items / w for w, _ in times)
    per_cpu = statistics.median(items / max(c, 1e-9) for _, c in times)
    return {
        "median": round(statistics.median(rates), 2),
        "min": round(rates[0], 2),
        "max": round(rates[-1], 2),
        "per_cpu_s": round(per_cpu, 2),
        "idle_2core_estimate": round(2 * per_cpu, 2),
    }


def bench_images(cfg: BenchConfig, cache: Path) -> dict:
    from raea.encoders import ImageConfig, ImageEncoder

    onnx = ImageEncoder(ImageConfig(cache_dir=cache))
    eager = ImageEncoder(ImageConfig(backend="torch", cache_dir=cache))
    rng = np.random.default_rng(0)
    out = {}
    for s in cfg.sizes:
        x = rng.integers(0, 256, (cfg.batch, s, s, 3), dtype=np.uint8)
        t0 = time.perf_counter()
        onnx.encode(x[:1])  # includes the one-off export into a fresh cache
        first = time.perf_counter() - t0
        diff = float(np.abs(onnx.feature_maps(x[:4]) - eager.feature_maps(x[:4])).max())
        out[f"{s}x{s}"] = {
            "onnx_images_per_s": rate(cfg.batch, timed(lambda x=x: onnx.encode_tokens(x), cfg.repeats)),
            "torch_images_per_s": rate(
                cfg.batch, timed(lambda x=x: eager.encode_tokens(x), cfg.torch_repeats)
            ),
            "onnx_vs_torch_max_abs_diff": diff,
            "first_call_with_export_s": round(first, 2),
            "tokens": int(onnx.encode_tokens(x[:1])[1].shape[1]),
        }
        print(f"image {s}x{s}: {out[f'{s}x{s}']}", flush=True)
    return out


def sentences(n: int) -> list[str]:
    rng = np.random.default_rng(1)
    return [
        f"{VERBS[rng.integers(10)]} the {TASK_WORDS[rng.integers(10)]} {['slowly', 'to the left', 'from above', 'now'][i % 4]}"
        for i in range(n)
    ]


def bench_text(cfg: BenchConfig) -> dict:
    from raea.encoders import TextConfig, TextEncoder

    texts = sentences(cfg.n_sentences)
    result = {}
    vecs = {}
    for backend in ("fp32", "int8"):
        t0 = time.perf_counter()
        enc = TextEncoder(TextConfig(backend=backend))
        enc.encode(texts[:2])
        load = time.perf_counter() - t0
        vecs[backend] = enc.encode(texts)
        result[backend] = {
            "sentences_per_s": rate(len(texts), timed(lambda e=enc: e.encode(texts), cfg.repeats)),
            "load_s": round(load, 2),
        }
        print(f"text {backend}: {result[backend]}", flush=True)
    cos = np.sum(vecs["fp32"] * vecs["int8"], axis=1)
    result["int8_vs_fp32_cos"] = {
        "min": float(cos.min()),
        "median": float(np.median(cos)),
        "mean": float(cos.mean()),
    }
    print(f"text int8 vs fp32 cos: {result['int8_vs_fp32_cos']}", flush=True)
    return result


def speak(text: str, path: Path) -> tuple[int, np.ndarray]:
    subprocess.run(["espeak-ng", "-w", str(path), text], check=True, capture_output=True)
    with wave.open(str(path)) as w:
        r, raw = w.getframerate(), w.readframes(w.getnframes())
    return r, np.frombuffer(raw, np.int16).astype(np.float32) / 32768.0


def bench_audio(cfg: BenchConfig, tmp: Path) -> dict:
    from raea.encoders import AudioEncoder, TextEncoder

    if shutil.which("espeak-ng") is None:
        return {"skipped": "espeak-ng not installed"}
    texts = sentences(8)
    clips = [speak(t, tmp / f"{i}.wav") for i, t in enumerate(texts)]
    seconds = sum(len(w) / r for r, w in clips)
    enc = AudioEncoder(TextEncoder())
    times = timed(lambda: enc.encode(clips), max(1, cfg.repeats // 2))
    rtfs = sorted(w / seconds for w, _ in times)
    heard = enc.transcribe(clips[:3])
    out = {
        "audio_seconds": round(seconds, 2),
        "real_time_factor": {
            "median": round(statistics.median(rtfs), 3),
            "min": round(rtfs[0], 3),
            "max": round(rtfs[-1], 3),
        },
        # CPU seconds per audio second: on an idle 2-core machine the real-time factor lies between half this and this.
        "cpu_seconds_per_audio_second": round(statistics.median(c for _, c in times) / seconds, 3),
        "examples": [{"text": t, "heard": h} for t, h in zip(texts[:3], heard, strict=True)],
    }
    print(f"audio: {out}", flush=True)
    return out


def bench_pointclouds(cfg: BenchConfig, cache: Path) -> dict:
    from raea.encoders import ImageConfig, ImageEncoder, PointCloudEncoder

    enc = PointCloudEncoder(ImageEncoder(ImageConfig(cache_dir=cache)))
    rng = np.random.default_rng(2)
    lo, hi = np.asarray(enc.config.bounds[0]), np.asarray(enc.config.bounds[1])
    clouds = [rng.uniform(lo, hi, (4096, 3)).astype(np.float32) for _ in range(16)]
    out = {"clouds_per_s": rate(len(clouds), timed(lambda: enc.encode(clouds), cfg.repeats)), "points": 4096}
    print(f"pointcloud: {out}", flush=True)
    return out


def bench_fused(cfg: BenchConfig, cache: Path) -> dict:
    from raea.encoders import load_encoders

    mm = load_encoders(("text", "image"), cache_dir=cache)
    rng = np.random.default_rng(3)
    imgs = rng.integers(0, 256, (cfg.batch, 128, 128, 3), dtype=np.uint8)
    texts = sentences(cfg.batch)
    out = {
        "text_image_128_per_s": rate(
            cfg.batch, timed(lambda: mm.embed({"text": texts, "image": imgs}), cfg.repeats)
        )
    }
    print(f"fused: {out}", flush=True)
    return out


def main(cfg: BenchConfig) -> dict:
    """Runs every measurement and writes the JSON (atomically) to ``cfg.out``."""
    import torch

    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        cache = tmp / "cache"
        runs: dict[str, Callable[[], dict]] = {
            "image": lambda: bench_images(cfg, cache),
            "text": lambda: bench_text(cfg),
            "audio": lambda: bench_audio(cfg, tmp),
            "pointcloud": lambda: bench_pointclouds(cfg, cache),
            "fused": lambda: bench_fused(cfg, cache),
        }
        results: dict = {
            "machine": "2-core CPU container",
            "python": platform.python_version(),
            "load_average_at_start": os.getloadavg(),
            "config": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
        }
        results |= {name: runs[name]() for name in cfg.sections}
        results["load_average_at_end"] = os.getloadavg()
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    part = cfg.out.with_suffix(".json.tmp")
    part.write_text(json.dumps(results, indent=2))
    os.replace(part, cfg.out)
    print(f"wrote {cfg.out}")
    return results


if __name__ == "__main__":
    main(tyro.cli(BenchConfig))
