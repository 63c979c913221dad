"""Why does (or doesn't) retrieval help on Meta-World? The measurements behind issue 5's answer.

Five subcommands; the first four on held-out demonstrations of the evaluated tasks or their starts (collected with their
own seed base, disjoint from the training demos and far below the evaluation seeds; never evaluation rollouts):

``content``: what the retrieved fragments carry, without any training. For every frame of the held-out
demos, the bank is queried as the policy would (query modes both / text / image, diversity rule 0.9 or
off) and the retrieved fragments' first H actions are compared with the frame's true next H actions
(MSE in raw action units, Meta-World actions lie in [-1, 1]). References: random bank fragments, the
training demos' mean action, and the nearest same-task frame of the training demos by image feature
(what a same-task memory could offer); the last two also in the normalised units of ``val_mse`` (the
demos' stats), to compare with trained policies. Also: which bank tasks are retrieved.

``variants``: trains BC (k = 0) and RAEA variants on the training demos of each task with
``raea train --val-demos`` and tabulates the held-out action-chunk MSE (``val_mse_raw``, raw action units;
runs trained before that metric existed are re-validated with ``raea validate``). Variants:
``--diversity``, ``--query``, ``--cross-attention literal``, ``--instruction text+audio``, and a
"same-task bank" (the bank is the task's own larger demo set; own episode excluded in training), which
tells whether the fusion can use relevant fragments when they exist; ``--fusion-gate`` (the fusion starts
closed, as plain BC); ``--fragment-dropout 0.5`` (each retrieved fragment emptied with p = 0.5 in
training); and the observation modalities ``--observation image+pointcloud|image+video`` (the point-cloud
variant reads ``demos/<task>-<n>-pointcloud`` and ``<val>/<task>-pointcloud``: the same episodes collected
again with ``--pointcloud``).

``paper-runs``: the held-out error of the reproduce run's own RAEA and BC runs next to their (already
finished) evaluation cells: does the error rank policies as rollouts do? Reads the evaluation, chooses nothing.

``val-rollouts``: rolls trained variant runs out from the same validation starts of each task
(:func:`raea.eval.validation_seeds`) and tabulates successes with Wilson intervals.

``starts``: how much of an evaluation rollout's outcome its start decides, from the paper run's finished
cells (read after the fact; nothing is chosen on them).

    .venv/bin/python benchmarks/bench_retrieval_help.py content --work out/reproduce-metaworld-paper \\
        --val out/val --out benchmarks/results/retrieval_help_content.json
    .venv/bin/python benchmarks/bench_retrieval_help.py variants --work out/reproduce-metaworld-paper \\
        --val out/val --tasks assembly-v3,button-press-topdown-v3,hammer-v3 --steps 2000 \\
        --out benchmarks/results/retrieval_help_variants.json
    .venv/bin/python benchmarks/bench_retrieval_help.py paper-runs --work out/reproduce-metaworld-paper \\
        --val out/val --out benchmarks/results/retrieval_help_paper_runs.json
    .venv/bin/python benchmarks/bench_retrieval_help.py val-rollouts --arms bc=out/retrieval-help/bc,raea=out/retrieval-help/raea \\
        --tasks assembly-v3,button-press-topdown-v3,hammer-v3 --out benchmarks/results/retrieval_help_val_rollouts_2000.json
    .venv/bin/python benchmarks/bench_retrieval_help.py starts --work out/reproduce-metaworld-paper \\
        --out benchmarks/results/retrieval_help_starts.json

``--val DIR`` holds one LeRobot dataset per task (``DIR/<task>``), e.g. made with
``raea collect metaworld --tasks hammer-v3 --episodes 10 --seed 2 --out out/val/hammer-v3 ...``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

TASKS = "assembly-v3,bin-picking-v3,button-press-topdown-v3,drawer-open-v3,hammer-v3"
CAMERAS = ["corner", "topview"]


def _features(path: Path, encoder: Any) -> list:
    from raea.datasets import LeRobotDataset
    from raea.encoders import default_cache_dir
    from raea.train.features import cache_features

    return cache_features(
        LeRobotDataset(path), encoder, CAMERAS, default_cache_dir() / "features", progress=False
    )


def _future(actions: np.ndarray, t: np.ndarray, H: int) -> tuple[np.ndarray, np.ndarray]:
    """``(n, H, 9)`` actions ``a_t..a_{t+H-1}`` and their ``(n, H)`` in-episode mask."""
    span = t[:, None] + np.arange(H)[None]
    return actions[np.clip(span, 0, len(actions) - 1)], span < len(actions)


def _err(
    pred: np.ndarray, pmask: np.ndarray, true: np.ndarray, tmask: np.ndarray, dims: np.ndarray
) -> np.ndarray:
    """Per-row masked MSE between ``(n, H, 9)`` chunks over valid steps of both and the action dims."""
    m = (pmask & tmask)[..., None] & dims[None, None]
    return ((pred - true) ** 2 * m).sum(axis=(1, 2)) / np.maximum(m.sum(axis=(1, 2)), 1)


def content(args: argparse.Namespace) -> dict:
    from raea.bank import MemoryBank, Retriever, RetrieverConfig
    from raea.encoders import load_encoders
    from raea.policy.batch import query_inputs
    from raea.train.features import demo_normalizer

    work = Path(args.work)
    pattern = args.bank or str(work / "bank")
    bank = MemoryBank.open(pattern.format(task=args.tasks.split(",")[0]))
    ident = bank.manifest["encoder"]
    enc = load_encoders(("text", "image"), dim=int(ident["dim"]), seed=int(ident["seed"]))
    H, k = args.chunk, args.k
    rng = np.random.default_rng(0)
    results = []
    for task in args.tasks.split(","):
        bank = MemoryBank.open(pattern.format(task=task))
        pay_all = bank.payload(np.arange(len(bank)))
        train = _features(work / "demos" / f"{task}-{args.demos}", enc)
        val = _features(Path(args.val) / task, enc)
        dims = train[0].action_mask
        mean_action = np.concatenate([f.actions for f in train]).mean(axis=0)
        bank_actions = pay_all["actions"]
        # same-task nearest neighbour by pooled image feature over the training demos
        tr_obs = np.concatenate([f.pooled.mean(axis=1) for f in train])
        tr_obs /= np.linalg.norm(tr_obs, axis=1, keepdims=True)
        tr_idx = np.concatenate(
            [np.stack([np.full(f.length, e), np.arange(f.length)], 1) for e, f in enumerate(train)]
        )
        row: dict[str, Any] = {
            "task": task,
            "val_frames": int(sum(f.length for f in val)),
            "bank_fragments": len(bank),
        }
        errs: dict[str, list[np.ndarray]] = {
            k: []
            for k in (
                "train_mean",
                "random",
                "same_task_nn",
                "normalised_train_mean",
                "normalised_same_task_nn",
            )
        }
        norm, emb = demo_normalizer(train), train[0].embodiment
        tasks_seen: dict[str, Counter] = {}
        for f in val:
            t = np.arange(f.length)
            true, tmask = _future(f.actions, t, H)
            errs["train_mean"].append(
                _err(np.broadcast_to(mean_action, true.shape), tmask, true, tmask, dims)
            )
            ids = rng.integers(0, len(bank), (f.length, k))
            rnd = bank_actions[ids][:, :, :H]
            rmask = pay_all["step_mask"][ids][:, :, :H]
            errs["random"].append(
                np.mean([_err(rnd[:, i], rmask[:, i], true, tmask, dims) for i in range(k)], axis=0)
            )
            obs = f.pooled.mean(axis=1)
            nn = np.argmax((obs / np.linalg.norm(obs, axis=1, keepdims=True)) @ tr_obs.T, axis=1)
            nn_chunks = [_future(train[e].actions, np.array([s]), H) for e, s in tr_idx[nn]]
            nn_pred, nn_mask = np.stack([c[0][0] for c in nn_chunks]), np.stack([c[1][0] for c in nn_chunks])
            errs["same_task_nn"].append(_err(nn_pred, nn_mask, true, tmask, dims))
            # the same two references in the units of the training loss / val_mse (the demos' stats)
            ntrue, npred = (norm.normalize("action", x, emb) for x in (true, nn_pred))
            errs["normalised_train_mean"].append(_err(np.zeros_like(ntrue), tmask, ntrue, tmask, dims))
            errs["normalised_same_task_nn"].append(_err(npred, nn_mask, ntrue, tmask, dims))
            instr = np.repeat(f.instr[:1], f.length, axis=0)
            for mode in ("both", "text", "image"):
                for thr in (0.9, None):
                    name = f"retrieved_{mode}_div{thr if thr is not None else 'off'}"
                    retr = Retriever(bank, enc, RetrieverConfig(k=k, diversity_threshold=thr))
                    _, rid = retr.retrieve(query_inputs(mode, instr, obs, t == 0))
                    pay = bank.payload(rid)
                    acts = pay["actions"]
                    smask = pay["step_mask"] & pay["valid"][..., None]
                    per = np.stack(
                        [_err(acts[:, i, :H], smask[:, i, :H], true, tmask, dims) for i in range(k)], 1
                    )
                    errs.setdefault(name + "_mean_of_k", []).append(per.mean(axis=1))
                    errs.setdefault(name + "_best_of_k", []).append(per.min(axis=1))
                    tasks_seen.setdefault(name, Counter()).update(pay["task"][pay["valid"]].tolist())
        row["mse"] = {name: float(np.concatenate(v).mean()) for name, v in errs.items()}
        row["top_retrieved_tasks"] = {
            name: [(t, round(n / sum(c.values()), 3)) for t, n in c.most_common(3)]
            for name, c in tasks_seen.items()
        }
        results.append(row)
        print(
            f"{task}: " + ", ".join(f"{n}={v:.3f}" for n, v in row["mse"].items() if "best" not in n),
            flush=True,
        )
    return {
        "bank": pattern,
        "chunk": H,
        "k": k,
        "tasks": results,
    }


VARIANTS: dict[str, list[str]] = {
    # name -> raea train arguments besides --demos/--out/--seed/--steps/--val-demos; "{bank}" / "{same}" filled in
    "bc": ["--k", "0"],
    "raea": ["--bank", "{bank}"],
    "raea-div-off": ["--bank", "{bank}", "--diversity", "1"],
    "raea-query-text": ["--bank", "{bank}", "--query", "text"],
    "raea-query-image": ["--bank", "{bank}", "--query", "image"],
    "raea-same-task-bank": ["--bank", "{same}", "--diversity", "1"],
    "raea-literal": ["--bank", "{bank}", "--cross-attention", "literal"],
    "raea-text-audio": ["--bank", "{bank}", "--instruction", "text+audio"],
    "raea-fusion-gate": ["--bank", "{bank}", "--fusion-gate"],
    "raea-fragment-dropout": ["--bank", "{bank}", "--fragment-dropout", "0.5"],
    "raea-obs-pointcloud": ["--bank", "{bank}", "--observation", "image+pointcloud"],
    "raea-obs-video": ["--bank", "{bank}", "--observation", "image+video"],
    "bc-obs-pointcloud": ["--k", "0", "--observation", "image+pointcloud"],
    "bc-obs-video": ["--k", "0", "--observation", "image+video"],
}
DEMOS_SUFFIX = {"raea-obs-pointcloud": "-pointcloud", "bc-obs-pointcloud": "-pointcloud"}
"""Variants whose demos (``demos/<task>-<n><suffix>``) and held-out demos (``<val>/<task><suffix>``) are
other datasets: the same episodes collected again with ``--pointcloud``."""


def variants(args: argparse.Namespace) -> dict:
    from raea.cli import main
    from raea.train.validate import validate_run

    work, out_root = Path(args.work), Path(args.runs)
    names = args.variants.split(",")
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        raise SystemExit(f"unknown variant(s) {unknown}; known: {sorted(VARIANTS)}")
    rows = []
    for task in args.tasks.split(","):
        same = out_root / "banks" / f"{task}-{args.same_task_demos}"
        if "raea-same-task-bank" in names and not (same / "manifest.json").exists():
            src = work / "demos" / f"{task}-{args.same_task_demos}"
            assert main(["bank", "build", "--source", str(src), "--out", str(same)]) == 0
        for name in names:
            run = out_root / name / f"{task}-{args.demos}-seed{args.seed}"
            summary = run / "train_summary.json"
            suffix = DEMOS_SUFFIX.get(name, "")
            val = Path(args.val) / f"{task}{suffix}"
            if not summary.exists():
                cmd = ["train", *(a.format(bank=work / "bank", same=same) for a in VARIANTS[name])]
                cmd += ["--demos", str(work / "demos" / f"{task}-{args.demos}{suffix}"), "--out", str(run)]
                cmd += ["--seed", str(args.seed), "--steps", str(args.steps), "--threads", str(args.threads)]
                cmd += ["--val-demos", str(val), "--no-progress"]
                assert main(cmd) == 0, f"training {name} on {task} failed"
            s = json.loads(summary.read_text())
            m = s if "val_mse_raw" in s else validate_run(run, val, progress=False)
            rows.append(
                {
                    "task": task,
                    "variant": name,
                    "val_mse_raw": m["val_mse_raw"],
                    "val_mse": m["val_mse"],
                    "train_loss_ema": s.get("loss_ema"),
                    "seconds": s.get("total_seconds"),
                }
            )
            print(
                f"{task} {name}: val_mse_raw {m['val_mse_raw']:.5f} (normalised {m['val_mse']:.4f})",
                flush=True,
            )
    table = {}
    for name in names:
        mine = [r for r in rows if r["variant"] == name]
        table[name] = {
            "mean_val_mse_raw": float(np.mean([r["val_mse_raw"] for r in mine])),
            "per_task_raw": {r["task"]: r["val_mse_raw"] for r in mine},
            "per_task_normalised": {r["task"]: r["val_mse"] for r in mine},
        }
    return {"demos": args.demos, "seed": args.seed, "steps": args.steps, "rows": rows, "summary": table}


def paper_runs(args: argparse.Namespace) -> dict:
    """Held-out action error of the reproduce run's own RAEA and BC runs, next to their rollout success.

    Tells whether ``val_mse_raw`` (what the variants are compared on) ranks policies as the rollouts do.
    Only runs whose evaluation cell is finished are read; each validation is cached next to the results
    (``--runs``), so a rerun only validates the new ones.
    """
    from scipy.stats import spearmanr

    from raea.eval.cells import load_cells
    from raea.train.validate import validate_run

    work, cache = Path(args.work), Path(args.runs) / "paper-val"
    methods = args.methods.split(",")
    cells = {
        (c.key.method, c.key.task, c.key.demos, c.key.train_seed): c
        for c in load_cells(work / "eval")
        if c.key.method in methods
    }
    rows = []
    for (method, task, demos, seed), cell in sorted(cells.items(), key=lambda kv: tuple(map(str, kv[0]))):
        if task not in args.tasks.split(","):
            continue
        run = Path(cell.policy)
        saved = cache / method / f"{run.name}.json"
        if saved.exists():
            m = json.loads(saved.read_text())
        else:
            m = validate_run(run, Path(args.val) / task, progress=False)
            saved.parent.mkdir(parents=True, exist_ok=True)
            saved.write_text(json.dumps(m))
        row = {"method": method, "task": task, "demos": demos, "seed": seed, "val_mse_raw": m["val_mse_raw"]}
        row |= {"successes": cell.successes, "n": cell.n}
        rows.append(row)
        print(
            f"{task} {demos} demos seed {seed} {method}: val_mse_raw {m['val_mse_raw']:.5f}, "
            f"{cell.successes}/{cell.n}",
            flush=True,
        )
    # pairs: the same (task, demos, seed) under two methods; does the lower error go with more successes?
    by_cell: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        by_cell.setdefault((r["task"], r["demos"], r["seed"]), {})[r["method"]] = r
    a, b = methods[:2]
    pairs = [(v[a], v[b]) for v in by_cell.values() if a in v and b in v]
    agree = sum(
        (x["val_mse_raw"] < y["val_mse_raw"]) == (x["successes"] > y["successes"])
        for x, y in pairs
        if x["successes"] != y["successes"]
    )
    decided = sum(x["successes"] != y["successes"] for x, y in pairs)
    rho_all = spearmanr([r["val_mse_raw"] for r in rows], [r["successes"] for r in rows])
    per_task = {}
    for task in sorted({r["task"] for r in rows}):
        mine = [r for r in rows if r["task"] == task]
        if len(mine) >= 3:
            rho = spearmanr([r["val_mse_raw"] for r in mine], [r["successes"] for r in mine])
            per_task[task] = float(rho.statistic)
    summary = {
        "runs": len(rows),
        "spearman_val_mse_vs_successes_all": float(rho_all.statistic),
        "spearman_within_task": per_task,
        f"pairs_{a}_vs_{b}": len(pairs),
        "pairs_with_different_successes": decided,
        "pairs_where_lower_val_mse_has_more_successes": agree,
    }
    print(json.dumps(summary, indent=1))
    return {"rows": rows, "summary": summary}


def val_rollouts(args: argparse.Namespace) -> dict:
    """Closed-loop check of trained variants on validation starts (never evaluation seeds).

    Each arm is ``label=FOLDER`` with runs ``FOLDER/<task>-<demos>-seed<seed>`` (as ``variants`` writes
    them); every run is rolled out from the same ``--rollouts`` starts of each task
    (:func:`raea.eval.validation_seeds`: the held-out demos' starts, then unused ones of their base).
    Results are cached per run (``val_rollouts.json`` in the run, or ``--cache/<label>/<run>.json`` to
    leave the run folders untouched, e.g. the paper run's), so a rerun only does new arms.
    """
    from raea.eval import rollout_from_seeds, validation_seeds
    from raea.eval.stats import wilson_interval

    arms = dict(a.split("=", 1) for a in args.arms.split(","))
    table: dict[str, dict] = {}
    for label, folder in arms.items():
        per_task = {}
        for task in args.tasks.split(","):
            run = Path(folder) / f"{task}-{args.demos}-seed{args.seed}"
            seeds = validation_seeds(task, args.rollouts)
            saved = Path(args.cache) / label / f"{run.name}.json" if args.cache else run / "val_rollouts.json"
            saved.parent.mkdir(parents=True, exist_ok=True)
            cached = json.loads(saved.read_text()) if saved.exists() else {}
            if cached.get("env_seeds") != seeds:
                recs = rollout_from_seeds(
                    run, task, seeds, workers=args.workers, task_in_bank=args.task_in_bank
                )
                cached = {
                    "env_seeds": seeds,
                    "success": [r.success for r in recs],
                    "steps": [r.steps for r in recs],
                    "seconds": [r.seconds for r in recs],
                }
                saved.write_text(json.dumps(cached))
            per_task[task] = sum(cached["success"])
            print(f"{label} {task}: {per_task[task]}/{len(seeds)}", flush=True)
        total, n = sum(per_task.values()), args.rollouts * len(per_task)
        lo, hi = wilson_interval(total, n)
        table[label] = {"per_task": per_task, "successes": total, "n": n, "wilson95": [lo, hi]}
        print(f"{label}: {total}/{n} = {100 * total / n:.1f}% [{100 * lo:.0f}-{100 * hi:.0f}]", flush=True)
    return {"demos": args.demos, "seed": args.seed, "rollouts_per_task": args.rollouts, "arms": table}


def starts(args: argparse.Namespace) -> dict:
    """How much of a rollout's outcome its start decides: the paper run's finished cells, read, not chosen on.

    Every method and training seed rolls out from the same evaluation starts of a task. For each (task,
    start) this counts the successes of ``--methods`` over all finished training seeds, and sets the
    histogram of those counts against the one expected if the starts of a task were alike (each
    policy's success a coin with the task's pooled rate). Far more all-fail and all-succeed starts than
    expected means the start decides much of the outcome, so a 30-start cell measures start luck too; the
    paired comparison (:func:`raea.eval.compare`) removes it.
    """
    import math
    from collections import defaultdict

    from raea.eval import compare, load_cells

    methods = args.methods.split(",")
    cells = [c for c in load_cells(Path(args.work) / "eval") if c.key.method in methods]
    out: dict[str, Any] = {}
    for demos in sorted({c.key.demos for c in cells if c.key.demos is not None}):
        at_demos = [c for c in cells if c.key.demos == demos]
        tasks = sorted({c.key.task for c in at_demos})
        # only training seeds every (method, task) has finished: a partial seed would skew the counts
        seeds = sorted(
            s
            for s in {c.key.train_seed for c in at_demos}
            if sum(c.key.train_seed == s for c in at_demos) == len(methods) * len(tasks)
        )
        mine = [c for c in at_demos if c.key.train_seed in seeds]
        wins: dict[tuple[str, int], int] = defaultdict(int)
        for c in mine:
            for r in c.rollouts:
                wins[(c.key.task, r.env_seed)] += r.success
        k_max = len(methods) * len(seeds)
        observed = Counter(wins.values())
        expected = [0.0] * (k_max + 1)
        for task in tasks:
            counts = [v for (t, _), v in wins.items() if t == task]
            rate = sum(counts) / (k_max * len(counts))
            for k in range(k_max + 1):
                expected[k] += len(counts) * math.comb(k_max, k) * rate**k * (1 - rate) ** (k_max - k)
        by_start = {c.cell_id: c.by_start() for c in mine}
        paired = {}
        if len(methods) == 2:
            for seed in seeds:
                seed_cells = {k: v for k, v in by_start.items() if k[3] == seed}
                cmp = compare(seed_cells, methods[0], methods[1], demos)
                if cmp is not None:
                    paired[str(seed)] = {
                        "only_" + methods[0]: cmp.only_ours,
                        "only_" + methods[1]: cmp.only_theirs,
                    }
        out[str(demos)] = {
            "seeds": seeds,
            "tasks": tasks,
            "policies_per_start": k_max,
            "starts": len(wins),
            "observed": [observed.get(k, 0) for k in range(k_max + 1)],
            "expected_if_starts_alike": [round(e, 1) for e in expected],
            "paired_per_seed": paired,
        }
        print(f"{demos} demos, {len(wins)} starts x {k_max} policies; successes per start:", flush=True)
        print(f"  observed {out[str(demos)]['observed']}", flush=True)
        print(f"  expected {out[str(demos)]['expected_if_starts_alike']}", flush=True)
    return {"methods": methods, "by_demos": out}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("content", "variants", "paper-runs"):
        p = sub.add_parser(name)
        p.add_argument("--work", required=True, help="a reproduce work folder (demos/ and bank/)")
        p.add_argument("--val", required=True, help="folder with one held-out LeRobot dataset per task")
        p.add_argument("--tasks", default=TASKS)
        p.add_argument("--demos", type=int, default=10)
        p.add_argument("--out", required=True)
    c = sub.choices["content"]
    c.add_argument("--k", type=int, default=4)
    c.add_argument("--chunk", type=int, default=4)
    c.add_argument(
        "--bank",
        help="bank to query instead of WORK/bank; {task} is filled in, e.g. out/retrieval-help/banks/{task}-25 "
        "(the same-task banks of the variants)",
    )
    v = sub.choices["variants"]
    v.add_argument("--variants", default=",".join(VARIANTS))
    v.add_argument("--runs", default="out/retrieval-help", help="where the variant runs go")
    v.add_argument("--steps", type=int, default=2000)
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--threads", type=int, default=1)
    v.add_argument("--same-task-demos", type=int, default=25)
    pr = sub.choices["paper-runs"]
    pr.add_argument("--methods", default="raea,bc", help="RAEA-network methods of the run (validated)")
    pr.add_argument("--runs", default="out/retrieval-help", help="where the validations are cached")
    vr = sub.add_parser("val-rollouts")
    vr.add_argument("--arms", required=True, help="label=FOLDER,... (FOLDER/<task>-<demos>-seed<seed> runs)")
    vr.add_argument("--tasks", default=TASKS)
    vr.add_argument("--demos", type=int, default=10)
    vr.add_argument("--seed", type=int, default=0)
    vr.add_argument("--rollouts", type=int, default=30)
    vr.add_argument("--workers", type=int, default=1)
    vr.add_argument("--cache", help="cache folder for the per-run results (default: inside each run)")
    vr.add_argument(
        "--task-in-bank",
        action="store_true",
        help="allow banks that hold the rolled-out task (the same-task-bank positive control), as long as "
        "none of their episodes started at the validation starts",
    )
    vr.add_argument("--out", required=True)
    st = sub.add_parser("starts")
    st.add_argument("--work", required=True, help="the reproduce work folder whose eval/ cells are read")
    st.add_argument("--methods", default="raea,bc")
    st.add_argument("--out", required=True)
    args = ap.parse_args()
    t0 = time.time()
    load = os.getloadavg()
    commands = {
        "content": content,
        "variants": variants,
        "paper-runs": paper_runs,
        "val-rollouts": val_rollouts,
        "starts": starts,
    }
    result = commands[args.cmd](args)
    report = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, no GPU",
        "command": "benchmarks/bench_retrieval_help.py " + " ".join(os.sys.argv[1:]),
        "load_average_before": load,
        "load_average_after": os.getloadavg(),
        "seconds": time.time() - t0,
        **result,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
