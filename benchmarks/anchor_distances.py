"""How far a bank's fragments are from their task's other demonstrations, in the units of REGENT's rule.

For up to ``--samples`` fragments of each task of a bank, the distance ``d = 1 - cos`` of its observation
vector to the nearest fragment of the same task from another episode (what a training sample of the
generalist retrieves first), divided by the bank's distance scale (``raea.policy.scope.distance_scale``,
the scale ``raea train --anchor-training`` uses). Prints the quantiles of ``d / scale``, the weight
``exp(-lambda * d / scale)`` that the median gets for a few lambdas, and the lambda that gives the median
fragment half the weight (``ln 2 / median``): the rule by which the generalist's ``gen-interp`` lambda
was chosen, on the training tasks' bank, never on evaluation rollouts.

    python benchmarks/anchor_distances.py --bank out/generalist/cmp/banks/train \
        --out benchmarks/results/anchor_distances.json
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from raea.bank import MemoryBank
from raea.policy.scope import distance_scale


def task_distances(bank: MemoryBank, samples: int, seed: int) -> dict[str, np.ndarray]:
    """Task -> ``(n,)`` distances of up to ``samples`` of its fragments to the nearest fragment of the same
    task from another episode."""
    rng = np.random.default_rng(seed)
    tasks = bank.column("task")
    out = {}
    for task in sorted(set(tasks.tolist())):
        rows = np.flatnonzero(tasks == task)
        pay = bank.payload(rows)
        obs = pay["obs_vec"] / np.maximum(np.linalg.norm(pay["obs_vec"], axis=1, keepdims=True), 1e-12)
        pick = rng.choice(len(rows), size=min(samples, len(rows)), replace=False)
        sims = obs[pick] @ obs.T
        episodes = pay["episode_id"]
        sims[episodes[pick, None] == episodes[None, :]] = -np.inf
        best = sims.max(axis=1)
        out[task] = 1.0 - best[np.isfinite(best)]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bank", type=Path, required=True)
    ap.add_argument("--samples", type=int, default=200, help="fragments per task (1..100000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if not 1 <= args.samples <= 100_000:
        raise SystemExit(f"--samples must be in 1..100000, got {args.samples}")
    bank = MemoryBank.open(args.bank)
    scale = distance_scale(bank)
    per_task = task_distances(bank, args.samples, args.seed)
    ratios = np.concatenate([d / scale for d in per_task.values()])
    q = {f"p{p}": float(np.percentile(ratios, p)) for p in (10, 25, 50, 75, 90)}
    median = q["p50"]
    result = {
        "bank": str(args.bank),
        "fragments": len(bank),
        "tasks": len(per_task),
        "scale": scale,
        "d_over_scale": q,
        "median_weight": {str(lam): math.exp(-lam * median) for lam in (0.5, 1.0, 2.0, 5.0, 10.0)},
        "lambda_half_weight_at_median": math.log(2.0) / max(median, 1e-12),
        "per_task_median": {t: float(np.median(d) / scale) for t, d in per_task.items()},
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
