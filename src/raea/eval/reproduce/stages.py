"""The stages of a reproduction, as calls of the stage functions: collect, build the bank, train, evaluate.

:func:`resolve` turns a preset and the command's overrides into a :class:`Reproduction` for one suite
(concrete tasks, cameras, image size, step limit); :func:`plan` orders its training runs in groups. Each
stage calls the same function as its command (``raea collect``, ``raea bank build``, ``raea train``,
``raea baseline``, ``raea eval``) with that command's dataclass, so a reader can follow a run from here.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from raea.errors import UserError
from raea.eval.reproduce.presets import METHODS, Preset, check_method
from raea.sim.base import SuiteSpec, get_suite, suite_available, suite_names

DONE_MARKER = ".reproduce-done"
"""Written into a run folder once its training finished and it was labelled; a rerun skips it."""


@dataclass(frozen=True)
class Reproduction:
    """A preset made concrete for one suite: what is collected, trained and evaluated.

    Attributes are those of :class:`~raea.eval.reproduce.presets.Preset`, with task sets resolved to
    tasks and ``cameras``, ``size`` and ``max_steps`` resolved against the suite, and:

    Attributes:
        leave_one_out: every task is evaluated (a suite of few tasks, Franka Kitchen's five): the bank
            tasks are all of them, and each evaluated task gets its own bank of the others.
        robot_suites: the other simulators (robots) whose demos of every task join the bank of the
            methods that retrieve across robots (``raea-all-robots``, paper Table 4).
    """

    suite: str
    tasks: tuple[str, ...]
    demos: tuple[int, ...]
    train_seeds: tuple[int, ...]
    rollouts: int
    bank_tasks: tuple[str, ...]
    bank_episodes: int
    methods: tuple[str, ...]
    cameras: tuple[str, ...]
    size: int
    max_steps: int
    ablations: tuple[str, ...] = ()
    ablation_seeds: int = 0
    steps: int | None = None
    train: dict[str, Any] = field(default_factory=dict)
    leave_one_out: bool = False
    robot_suites: tuple[str, ...] = ()

    @property
    def spec(self) -> SuiteSpec:
        return get_suite(self.suite)

    def bank_dir(self, work: Path, task: str, robots: bool = False) -> Path:
        """The bank that a run on ``task`` retrieves from: of this robot only, or of every robot."""
        name = "bank-robots" if robots else "bank"
        return work / "banks" / f"{name}-without-{task}" if self.leave_one_out else work / name


def resolve(suite: str, preset: Preset, **overrides: Any) -> Reproduction:
    """``preset`` on ``suite``, with overrides of any :class:`Reproduction` field (``None`` = keep).

    Raises:
        UserError: an unknown task or method, or a bank that would hold an evaluated task.
    """
    spec = get_suite(suite)

    def task_set(name: str, fallback: Sequence[str]) -> tuple[str, ...]:
        return tuple(spec.resolve_tasks(name)) if name in spec.task_sets else tuple(fallback)

    evaluated = spec.resolve_tasks(spec.eval_tasks)
    tasks = task_set(preset.tasks or spec.eval_tasks, evaluated[:1])
    if overrides.get("tasks") is not None:
        tasks = tuple(spec.resolve_tasks(overrides.pop("tasks")))
    others = [t for t in spec.tasks if t not in tasks]
    bank = task_set(preset.bank_tasks, others) if preset.bank_tasks else tuple(others)
    leave_one_out = not bank
    if leave_one_out:
        bank = tuple(spec.tasks)
    r = Reproduction(
        suite=spec.name,
        tasks=tasks,
        demos=preset.demos,
        train_seeds=preset.train_seeds,
        rollouts=preset.rollouts,
        bank_tasks=bank,
        bank_episodes=preset.bank_episodes,
        methods=preset.methods,
        cameras=tuple(spec.default_cameras[: preset.n_cameras]),
        size=preset.size or spec.image_size,
        max_steps=preset.max_steps or spec.max_steps,
        ablations=preset.ablations,
        ablation_seeds=preset.ablation_seeds,
        steps=preset.steps,
        train=dict(preset.train),
    )
    r = replace(r, **{k: v for k, v in overrides.items() if v is not None})
    r = replace(r, leave_one_out=leave_one_out)
    across = [m for m in (*r.methods, *r.ablations) if check_method(m).robots]
    if across:
        robots = tuple(
            n
            for n in suite_names()
            if n != spec.name and suite_available(n) and get_suite(n).embodiment.name != spec.embodiment.name
        )
        if not robots:
            raise UserError(
                f"{across[0]} retrieves from other robots' demos, but no simulator of another robot is "
                f"registered (known: {', '.join(suite_names())})"
            )
        r = replace(r, robot_suites=robots)
    leaked = sorted(set(r.bank_tasks) & set(r.tasks))
    if leaked and not r.leave_one_out:
        raise UserError(f"the bank would hold evaluated task(s) {leaked}: remove them from the bank's tasks")
    return r


def demos_dir(work: Path, task: str, demos: int, method: str) -> Path:
    """The target demos ``method`` trains on: ``demos/<task>-<n>``, or ``...-pointcloud`` for point-cloud
    methods (the same episodes, same seeds, collected again with their point clouds)."""
    return work / "demos" / (f"{task}-{demos}" + ("-pointcloud" if METHODS[method].pointcloud else ""))


def run_dir(work: Path, method: str, task: str, demos: int, seed: int) -> Path:
    return work / "runs" / method / f"{task}-{demos}-seed{seed}"


@dataclass(frozen=True)
class Job:
    """One training run (method, task, demos, training seed) and its folder."""

    method: str
    task: str
    demos: int
    seed: int
    run: Path


def plan(r: Reproduction, work: Path) -> list[tuple[str, list[Job]]]:
    """The reproduction as groups of runs, in the order they are trained and evaluated.

    Seed-major: every main method at training seed 0 (each demo count), then seed 1, ...; the ablations
    follow, seed by seed (only the first ``ablation_seeds`` seeds, at the smallest demo count). Each group
    is trained, then evaluated in one process pool, then the report is rewritten, so a run cut off after
    any group leaves a report of complete, comparable seeds.
    """

    def jobs(methods: Sequence[str], n: int, seed: int) -> list[Job]:
        return [Job(m, t, n, seed, run_dir(work, m, t, n, seed)) for m in methods for t in r.tasks]

    groups = [(f"seed {s}, {n} demos", jobs(r.methods, n, s)) for s in r.train_seeds for n in r.demos]
    if r.ablations:
        seeds = r.train_seeds[: r.ablation_seeds] if r.ablation_seeds else r.train_seeds
        groups += [(f"ablations, seed {s}", jobs(r.ablations, min(r.demos), s)) for s in seeds]
    return groups


def collect_stage(r: Reproduction, work: Path, workers: int) -> None:
    """Target demos per (task, demos) and the bank's demos, then the bank; each resumes by itself."""
    from raea.bank.commands import BuildCmd, run_build
    from raea.sim.collect import CollectCmd, run_collect

    spec = r.spec
    counts = {n: set(r.methods) for n in r.demos}
    if r.ablations:
        counts[min(r.demos)] |= set(r.ablations)

    def collect(cmd: CollectCmd) -> None:
        print(f"\n[reproduce] collect {cmd.suite} {cmd.tasks} -> {cmd.out}", file=sys.stderr, flush=True)
        if run_collect(cmd) != 0:
            raise UserError(f"collection into {cmd.out} gave up on some episodes; see its summary above")

    common: dict[str, Any] = {"cameras": ",".join(r.cameras), "size": r.size, "workers": workers}
    for task in r.tasks:
        for n, methods in counts.items():
            for cloud in sorted({METHODS[m].pointcloud for m in methods}):
                out = demos_dir(work, task, n, "raea-obs-pointcloud" if cloud else "raea")
                collect(
                    CollectCmd(
                        spec.name,
                        task,
                        out,
                        episodes=n,
                        seed=spec.seed_bases.demos,
                        pointcloud=cloud,
                        **common,
                    )
                )
    # the bank's demos: one dataset, or one per task where each evaluated task's bank leaves it out
    by_task = {t: work / "bank-demos-by-task" / t for t in r.bank_tasks} if r.leave_one_out else {}
    for tasks, out in by_task.items() if by_task else [(",".join(r.bank_tasks), work / "bank-demos")]:
        collect(
            CollectCmd(spec.name, tasks, out, episodes=r.bank_episodes, seed=spec.seed_bases.bank, **common)
        )
    robot_demos = []  # every task of each other robot, seen by as many of its own cameras, at this size
    for name in r.robot_suites:
        other = get_suite(name)
        out = work / f"bank-demos-{name}"
        cameras = ",".join(other.default_cameras[: len(r.cameras)])
        seed = other.seed_bases.bank
        collect(
            CollectCmd(
                name, "all", out, episodes=r.bank_episodes, seed=seed, **{**common, "cameras": cameras}
            )
        )
        robot_demos.append(out)

    def build(out: Path, sources: Sequence[Path]) -> None:
        print(
            f"\n[reproduce] bank build {', '.join(map(str, sources))} -> {out}", file=sys.stderr, flush=True
        )
        run_build(BuildCmd(source=tuple(sources), out=out))

    for robots in (False, True) if r.robot_suites else (False,):
        extra = robot_demos if robots else []
        if r.leave_one_out:
            for task in r.tasks:
                build(r.bank_dir(work, task, robots), [d for t, d in by_task.items() if t != task] + extra)
        else:
            build(r.bank_dir(work, "", robots), [work / "bank-demos", *extra])


def train_job(r: Reproduction, work: Path, job: Job, threads: int | None) -> None:
    """Trains one run unless its folder is marked done, then labels it for the evaluation cells."""
    if (job.run / DONE_MARKER).exists():
        return
    method = METHODS[job.method]
    demos = demos_dir(work, job.task, job.demos, job.method)
    print(
        f"\n[reproduce] train {job.method} {job.task} {job.demos} demos seed {job.seed}",
        file=sys.stderr,
        flush=True,
    )
    if method.stage == "train":
        from raea.train.commands import TrainCmd, run_training

        options: dict[str, Any] = {**r.train, **method.train}
        if threads is not None:
            options["threads"] = threads
        bank = r.bank_dir(work, job.task, method.robots) if method.bank else None
        run_training(TrainCmd(demos=demos, out=job.run, bank=bank, seed=job.seed, steps=r.steps, **options))
    elif method.stage == "mlp":
        from raea.baselines.commands import MLPCommand

        steps: dict[str, Any] = {"steps": r.steps} if r.steps else {}
        MLPCommand(demos=demos, out=job.run, seed=job.seed, **steps, **method.train).run()
    else:
        from raea.baselines.commands import VINNCommand

        VINNCommand(demos=demos, out=job.run, seed=job.seed).run()
    _label(job.run, job.method, job.demos, job.seed)
    (job.run / DONE_MARKER).write_text(time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))


def train_group(
    r: Reproduction, work: Path, jobs: Sequence[Job], threads: int | None, workers: int = 1
) -> None:
    """Trains the group's runs that are not done; ``workers`` > 1 trains that many at once (spawned
    processes, ``threads`` defaulting to 1 each). A failed run stops the reproduction after the others end."""
    pending = [j for j in jobs if not (j.run / DONE_MARKER).exists()]
    if workers <= 1 or len(pending) <= 1:
        for job in pending:
            train_job(r, work, job, threads)
        return
    in_pool(train_job, [(r, work, job, 1 if threads is None else threads) for job in pending], workers)


def in_pool(fn: Callable[..., Any], calls: Sequence[tuple], workers: int) -> None:
    """``fn(*args)`` for every ``args`` of ``calls``, ``workers`` spawned processes at a time; the first
    failure is raised after the other calls end.

    One BLAS / OpenMP thread per worker, set before the spawned interpreters import numpy: threaded
    OpenBLAS busy-waits for its helper threads, and with more runnable threads than cores (worse under a
    real-time scheduling policy) the first matrix product of a worker was seen spinning for 12 minutes."""
    single = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    saved = {k: os.environ.get(k) for k in single}
    os.environ.update(single)
    try:
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(fn, *args) for args in calls]
            for future in futures:
                future.result()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _label(run: Path, method: str, demos: int, seed: int) -> None:
    """Records the method label, demo count and seed in the run's config.json (the evaluation cell's key)."""
    from raea.run import read_run_config, write_run_config

    write_run_config(run, read_run_config(run).with_updates(method=method, num_demos=demos, seed=seed))


def eval_group(r: Reproduction, work: Path, jobs: Sequence[Job], workers: int) -> list:
    """Evaluates every run of a group on its own task, in one process pool; finished cells are reused."""
    from raea.eval.rollout import evaluate_runs

    result = evaluate_runs(
        [(j.run, [j.task]) for j in jobs],
        out=work / "eval",
        rollouts=r.rollouts,
        seeds=(0,),
        suite=r.suite,
        videos=1,
        workers=workers,
        max_steps=r.max_steps,
    )
    return list(result.cells)
