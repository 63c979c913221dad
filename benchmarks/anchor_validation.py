"""REGENT's anchoring lambda chosen by validation rollouts, never on the evaluation starts.

Per-task BC on the simulator state (``bc-state``'s recipe: ``--k 0 --cameras state``, per-task BC's
steps) is trained on the first N demos of each of five *training* tasks of the generalist comparison. It
sees no other task, so a training task is as new to it as a held-out one. Each run is then anchored to a
memory of its own N demos (``raea.eval.reproduce.generalist.anchored_run``: the same weights, a state bank
of the five tasks' N demos, retrieval restricted to the task) at every lambda of ``--lambdas``, and rolled
out from validation starts: those of the comparison's validation demos' collection seed, below the
evaluation seeds and apart from the demos' own starts (the leakage guard checks it). Nothing is written to
the comparison's work folder.

The lambdas are in the units of the comparison's memory: REGENT's weight is ``exp(-lambda * d / scale)``
with ``scale`` the bank's own distance scale, and the memory here (five tasks' N demos) is sparser than the
comparison's (45 tasks' 20 demos, then the new task's N), so each lambda is run here as
``lambda * scale_here / scale_there``: the same weight at the same distance. The rule fixed before any
rollout: the lambda with the most validation successes pooled over N (ties: the smaller), and "off"
(lambda 0 meaning no anchoring) competes as well.

    python benchmarks/anchor_validation.py --work out/generalist/cmp --scratch out/anchor-val \
        --out benchmarks/results/anchor_validation_state.json
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

VALIDATION_TASKS = "door-close-v3,drawer-open-v3,peg-insert-side-v3,pick-place-v3,window-close-v3"
"""The five training tasks the generalist's settings were validated on (BENCHMARKS.md)."""


def collect_first_demos(
    scratch: Path, tasks: list[str], ns: list[int], workers: int = 1
) -> dict[tuple[str, int], Path]:
    """The first n demos of each task's training collection (the same seeds) under ``scratch/demos``, once:
    a folder without its ``.done`` mark (a cut-off collection) is collected again from scratch."""
    from raea.sim.base import get_suite
    from raea.sim.collect import CollectCmd, run_collect

    spec = get_suite("metaworld")
    demos = {(t, n): scratch / "demos" / f"{t}-{n}" for t in tasks for n in ns}
    for (t, n), d in demos.items():
        if not (d / ".done").exists():
            shutil.rmtree(d, ignore_errors=True)
            cmd = CollectCmd(
                "metaworld", t, d, episodes=n, seed=spec.seed_bases.bank, workers=workers, progress=False
            )
            if run_collect(cmd) != 0:
                raise SystemExit(f"collection of {t} x {n} failed")
            (d / ".done").write_text("")
    return demos


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="the generalist comparison's work folder")
    ap.add_argument("--scratch", type=Path, required=True, help="where the demos, banks and runs go")
    ap.add_argument("--out", type=Path, required=True, help="the result (JSON)")
    ap.add_argument("--tasks", default=VALIDATION_TASKS)
    ap.add_argument("--demos", default="3,5", help="the N of the memory, comma-separated")
    ap.add_argument("--lambdas", default="0,0.85,1.7,3.4,6.8", help="0 = not anchored (the plain run)")
    ap.add_argument("--rollouts", type=int, default=20, help="validation rollouts per task, N and lambda")
    ap.add_argument("--seed", type=int, default=0, help="the BC runs' training seed")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()

    from raea.bank import MemoryBank
    from raea.bank.commands import BuildCmd, run_build
    from raea.datasets import open_dataset
    from raea.eval.reproduce.generalist import anchored_run
    from raea.eval.reproduce.generalist_presets import PRESETS, STATE
    from raea.eval.rollout import rollout_from_seeds, validation_seeds
    from raea.policy.scope import distance_scale
    from raea.sim.base import get_suite
    from raea.train.commands import TrainCmd, run_training

    spec, preset = get_suite("metaworld"), PRESETS["paper"]
    tasks = [t.strip() for t in a.tasks.split(",") if t.strip()]
    ns = [int(n) for n in a.demos.split(",")]
    lambdas = [float(x) for x in a.lambdas.split(",")]
    if not 1 <= a.rollouts <= 1000 or not all(1 <= n <= 20 for n in ns):
        raise SystemExit("--rollouts must be in 1..1000 and every N in 1..20")
    if not all(0.0 <= x <= 1000.0 for x in lambdas):
        raise SystemExit(f"--lambdas must be in 0..1000, got {lambdas}")
    val = open_dataset(a.work / "demos" / "val")
    base = val.raea["fingerprint"]["seed"]
    starts = {t: validation_seeds(spec, t, a.rollouts, base) for t in tasks}
    result: dict = {"tasks": tasks, "rollouts": a.rollouts, "seed_base": base, "by_n": {}}
    t0 = time.time()
    for n in ns:
        demos = {t: d for (t, _), d in collect_first_demos(a.scratch, tasks, [n], a.workers).items()}
        bank = a.scratch / "banks" / f"state-{n}"
        if not (bank / "manifest.json").exists():
            shutil.rmtree(bank, ignore_errors=True)
            run_build(
                BuildCmd(
                    source=tuple(demos.values()),
                    out=bank,
                    fragment_length=preset.fragment_length,
                    stride=preset.stride,
                    cameras=STATE["cameras"],
                    progress=False,
                )
            )
        there = distance_scale(MemoryBank.open(a.work / "banks" / f"train-state+heldout-{n}"))
        here = distance_scale(MemoryBank.open(bank))
        row: dict = {"scale_here": here, "scale_there": there, "lambdas": {}}
        for t in tasks:
            run = a.scratch / "runs" / f"bc-state-{t}-{n}-seed{a.seed}"
            if not (run / "config.json").exists():
                train = TrainCmd(
                    demos=demos[t],
                    out=run,
                    k=0,
                    steps=preset.task_steps,
                    seed=a.seed,
                    method="bc-state",
                    progress=False,
                    **STATE,
                )
                run_training(train)
        for lam in lambdas:
            per_task = {}
            for t in tasks:
                run = a.scratch / "runs" / f"bc-state-{t}-{n}-seed{a.seed}"
                if lam > 0:
                    anchored = a.scratch / "runs" / f"bc-state-anchor{lam:g}-{t}-{n}-seed{a.seed}"
                    anchored_run(run, anchored, lam * here / there, bank, t)
                    run = anchored
                recs = rollout_from_seeds(run, t, starts[t], workers=a.workers, task_in_bank=True)
                per_task[t] = sum(r.success for r in recs)
            row["lambdas"][f"{lam:g}"] = {"per_task": per_task, "successes": sum(per_task.values())}
            print(f"N={n} lambda={lam:g}: {per_task} ({time.time() - t0:.0f} s)", flush=True)
        result["by_n"][str(n)] = row
    pooled = {
        f"{lam:g}": sum(r["lambdas"][f"{lam:g}"]["successes"] for r in result["by_n"].values())
        for lam in lambdas
    }
    best = max(lambdas, key=lambda lam: (pooled[f"{lam:g}"], -lam))
    result |= {
        "pooled": pooled,
        "of": a.rollouts * len(tasks) * len(ns),
        "chosen": best,
        "seconds": time.time() - t0,
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({"pooled": pooled, "of": result["of"], "chosen": best}))


if __name__ == "__main__":
    main()
