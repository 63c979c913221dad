"""End-to-end latency of ``RAEAPolicy.select_action`` (paper §3, run time): two cameras encoded by the real
EfficientNet-Lite0 (ONNX), retrieval from a 100k-fragment memory bank, the default-size generator.

The bank holds synthetic payloads and clustered synthetic memory vectors (built once with the bank's own
writer and the real encoders' identity, cached at ``--bank``); the policy's weights are random (latency
does not depend on them). With ``n_action_steps = 1`` every call encodes, retrieves and runs the generator
(the worst case); the chunked queue (``n_action_steps = H``) is reported too.

Cluster spread of the synthetic memory vectors is chosen so that neighbours are below the retriever's 0.9
diversity threshold (tighter clusters make the diversity rule refetch many times, an artefact).

Example:
  .venv/bin/python benchmarks/bench_select_action.py --steps 500 --threads 1 --out /tmp/bench/select_action.json
"""

from __future__ import annotations

import os

# numpy's BLAS threads spin-wait on a busy 2-core machine: a (1, 1280) @ (1280, 512) projection took 12 ms
# with the default threads and 0.2 ms with one (measured); set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import json
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro
from tqdm.auto import tqdm

from raea.policy.configuration_raea import RAEAConfig
from raea.policy.modeling_raea import RAEAGenerator
from raea.policy.normalize import compute_normalizer
from raea.policy.policy import RAEAPolicy
from raea.schema import MAX_DIM, EmbodimentSpec, Fragment

EMB = EmbodimentSpec("sawyer-bench", ("dx", "dy", "dz", "grip"), ("x", "y", "z", "g"))
CAMERAS = ("corner", "topview")


@dataclass(frozen=True)
class Bench:
    """select_action latency benchmark."""

    steps: int = 500
    fragments: int = 100_000
    bank: Path = Path("/tmp/bench/bank_synthetic_100k_v2")
    demos: Path | None = None  # frames to feed (default: random 128x128 images)
    size: int = 128
    threads: int = 2
    out: Path | None = None


def build_synthetic_bank(root: Path, encoder: object, n: int, L: int = 8, per_segment: int = 10_000) -> None:
    """A bank of ``n`` fragments with synthetic payloads and clustered memory vectors."""
    from raea.bank.build import BuildConfig
    from raea.bank.writer import BankWriter, EpisodeInfo

    rng = np.random.default_rng(0)
    writer = BankWriter(root, encoder, BuildConfig(fragment_length=L, stride=L), list(CAMERAS))
    try:
        if writer.manifest["vectors"]["rows"] >= n and writer.manifest.get("complete"):
            return
        dim = writer.manifest["dim"]
        centres = rng.standard_normal((256, dim)).astype(np.float32)
        instr_p = rng.standard_normal((64, 384)).astype(np.float32)
        obs_p = np.abs(rng.standard_normal((64, 1280))).astype(np.float32)
        amask = np.zeros(MAX_DIM, bool)
        amask[:4] = True
        for lo in tqdm(range(0, n, per_segment), desc="synthetic bank"):
            m = min(per_segment, n - lo)
            proto = rng.integers(0, 64, m)
            frags = [
                Fragment(
                    "synthetic",
                    f"syn/{(lo + i) // 20:07d}",
                    f"task-{(lo + i) // 20 % 45}",
                    EMB.name,
                    (lo + i) % 20 * L,
                    L,
                    "do a task",
                    {},
                    np.zeros((L, MAX_DIM), np.float32),
                    amask,
                    np.zeros((L, MAX_DIM), np.float32),
                    amask,
                    np.ones(L, bool),
                )
                for i in range(m)
            ]
            mem = centres[rng.integers(0, 256, m)] + 0.6 * rng.standard_normal((m, dim)).astype(np.float32)
            mem /= np.linalg.norm(mem, axis=1, keepdims=True)
            eps = [
                EpisodeInfo("synthetic", f"syn/{e:07d}", f"syn-{e:07d}", EMB)
                for e in sorted({(lo + i) // 20 for i in range(m)})
            ]
            keys = [f"syn-{(lo + i) // 20:07d}" for i in range(m)]
            writer.commit(frags, keys, (instr_p[proto], obs_p[proto], mem), eps, {})
        writer.finish()
    finally:
        writer.close()


def frames(cfg: Bench) -> list[dict[str, np.ndarray]]:
    if cfg.demos is None:
        rng = np.random.default_rng(1)
        return [
            {c: rng.integers(0, 256, (cfg.size, cfg.size, 3), dtype=np.uint8) for c in CAMERAS}
            for _ in range(50)
        ]
    from raea.datasets import LeRobotDataset

    ep = LeRobotDataset(cfg.demos).load_episode(0, cameras=list(CAMERAS))
    return [{c: ep.images[c][t] for c in CAMERAS} for t in range(ep.length)]


def _pct(xs: list[float]) -> dict[str, float]:
    s = sorted(xs)
    return {
        "p50_ms": 1e3 * statistics.median(s),
        "p99_ms": 1e3 * s[min(len(s) - 1, int(0.99 * len(s)))],
        "mean_ms": 1e3 * statistics.fmean(s),
        "min_ms": 1e3 * s[0],
        "max_ms": 1e3 * s[-1],
    }


def time_policy(
    policy: RAEAPolicy, obs: list[dict[str, np.ndarray]], steps: int, proprio: np.ndarray
) -> list[float]:
    times = []
    policy.reset()
    for t in tqdm(range(steps + 10), desc=f"select_action n_action_steps={policy.n_action_steps}"):
        o = {"images": obs[t % len(obs)], "proprio": proprio, "instruction": "open the drawer"}
        t0 = time.perf_counter()
        policy.select_action(o)
        if t >= 10:  # warm-up excluded
            times.append(time.perf_counter() - t0)
    return times


def main() -> None:
    cfg = tyro.cli(Bench)
    torch.set_num_threads(cfg.threads)
    from raea.bank import MemoryBank, Retriever, RetrieverConfig
    from raea.encoders import load_encoders

    encoder = load_encoders(("text", "image"))
    t0 = time.perf_counter()
    build_synthetic_bank(cfg.bank, encoder, cfg.fragments)
    bank = MemoryBank.open(cfg.bank)
    build_s = time.perf_counter() - t0
    gcfg = RAEAConfig(
        k=4, fragment_length=bank.fragment_length, chunk=4, n_cameras=2, image_tokens=(cfg.size // 32) ** 2
    )
    torch.manual_seed(0)
    generator = RAEAGenerator(gcfg)
    mask = np.zeros(MAX_DIM, bool)
    mask[:4] = True
    rows = np.random.default_rng(0).standard_normal((100, MAX_DIM)) * mask
    norm = compute_normalizer({EMB.name: {"action": (rows, mask), "proprio": (rows, mask)}})
    retriever = Retriever(bank, encoder, RetrieverConfig(k=4))
    obs = frames(cfg)
    proprio = np.zeros(4, np.float32)
    result: dict = {
        "machine": "2-core CPU container",
        "bank_fragments": len(bank),
        "bank_ready_s": build_s,
        "index": bank.manifest["index"]["kind"],
        "steps": cfg.steps,
        "image_size": cfg.size,
    }
    for n_steps in (1, gcfg.chunk):
        policy = RAEAPolicy(generator, norm, EMB, list(CAMERAS), encoder, retriever, n_action_steps=n_steps)
        result[f"n_action_steps={n_steps}"] = _pct(time_policy(policy, obs, cfg.steps, proprio))
    # breakdown of one full step
    policy = RAEAPolicy(generator, norm, EMB, list(CAMERAS), encoder, retriever, n_action_steps=1)
    parts: dict[str, list[float]] = {"encode_images": [], "retrieve": [], "generator": []}
    instr = policy._instruction_vector("open the drawer")
    for t in range(200):
        a = time.perf_counter()
        pooled, tokens = policy._observation_features(obs[t % len(obs)])
        b = time.perf_counter()
        ret = policy._retrieve(instr, pooled.mean(axis=0), t == 0, None)
        c = time.perf_counter()
        batch = {
            "obs_tokens": tokens[None],
            "instr_vec": instr[None],
            "proprio": np.zeros((1, 9), np.float32),
            "proprio_mask": mask[None],
            **ret,
        }
        with torch.no_grad():
            generator.predict({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()})
        d = time.perf_counter()
        for key, (x, y) in zip(parts, ((a, b), (b, c), (c, d)), strict=True):
            parts[key].append(y - x)
    result["breakdown"] = {k: _pct(v[10:]) for k, v in parts.items()}
    text = json.dumps(result, indent=2)
    print(text)
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        cfg.out.write_text(text)


if __name__ == "__main__":
    main()
