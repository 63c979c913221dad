"""Index speed and recall on clustered synthetic vectors (the memory bank's search, paper §3.2).

For N vectors of dimension d drawn from a Gaussian mixture around ``--centres`` unit centres (then
L2-normalised, like the bank's memory vectors), builds each index kind of ``raea.bank.index`` and reports
build time, single-query latency (p50/p99 over ``--queries`` held-out queries, one at a time) and
recall@10 against exact search.

    .venv/bin/python benchmarks/bench_index.py --n 100000 --out /tmp/bench_index_100k.json
    .venv/bin/python benchmarks/bench_index.py --n 1000000 --out /tmp/bench_index_1m.json
"""

from __future__ import annotations

import argparse
import json
import time

import faiss
import numpy as np

from raea.bank.index import IndexConfig, build_index, exact_search, search


def clustered(n: int, d: int, centres: int, spread: float, rng: np.random.Generator) -> np.ndarray:
    """``n`` L2-normalised points around ``centres`` random unit centres (noise norm ~``spread``)."""
    c = rng.standard_normal((centres, d)).astype(np.float32)
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    out = np.empty((n, d), np.float32)
    for lo in range(0, n, 100_000):
        m = min(100_000, n - lo)
        lab = rng.integers(0, centres, m)
        x = c[lab] + rng.standard_normal((m, d)).astype(np.float32) * (spread / np.sqrt(d))
        out[lo : lo + m] = x / np.linalg.norm(x, axis=1, keepdims=True)
    return out


def latencies(fn, queries: np.ndarray) -> np.ndarray:
    """Per-query wall times (ms) of ``fn(q[None])`` for each query."""
    out = []
    for q in queries:
        t = time.perf_counter()
        fn(q[None])
        out.append((time.perf_counter() - t) * 1e3)
    return np.asarray(out)


def recall_at(ids: np.ndarray, truth: np.ndarray, k: int) -> float:
    hits = [len(set(a[:k]) & set(b[:k])) for a, b in zip(ids, truth, strict=True)]
    return float(np.mean(hits) / k)


def run_kind(kind: str, xb: np.ndarray, xq: np.ndarray, truth: np.ndarray, args) -> list[dict]:
    rows = []
    cfg = IndexConfig(kind=kind, hnsw_m=args.hnsw_m, hnsw_ef_construction=args.ef_construction)
    t = time.perf_counter()
    index = build_index(xb, cfg)
    build_s = time.perf_counter() - t
    sweep = {"flat": [None], "hnsw": args.ef_search, "ivf": args.nprobe}[kind]
    for p in sweep:
        cfg_p = cfg
        if kind == "hnsw":
            cfg_p = IndexConfig(kind=kind, hnsw_m=args.hnsw_m, hnsw_ef_search=p)
        elif kind == "ivf":
            cfg_p = IndexConfig(kind=kind, ivf_nprobe=p)
        nq = min(len(xq), args.flat_queries) if kind == "flat" else len(xq)
        lat = latencies(lambda q, c=cfg_p: search(index, xb, q, 10, c), xq[:nq])
        _, ids = search(index, xb, xq, 10, cfg_p)
        row = {
            "kind": kind,
            "param": p,
            "n": len(xb),
            "build_s": round(build_s, 2),
            "p50_ms": round(float(np.median(lat)), 3),
            "p99_ms": round(float(np.percentile(lat, 99)), 3),
            "iqr_ms": round(float(np.percentile(lat, 75) - np.percentile(lat, 25)), 3),
            "recall@10": round(recall_at(ids, truth, 10), 4),
            "queries_timed": nq,
        }
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--d", type=int, default=512)
    ap.add_argument("--centres", type=int, default=1000)
    ap.add_argument("--spread", type=float, default=1.0, help="noise norm relative to the unit centres")
    ap.add_argument("--queries", type=int, default=1000)
    ap.add_argument("--flat-queries", type=int, default=100, help="exact search is slow: time fewer")
    ap.add_argument("--kinds", default="flat,hnsw,ivf")
    ap.add_argument("--hnsw-m", type=int, default=32)
    ap.add_argument("--ef-construction", type=int, default=40)
    ap.add_argument("--ef-search", type=int, nargs="+", default=[16, 32, 64, 128])
    ap.add_argument("--nprobe", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    faiss.omp_set_num_threads(2)
    rng = np.random.default_rng(args.seed)
    t = time.perf_counter()
    data = clustered(args.n + args.queries, args.d, args.centres, args.spread, rng)
    xb, xq = data[: args.n], data[args.n :]
    truth = exact_search(xb, xq, 10)[1]
    print(f"data + ground truth: {time.perf_counter() - t:.1f} s", flush=True)
    rows = []
    for kind in args.kinds.split(","):
        rows += run_kind(kind, xb, xq, truth, args)
    meta = {"machine": "2-core CPU container", "args": vars(args), "faiss": faiss.__version__}
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"meta": meta, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
