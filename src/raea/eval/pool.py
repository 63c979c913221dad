"""Rolling policies out, one episode at a time, on a pool of worker processes (paper §4, "Evaluation").

:func:`run_episode` rolls a policy out once in an environment until its first success or the step limit.
:func:`execute` runs many :class:`RolloutJob` on both cores: each spawned worker keeps the policies and
environments it used last (loaded on first use), one thread each. Cameras are rendered only for the steps
whose observation the policy reads (``needs_observation``, e.g. once per action chunk) or when a video is
recorded; the results are the same as rendering every step.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm import tqdm

from raea.eval.cells import CellKey, RolloutRecord
from raea.eval.video import tile_cameras, write_mp4
from raea.run import Policy, load_policy, needs_observation
from raea.schema import STATE_VIEW
from raea.sim.base import SuiteSpec, get_suite

RENDER_MODES = ("lazy", "every")
"""``"lazy"``: render only the observations the policy reads (or records); ``"every"``: after every step."""

POLICIES_PER_WORKER = 2
"""Loaded policies a worker keeps (the most recently used); jobs arrive grouped by run."""

ENVS_PER_WORKER = 8
"""Environments a worker keeps, one per (task, cameras, image size); the least recently used is closed."""


@dataclass(frozen=True)
class RolloutOutcome:
    """Outcome of one rollout: success flag, steps taken, wall time, (if recorded) tiled frames, and for a
    retrieving policy the share of its retrieved fragments that belong to the rollout's task, and the share
    that come from its own robot."""

    success: bool
    steps: int
    seconds: float
    frames: list[np.ndarray] | None
    retrieval_precision: float | None = None
    episode_return: float | None = None
    retrieval_own_robot: float | None = None


def run_episode(
    policy: Policy,
    env: Any,
    task: str,
    env_seed: int,
    instruction: str,
    max_steps: int,
    video_cameras: Sequence[str] | None = None,
    lazy_render: bool = True,
    return_steps: int | None = None,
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
        return_steps: also sum the env's rewards over the first ``return_steps`` steps (the episode
            return REGENT normalises), stepping on after a success until then; the success and its step
            are those of the first success either way.
    """
    start = time.perf_counter()
    policy.reset()
    rendering = bool(getattr(env, "rendering", False))
    lazy = lazy_render and rendering and not video_cameras and hasattr(env, "set_rendering")
    frames: list[np.ndarray] | None = [] if video_cameras else None
    success, steps, t, total = False, 0, 0, 0.0
    horizon = return_steps or 0
    obs = env.reset(seed=env_seed)
    try:
        while t < max_steps:
            if frames is not None and video_cameras:
                frames.append(tile_cameras(obs["images"], video_cameras))
            action = np.asarray(
                policy.select_action({**obs, "instruction": instruction, "task": task}), np.float32
            )
            if lazy:
                env.set_rendering(t + 1 < max_steps and needs_observation(policy))
            obs, reward, done, _info = env.step(action)
            total += float(reward) if t < horizon else 0.0
            t += 1
            if done and not success:
                success, steps = True, t
            if success and t >= horizon:
                break
    finally:
        if lazy:
            env.set_rendering(rendering)
    steps = steps if success else t
    if frames is not None and video_cameras:
        frames.append(tile_cameras(obs["images"], video_cameras))
    retrieved = getattr(policy, "retrieved_tasks", None)
    precision = sum(t == task for t in retrieved) / len(retrieved) if retrieved else None
    robots = getattr(policy, "retrieved_robots", None)
    robot = getattr(getattr(policy, "embodiment", None), "name", None)
    own = sum(e == robot for e in robots) / len(robots) if robots else None
    seconds = time.perf_counter() - start
    return RolloutOutcome(success, steps, seconds, frames, precision, total if return_steps else None, own)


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
    return_steps: int | None = None


class _Worker:
    """Per-process state: the most recent policies (loaded on first use) and environments, both bounded."""

    def __init__(self, max_steps: int, lazy_render: bool = True, device: str = "cpu") -> None:
        self.max_steps, self.lazy_render, self.device = max_steps, lazy_render, device
        self.policies: OrderedDict[str, Policy] = OrderedDict()
        self.envs: OrderedDict[tuple[str, str, tuple[str, ...], int, int | None], Any] = OrderedDict()

    def policy(self, run_dir: str) -> Policy:
        if run_dir in self.policies:
            self.policies.move_to_end(run_dir)
            return self.policies[run_dir]
        while len(self.policies) >= POLICIES_PER_WORKER:
            self.policies.popitem(last=False)  # drop before loading: at most POLICIES_PER_WORKER in memory
        policy = self.policies[run_dir] = load_policy(run_dir, device=self.device)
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
        seen = tuple(c for c in job.cameras if c != STATE_VIEW)  # the state view renders nothing
        cams = seen or (spec.default_cameras[:1] if record else ())  # a policy that sees none: film one
        policy = self.policy(job.run_dir)
        env = self.env(spec, job.cell.task, cams, job.image_size, job.pointcloud_points if seen else None)
        ep = run_episode(
            policy,
            env,
            job.cell.task,
            job.env_seed,
            job.instruction,
            self.max_steps,
            cams if record else None,
            lazy_render=self.lazy_render,
            return_steps=job.return_steps,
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
            ep.retrieval_precision,
            ep.episode_return,
            ep.retrieval_own_robot,
        )

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()
        self.policies.clear()


_WORKER: _Worker | None = None


def _init_worker(max_steps: int, lazy_render: bool, device: str) -> None:
    """Pool initializer: one thread per worker (the pool already fills the cores); policies load lazily."""
    global _WORKER
    os.environ["OMP_NUM_THREADS"] = "1"
    _WORKER = _Worker(max_steps, lazy_render, device)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _run_job(job: RolloutJob) -> RolloutRecord:
    assert _WORKER is not None, "worker not initialised"
    record = _WORKER.run(job)
    if "torch" in sys.modules:  # a policy load may import torch after the initializer ran
        sys.modules["torch"].set_num_threads(1)
    return record


def execute(
    jobs: list[RolloutJob],
    max_steps: int,
    lazy_render: bool,
    workers: int,
    progress: bool,
    device: str = "cpu",
) -> Iterator[tuple[RolloutJob, RolloutRecord]]:
    """Yields (job, record) as rollouts finish; in-process for one worker, else one spawn process pool.

    Jobs are submitted in order (grouped by run), so a worker rarely has to load a policy again.
    """
    bar = tqdm(total=len(jobs), desc="rollouts", unit="ep", disable=not progress, file=sys.stderr)
    if workers == 1:
        worker = _Worker(max_steps, lazy_render, device)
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
        initargs=(max_steps, lazy_render, device),
    )
    try:
        futures: dict[Future, RolloutJob] = {pool.submit(_run_job, j): j for j in jobs}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()
            bar.update()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        bar.close()
