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
N = 1 and 3): a validation that is to choose settings must first give that order. Tasks that per-task BC
solves always or never cannot give it; ``--screen`` finds the ones that can (per-task BC alone on every
training task, from starts no validation uses) and prints them for ``--tasks``. ``--extend`` adds fine-tune
recipes (:data:`RECIPES`, the comparison's methods of those names) to an earlier result, on its networks
and starts, so each is paired with what was run before.

    python benchmarks/transfer_validation.py --work out/generalist/cmp --scratch out/transfer-val \
        --out benchmarks/results/transfer_validation_state.json
    python benchmarks/transfer_validation.py --pool seed0.json,seed1.json --out pooled.json  # seeds pooled
    python benchmarks/transfer_validation.py --work out/generalist/cmp --scratch out/transfer-val \
        --extend seed0.json --recipes mtbc-state-ft-long --out seed0-long.json   # one more recipe
    python benchmarks/transfer_validation.py --screen --rollouts 10 --work out/generalist/cmp \
        --scratch out/transfer-val --out benchmarks/results/transfer_validation_screen.json
"""

from __future__ import annotations

import argparse
import json
import time
from hashlib import sha1
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from anchor_validation import VALIDATION_TASKS, collect_first_demos

CANDIDATES = {"mtbc-state": "train", "mtbc-state-wide": "train-wide"}
"""Candidate network -> its pretraining demos under the comparison's ``WORK/demos``."""
RECIPES = {"mtbc-state-ft-rehearse": "mtbc-state", "mtbc-state-ft-long": "mtbc-state"}
"""Fine-tune recipes besides ``mtbc-state-ft``'s, each the comparison's method of that name
(``--extend``: added to an earlier result) -> the candidate network they fine-tune."""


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


def _fine_tune(
    demos: Path,
    out: Path,
    init: Path | None,
    seed: int,
    method: str = "mtbc-state-ft",
    rehearse: Path | None = None,
) -> None:
    """``method``'s fine-tune of ``init`` on ``demos`` (``mtbc-state-ft`` or one of :data:`RECIPES`;
    ``rehearse``: the network's pretraining demos, for a recipe that rehearses them), or (``init`` None)
    ``bc-state``'s training."""
    from raea.eval.reproduce.generalist_presets import PRESETS, STATE, fine_tune_options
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
            retrieval_scope="all",
            batch_size=int(p.gen.get("batch_size", 32)),
            method=method,
            **fine_tune_options(p, method, rehearse),
            **common,
        )
    run_training(cmd)


def _star(args: tuple) -> None:
    fn, *rest = args
    fn(*rest)


SCREEN_START = 1000
"""The screen's rollouts start at this index of the validation starts: past any ``--rollouts``, never reused."""
SCREEN_BAND = (0.2, 0.6)
"""A task is informative when per-task BC's screen success, averaged over the N, lies in this band."""


def _pool_map(jobs: list[tuple], workers: int) -> None:
    with get_context("spawn").Pool(workers) as pool:
        pool.map(_star, jobs, chunksize=1)


def _roll(runs: dict[tuple[str, str, int], Path], starts: dict[str, list[int]], workers: int, t0: float):
    from raea.eval.rollout import rollout_from_seeds

    outcomes: dict[str, dict[str, dict[str, list[bool]]]] = {}
    for (m, t, n), run in runs.items():
        recs = rollout_from_seeds(run, t, starts[t], workers=workers, task_in_bank=True)
        hits = outcomes.setdefault(m, {}).setdefault(str(n), {})[t] = [bool(r.success) for r in recs]
        print(f"{m} {t} N={n}: {sum(hits)}/{len(hits)} ({time.time() - t0:.0f} s)", flush=True)
    return outcomes


def screen(a: argparse.Namespace, ns: list[int], t0: float) -> dict[str, Any]:
    """Per-task BC alone on every training task, from starts no validation uses: which tasks inform.

    A task at BC's ceiling or floor cannot tell two pretrained networks apart; the rule (fixed before any
    screen ran) keeps the tasks whose BC success, averaged over the N, lies in :data:`SCREEN_BAND`, and
    takes the five nearest the band's middle (ties in task order).
    """
    from raea.datasets import open_dataset
    from raea.eval.reproduce.generalist_presets import PRESETS
    from raea.eval.rollout import validation_seeds
    from raea.sim.base import get_suite

    spec = get_suite("metaworld")
    tasks = spec.resolve_tasks(PRESETS["paper"].train_tasks)
    demos = collect_first_demos(a.scratch, tasks, ns)
    runs = {("bc-state", t, n): a.scratch / "runs" / f"bc-state-{t}-{n}-seed{a.seed}" for t, n in demos}
    _pool_map([(_fine_tune, demos[t, n], run, None, a.seed) for (_, t, n), run in runs.items()], a.workers)
    print(f"trained ({time.time() - t0:.0f} s)", flush=True)
    base = open_dataset(a.work / "demos" / "val").raea["fingerprint"]["seed"]
    end = SCREEN_START + a.rollouts
    starts = {t: validation_seeds(spec, t, end, base)[SCREEN_START:] for t in tasks}
    outcomes = _roll(runs, starts, a.workers, t0)["bc-state"]
    rate = {t: sum(sum(outcomes[str(n)][t]) for n in ns) / (len(ns) * a.rollouts) for t in tasks}
    lo, hi = SCREEN_BAND
    inside = [t for t in tasks if lo <= rate[t] <= hi]
    chosen = sorted(inside, key=lambda t: (abs(rate[t] - (lo + hi) / 2), tasks.index(t)))[:5]
    return {
        "screen": True,
        "demos": ns,
        "rollouts": a.rollouts,
        "seed": a.seed,
        "seed_base": base,
        "starts_from": SCREEN_START,
        "band": list(SCREEN_BAND),
        "rate": rate,
        "outcomes": outcomes,
        "chosen": ",".join(sorted(chosen, key=tasks.index)),
        "seconds": time.time() - t0,
    }


def validate(a: argparse.Namespace, ns: list[int], t0: float) -> dict[str, Any]:
    from raea.datasets import open_dataset
    from raea.eval.rollout import validation_seeds
    from raea.sim.base import get_suite

    spec = get_suite("metaworld")
    tasks = spec.resolve_tasks(a.tasks)
    missing = [d for d in CANDIDATES.values() if not (a.work / "demos" / d / "meta" / "info.json").exists()]
    if missing:
        raise SystemExit(f"{a.work}/demos lacks {missing}: run the comparison's -wide methods first")
    # networks pretrained without other tasks are other networks, and so are their fine-tunes
    default = tasks == spec.resolve_tasks(VALIDATION_TASKS)
    tag = "" if default else "-" + sha1(",".join(tasks).encode()).hexdigest()[:8]
    nets = {c: a.scratch / "networks" / f"{c}-seed{a.seed}{tag}" for c in CANDIDATES}
    jobs = [(_pretrain, a.work, nets[c], d, ",".join(tasks), a.seed, a.steps) for c, d in CANDIDATES.items()]
    _pool_map(jobs, a.workers)
    print(f"pretrained ({time.time() - t0:.0f} s)", flush=True)
    demos = collect_first_demos(a.scratch, tasks, ns)
    methods = {f"{c}-ft": nets[c] for c in CANDIDATES} | {"bc-state": None}
    earlier: dict[str, Any] = {}
    if a.extend is not None:  # the earlier result's methods are kept, the recipes added on the same starts
        earlier = json.loads(a.extend.read_text())
        if (earlier["tasks"], earlier["seed"], earlier["demos"]) != (tasks, a.seed, ns):
            raise SystemExit(f"--extend {a.extend}: another task set, seed or N")
        wanted = a.recipes.split(",") if a.recipes else list(RECIPES)
        unknown = sorted(set(wanted) - set(RECIPES))
        if unknown:
            raise SystemExit(f"--recipes {unknown}: not in {list(RECIPES)}")
        methods = {r: nets[RECIPES[r]] for r in wanted if r not in earlier["outcomes"]}
    rehearse = a.work / "demos" / CANDIDATES["mtbc-state"]
    runs = {
        (m, t, n): a.scratch / "runs" / f"{m}-{t}-{n}-seed{a.seed}{tag if methods[m] else ''}"
        for m in methods
        for t, n in demos
    }
    _pool_map(
        [
            (
                _fine_tune,
                demos[t, n],
                run,
                methods[m],
                a.seed,
                m if m in RECIPES else "mtbc-state-ft",
                rehearse,
            )
            for (m, t, n), run in runs.items()
        ],
        a.workers,
    )
    print(f"fine-tuned ({time.time() - t0:.0f} s)", flush=True)
    base = open_dataset(a.work / "demos" / "val").raea["fingerprint"]["seed"]
    starts = {t: validation_seeds(spec, t, a.rollouts, base) for t in tasks}
    outcomes = earlier.get("outcomes", {}) | _roll(runs, starts, a.workers, t0)
    result = {
        "tasks": tasks,
        "demos": ns,
        "rollouts": a.rollouts,
        "seed": a.seed,
        "steps": a.steps,
        "seed_base": base,
        "of": a.rollouts * len(tasks),
        "outcomes": outcomes,
        "seconds": time.time() - t0 + earlier.get("seconds", 0.0),
    }
    return result | {"summary": pool([result])}


def pool(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Results pooled (seeds of one task set, or several task sets): each paired difference, its interval
    and McNemar's p."""
    from raea.eval.stats import mcnemar_exact, paired_difference_interval

    keys = {(tuple(r["demos"]), r["rollouts"], r["steps"]) + tuple(r["outcomes"]) for r in results}
    runs = {(tuple(r["tasks"]), r["seed"]) for r in results}
    if len(keys) != 1 or len(runs) != len(results):
        raise SystemExit(
            f"--pool takes one N, rollouts, steps and methods, no (tasks, seed) twice, got {keys}"
        )
    methods = list(results[0]["outcomes"])
    tasks = list(dict.fromkeys(t for r in results for t in r["tasks"]))
    out: dict[str, Any] = {"seeds": sorted({r["seed"] for r in results}), "tasks": tasks}
    for n in map(str, results[0]["demos"]):
        cell = {m: [x for r in results for t in r["tasks"] for x in r["outcomes"][m][n][t]] for m in methods}
        row: dict[str, Any] = {m: f"{sum(v)}/{len(v)}" for m, v in cell.items()}
        for i, m in enumerate(methods):
            for other in methods[i + 1 :]:
                a, b = cell[m], cell[other]
                only_a = sum(x and not y for x, y in zip(a, b, strict=True))
                only_b = sum(y and not x for x, y in zip(a, b, strict=True))
                both = sum(x and y for x, y in zip(a, b, strict=True))
                lo, hi = paired_difference_interval(both, only_a, only_b, len(a) - both - only_a - only_b)
                d = (only_a - only_b) / len(a)
                row[f"{m} - {other}"] = (
                    f"{100 * d:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] "
                    f"({only_a} / {only_b}, p = {mcnemar_exact(only_a, only_b):.3g})"
                )
        out[n] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, help="the generalist comparison's work folder")
    ap.add_argument("--scratch", type=Path, help="where the networks, demos and runs go")
    ap.add_argument("--out", type=Path, required=True, help="the result (JSON)")
    ap.add_argument("--pool", default="", help="comma-separated results of seeds to pool (nothing is run)")
    ap.add_argument("--tasks", default=VALIDATION_TASKS, help="the training tasks left out, fine-tuned on")
    ap.add_argument(
        "--extend", type=Path, help="an earlier result: add RECIPES' fine-tunes to it (same starts)"
    )
    ap.add_argument("--recipes", default="", help="with --extend: which RECIPES to add (default: all)")
    ap.add_argument("--screen", action="store_true", help="per-task BC on every training task: pick --tasks")
    ap.add_argument("--demos", default="1,3", help="the N of the fine-tune, comma-separated")
    ap.add_argument("--rollouts", type=int, default=30, help="validation rollouts per task, N and method")
    ap.add_argument("--seed", type=int, default=0, help="the training seed")
    ap.add_argument("--steps", type=int, default=4000, help="pretraining steps (the comparison's)")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    ns = [int(n) for n in a.demos.split(",")]
    if not 1 <= a.rollouts <= 1000 or not all(1 <= n <= 20 for n in ns) or not 1 <= a.steps <= 100_000:
        raise SystemExit("--rollouts must be in 1..1000, every N in 1..20 and --steps in 1..100000")
    t0 = time.time()
    if a.pool:
        result = pool([json.loads(Path(f).read_text()) for f in a.pool.split(",")])
    elif a.work is None or a.scratch is None:
        raise SystemExit("--work and --scratch are needed unless --pool")
    else:
        result = screen(a, ns, t0) if a.screen else validate(a, ns, t0)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k not in ("outcomes", "rate")}, indent=1))


if __name__ == "__main__":
    main()
