"""How well the state encoder's inner product ranks like L2 distance, on real demonstrations.

REGENT retrieves by the L2 distance between simulator states; raea's bank searches by inner product over
the state encoder's random Fourier features (:class:`raea.encoders.StateEncoder`). For random frames of
the training demos, the memory is the frames of ``--memory`` other demos of the same task (a new task's
memory of N demos); the benchmark compares the frame the encoder ranks first with the nearest frame by
L2: how often they are the same frame, and the ratio of their distances (1 = as near as the nearest).
Each row is one choice of length scales.

    .venv/bin/python benchmarks/bench_state_retrieval.py --demos out/generalist/cmp/demos/train --memory 1
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict

import numpy as np

from raea.datasets import open_dataset
from raea.encoders import StateEncoder
from raea.schema import STATE_VIEW

SCALES = [
    ((0.05, 0.2), 512),
    ((0.05, 0.2, 0.8), 510),
    ((0.03, 0.1, 0.3, 1.0), 512),
    ((0.02, 0.05, 0.2, 0.8), 512),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", required=True, help="a dataset that stores observation.environment_state")
    ap.add_argument("--memory", type=int, default=1, help="other demos of the task in the memory")
    ap.add_argument("--queries", type=int, default=10, help="query frames per task")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    ds = open_dataset(args.demos)
    by_task: dict[str, list[np.ndarray]] = defaultdict(list)
    for i in range(len(ds)):
        ep = ds.load_episode(i, cameras=[STATE_VIEW])
        by_task[ep.task].append(ep.view(STATE_VIEW))
    rng = np.random.default_rng(args.seed)
    queries = []  # (query state, memory states) per query, the same for every choice of scales
    for demos in by_task.values():
        if len(demos) <= args.memory:
            continue
        for _ in range(args.queries):
            i = int(rng.integers(len(demos)))
            others = rng.choice([j for j in range(len(demos)) if j != i], args.memory, replace=False)
            queries.append(
                (demos[i][rng.integers(len(demos[i]))], np.concatenate([demos[j] for j in others]))
            )
    rows = []
    for scales, dim in SCALES:
        enc = StateEncoder(int(ds.features["observation.environment_state"]["shape"][0]), dim, scales)
        same, ratio = [], []
        for q, memory in queries:
            d = np.linalg.norm(memory - q, axis=1)
            first = int(np.argmax(enc.encode(memory) @ enc.encode(q[None])[0]))
            same.append(first == int(np.argmin(d)))
            ratio.append(d[first] / max(float(d.min()), 1e-9))
        rows.append(
            {
                "length_scales": list(scales),
                "dim": dim,
                "queries": len(queries),
                "same_frame": round(float(np.mean(same)), 3),
                "distance_ratio_p50": round(float(np.median(ratio)), 3),
                "distance_ratio_p90": round(float(np.percentile(ratio, 90)), 3),
            }
        )
        print(json.dumps(rows[-1]))


if __name__ == "__main__":
    main()
