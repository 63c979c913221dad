"""ManiSkill experts and simulator speed: what collection costs, per task.

For each task of ``raea.sim.maniskill`` (all five by default), from seeds ``--seed-base ..
--seed-base + N - 1`` without rendering: whether ManiSkill's motion-planning solution succeeds (the
plan, in joint positions) and whether raea's expert, tracking it in ``pd_ee_delta_pose``, succeeds in
the environment raea collects from; the steps to success; the planning time per episode; and the
state-only step time. With ``--render-steps K`` it also times K rendered steps per task (the median step)
with both default cameras at ``--size``, with the ``base_camera`` alone, and with both cameras drawing
ManiSkill's own robot meshes instead of raea's simplified ones (``raea.sim.maniskill.meshes``).

``--candidates`` probes tasks outside the suite whose solutions ship with ManiSkill (:data:`CANDIDATES`)
the same way, state-only: whether they would make good suite tasks. Run it in ``.venv-maniskill``:

    .venv-maniskill/bin/python benchmarks/bench_maniskill.py --seeds 20 --render-steps 40 \
        --out benchmarks/results/maniskill_expert.json
    .venv-maniskill/bin/python benchmarks/bench_maniskill.py --candidates all --seeds 10 \
        --out benchmarks/results/maniskill_candidates.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

CANDIDATES: dict[str, tuple[str, str]] = {
    "plug-charger": ("PlugCharger-v1", "solvePlugCharger"),
    "place-sphere": ("PlaceSphere-v1", "solvePlaceSphere"),
    "stack-pyramid": ("StackPyramid-v1", "solveStackPyramid"),
    "pull-cube-tool": ("PullCubeTool-v1", "solvePullCubeTool"),
    "peg-insertion-side": ("PegInsertionSide-v1", "solvePegInsertionSide"),
}
"""Tasks not in the suite: name -> (ManiSkill environment id, its solution's name)."""


def add_candidates(spec: str) -> list[str]:
    """Registers the named :data:`CANDIDATES` (comma list, or ``all``) for this process only."""
    from raea.sim.maniskill import tasks

    names = list(CANDIDATES) if spec == "all" else [n for n in spec.split(",") if n]
    unknown = [n for n in names if n not in CANDIDATES]
    if unknown or not names:
        raise SystemExit(f"--candidates: unknown {unknown or spec!r}; known: all, {', '.join(CANDIDATES)}")
    for name in names:
        tasks.ENV_IDS[name], tasks.SOLUTIONS[name] = CANDIDATES[name]
    return names


def expert_episode(env, seed: int) -> dict:
    """One state-only episode of the tracked expert; the plan is timed separately (it runs at the first
    expert call)."""
    obs = env.reset(seed)
    t0 = time.perf_counter()
    action = env.expert_action(obs)
    plan_s = time.perf_counter() - t0
    planned = bool(env._expert.planned)
    first, step_s, steps = None, 0.0, 0
    for t in range(1, env.max_steps + 1):
        s0 = time.perf_counter()
        obs, _, success, _ = env.step(action)
        step_s += time.perf_counter() - s0
        steps += 1
        if success:
            first = t
            break
        action = env.expert_action(obs)
    return {
        "seed": seed,
        "planned": planned,
        "success_step": first,
        "plan_s": plan_s,
        "step_ms": 1e3 * step_s / steps,
    }


def render_ms(task: str, cameras: list[str], size: int, steps: int, mesh_keep: float | None = None) -> float:
    """Median milliseconds of a rendered expert step (``mesh_keep``: the robot's mesh detail; None: raea's)."""
    from raea.sim.maniskill import ManiSkillEnv
    from raea.sim.maniskill.meshes import ROBOT_MESH_KEEP

    keep = ROBOT_MESH_KEEP if mesh_keep is None else mesh_keep
    with ManiSkillEnv(task, cameras=cameras, size=size, robot_mesh_keep=keep) as env:
        obs = env.reset(0)
        for _ in range(3):
            obs, *_ = env.step(env.expert_action(obs))
        times = []
        for _ in range(steps):
            t0 = time.perf_counter()
            obs, *_ = env.step(env.expert_action(obs))
            times.append(time.perf_counter() - t0)
        return 1e3 * float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="all")
    ap.add_argument("--seeds", type=int, default=10, help="episodes per task (1..1000)")
    ap.add_argument("--seed-base", type=int, default=0)
    ap.add_argument("--render-steps", type=int, default=0, help="rendered steps timed per task (0: none)")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--candidates", default="", help="probe these tasks outside the suite instead (or all)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if not 1 <= args.seeds <= 1000 or not 0 <= args.render_steps <= 1000:
        raise SystemExit(
            f"--seeds must be in 1..1000 and --render-steps in 0..1000, got {args.seeds}, {args.render_steps}"
        )
    from raea.sim.maniskill import SUITE, ManiSkillEnv

    result: dict = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "load_before": os.getloadavg()[0],
        "tasks": {},
    }
    print(
        f"{'task':<18} {'plan ok':>8} {'expert ok':>10} {'median steps':>13} {'plan s':>7} {'step ms':>8} {'2 cams ms':>10} {'base ms':>8} {'full mesh':>10}"
    )
    names = add_candidates(args.candidates) if args.candidates else SUITE.resolve_tasks(args.tasks)
    for task in names:
        with ManiSkillEnv(task, render=False) as env:
            eps = [expert_episode(env, args.seed_base + i) for i in range(args.seeds)]
        ok = [e for e in eps if e["success_step"] is not None]
        row = {
            "episodes": eps,
            "planned": sum(e["planned"] for e in eps),
            "successes": len(ok),
            "median_steps": float(np.median([e["success_step"] for e in ok])) if ok else None,
            "plan_s_median": float(np.median([e["plan_s"] for e in eps])),
            "step_ms_median": float(np.median([e["step_ms"] for e in eps])),
        }
        if args.render_steps:
            row["render_ms_two_cameras"] = render_ms(
                task, list(SUITE.default_cameras), args.size, args.render_steps
            )
            row["render_ms_base"] = render_ms(task, ["base_camera"], args.size, args.render_steps)
            row["render_ms_two_cameras_full_mesh"] = render_ms(
                task, list(SUITE.default_cameras), args.size, args.render_steps, mesh_keep=1.0
            )
        result["tasks"][task] = row
        nan = float("nan")
        two, base, full = (
            row.get(k, nan)
            for k in ("render_ms_two_cameras", "render_ms_base", "render_ms_two_cameras_full_mesh")
        )
        print(
            f"{task:<18} {row['planned']:>4}/{args.seeds:<3} {row['successes']:>6}/{args.seeds:<3} "
            f"{row['median_steps'] or float('nan'):>13.0f} {row['plan_s_median']:>7.2f} {row['step_ms_median']:>8.1f} "
            f"{two:>10.1f} {base:>8.1f} {full:>10.1f}",
            flush=True,
        )
    result["load_after"] = os.getloadavg()[0]
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
