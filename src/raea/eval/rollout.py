"""Rolling policies out in the real simulator, on both cores, cell by cell (paper §4, "Evaluation").

Success is the environment's own success flag at any step within the step limit (the suite's, e.g. 500
in Meta-World); a rollout stops at its first success. Evaluation seeds are ``eval_seed_base + seed_index
* SEED_STRIDE + rollout_index`` (:meth:`raea.sim.base.SuiteSpec.eval_env_seed`): never below the suite's
``eval_seed_base``, so they are disjoint from every demonstration seed. Environments, instructions and
seeds come from the suite's :class:`~raea.sim.base.SuiteSpec`; nothing here knows a simulator.
Rollouts of one or many policy runs (:func:`evaluate_runs`) run in one process pool
(:mod:`raea.eval.pool`); each finished cell is written to disk atomically, and cells already on disk with
the same parameters are skipped (resume). For choosing settings, :func:`rollout_from_seeds` rolls a run
out from validation starts (:func:`validation_seeds`, below the evaluation seeds) and writes nothing.
"""

from __future__ import annotations

import sys
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from raea.errors import UserError
from raea.eval.cells import (
    CellKey,
    CellParams,
    CellResult,
    RolloutRecord,
    kept_rollouts,
    load_cell,
    save_cell,
)
from raea.eval.leakage import check_leakage
from raea.eval.pool import RENDER_MODES, RolloutJob, execute, run_episode
from raea.run import RunConfig, check_run, policy_checksum, read_run_config
from raea.sim.base import SuiteSpec, get_suite

__all__ = [
    "EvalRun",
    "evaluate_policy",
    "evaluate_runs",
    "rollout_from_seeds",
    "run_episode",
    "validation_seeds",
]


@dataclass(frozen=True)
class EvalRun:
    """What :func:`evaluate_runs` did: every cell (reused or new) and how many rollouts it executed."""

    cells: tuple[CellResult, ...]
    executed_rollouts: int
    reused_cells: int


@dataclass(frozen=True)
class _RunPlan:
    """One policy run of an evaluation: its suite, config, cell parameters and tasks."""

    spec: SuiteSpec
    run_dir: str
    cfg: RunConfig
    params: CellParams
    tasks: tuple[str, ...]


def _jobs_for(run: _RunPlan, key: CellKey, out: Path, videos: int) -> list[RolloutJob]:
    params = run.params
    texts = run.spec.instructions(key.task)
    jobs = []
    for si, s in enumerate(params.seeds):
        for r in range(params.rollouts):
            n = si * params.rollouts + r
            rel = f"videos/{key.suite}/{key.task}/{key.stem}__rollout-{s}-{r}.mp4" if n < videos else None
            jobs.append(
                RolloutJob(
                    run.spec.name,
                    run.run_dir,
                    run.cfg.cameras,
                    run.cfg.image_size,
                    run.cfg.pointcloud_points,
                    key,
                    s,
                    r,
                    run.spec.eval_env_seed(s, r),
                    texts[n % len(texts)],
                    str(out / rel) if rel else None,
                    rel,
                    params.return_steps,
                )
            )
    return jobs


def _plan_run(
    spec: SuiteSpec,
    run_dir: str | Path,
    tasks: Sequence[str],
    rollouts: int,
    seeds: Sequence[int],
    max_steps: int,
    return_steps: int | None = None,
) -> _RunPlan:
    """Reads a run's config, builds its cell parameters and runs the leakage guard for its tasks."""
    cfg = read_run_config(run_dir)
    check_run(cfg)
    check_suite(cfg, spec)
    for task in tasks:
        spec.check_task(task)
    params = CellParams(
        rollouts,
        tuple(seeds),
        policy_checksum(run_dir),
        max_steps,
        cfg.cameras,
        cfg.image_size,
        return_steps,
    )
    env_seeds = [spec.eval_env_seed(s, r) for s in params.seeds for r in range(rollouts)]
    check_leakage(cfg, tasks, env_seeds)
    return _RunPlan(spec, str(run_dir), cfg, params, tuple(tasks))


def _runs_suite(run_dirs: Sequence[str | Path]) -> str:
    """The one suite every run was trained for."""
    suites = {read_run_config(r).suite for r in run_dirs}
    if len(suites) != 1 or None in suites:
        raise UserError(
            f"name the suite to evaluate in: the runs were trained for {sorted(map(str, suites))}"
        )
    return str(suites.pop())


def check_suite(cfg: RunConfig, spec: SuiteSpec) -> None:
    """Refuses to roll a policy out in another simulator than the one it was trained for."""
    if cfg.suite is not None and cfg.suite != spec.name:
        raise UserError(f"policy {str(cfg.run_dir)!r} was trained for suite {cfg.suite!r}, not {spec.name!r}")


def evaluate_runs(
    runs: Sequence[tuple[str | Path, Sequence[str]]],
    *,
    out: str | Path,
    rollouts: int,
    seeds: Sequence[int],
    suite: str | None = None,
    videos: int = 2,
    workers: int = 2,
    max_steps: int | None = None,
    progress: bool = True,
    render: str = "lazy",
    device: str = "cpu",
    return_steps: int | None = None,
) -> EvalRun:
    """Evaluates several policy runs, each on its tasks, in one process pool; one cell per (run, task).

    Every run is planned first (config, checksum, leakage guard, cells already on disk with the same
    parameters are reused; a stored cell of fewer rollouts, the same otherwise, keeps them and runs only the
    new starts), then all remaining rollouts go to one pool, grouped by run. A cell is saved as soon as its
    last rollout arrives, so an interrupted evaluation resumes from the finished cells.

    Args:
        runs: ``(RUN directory, tasks)`` pairs.
        out: output folder (``cells/`` and ``videos/`` go under it).
        rollouts: rollouts per evaluation seed index.
        seeds: evaluation seed indices.
        suite: the simulator (a registered suite's name), also the cell keys' suite; default: the suite
            the runs were trained for (their configs must name one).
        videos: rollouts per cell saved as mp4.
        workers: processes (1 = in this process; a suite added with ``register_suite`` needs 1).
        max_steps: step limit per rollout (default: the suite's).
        progress: show a tqdm bar.
        render: ``"lazy"`` renders only the observations a policy reads (same results, faster);
            ``"every"`` renders after every step (for measuring the difference).
        device: where the policies run (``"cpu"``, ``"cuda"``).
        return_steps: also record each rollout's return over its first ``return_steps`` steps
            (:func:`raea.eval.pool.run_episode`); ``None`` = not recorded.

    Returns:
        The cells in the order of ``runs``, then of each run's tasks.

    Raises:
        LeakageError: a policy's bank or demos hold one of its evaluated tasks or episodes (checked for
            every run before any rollout).
        ValueError: bad arguments, or two (run, task) pairs that fill the same cell.
    """
    if workers < 1 or videos < 0 or not runs or any(not tasks for _, tasks in runs):
        raise UserError(
            f"need workers >= 1, videos >= 0 and some tasks for every run; got workers={workers}, "
            f"videos={videos}, runs={[(str(r), list(t)) for r, t in runs]}"
        )
    if render not in RENDER_MODES:
        raise UserError(f"render must be one of {list(RENDER_MODES)}, got {render!r}")
    spec = get_suite(suite if suite is not None else _runs_suite([r for r, _ in runs]))
    max_steps = spec.max_steps if max_steps is None else max_steps
    if not 1 <= max_steps <= spec.max_steps:
        raise UserError(f"max_steps must be in 1..{spec.max_steps} ({spec.title}'s limit), got {max_steps}")
    out = Path(out)
    if return_steps is not None and not 1 <= return_steps <= max_steps:
        raise UserError(f"return_steps must be in 1..max_steps={max_steps}, got {return_steps}")
    owner = _cells(
        [_plan_run(spec, run_dir, tasks, rollouts, seeds, max_steps, return_steps) for run_dir, tasks in runs]
    )
    done: dict[CellKey, CellResult] = {}
    jobs: list[RolloutJob] = []
    pending: dict[CellKey, list[RolloutRecord]] = defaultdict(list)
    for key, plan in owner.items():
        stored, why = load_cell(out, key, plan.params)
        if stored is not None:
            done[key] = stored
            continue
        kept = kept_rollouts(out, key, plan.params)
        if kept:  # a cell grown: its rollouts kept, only the new starts run
            print(f"[eval] growing {key.task}/{key.stem}: {len(kept)} rollouts kept", file=sys.stderr)
            pending[key] = list(kept)
        elif why != "missing":
            print(f"[eval] recomputing {key.task}/{key.stem}: {why}", file=sys.stderr)
        have = {(r.seed_index, r.rollout_index) for r in kept}
        jobs += [j for j in _jobs_for(plan, key, out, videos) if (j.seed_index, j.rollout_index) not in have]
    reused = len(done)
    expected = rollouts * len(tuple(seeds))
    finished = (
        execute(jobs, max_steps, render == "lazy", min(workers, len(jobs)), progress, device)
        if jobs
        else iter(())
    )
    for job, rec in finished:
        pending[job.cell].append(rec)
        if len(pending[job.cell]) == expected:
            recs = tuple(sorted(pending.pop(job.cell), key=lambda r: (r.seed_index, r.rollout_index)))
            plan = owner[job.cell]
            # stamped here, so that every copy of the cell (the run's record) says when it finished
            result = CellResult(job.cell, plan.params, recs, plan.run_dir, datetime.now(UTC).isoformat())
            save_cell(out, result)
            done[job.cell] = result
    return EvalRun(tuple(done[k] for k in owner), len(jobs), reused)


def _cells(plans: Sequence[_RunPlan]) -> dict[CellKey, _RunPlan]:
    """Each (run, task) pair's cell, in order; two pairs that fill one cell are refused."""
    owner: dict[CellKey, _RunPlan] = {}
    for plan in plans:
        for task in plan.tasks:
            key = CellKey(plan.spec.name, task, plan.cfg.num_demos, plan.cfg.seed, plan.cfg.method)
            if key in owner:
                raise UserError(
                    f"runs {owner[key].run_dir!r} and {plan.run_dir!r} both fill cell {key.task}/{key.stem} "
                    "(same task, method, num_demos and seed); give them distinct 'method' or 'seed' labels"
                    if owner[key].run_dir != plan.run_dir
                    else f"run {plan.run_dir!r} lists task {task!r} twice"
                )
            owner[key] = plan
    return owner


def evaluate_policy(run_dir: str | Path, tasks: Sequence[str], **kwargs: Any) -> EvalRun:
    """Evaluates one policy run on ``tasks``: the one-run case of :func:`evaluate_runs` (same keywords)."""
    return evaluate_runs([(run_dir, tasks)], **kwargs)


def validation_seeds(suite: str | SuiteSpec, task: str, n: int, base: int | None = None) -> list[int]:
    """``n`` start seeds of ``task`` for validation rollouts: the first-try seeds of collection base ``base``.

    The default base is the suite's ``seed_bases.validation``, the one the held-out demonstrations are
    collected with (``raea collect SUITE ... --seed 2``), so the first of these starts are theirs and the
    rest are unused starts of the same base: below the suite's ``eval_seed_base`` (never an evaluation
    seed) and apart from the training demos' base.
    """
    from raea.sim.base import suite_of
    from raea.sim.collect import episode_seed

    spec = suite_of(suite)
    spec.check_task(task)
    base = spec.seed_bases.validation if base is None else base
    return [episode_seed(base, task, i, 0, spec.eval_seed_base) for i in range(n)]


def rollout_from_seeds(
    run_dir: str | Path,
    task: str,
    env_seeds: Sequence[int],
    *,
    max_steps: int | None = None,
    workers: int = 1,
    progress: bool = False,
    task_in_bank: bool = False,
) -> list[RolloutRecord]:
    """Rolls a policy run out on ``task`` from the given env seeds (e.g. :func:`validation_seeds`).

    For choosing settings without touching the evaluation seeds: nothing is written to disk. The leakage
    guard runs as for an evaluation (no start may be one of the run's demonstrations, the bank may not hold
    ``task``). ``task_in_bank=True`` lets the bank hold ``task`` (a positive control: a memory of the task's
    own demonstrations) as long as none of its episodes started at ``env_seeds``. The simulator is the
    run's suite; ``max_steps`` defaults to the suite's step limit.

    Returns:
        one record per seed, in the order of ``env_seeds``.
    """
    cfg = read_run_config(run_dir)
    if cfg.suite is None:
        raise UserError(f"policy {str(run_dir)!r} records no suite; it cannot be rolled out")
    spec = get_suite(cfg.suite)
    spec.check_task(task)
    seeds = [int(s) for s in env_seeds]
    if not seeds or any(not 0 <= s < spec.eval_seed_base for s in seeds):
        raise UserError(
            f"validation env seeds must be a non-empty list in [0, {spec.eval_seed_base}), got {seeds[:5]}"
        )
    check_leakage(cfg, [task], seeds, task_in_bank=task_in_bank)
    key = CellKey("validation", task, cfg.num_demos, cfg.seed, cfg.method)
    texts = spec.instructions(task)
    jobs = [
        RolloutJob(
            spec.name,
            str(run_dir),
            cfg.cameras,
            cfg.image_size,
            cfg.pointcloud_points,
            key,
            0,
            i,
            s,
            texts[i % len(texts)],
            None,
            None,
        )
        for i, s in enumerate(seeds)
    ]
    steps = spec.max_steps if max_steps is None else max_steps
    done = {job.rollout_index: rec for job, rec in execute(jobs, steps, True, workers, progress)}
    return [done[i] for i in range(len(jobs))]
