"""``raea collect SUITE``: scripted-expert demonstrations into a LeRobot v3.0 dataset (paper §4's demos).

Runs a suite's scripted experts in a pool of worker processes (one simulator each), keeps only episodes
that reach the environment's own success flag, and appends them to the episode store in a fixed order,
so a run is deterministic for its seed and an interrupted run resumes where it stopped. Everything
suite-specific (environments, experts, instructions, cameras, seed bases) comes from the suite's
:class:`~raea.sim.base.SuiteSpec`.

Seeds: episode ``j`` of task ``t`` tries the candidate seeds ``episode_seed(S, t, j, k)`` for
``k = 0, 1, ...`` and keeps the first that succeeds; all are below the suite's ``eval_seed_base``.
"""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Generator, Sequence
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro
from tqdm import tqdm

from raea.schema import Episode
from raea.sim.base import SimError, SuiteSpec, get_suite

MAX_TRIES = 100
"""Candidate seeds per episode before collection gives up on it."""


@dataclass(frozen=True)
class CollectCmd:
    """Collect successful scripted-expert episodes of a suite's tasks into a LeRobot v3.0 dataset.

    Attributes:
        suite: the simulator (``metaworld``).
        tasks: comma-separated task names and task-set names (e.g. ``r3m5``, ``all``).
        out: dataset folder; an existing dataset with the same settings is resumed.
        episodes: successful episodes to collect per task.
        cameras: comma-separated camera names (default: the suite's two default cameras).
        size: square image size in pixels (default: the suite's).
        depth: also store per-camera depth maps (metres).
        pointcloud: also store a workspace-cropped point cloud per step.
        pointcloud_points: points per cloud.
        audio: also store spoken versions of the instructions (espeak-ng).
        seed: base seed S; episode seeds derive from (S, task, episode index).
        workers: simulator worker processes (1 = run in this process).
        stop_after: steps to keep recording after the first success.
        progress: show a progress bar.
    """

    suite: Annotated[str, tyro.conf.Positional]
    tasks: str
    out: Path
    episodes: int = 10
    cameras: str | None = None
    size: int | None = None
    depth: bool = False
    pointcloud: bool = False
    pointcloud_points: int = 1024
    audio: bool = False
    seed: int = 0
    workers: int = 2
    stop_after: int = 10
    progress: bool = True

    def __post_init__(self) -> None:
        spec = get_suite(self.suite)
        spec.resolve_tasks(self.tasks)
        spec.resolve_cameras(self.cameras)
        if not 1 <= self.episodes <= 100_000:
            raise SimError(f"--episodes must be in 1..100000, got {self.episodes}")
        if self.size is not None and not 8 <= self.size <= 2048:
            raise SimError(f"--size must be 8..2048 pixels, got {self.size}")
        if not 0 <= self.seed < 2**31:
            raise SimError(f"--seed must be in 0..2**31-1, got {self.seed}")
        if not 1 <= self.workers <= 64:
            raise SimError(f"--workers must be in 1..64, got {self.workers}")
        if not 0 <= self.stop_after < spec.max_steps:
            raise SimError(f"--stop-after must be 0..{spec.max_steps - 1} steps, got {self.stop_after}")
        if not 1 <= self.pointcloud_points <= 1_000_000:
            raise SimError(f"--pointcloud-points must be in 1..1000000, got {self.pointcloud_points}")
        if self.out.exists() and not self.out.is_dir():
            raise SimError(f"--out {str(self.out)!r} exists and is not a folder")

    @property
    def spec(self) -> SuiteSpec:
        return get_suite(self.suite)

    @property
    def task_list(self) -> list[str]:
        return self.spec.resolve_tasks(self.tasks)

    @property
    def camera_list(self) -> list[str]:
        return self.spec.resolve_cameras(self.cameras)

    @property
    def image_size(self) -> int:
        return self.size if self.size is not None else self.spec.image_size


@dataclass
class EpisodeResult:
    """What a worker returns for one requested episode."""

    task: str
    index: int
    episode: Episode | None
    failures: int
    env_steps: int
    error: str | None = None


@dataclass
class TaskSummary:
    """Per-task counts of one collection run."""

    collected: int = 0
    skipped: int = 0
    failures: int = 0
    frames: int = 0
    env_steps: int = 0
    gave_up: list[int] = field(default_factory=list)


def episode_seed(seed: int, task: str, index: int, attempt: int, limit: int) -> int:
    """The ``attempt``-th candidate seed for episode ``index`` of ``task`` under base seed ``seed``.

    Candidates of one task never collide (``index * MAX_TRIES + attempt`` after a per-(seed, task)
    offset) and are always below ``limit`` (the suite's ``eval_seed_base``).
    """
    if not 0 <= attempt < MAX_TRIES:
        raise ValueError(f"attempt must be 0..{MAX_TRIES - 1}, got {attempt}")
    digest = hashlib.blake2b(f"{seed}/{task}".encode(), digest_size=8).digest()
    offset = int.from_bytes(digest, "little") % limit
    return (offset + index * MAX_TRIES + attempt) % limit


def episode_id(task: str, index: int) -> str:
    """The dataset-wide id of episode ``index`` of ``task``."""
    return f"{task}/{index:06d}"


def rollout(
    env: Any,
    seed: int,
    stop_after: int,
    *,
    replay: np.ndarray | None = None,
    snapshots: list | None = None,
) -> tuple[list[dict], np.ndarray, np.ndarray, int | None]:
    """Runs the expert from ``reset(seed)`` until ``stop_after`` steps after first success or the limit.

    With ``replay`` (the actions of an earlier rollout from the same seed), steps those actions instead of
    asking the expert: the same physics, without the expert's work (a motion planner's) a second time.
    With ``snapshots`` (a list, for an env that ``renders_snapshots``), appends ``env.snapshot()`` at
    every observation, so that :func:`render_snapshots` can draw them later.

    Returns:
        (observations, actions ``(T, A)`` as the expert gave them, success flags ``(T,)``, first success
        step or ``None``); ``actions[t]`` is taken after ``observations[t]`` and ``success[t]`` is the flag
        it produced.
    """
    obs = env.reset(seed)
    observations, actions, flags = [], [], []
    first: int | None = None
    for t in range(env.max_steps if replay is None else len(replay)):
        action = env.expert_action(obs) if replay is None else replay[t]
        observations.append(obs)
        if snapshots is not None:
            snapshots.append(env.snapshot())
        actions.append(action)
        obs, _, success, _ = env.step(action)
        flags.append(success)
        if success and first is None:
            first = t
        if replay is None and first is not None and t >= first + stop_after:
            break
    return observations, np.stack(actions), np.asarray(flags, bool), first


def render_snapshots(env: Any, observations: list[dict], snapshots: Sequence[Any]) -> None:
    """Adds to each of a state-only rollout's ``observations`` the images (and depth / point cloud) that
    ``env`` draws from its snapshot, without stepping the physics again."""
    for step, (obs, snap) in enumerate(zip(observations, snapshots, strict=True)):
        obs.update(env.render_snapshot(snap, step))


def build_episode(
    cfg: CollectCmd,
    task: str,
    index: int,
    seed: int,
    observations: list[dict],
    actions: np.ndarray,
    success: np.ndarray,
    audio: list[tuple[int, np.ndarray]] | None,
) -> Episode:
    """Packs one recorded rollout as an :class:`~raea.schema.Episode`."""
    spec = cfg.spec
    images = {c: np.stack([o["images"][c] for o in observations]) for c in cfg.camera_list}
    depth = (
        {c: np.stack([o["depth"][c] for o in observations]) for c in cfg.camera_list} if cfg.depth else None
    )
    cloud = np.stack([o["pointcloud"] for o in observations]) if cfg.pointcloud else None
    extra = {}
    if spec.environment_state_dim is not None:
        extra["environment_state"] = np.stack([o["state"] for o in observations]).astype(np.float32)
    return Episode(
        source=spec.source,
        embodiment=spec.embodiment,
        episode_id=episode_id(task, index),
        task=task,
        instructions=list(spec.instructions(task)),
        images=images,
        proprio=np.stack([o["proprio"] for o in observations]).astype(np.float32),
        actions=np.asarray(actions, np.float32),
        depth=depth,
        pointcloud=cloud,
        audio=audio,
        success=success,
        seed=seed,
        fps=spec.fps,
        extra=extra,
    )


class _Worker:
    """One simulator process's state: an env for the current task and its spoken instructions."""

    def __init__(self, cfg: CollectCmd) -> None:
        self.cfg = cfg
        self.task: str | None = None
        self.env: Any = None
        self.audio: list[tuple[int, np.ndarray]] | None = None

    def _switch(self, task: str) -> None:
        from raea.sim.speech import speak_all

        if self.env is not None:
            self.env.close()
        cfg = self.cfg
        self.env = cfg.spec.make_env(
            task,
            cameras=cfg.camera_list,
            size=cfg.image_size,
            depth=cfg.depth,
            pointcloud=cfg.pointcloud,
            pointcloud_points=cfg.pointcloud_points,
        )
        self.audio = speak_all(cfg.spec.instructions(task)) if cfg.audio else None
        self.task = task

    def run(self, job: tuple[str, int]) -> EpisodeResult:
        """Collects episode ``index`` of ``task``: dry-runs candidate seeds without rendering, then renders
        the successful seed's saved states (an env that ``renders_snapshots``) or steps its actions
        again, rendered."""
        task, index = job
        if task != self.task:
            self._switch(task)
        env, cfg, steps = self.env, self.cfg, 0
        for attempt in range(MAX_TRIES):
            seed = episode_seed(cfg.seed, task, index, attempt, cfg.spec.eval_seed_base)
            env.set_rendering(False)
            snaps: list | None = [] if getattr(env, "renders_snapshots", False) else None
            obs, acts, flags, first = rollout(env, seed, cfg.stop_after, snapshots=snaps)
            steps += len(acts)
            if first is None:
                continue
            env.set_rendering(True)
            if snaps is not None:  # the dry run's own states, drawn: no physics a second time
                render_snapshots(env, obs, snaps)
                ep = build_episode(cfg, task, index, seed, obs, acts, flags, self.audio)
                return EpisodeResult(task, index, ep, attempt, steps)
            # the same actions again, rendered
            obs, acts, flags, first_again = rollout(env, seed, cfg.stop_after, replay=acts)
            steps += len(acts)
            if first_again != first:  # physics should not depend on rendering; never keep a mismatch
                continue
            ep = build_episode(cfg, task, index, seed, obs, acts, flags, self.audio)
            return EpisodeResult(task, index, ep, attempt, steps)
        return EpisodeResult(task, index, None, MAX_TRIES, steps, f"no success in {MAX_TRIES} seeds")


_WORKER: _Worker | None = None


def _init_worker(cfg: CollectCmd) -> None:
    global _WORKER
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _WORKER = _Worker(cfg)


def _run_job(job: tuple[str, int]) -> EpisodeResult:
    assert _WORKER is not None, "worker process was not initialised"
    return _WORKER.run(job)


def _results(cfg: CollectCmd, jobs: Sequence[tuple[str, int]]) -> Generator[EpisodeResult, None, None]:
    """Yields results in job order, from a process pool (``workers > 1``) or in this process."""
    if cfg.workers == 1 or len(jobs) <= 1:
        worker = _Worker(cfg)
        try:
            yield from (worker.run(job) for job in jobs)
        finally:
            if worker.env is not None:
                worker.env.close()
        return
    ctx = mp.get_context("spawn")  # fresh interpreters: no GL context or MuJoCo state is forked
    pool = ctx.Pool(min(cfg.workers, len(jobs)), initializer=_init_worker, initargs=(cfg,))
    try:
        yield from pool.imap(_run_job, jobs, chunksize=1)
        pool.close()
    finally:
        pool.terminate()
        pool.join()


def _writer(cfg: CollectCmd) -> Any:
    """Opens (or resumes) the LeRobot v3.0 dataset at ``cfg.out`` for this configuration."""
    from raea.datasets import LeRobotWriter

    spec = cfg.spec
    fingerprint = {
        "generator": f"raea collect {spec.name}",
        **spec.fingerprint(),
        "seed": cfg.seed,
        "size": cfg.image_size,
        "stop_after": cfg.stop_after,
    }
    size = cfg.image_size
    return LeRobotWriter(
        cfg.out,
        embodiment=spec.embodiment,
        fps=spec.fps,
        robot_type=spec.robot_type,
        source=spec.source,
        cameras={c: (size, size) for c in cfg.camera_list},
        depth=cfg.depth,
        pointcloud_points=cfg.pointcloud_points if cfg.pointcloud else None,
        audio=cfg.audio,
        environment_state_dim=spec.environment_state_dim,
        fingerprint=fingerprint,
    )


def collect(
    cfg: CollectCmd, on_episode: Callable[[EpisodeResult], None] | None = None
) -> dict[str, TaskSummary]:
    """Collects ``cfg.episodes`` successful episodes per task into ``cfg.out``, resuming a previous run.

    Args:
        cfg: the collection settings.
        on_episode: called after each episode is durably written (progress hooks, tests).

    Returns:
        Task name -> counts for this run.
    """
    tasks = cfg.task_list
    summary = {t: TaskSummary() for t in tasks}
    with _writer(cfg) as writer:
        done = set(writer.committed_episode_ids)
        jobs = []
        for t in tasks:
            for j in range(cfg.episodes):
                if episode_id(t, j) in done:
                    summary[t].skipped += 1
                else:
                    jobs.append((t, j))
        with (
            tqdm(total=len(jobs), desc="collect", unit="ep", disable=not jobs or not cfg.progress) as bar,
            closing(_results(cfg, jobs)) as results,
        ):
            for res in results:
                s = summary[res.task]
                s.failures += res.failures
                s.env_steps += res.env_steps
                if res.episode is None:
                    s.gave_up.append(res.index)
                else:
                    writer.add_episode(res.episode)
                    s.collected += 1
                    s.frames += res.episode.length
                bar.update(1)
                bar.set_postfix(task=res.task, failed=sum(x.failures for x in summary.values()))
                if on_episode is not None:
                    on_episode(res)
    return summary


def format_summary(summary: dict[str, TaskSummary], seconds: float, out: Path) -> str:
    """A table of episodes, failures and steps per task plus throughput."""
    width = max([len(t) for t in summary] + [4])
    lines = [f"{'task':<{width}}  new  existing  failed  frames  env_steps"]
    for t, s in summary.items():
        lines.append(
            f"{t:<{width}}  {s.collected:>3}  {s.skipped:>8}  {s.failures:>6}  {s.frames:>6}  {s.env_steps:>9}"
        )
        if s.gave_up:
            lines.append(f"  ! gave up on episode(s) {s.gave_up} after {MAX_TRIES} failed seeds each")
    new = sum(s.collected for s in summary.values())
    frames = sum(s.frames for s in summary.values())
    steps = sum(s.env_steps for s in summary.values())
    failed = sum(s.failures for s in summary.values())
    rate = f"{frames / seconds:.1f} recorded steps/s, {steps / seconds:.1f} env steps/s (incl. dry runs), "
    rate += f"{60.0 * new / seconds:.2f} episodes/min" if seconds > 0 else ""
    lines.append(
        f"total: {new} new episodes ({failed} failed seeds skipped), {frames} frames in {seconds:.1f} s: {rate}"
    )
    lines.append(f"dataset: {out}")
    return "\n".join(lines)


def run_collect(cfg: CollectCmd) -> int:
    """Collects, prints the per-task summary and returns the exit status (1 if an episode was given up)."""
    start = time.perf_counter()
    summary = collect(cfg)
    print(format_summary(summary, time.perf_counter() - start, cfg.out))
    return 1 if any(s.gave_up for s in summary.values()) else 0
