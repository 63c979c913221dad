"""Franka Kitchen scripted experts: success rate, steps to success and simulator throughput per task.

For each task of the ``raea.sim.kitchen`` package (R3M's five by default) the expert runs from seeds
``--seed-base .. --seed-base + N - 1`` without rendering: its success rate (gymnasium-robotics' own
completion test), the median and 90th percentile of the steps to the first success, whether the task is
still complete ``--stop-after`` steps later, and physics steps/s (time in ``env.step`` only) and
expert-driven steps/s (``expert_action`` + ``step``).

With ``--render`` it also times what ``raea collect`` does per episode on the first ``--render-seeds``
seeds: a state-only dry run until ``--stop-after`` steps past the first success, then the same rollout
rendered with the two default cameras at ``--size``; it reports rendered steps/s, episodes/min of that
two-pass collection and the dry runs' share of its time (one process; multiply by the worker count for a
pool).

    MUJOCO_GL=egl python benchmarks/bench_kitchen_expert.py --seeds 50
    MUJOCO_GL=egl python benchmarks/bench_kitchen_expert.py --seeds 10 --render
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from dataclasses import dataclass, field

import numpy as np


@dataclass
class TaskResult:
    task: str
    seeds: int = 0
    successes: int = 0
    held: int = 0
    steps_to_success: list[int] = field(default_factory=list)
    failed_seeds: list[int] = field(default_factory=list)
    step_time: float = 0.0
    steps: int = 0
    loop_time: float = 0.0
    render_episodes: int = 0
    render_steps: int = 0
    render_time: float = 0.0
    collect_time: float = 0.0


def rollout(
    env, seed: int, stop_after: int, timing: TaskResult | None = None
) -> tuple[int, int | None, bool]:
    """Runs the expert from ``reset(seed)`` until ``stop_after`` steps past the first success or the limit.

    Returns:
        (steps taken, first success step counted from 1 or None, success at the last step).
    """
    obs = env.reset(seed)
    first: int | None = None
    success = False
    t = 0
    for t in range(1, env.max_steps + 1):
        action = env.expert_action(obs)
        start = time.perf_counter()
        obs, _, success, _ = env.step(action)
        if timing is not None:
            timing.step_time += time.perf_counter() - start
            timing.steps += 1
        if success and first is None:
            first = t
        if first is not None and t >= first + stop_after:
            break
    return t, first, bool(success)


def bench_task(task: str, args: argparse.Namespace) -> TaskResult:
    from raea.sim.kitchen import KitchenEnv

    res = TaskResult(task)
    env = KitchenEnv(task, size=args.size, render=args.render)
    try:
        env.set_rendering(False)
        start = time.perf_counter()
        for seed in range(args.seed_base, args.seed_base + args.seeds):
            _, first, held = rollout(env, seed, args.stop_after, res)
            res.seeds += 1
            if first is None:
                res.failed_seeds.append(seed)
            else:
                res.successes += 1
                res.steps_to_success.append(first)
                res.held += int(held)
        res.loop_time = time.perf_counter() - start
        if args.render:
            for seed in range(args.seed_base, args.seed_base + min(args.render_seeds, args.seeds)):
                start = time.perf_counter()
                env.set_rendering(False)
                _, first, _ = rollout(env, seed, args.stop_after)
                if first is None:
                    continue  # collection would try the next seed; not timed here
                env.set_rendering(True)
                mid = time.perf_counter()
                steps, _, _ = rollout(env, seed, args.stop_after)
                end = time.perf_counter()
                res.render_episodes += 1
                res.render_steps += steps + 1  # + the reset's observation
                res.render_time += end - mid
                res.collect_time += end - start
    finally:
        env.close()
    return res


def table(results: list[TaskResult], args: argparse.Namespace) -> str:
    head = (
        f"| task | success | median steps | p90 steps | still done +{args.stop_after} | physics steps/s "
        "| expert+env steps/s |"
    )
    sep = "|---|---|---|---|---|---|---|"
    if args.render:
        head += (
            f" rendered steps/s ({args.size}², 2 cams) | collect episodes/min (dry + rendered) | dry share |"
        )
        sep += "---|---|---|"
    lines = [head, sep]
    for r in results:
        med = f"{np.median(r.steps_to_success):.0f}" if r.steps_to_success else "-"
        p90 = f"{np.percentile(r.steps_to_success, 90):.0f}" if r.steps_to_success else "-"
        row = (
            f"| {r.task} | {r.successes}/{r.seeds} ({100.0 * r.successes / max(r.seeds, 1):.0f}%) | {med} | {p90} "
            f"| {r.held}/{r.successes} | {r.steps / max(r.step_time, 1e-9):.0f} | {r.steps / max(r.loop_time, 1e-9):.0f} |"
        )
        if args.render:
            if r.render_episodes:
                dry = (r.collect_time - r.render_time) / r.collect_time
                row += (
                    f" {r.render_steps / r.render_time:.1f} | {60.0 * r.render_episodes / r.collect_time:.1f} "
                    f"({r.render_episodes} ep) | {100.0 * dry:.0f}% |"
                )
            else:
                row += " - | - | - |"
        lines.append(row)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=50, help="seeds per task (default 50)")
    parser.add_argument("--seed-base", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--tasks", default="r3m5", help="comma list of tasks or task sets (default r3m5)")
    parser.add_argument("--render", action="store_true", help="also time rendered collection")
    parser.add_argument("--render-seeds", type=int, default=5, help="episodes per task timed with --render")
    parser.add_argument("--size", type=int, default=128, help="image size with --render (default 128)")
    parser.add_argument("--stop-after", type=int, default=10, help="steps recorded after the first success")
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.render_seeds < 1:
        parser.error("--seeds and --render-seeds must be >= 1")

    from raea.sim.kitchen import SUITE

    tasks = SUITE.resolve_tasks(args.tasks)
    fp = SUITE.fingerprint()
    print(
        f"# Franka Kitchen experts: {args.seeds} seeds from {args.seed_base}, {len(tasks)} tasks; "
        f"gymnasium-robotics {fp['gymnasium_robotics']}, mujoco {fp['mujoco']}, "
        f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}, {os.cpu_count()} CPUs ({platform.machine()})",
        file=sys.stderr,
    )
    results = []
    for task in tasks:
        start = time.perf_counter()
        results.append(bench_task(task, args))
        r = results[-1]
        extra = f", failed seeds {r.failed_seeds}" if r.failed_seeds else ""
        print(
            f"{task}: {r.successes}/{r.seeds} in {time.perf_counter() - start:.1f} s{extra}", file=sys.stderr
        )
    print(table(results, args))
    return 0 if all(r.successes >= 0.9 * r.seeds for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
