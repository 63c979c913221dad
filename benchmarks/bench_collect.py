"""Benchmark of Meta-World demonstration collection (paper §4 data): expert success and throughput.

Two measurements:

* ``success``: Meta-World's scripted expert over ``--episodes`` seeds per task (the first candidate
  demo seeds that ``raea collect`` would try), state-only, 500-step limit, success = the env's flag.
* ``throughput``: ``raea.sim.collect.collect`` end to end (expert, rendering, store writes) with the
  given cameras, size and workers, repeated ``--repeats`` times into fresh folders; reports the median
  and range of recorded env steps per second and episodes per minute (wall clock), and recorded steps
  per CPU-second of all processes (parent + workers): on a shared machine the wall-clock rate reflects
  the other jobs too, the CPU-normalised one does not (x2 cores is the idle-machine ceiling).

Usage::

    .venv/bin/python benchmarks/bench_collect.py success --tasks r3m5 --episodes 10
    .venv/bin/python benchmarks/bench_collect.py throughput --tasks r3m5 --episodes 2 --repeats 3
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import tyro  # noqa: E402


@dataclass(frozen=True)
class Success:
    """Scripted-expert success rate per task over seeds."""

    tasks: str = "r3m5"
    episodes: int = 10
    seed: int = 0
    json: Path | None = None


@dataclass(frozen=True)
class Throughput:
    """Collection throughput (recorded steps/s, episodes/min) with rendering and store writes."""

    tasks: str = "r3m5"
    episodes: int = 2
    cameras: str = "corner,topview"
    size: int = 128
    workers: int = 2
    repeats: int = 3
    json: Path | None = None


def run_success(cfg: Success) -> dict:
    """Runs the expert state-only and returns per-task successes and first-success steps."""
    from raea.sim.base import get_suite
    from raea.sim.collect import episode_seed
    from raea.sim.metaworld import MetaWorldEnv

    results = {}
    for task in get_suite("metaworld").resolve_tasks(cfg.tasks):
        firsts: list[int | None] = []
        with MetaWorldEnv(task, render=False) as env:
            for j in range(cfg.episodes):
                obs = env.reset(episode_seed(cfg.seed, task, j, 0))
                first = None
                for t in range(env.max_steps):
                    obs, _, success, _ = env.step(env.expert_action(obs))
                    if success:
                        first = t
                        break
                firsts.append(first)
        ok = [f for f in firsts if f is not None]
        results[task] = {
            "success": len(ok),
            "episodes": cfg.episodes,
            "first_success_median": statistics.median(ok) if ok else None,
            "first_success_range": [min(ok), max(ok)] if ok else None,
        }
        print(
            f"{task:<28} {len(ok):>2}/{cfg.episodes}  first success at step (median) "
            f"{results[task]['first_success_median']}",
            flush=True,
        )
    total = sum(r["success"] for r in results.values())
    print(f"total {total}/{cfg.episodes * len(results)}")
    return results


def _cpu_seconds() -> float:
    """CPU time of this process plus its reaped children (the pool's workers once it has joined)."""
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        u = resource.getrusage(who)
        total += u.ru_utime + u.ru_stime
    return total


def run_throughput(cfg: Throughput) -> dict:
    """Collects into fresh temp folders ``repeats`` times; returns median and range of the rates."""
    from raea.sim.collect import MetaWorldCollect, collect

    rates, epm, cpu_rates, loads = [], [], [], []
    for r in range(cfg.repeats):
        with tempfile.TemporaryDirectory(prefix="bench_collect_") as tmp:
            c = MetaWorldCollect(
                tasks=cfg.tasks,
                out=Path(tmp) / "ds",
                episodes=cfg.episodes,
                cameras=cfg.cameras,
                size=cfg.size,
                workers=cfg.workers,
                seed=r,
            )
            cpu0, start = _cpu_seconds(), time.perf_counter()
            summary = collect(c)
            secs = time.perf_counter() - start
            cpu = _cpu_seconds() - cpu0
        loads.append(os.getloadavg()[0])
        frames = sum(s.frames for s in summary.values())
        new = sum(s.collected for s in summary.values())
        rates.append(frames / secs)
        epm.append(60.0 * new / secs)
        cpu_rates.append(frames / cpu)
        print(
            f"repeat {r}: {new} episodes, {frames} steps in {secs:.1f} s -> {rates[-1]:.1f} steps/s, "
            f"{epm[-1]:.2f} episodes/min; {cpu:.1f} CPU-s -> {cpu_rates[-1]:.1f} steps per CPU-second; "
            f"load average {loads[-1]:.1f}",
            flush=True,
        )
    out = {
        "steps_per_s_median": statistics.median(rates),
        "steps_per_s_range": [min(rates), max(rates)],
        "episodes_per_min_median": statistics.median(epm),
        "episodes_per_min_range": [min(epm), max(epm)],
        "steps_per_cpu_second_median": statistics.median(cpu_rates),
        "steps_per_cpu_second_range": [min(cpu_rates), max(cpu_rates)],
        "load_average_1min": loads,
        "config": {k: str(v) for k, v in vars(cfg).items()},
    }
    print(
        f"steps/s median {out['steps_per_s_median']:.1f} (range {min(rates):.1f}-{max(rates):.1f}); "
        f"episodes/min median {out['episodes_per_min_median']:.2f} (range {min(epm):.2f}-{max(epm):.2f}); "
        f"steps per CPU-second median {statistics.median(cpu_rates):.1f} "
        f"(range {min(cpu_rates):.1f}-{max(cpu_rates):.1f}); machine: 2-core CPU container, "
        f"1-min load average {min(loads):.1f}-{max(loads):.1f} (other jobs share the cores)"
    )
    return out


def main() -> None:
    cfg = tyro.extras.subcommand_cli_from_dict({"success": Success, "throughput": Throughput})
    result = run_success(cfg) if isinstance(cfg, Success) else run_throughput(cfg)
    if cfg.json is not None:  # atomic: a temp file in the same folder, then rename
        tmp = cfg.json.with_name(cfg.json.name + ".tmp")
        tmp.write_text(json.dumps(result, indent=2))
        os.replace(tmp, cfg.json)


if __name__ == "__main__":
    main()
