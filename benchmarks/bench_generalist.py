"""The generalist's run-time budgets on a 100k-fragment memory bank: ``bank add`` of one episode, a
retrieval query restricted to one task (the task filter), and closed-loop control (``select_action``).

The bank holds synthetic payloads and clustered memory vectors of 45 tasks (built once with the bank's
own writer under the real encoders' identity, cached at ``--bank``, as in ``bench_select_action.py``);
each timed ``bank add`` appends one real-shaped episode (150 steps, two 128² cameras, encoded by the real
encoders) to a copy of it. Control uses the generalist's network shape (pooled image tokens, d_model 128,
2 layers per stage) with random weights (latency does not depend on them) and the task filter.

Example:
  .venv/bin/python benchmarks/bench_generalist.py --out benchmarks/results/generalist_budgets.json
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # see bench_select_action.py

import json
import shutil
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_select_action import CAMERAS, EMB, build_synthetic_bank  # noqa: E402

from raea.device import describe_machine  # noqa: E402


@dataclass(frozen=True)
class Bench:
    """Generalist budgets: bank add, filtered query, closed-loop control."""

    fragments: int = 100_000
    bank: Path = Path("/tmp/bench/bank_synthetic_100k_v3")
    adds: int = 5
    queries: int = 1000
    steps: int = 300
    threads: int = 2
    out: Path | None = None


def _pct(xs: list[float]) -> dict[str, float]:
    s = sorted(xs)
    return {
        "p50_ms": 1e3 * statistics.median(s),
        "p90_ms": 1e3 * s[min(len(s) - 1, int(0.9 * len(s)))],
        "min_ms": 1e3 * s[0],
        "max_ms": 1e3 * s[-1],
        "n": len(s),
    }


class _Episodes:
    """``n`` one-episode sources of 150 steps with random 128² frames (an EpisodeSource of one episode)."""

    def __init__(self, k: int) -> None:
        from raea.schema import Episode

        rng = np.random.default_rng(100 + k)
        self.cameras = list(CAMERAS)
        self.episode = Episode(
            "bench-add",
            EMB,
            f"new-task/{k:06d}",
            "new-task",
            ["do the new task"],
            {c: rng.integers(0, 256, (150, 128, 128, 3), dtype=np.uint8) for c in CAMERAS},
            rng.standard_normal((150, 4)).astype(np.float32),
            rng.standard_normal((150, 4)).astype(np.float32),
        )

    def __len__(self) -> int:
        return 1

    def episode_meta(self, i: int) -> dict:
        e = self.episode
        return {"source": e.source, "episode_id": e.episode_id, "task": e.task, "length": e.length}

    def episode_key(self, i: int) -> str:
        return f"bench-add:{self.episode.episode_id}"

    def load_episode(self, i: int, cameras=None, images: bool = True):  # noqa: ANN001
        return self.episode


def bench_add(cfg: Bench, encoder: object) -> dict:
    from raea.bank import add_episodes

    copy = cfg.bank.with_name(cfg.bank.name + "-add")
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(cfg.bank, copy)
    times = []
    try:
        for k in range(cfg.adds):
            t0 = time.perf_counter()
            add_episodes(copy, [("bench-add", _Episodes(k))], encoder, progress=False)
            times.append(time.perf_counter() - t0)
    finally:
        shutil.rmtree(copy, ignore_errors=True)
    return _pct(times)


def bench_query(cfg: Bench, bank: object, retriever: object) -> dict:
    from raea.bank import Filter

    rng = np.random.default_rng(3)
    queries = rng.standard_normal((cfg.queries, bank.dim)).astype(np.float32)  # type: ignore[attr-defined]
    queries /= np.linalg.norm(queries, axis=1, keepdims=True)
    out = {}
    for name, include in (("task_filter", Filter(tasks=frozenset({"task-7"}))), ("no_filter", None)):
        raw, full = [], []
        for q in queries:
            t0 = time.perf_counter()
            bank.search(q[None], 4, include=include)  # type: ignore[attr-defined]
            t1 = time.perf_counter()
            retriever.retrieve(q[None], include=include)  # type: ignore[attr-defined]
            t2 = time.perf_counter()
            raw.append(t1 - t0)
            full.append(t2 - t1)
        out[name] = {"bank_search_k4": _pct(raw), "retriever_k4_diversity": _pct(full)}
    return out


def bench_control(cfg: Bench, bank: object, encoder: object) -> dict:
    from raea.bank import Retriever, RetrieverConfig
    from raea.policy.configuration_raea import RAEAConfig
    from raea.policy.modeling_raea import RAEAGenerator
    from raea.policy.normalize import compute_normalizer
    from raea.policy.policy import RAEAPolicy
    from raea.run import RunConfig
    from raea.schema import MAX_DIM

    gcfg = RAEAConfig(
        d_model=128,
        main_layers=2,
        retrieved_layers=2,
        post_layers=2,
        k=4,
        fragment_length=bank.fragment_length,  # type: ignore[attr-defined]
        chunk=4,
        n_cameras=2,
        image_tokens=1,
    )
    torch.manual_seed(0)
    generator = RAEAGenerator(gcfg)
    mask = np.zeros(MAX_DIM, bool)
    mask[:4] = True
    rows = np.random.default_rng(0).standard_normal((100, MAX_DIM)) * mask
    norm = compute_normalizer({EMB.name: {"action": (rows, mask), "proprio": (rows, mask)}})
    retriever = Retriever(bank, encoder, RetrieverConfig(k=4))  # type: ignore[arg-type]
    run = RunConfig("raea", extra={"tokens": "pooled", "retrieval_scope": "task"})
    rng = np.random.default_rng(1)
    frames = [{c: rng.integers(0, 256, (128, 128, 3), dtype=np.uint8) for c in CAMERAS} for _ in range(50)]
    out = {}
    for n_steps in (1, gcfg.chunk):
        policy = RAEAPolicy(
            generator, norm, EMB, list(CAMERAS), encoder, retriever, run=run, n_action_steps=n_steps
        )
        times = []
        for t in range(cfg.steps + 10):
            obs = {
                "images": frames[t % 50],
                "proprio": np.zeros(4, np.float32),
                "instruction": "do it",
                "task": "task-7",
            }
            t0 = time.perf_counter()
            policy.select_action(obs)
            if t >= 10:
                times.append(time.perf_counter() - t0)
        out[f"n_action_steps={n_steps}"] = _pct(times)
    return out


def main() -> None:
    cfg = tyro.cli(Bench)
    torch.set_num_threads(cfg.threads)
    from raea.bank import MemoryBank, Retriever, RetrieverConfig
    from raea.encoders import load_encoders

    encoder = load_encoders(("text", "image"))
    build_synthetic_bank(cfg.bank, encoder, cfg.fragments)
    bank = MemoryBank.open(cfg.bank)
    retriever = Retriever(bank, encoder, RetrieverConfig(k=4))
    result = {
        "machine": describe_machine(),
        "load_average": os.getloadavg()[0],
        "bank_fragments": len(bank),
        "index": bank.manifest["index"]["kind"],
        "bank_add_one_episode": bench_add(cfg, encoder),
        "query": bench_query(cfg, bank, retriever),
        "control": bench_control(cfg, bank, encoder),
    }
    text = json.dumps(result, indent=2)
    print(text)
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        cfg.out.write_text(text)


if __name__ == "__main__":
    main()
