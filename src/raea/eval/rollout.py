"""Rolling policies out in the real simulator, on both cores, cell by cell (paper §4, "Evaluation").

Success is the environment's own success flag at any step within the step limit (the suite's, e.g. 500
in Meta-World); a rollout stops at its first success. Evaluation seeds are ``eval_seed_base + seed_index
* SEED_STRIDE + rollout_index`` (:meth:`raea.sim.base.SuiteSpec.eval_env_seed`): never below the suite's
``eval_seed_base``, so they are disjoint from every demonstration seed. Environments, instructions and
seeds come from the suite's :class:`~raea.sim.base.SuiteSpec`; nothing here knows a simulator.
Rollouts of one or many policy runs (:func:`evaluate_runs`) run in one process pool whose workers load each
policy lazily and keep the most recent ones; each finished cell is written to disk atomically, and cells
already on disk with the same parameters are skipped (resume). Cameras are rendered only for the steps
whose observation the policy reads (``needs_observation``, e.g. once per action chunk) or when a video is
recorded; the results are the same as rendering every step. For choosing settings, :func:`rollout_from_seeds`
rolls a run out from validation starts (:func:`validation_seeds`, below the evaluation seeds) and writes nothing.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from collections import OrderedDict, defaultdict
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from raea.errors import UserError
from raea.eval.cells import CellKey, CellParams, CellResult, RolloutRecord, load_cell, save_cell
from raea.eval.leakage import check_leakage
from raea.eval.video import tile_cameras, write_mp4
from raea.run import Policy, RunConfig, load_policy, needs_observation, policy_checksum, read_run_config
from raea.sim.base import SuiteSpec, get_suite

RENDER_MODES = ("lazy", "every")
"""``"lazy"``: render only the observations the policy reads (or records); ``"every"``: after every step."""

POLICIES_PER_WORKER = 2
"""Loaded policies a worker keeps (the most recently used); jobs arrive grouped by run."""

ENVS_PER_WORKER = 8
"""Environments a worker keeps, one per (task, cameras, image size); the least recently used is closed."""


@dataclass(frozen=True)
class RolloutOutcome:
    """Outcome of one rollout: success flag, steps taken, wall time and (if recorded) tiled frames."""

    success: bool
    steps: int
    seconds: float
    frames: list[np.ndarray] | None


def run_episode(
    policy: Policy,
    env: Any,
    task: str,
    env_seed: int,
    instruction: str,
    max_steps: int,
    video_cameras: Sequence[str] | None = None,
    lazy_render: bool = True,
) -> RolloutOutcome:
    """Rolls ``policy`` out once in ``env`` (a :class:`raea.sim.base.Env`) until first success or ``max_steps``.

    With ``lazy_render`` (and no video), the env renders the reset observation, and after each action
    renders the next observation only if the policy will read it (:func:`~raea.eval.policies.needs_observation`);
    the other observations carry no images. Physics, actions and outcome are the same as rendering every
    step. An env whose rendering is off on entry stays off; the env's render state is restored on exit.

    Args:
        policy: the policy; reset before the first step.
        env: the environment, already built for ``task``.
        task: task name, passed to the policy as ``observation["task"]``.
        env_seed: seed for ``env.reset``.
        instruction: passed to the policy as ``observation["instruction"]``.
        max_steps: step limit.
        video_cameras: if given, the frames of these cameras are tiled and returned.
        lazy_render: skip rendering the observations the policy does not read.
    """
    start = time.perf_counter()
    policy.reset()
    rendering = bool(getattr(env, "rendering", False))
    lazy = lazy_render and rendering and not video_cameras and hasattr(env, "set_rendering")
    frames: list[np.ndarray] | None = [] if video_cameras else None
    success, steps = False, 0
    obs = env.reset(seed=env_seed)
    try:
        for t in range(max_steps):
            if frames is not None and video_cameras:
                frames.append(tile_cameras(obs["images"], video_cameras))
            action = np.asarray(
                policy.select_action({**obs, "instruction": instruction, "task": task}), np.float32
            )
            if lazy:
                env.set_rendering(t + 1 < max_steps and needs_observation(policy))
            obs, _reward, success, _info = env.step(action)
            steps = t + 1
            if success:
                break
    finally:
        if lazy:
            env.set_rendering(rendering)
    if frames is not None and video_cameras:
        frames.append(tile_cameras(obs["images"], video_cameras))
    return RolloutOutcome(bool(success), steps, time.perf_counter() - start, frames)


@dataclass(frozen=True)
class RolloutJob:
    """One rollout to run: which policy run and cell it belongs to, its seeds, instruction and video path.

    ``cameras``, ``image_size`` and ``pointcloud_points`` come from the run's config (what the policy sees).
    """

    suite: str
    run_dir: str
    cameras: tuple[str, ...]
    image_size: int
    pointcloud_points: int | None
    cell: CellKey
    seed_index: int
    rollout_index: int
    env_seed: int
    instruction: str
    video_path: str | None
    video_rel: str | None


class _Worker:
    """Per-process state: the most recent policies (loaded on first use) and environments, both bounded."""

    def __init__(self, max_steps: int, lazy_render: bool = True) -> None:
        self.max_steps, self.lazy_render = max_steps, lazy_render
        self.policies: OrderedDict[str, Policy] = OrderedDict()
        self.envs: OrderedDict[tuple[str, str, tuple[str, ...], int, int | None], Any] = OrderedDict()

    def policy(self, run_dir: str) -> Policy:
        if run_dir in self.policies:
            self.policies.move_to_end(run_dir)
            return self.policies[run_dir]
        while len(self.policies) >= POLICIES_PER_WORKER:
            self.policies.popitem(last=False)  # drop before loading: at most POLICIES_PER_WORKER in memory
        policy = self.policies[run_dir] = load_policy(run_dir)
        return policy

    def env(
        self, spec: SuiteSpec, task: str, cameras: tuple[str, ...], image_size: int, points: int | None = None
    ) -> Any:
        key = (spec.name, task, cameras, image_size, points)
        if key in self.envs:
            self.envs.move_to_end(key)
            return self.envs[key]
        while len(self.envs) >= ENVS_PER_WORKER:
            self.envs.popitem(last=False)[1].close()
        cloud = points is not None and bool(cameras)
        env = self.envs[key] = spec.make_env(
            task,
            cameras=cameras or spec.default_cameras[:1],
            size=image_size,
            render=bool(cameras),
            pointcloud=cloud,
            pointcloud_points=points if cloud and points is not None else 1024,
        )
        return env

    def run(self, job: RolloutJob) -> RolloutRecord:
        spec = get_suite(job.suite)
        record = job.video_path is not None
        cams = job.cameras or (
            spec.default_cameras[:1] if record else ()
        )  # a policy that sees none: film one
        policy = self.policy(job.run_dir)
        env = self.env(
            spec, job.cell.task, cams, job.image_size, job.pointcloud_points if job.cameras else None
        )
        ep = run_episode(
            policy,
            env,
            job.cell.task,
            job.env_seed,
            job.instruction,
            self.max_steps,
            cams if record else None,
            lazy_render=self.lazy_render,
        )
        if record and ep.frames:
            assert job.video_path is not None
            write_mp4(ep.frames, job.video_path, fps=30.0)
        return RolloutRecord(
            job.seed_index,
            job.rollout_index,
            job.env_seed,
            ep.success,
            ep.steps,
            job.instruction,
            ep.seconds,
            job.video_rel if record else None,
        )

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()
        self.policies.clear()


_WORKER: _Worker | None = None


def _init_worker(max_steps: int, lazy_render: bool) -> None:
    """Pool initializer: one thread per worker (the pool already fills the cores); policies load lazily."""
    global _WORKER
    os.environ["OMP_NUM_THREADS"] = "1"
    _WORKER = _Worker(max_steps, lazy_render)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _run_job(job: RolloutJob) -> RolloutRecord:
    assert _WORKER is not None, "worker not initialised"
    record = _WORKER.run(job)
    if "torch" in sys.modules:  # a policy load may import torch after the initializer ran
        sys.modules["torch"].set_num_threads(1)
    return record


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
                )
            )
    return jobs


def _execute(
    jobs: list[RolloutJob], max_steps: int, lazy_render: bool, workers: int, progress: bool
) -> Iterator[tuple[RolloutJob, RolloutRecord]]:
    """Yields (job, record) as rollouts finish; in-process for one worker, else one spawn process pool.

    Jobs are submitted in order (grouped by run), so a worker rarely has to load a policy again.
    """
    bar = tqdm(total=len(jobs), desc="rollouts", unit="ep", disable=not progress, file=sys.stderr)
    if workers == 1:
        worker = _Worker(max_steps, lazy_render)
        try:
            for job in jobs:
                yield job, worker.run(job)
                bar.update()
        finally:
            worker.close()
            bar.close()
        return
    pool = ProcessPoolExecutor(
        workers,
        mp_context=mp.get_context("spawn"),
        initializer=_init_worker,
        initargs=(max_steps, lazy_render),
    )
    try:
        futures: dict[Future, RolloutJob] = {pool.submit(_run_job, j): j for j in jobs}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()
            bar.update()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        bar.close()


def _plan_run(
    spec: SuiteSpec,
    run_dir: str | Path,
    tasks: Sequence[str],
    rollouts: int,
    seeds: Sequence[int],
    max_steps: int,
) -> _RunPlan:
    """Reads a run's config, builds its cell parameters and runs the leakage guard for its tasks."""
    cfg = read_run_config(run_dir)
    check_suite(cfg, spec)
    for task in tasks:
        spec.check_task(task)
    params = CellParams(
        rollouts, tuple(seeds), policy_checksum(run_dir), max_steps, cfg.cameras, cfg.image_size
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
) -> EvalRun:
    """Evaluates several policy runs, each on its tasks, in one process pool; one cell per (run, task).

    Every run is planned first (config, checksum, leakage guard, cells already on disk with the same
    parameters are reused), then all remaining rollouts go to one pool, grouped by run. A cell is saved as
    soon as its last rollout arrives, so an interrupted evaluation resumes from the finished cells.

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
    plans = [_plan_run(spec, run_dir, tasks, rollouts, seeds, max_steps) for run_dir, tasks in runs]
    owner: dict[CellKey, _RunPlan] = {}
    order: list[CellKey] = []
    for plan in plans:
        for task in plan.tasks:
            key = CellKey(spec.name, task, plan.cfg.num_demos, plan.cfg.seed, plan.cfg.method)
            if key in owner:
                raise UserError(
                    f"runs {owner[key].run_dir!r} and {plan.run_dir!r} both fill cell {key.task}/{key.stem} "
                    "(same task, method, num_demos and seed); give them distinct 'method' or 'seed' labels"
                    if owner[key].run_dir != plan.run_dir
                    else f"run {plan.run_dir!r} lists task {task!r} twice"
                )
            owner[key] = plan
            order.append(key)
    done: dict[CellKey, CellResult] = {}
    jobs: list[RolloutJob] = []
    for key in order:
        plan = owner[key]
        stored, why = load_cell(out, key, plan.params)
        if stored is not None:
            done[key] = stored
            continue
        if why != "missing":
            print(f"[eval] recomputing {key.task}/{key.stem}: {why}", file=sys.stderr)
        jobs += _jobs_for(plan, key, out, videos)
    reused = len(done)
    pending: dict[CellKey, list[RolloutRecord]] = defaultdict(list)
    expected = rollouts * len(tuple(seeds))
    lazy = render == "lazy"
    finished = _execute(jobs, max_steps, lazy, min(workers, len(jobs)), progress) if jobs else iter(())
    for job, rec in finished:
        pending[job.cell].append(rec)
        if len(pending[job.cell]) == expected:
            recs = tuple(sorted(pending.pop(job.cell), key=lambda r: (r.seed_index, r.rollout_index)))
            plan = owner[job.cell]
            # stamped here, so that every copy of the cell (the run's record) says when it finished
            result = CellResult(job.cell, plan.params, recs, plan.run_dir, datetime.now(UTC).isoformat())
            save_cell(out, result)
            done[job.cell] = result
    return EvalRun(tuple(done[k] for k in order), len(jobs), reused)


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
    done = {job.rollout_index: rec for job, rec in _execute(jobs, steps, True, workers, progress)}
    return [done[i] for i in range(len(jobs))]
