"""Rolling policies out in the real simulator, on both cores, cell by cell (paper §4, "Evaluation").

Success is the environment's own success flag at any step within the step limit (500 in Meta-World);
a rollout stops at its first success. Evaluation seeds are ``EVAL_SEED_BASE + seed_index * SEED_STRIDE +
rollout_index``: never below ``EVAL_SEED_BASE``, so they are disjoint from every demonstration seed.
Rollouts run in a process pool whose workers each load the policy once; each finished cell is written to
disk atomically, and cells already on disk with the same parameters are skipped (resume).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from collections import defaultdict
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from raea.eval.cells import CellKey, CellParams, CellResult, RolloutRecord, load_cell, save_cell
from raea.eval.policies import (
    Policy,
    RunConfig,
    check_leakage,
    load_policy,
    policy_checksum,
    read_run_config,
)
from raea.eval.video import tile_cameras, write_mp4

SEED_STRIDE = 100_000
"""Environment seeds per evaluation seed index (so seed indices never share a rollout)."""

DEFAULT_VIDEO_CAMERAS = ("corner",)
"""Cameras recorded for a policy that sees none (the scripted expert)."""


def eval_env_seed(seed_index: int, rollout_index: int) -> int:
    """The environment seed of rollout ``rollout_index`` of evaluation seed index ``seed_index``."""
    from raea.sim.metaworld import EVAL_SEED_BASE

    if seed_index < 0 or not 0 <= rollout_index < SEED_STRIDE:
        raise ValueError(
            f"need seed_index >= 0 and 0 <= rollout_index < {SEED_STRIDE}, got seed_index={seed_index}, "
            f"rollout_index={rollout_index}"
        )
    return EVAL_SEED_BASE + seed_index * SEED_STRIDE + rollout_index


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
) -> RolloutOutcome:
    """Rolls ``policy`` out once in ``env`` (a ``MetaWorldEnv``) until first success or ``max_steps``.

    Args:
        policy: the policy; reset before the first step.
        env: the environment, already built for ``task``.
        task: task name, passed to the policy as ``observation["task"]``.
        env_seed: seed for ``env.reset``.
        instruction: passed to the policy as ``observation["instruction"]``.
        max_steps: step limit.
        video_cameras: if given, the frames of these cameras are tiled and returned.
    """
    start = time.perf_counter()
    policy.reset()
    obs = env.reset(seed=env_seed)
    frames: list[np.ndarray] | None = [] if video_cameras else None
    success, steps = False, 0
    for t in range(max_steps):
        if frames is not None and video_cameras:
            frames.append(tile_cameras(obs["images"], video_cameras))
        action = np.asarray(
            policy.select_action({**obs, "instruction": instruction, "task": task}), np.float32
        )
        obs, _reward, success, _info = env.step(action)
        steps = t + 1
        if success:
            break
    if frames is not None and video_cameras:
        frames.append(tile_cameras(obs["images"], video_cameras))
    return RolloutOutcome(bool(success), steps, time.perf_counter() - start, frames)


@dataclass(frozen=True)
class RolloutJob:
    """One rollout to run: which cell it fills, its seeds, its instruction and where its video goes."""

    cell: CellKey
    seed_index: int
    rollout_index: int
    env_seed: int
    instruction: str
    video_path: str | None
    video_rel: str | None


class _Worker:
    """Per-process state: the policy (loaded once) and one environment per (task, cameras)."""

    def __init__(self, run_dir: str, cameras: tuple[str, ...], image_size: int, max_steps: int) -> None:
        self.policy = load_policy(run_dir)
        self.cameras, self.image_size, self.max_steps = cameras, image_size, max_steps
        self.envs: dict[tuple[str, tuple[str, ...]], Any] = {}

    def env(self, task: str, cameras: tuple[str, ...]) -> Any:
        from raea.sim.metaworld import MetaWorldEnv

        key = (task, cameras)
        if key not in self.envs:
            cams = cameras or DEFAULT_VIDEO_CAMERAS
            self.envs[key] = MetaWorldEnv(task, cameras=cams, size=self.image_size, render=bool(cameras))
        return self.envs[key]

    def run(self, job: RolloutJob) -> RolloutRecord:
        record = job.video_path is not None
        cams = self.cameras or (DEFAULT_VIDEO_CAMERAS if record else ())
        env = self.env(job.cell.task, cams)
        ep = run_episode(
            self.policy,
            env,
            job.cell.task,
            job.env_seed,
            job.instruction,
            self.max_steps,
            cams if record else None,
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


_WORKER: _Worker | None = None


def _init_worker(run_dir: str, cameras: tuple[str, ...], image_size: int, max_steps: int) -> None:
    """Pool initializer: one thread per worker (the pool already fills the cores), then load the policy once."""
    global _WORKER
    os.environ["OMP_NUM_THREADS"] = "1"
    _WORKER = _Worker(run_dir, cameras, image_size, max_steps)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _run_job(job: RolloutJob) -> RolloutRecord:
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.run(job)


@dataclass(frozen=True)
class EvalRun:
    """What :func:`evaluate_policy` did: every cell (reused or new) and how many rollouts it executed."""

    cells: tuple[CellResult, ...]
    executed_rollouts: int
    reused_cells: int


def _jobs_for(key: CellKey, params: CellParams, out: Path, videos: int) -> list[RolloutJob]:
    from raea.sim.metaworld import instructions

    texts = instructions(key.task)
    jobs = []
    for si, s in enumerate(params.seeds):
        for r in range(params.rollouts):
            n = si * params.rollouts + r
            rel = f"videos/{key.suite}/{key.task}/{key.stem}__rollout-{s}-{r}.mp4" if n < videos else None
            jobs.append(
                RolloutJob(
                    key,
                    s,
                    r,
                    eval_env_seed(s, r),
                    texts[n % len(texts)],
                    str(out / rel) if rel else None,
                    rel,
                )
            )
    return jobs


def _execute(jobs: list[RolloutJob], worker_args: tuple, workers: int, progress: bool):  # noqa: ANN202
    """Yields (job, record) as rollouts finish; in-process for one worker, else a spawn process pool."""
    bar = tqdm(total=len(jobs), desc="rollouts", unit="ep", disable=not progress, file=sys.stderr)
    if workers == 1:
        worker = _Worker(*worker_args)
        try:
            for job in jobs:
                yield job, worker.run(job)
                bar.update()
        finally:
            worker.close()
            bar.close()
        return
    pool = ProcessPoolExecutor(
        workers, mp_context=mp.get_context("spawn"), initializer=_init_worker, initargs=worker_args
    )
    try:
        futures: dict[Future, RolloutJob] = {pool.submit(_run_job, j): j for j in jobs}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()
            bar.update()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        bar.close()


def _plan(
    cfg: RunConfig, params: CellParams, tasks: Sequence[str], suite: str, out: Path, videos: int
) -> tuple[list[CellResult], list[RolloutJob]]:
    """Stored cells that can be reused, and the rollout jobs of every other cell."""
    done: list[CellResult] = []
    jobs: list[RolloutJob] = []
    for task in tasks:
        key = CellKey(suite, task, cfg.num_demos, cfg.seed, cfg.method)
        stored, why = load_cell(out, key, params)
        if stored is not None:
            done.append(stored)
            continue
        if why != "missing":
            print(f"[eval] recomputing {key.task}/{key.stem}: {why}", file=sys.stderr)
        jobs += _jobs_for(key, params, out, videos)
    return done, jobs


def evaluate_policy(
    run_dir: str | Path,
    tasks: Sequence[str],
    *,
    out: str | Path,
    rollouts: int,
    seeds: Sequence[int],
    suite: str = "metaworld",
    videos: int = 2,
    workers: int = 2,
    max_steps: int = 500,
    progress: bool = True,
) -> EvalRun:
    """Evaluates one policy run on ``tasks``: one cell per task, resuming from cells already on disk.

    Args:
        run_dir: the policy's RUN directory.
        tasks: tasks to evaluate.
        out: output folder (``cells/`` and ``videos/`` go under it).
        rollouts: rollouts per evaluation seed index.
        seeds: evaluation seed indices.
        suite: suite label for the cell keys.
        videos: rollouts per cell saved as mp4.
        workers: processes (1 = in this process).
        max_steps: step limit per rollout.
        progress: show a tqdm bar.

    Raises:
        LeakageError: the policy's bank or demos hold an evaluated task or episode.
        ValueError: bad arguments.
    """
    if workers < 1 or videos < 0 or not tasks:
        raise ValueError(
            f"need workers >= 1, videos >= 0 and some tasks; got workers={workers}, videos={videos}, tasks={list(tasks)}"
        )
    cfg = read_run_config(run_dir)
    params = CellParams(
        rollouts, tuple(seeds), policy_checksum(run_dir), max_steps, cfg.cameras, cfg.image_size
    )
    env_seeds = [eval_env_seed(s, r) for s in params.seeds for r in range(rollouts)]
    check_leakage(cfg, tasks, env_seeds)
    out = Path(out)
    done, jobs = _plan(cfg, params, tasks, suite, out, videos)
    reused = len(done)
    pending: dict[CellKey, list[RolloutRecord]] = defaultdict(list)
    expected = rollouts * len(params.seeds)
    worker_args = (str(run_dir), cfg.cameras, cfg.image_size, max_steps)
    finished = _execute(jobs, worker_args, min(workers, len(jobs)), progress) if jobs else iter(())
    for job, rec in finished:
        pending[job.cell].append(rec)
        if len(pending[job.cell]) == expected:
            recs = tuple(sorted(pending.pop(job.cell), key=lambda r: (r.seed_index, r.rollout_index)))
            result = CellResult(job.cell, params, recs, str(run_dir))
            save_cell(out, result)
            done.append(result)
    order = {t: i for i, t in enumerate(tasks)}
    cells = tuple(sorted(done, key=lambda c: order[c.key.task]))
    return EvalRun(cells, len(jobs), reused)
