"""Transfer validation: pretrained networks ranked by how they fine-tune on tasks left out of their pretraining.

The generalist comparison's settings cannot be chosen by the training tasks' validation error: networks
that fit the 45 training tasks better (more steps, more demos, a network that reads its memory) fine-tuned
no better, or worse, on the held-out tasks. This measures what the comparison measures, on training tasks
only, never on the evaluation starts: each candidate network (multi-task BC on the state, ``mtbc-state``'s
recipe) is pretrained with five training tasks left out (``--exclude-tasks``), fine-tuned on the first N
demos of each left-out task (``mtbc-state-ft``'s recipe: ``ft_steps`` at ``ft_lr``), and rolled out from
validation starts (the comparison's validation demos' collection seed, apart from every demo's start); per-task
BC on the same N demos (``bc-state``) is the reference. Every network, run and result is kept under
``--scratch`` and skipped when done; nothing is written to the comparison's work folder.

The candidates are the comparison's own ``mtbc-state`` (20 demos a training task) and ``mtbc-state-wide``
(50), whose order the evaluation knows (``mtbc-state-wide-ft`` - ``mtbc-state-ft``: -5.6 and -5.1 points at
N = 1 and 3): a validation that is to choose settings must first give that order.

    python benchmarks/transfer_validation.py --work out/generalist/cmp --scratch out/transfer-val \
        --out benchmarks/results/transfer_validation_state.json
"""

from __future__ import annotations

import argparse
import json
import time
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from anchor_validation import VALIDATION_TASKS

CANDIDATES = {"mtbc-state": "train", "mtbc-state-wide": "train-wide"}
"""Candidate network -> its pretraining demos under the comparison's ``WORK/demos``."""


def _pretrain(work: Path, out: Path, demos: str, exclude: str, seed: int, steps: int) -> None:
    from raea.eval.reproduce.generalist_presets import PRESETS, STATE
    from raea.train.commands import TrainCmd, run_training

    if (out / "train_summary.json").exists():
        return
    options: dict[str, Any] = {**PRESETS["paper"].gen, **STATE, "k": 0, "threads": 1}
    run_training(
        TrainCmd(
            demos=work / "demos" / demos,
            out=out,
            seed=seed,
            steps=steps,
            exclude_tasks=exclude,
            val_demos=work / "demos" / "val",
            method="mtbc-state",
            progress=False,
            **options,
        )
    )


def _fine_tune(demos: Path, out: Path, init: Path | None, seed: int) -> None:
    """``mtbc-state-ft``'s fine-tune of ``init`` on ``demos``, or (``init`` None) ``bc-state``'s training."""
    from raea.eval.reproduce.generalist_presets import PRESETS, STATE
    from raea.train.commands import TrainCmd, run_training

    if (out / "config.json").exists():
        return
    p = PRESETS["paper"]
    common: dict[str, Any] = {"seed": seed, "progress": False, "threads": 1}
    if init is None:
        cmd = TrainCmd(demos=demos, out=out, k=0, steps=p.task_steps, method="bc-state", **STATE, **common)
    else:
        cmd = TrainCmd(
            demos=demos,
            out=out,
            init=init,
            steps=p.ft_steps,
            lr=p.ft_lr,
            retrieval_scope="all",
            batch_size=int(p.gen.get("batch_size", 32)),
            checkpoint_every=p.ft_steps,
            method="mtbc-state-ft",
            **common,
        )
    run_training(cmd)


def _star(args: tuple) -> None:
    fn, *rest = args
    fn(*rest)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="the generalist comparison's work folder")
    ap.add_argument("--scratch", type=Path, required=True, help="where the networks, demos and runs go")
    ap.add_argument("--out", type=Path, required=True, help="the result (JSON)")
    ap.add_argument("--tasks", default=VALIDATION_TASKS, help="the training tasks left out, fine-tuned on")
    ap.add_argument("--demos", default="1,3", help="the N of the fine-tune, comma-separated")
    ap.add_argument("--rollouts", type=int, default=30, help="validation rollouts per task, N and method")
    ap.add_argument("--seed", type=int, default=0, help="the training seed")
    ap.add_argument("--steps", type=int, default=4000, help="pretraining steps (the comparison's)")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()

    from raea.datasets import open_dataset
    from raea.eval.rollout import rollout_from_seeds, validation_seeds
    from raea.sim.base import get_suite
    from raea.sim.collect import CollectCmd, run_collect

    spec = get_suite("metaworld")
    tasks = spec.resolve_tasks(a.tasks)
    ns = [int(n) for n in a.demos.split(",")]
    if not 1 <= a.rollouts <= 1000 or not all(1 <= n <= 20 for n in ns) or not 1 <= a.steps <= 100_000:
        raise SystemExit("--rollouts must be in 1..1000, every N in 1..20 and --steps in 1..100000")
    missing = [d for d in CANDIDATES.values() if not (a.work / "demos" / d / "meta" / "info.json").exists()]
    if missing:
        raise SystemExit(f"{a.work}/demos lacks {missing}: run the comparison's -wide methods first")
    t0 = time.time()
    nets = {c: a.scratch / "networks" / f"{c}-seed{a.seed}" for c in CANDIDATES}
    jobs = [(_pretrain, a.work, nets[c], d, ",".join(tasks), a.seed, a.steps) for c, d in CANDIDATES.items()]
    with get_context("spawn").Pool(a.workers) as pool:
        pool.map(_star, jobs, chunksize=1)
    print(f"pretrained ({time.time() - t0:.0f} s)", flush=True)
    demos = {(t, n): a.scratch / "demos" / f"{t}-{n}" for t in tasks for n in ns}
    for (t, n), d in demos.items():  # the first n demos of the training collection (the same seeds)
        if not (d / ".done").exists():
            cmd = CollectCmd(
                "metaworld", t, d, episodes=n, seed=spec.seed_bases.bank, workers=1, progress=False
            )
            if run_collect(cmd) != 0:
                raise SystemExit(f"collection of {t} x {n} failed")
            (d / ".done").write_text("")
    methods = {f"{c}-ft": nets[c] for c in CANDIDATES} | {"bc-state": None}
    runs = {(m, t, n): a.scratch / "runs" / f"{m}-{t}-{n}-seed{a.seed}" for m in methods for t, n in demos}
    jobs = [(_fine_tune, demos[t, n], run, methods[m], a.seed) for (m, t, n), run in runs.items()]
    with get_context("spawn").Pool(a.workers) as pool:
        pool.map(_star, jobs, chunksize=1)
    print(f"fine-tuned ({time.time() - t0:.0f} s)", flush=True)
    base = open_dataset(a.work / "demos" / "val").raea["fingerprint"]["seed"]
    starts = {t: validation_seeds(spec, t, a.rollouts, base) for t in tasks}
    outcomes: dict[str, dict[str, dict[str, list[bool]]]] = {}
    for (m, t, n), run in runs.items():
        recs = rollout_from_seeds(run, t, starts[t], workers=a.workers, task_in_bank=True)
        outcomes.setdefault(m, {}).setdefault(str(n), {})[t] = [bool(r.success) for r in recs]
        print(
            f"{m} {t} N={n}: {sum(outcomes[m][str(n)][t])}/{a.rollouts} ({time.time() - t0:.0f} s)",
            flush=True,
        )
    summary: dict[str, Any] = {}
    for n in map(str, ns):
        row: dict[str, Any] = {m: sum(sum(v) for v in outcomes[m][n].values()) for m in methods}
        for m in (x for x in methods if x != "bc-state"):
            for other in (x for x in methods if x != m):
                pairs = [
                    (x, y)
                    for t in tasks
                    for x, y in zip(outcomes[m][n][t], outcomes[other][n][t], strict=True)
                ]
                row[f"{m} vs {other}: won alone"] = [
                    sum(x and not y for x, y in pairs),
                    sum(y and not x for x, y in pairs),
                ]
        summary[n] = row
    result = {
        "tasks": tasks,
        "demos": ns,
        "rollouts": a.rollouts,
        "seed": a.seed,
        "steps": a.steps,
        "seed_base": base,
        "of": a.rollouts * len(tasks),
        "outcomes": outcomes,
        "summary": summary,
        "seconds": time.time() - t0,
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
