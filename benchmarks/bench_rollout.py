"""Rollout cost of the evaluation harness: steps/s and seconds per rollout, expert and baselines (paper §4).

Collects a few scripted-expert demos (2 cameras at 128² by default), trains the MLP baseline and builds
VINN on them, then evaluates the expert, the MLP and VINN with ``raea.eval.rollout.evaluate_policy`` on
both cores, in a fresh output folder (nothing reused). Per policy it reports the wall time, the pooled
throughput (env steps / wall second, both workers), and per rollout the median / min / max of seconds and
of steps per second. The collected demos and trained baselines are kept in ``--work`` and reused.

``--raea-run RUN`` also evaluates an already trained RAEA run (read only; its cells go under ``--work``).
``--render lazy|every|both`` measures rendering only the observations a policy reads (the default) against
rendering after every step; ``both`` runs each policy in both modes, "every" first.

    .venv/bin/python benchmarks/bench_rollout.py --out benchmarks/results/rollout.json
    .venv/bin/python benchmarks/bench_rollout.py --policies raea --raea-run RUN --render both --rollouts 4 \
        --long-rollouts 0 --out benchmarks/results/rollout-render.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

from raea.baselines.mlp import MLPConfig, train_mlp
from raea.baselines.vinn import build_vinn
from raea.eval.rollout import evaluate_policy
from raea.run import write_run_config


def _spread(values: list[float]) -> dict[str, float]:
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def _prepare(args: argparse.Namespace, work: Path) -> dict[str, Path]:
    from raea.sim.collect import MetaWorldCollect, collect

    demos = work / "demos"
    t = time.perf_counter()
    collect(
        MetaWorldCollect(
            tasks=args.task,
            out=demos,
            episodes=args.demos,
            cameras=args.cameras,
            size=args.size,
            workers=args.workers,
        )
    )
    print(f"[bench] demos ready in {time.perf_counter() - t:.1f} s")
    t = time.perf_counter()
    mlp = train_mlp(demos, work / "mlp", config=MLPConfig(steps=args.mlp_steps), cache_dir=work / "features")
    print(f"[bench] mlp ready in {time.perf_counter() - t:.1f} s")
    t = time.perf_counter()
    vinn = build_vinn(demos, work / "vinn", cache_dir=work / "features")
    print(f"[bench] vinn ready in {time.perf_counter() - t:.1f} s")
    expert = work / "expert"
    write_run_config(
        expert, {"policy_type": "expert", "cameras": args.cameras.split(","), "image_size": args.size}
    )
    return {"expert": expert, "mlp": mlp, "vinn": vinn}


def _measure(
    name: str, run: Path, args: argparse.Namespace, out: Path, task: str, rollouts: int, render: str
) -> dict:
    t = time.perf_counter()
    res = evaluate_policy(
        run,
        [task],
        out=out / f"{name}-{task}-{render}",
        rollouts=rollouts,
        seeds=[0],
        videos=0,
        workers=args.workers,
        max_steps=args.max_steps,
        progress=False,
        render=render,
    )
    wall = time.perf_counter() - t
    (cell,) = res.cells
    secs = [r.seconds for r in cell.rollouts]
    steps = [r.steps for r in cell.rollouts]
    return {
        "policy": name,
        "task": task,
        "render": render,
        "rollouts": cell.n,
        "successes": cell.successes,
        "wall_s": wall,
        "env_steps": sum(steps),
        "throughput_steps_per_s": sum(steps) / wall,
        "seconds_per_rollout": _spread(secs),
        "steps_per_rollout": _spread([float(s) for s in steps]),
        "steps_per_s_per_rollout": _spread([s / x for s, x in zip(steps, secs, strict=True)]),
        "startup_overhead_s": wall - sum(secs) / args.workers,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="drawer-open-v3")
    p.add_argument("--cameras", default="corner,corner2")
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--demos", type=int, default=5)
    p.add_argument("--mlp-steps", type=int, default=2000)
    p.add_argument("--rollouts", type=int, default=6)
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--policies", default="expert,mlp,vinn", help="any of expert, mlp, vinn, raea")
    p.add_argument("--raea-run", type=Path, default=None, help="a trained RAEA RUN dir (for policy raea)")
    p.add_argument("--render", choices=("lazy", "every", "both"), default="lazy")
    p.add_argument(
        "--long-task", default="hammer-v3", help="task not in the demos: baselines run all 500 steps"
    )
    p.add_argument("--long-rollouts", type=int, default=2)
    p.add_argument("--work", type=Path, default=Path("/tmp/raea-bench-rollout"))
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/rollout.json"))
    args = p.parse_args()
    names = args.policies.split(",")
    if "raea" in names and args.raea_run is None:
        p.error("--policies raea needs --raea-run RUN")
    runs = _prepare(args, args.work) if set(names) - {"raea"} else {}
    if args.raea_run is not None:
        runs["raea"] = args.raea_run
    unknown = sorted(set(names) - set(runs))
    if unknown:
        p.error(f"unknown policies {unknown}; choose from {sorted(runs)}")
    modes = ("every", "lazy") if args.render == "both" else (args.render,)
    eval_out = args.work / f"eval-{int(time.time())}"
    load_before = os.getloadavg()
    rows = [_measure(n, runs[n], args, eval_out, args.task, args.rollouts, m) for n in names for m in modes]
    if args.long_task and args.long_rollouts > 0:  # a task the demos do not cover: full-length rollouts
        rows += [
            _measure(n, runs[n], args, eval_out, args.long_task, args.long_rollouts, m)
            for n in names
            for m in modes
        ]
    result = {
        "machine": "2-core CPU container (other jobs shared the cores; see load averages)",
        "command": "benchmarks/bench_rollout.py "
        + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()),
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "settings": {k: str(v) for k, v in vars(args).items()},
        "results": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.tmp")
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(args.out)
    print(
        f"\n{'policy':<8} {'render':<6} {'task':<16} {'ok':>5} {'wall s':>7} {'steps/s (pool)':>15} {'s/rollout med [min, max]':>28} {'steps/s/rollout med':>20}"
    )
    for r in rows:
        s, v = r["seconds_per_rollout"], r["steps_per_s_per_rollout"]
        print(
            f"{r['policy']:<8} {r['render']:<6} {r['task']:<16} {r['successes']:>2}/{r['rollouts']:<2} {r['wall_s']:7.1f} {r['throughput_steps_per_s']:15.1f} "
            f"{s['median']:10.2f} [{s['min']:6.2f}, {s['max']:6.2f}] {v['median']:20.1f}"
        )
    print(f"load average before/after: {load_before} / {result['load_average_after']}; wrote {args.out}")


if __name__ == "__main__":
    main()
