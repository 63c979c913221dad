"""``raea reproduce SUITE``: the paper's per-task experiment end to end (paper §4, Fig. 5-6, Tables 2-3).

collect target demos (10 / 25 per evaluated task) -> collect the bank's demos from the *other* tasks ->
build the policy memory bank -> train RAEA and every baseline for each training seed -> evaluate in the
simulator -> write a report folder (markdown tables, bar charts, ablations, videos).

Runs go in seed-major groups (every main method at training seed 0, then seed 1, ..., then the ablations);
each group is trained and evaluated in batches of runs, and the report is rewritten after each batch, so a
long run cut off midway still leaves a report of complete seeds (and of the group in progress, marked
so). Every stage is resumable and skips finished work: collection and bank builds resume by themselves, a
training run whose folder already holds a finished model is skipped, and finished evaluation cells are
reused. The report folder keeps the run's record of finished cells (:mod:`raea.eval.reproduce.record`).

- :mod:`raea.eval.reproduce.presets`: the methods and the presets.
- :mod:`raea.eval.reproduce.stages`: the stages, as calls of each command's function.
- :mod:`raea.eval.reproduce.record`: the record of finished cells.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

from raea.errors import UserError
from raea.eval.reproduce.presets import ABLATIONS, METHOD_NOTES, check_method, check_preset
from raea.eval.reproduce.record import group_cells, record_cells, recorded_cells
from raea.eval.reproduce.stages import (
    DONE_MARKER,
    Reproduction,
    collect_stage,
    eval_group,
    plan,
    resolve,
    train_group,
)
from raea.sim.base import get_suite


@dataclass(frozen=True)
class ReproduceCmd:
    """Reproduce the paper's per-task experiment on a suite, end to end.

    Attributes:
        suite: the simulator (``metaworld``).
        preset: ``quick`` (one task, one seed, few rollouts), ``pilot`` (the evaluation tasks, one seed),
            ``paper`` (the full protocol) or ``smoke`` (the test suite's tiny end-to-end run).
        work: folder for demos, the bank, runs and evaluation cells (large; not committed).
        report: folder for the report (markdown, plots, a few small videos) and the run's record of
            finished cells (``cells/``, small; committed with the report).
        steps: override the training steps of every method (smoke runs).
        rollouts: override rollouts per cell.
        seeds: override the training seeds, e.g. ``0,1,2``.
        demos: override the target demo counts, e.g. ``10``.
        tasks: override the evaluated tasks (comma-separated tasks or task sets).
        methods: override the methods (comma-separated).
        workers: processes for collection and rollouts.
        skip_ablations: do not train the ablation methods.
        train_threads: torch threads of every ``raea train`` (default: the trainer's, or 1 with
            ``train_workers`` > 1; 1 when sharing the cores).
        train_workers: training runs at a time, each in its own process (2 workers x 1 thread fill a 2-core
            machine: one run at 1 thread leaves a core idle, one run at 2 threads gains little).
        batch_runs: runs trained, then evaluated and recorded, together; an interruption loses at most
            one batch (10 = two methods on the paper's 5 tasks, which keeps 2 training workers busy).
        report_only: run nothing; rewrite the report from the evaluation cells in ``work``, else in the
            record (finished groups, and a group in progress as far as it got; give the options of the run
            that made them), e.g. after a change to the report.
    """

    suite: Annotated[str, tyro.conf.Positional]
    preset: str = "quick"
    work: Path | None = None
    report: Path | None = None
    steps: int | None = None
    rollouts: int | None = None
    seeds: str | None = None
    demos: str | None = None
    tasks: str | None = None
    methods: str | None = None
    workers: int = 2
    skip_ablations: bool = False
    train_threads: int | None = None
    train_workers: int = 1
    batch_runs: int = 10
    report_only: bool = False

    def __post_init__(self) -> None:
        get_suite(self.suite)
        check_preset(self.preset)
        for name, value, low, high in (
            ("--workers", self.workers, 1, 64),
            ("--train-workers", self.train_workers, 1, 64),
            ("--batch-runs", self.batch_runs, 1, 10_000),
            ("--train-threads", self.train_threads or 1, 1, 256),
            ("--steps", self.steps or 1, 1, 10**9),
            ("--rollouts", self.rollouts or 1, 1, 100_000),
        ):
            if not low <= value <= high:
                raise UserError(f"{name} must be in {low}..{high}, got {value}")
        for n in _split(self.demos):
            if not n.isdigit() or not 1 <= int(n) <= 100_000:
                raise UserError(f"--demos takes positive integers, e.g. 10,25; got {n!r} in {self.demos!r}")
        for s in _split(self.seeds):
            if not s.isdigit():
                raise UserError(
                    f"--seeds takes non-negative integers, e.g. 0,1,2; got {s!r} in {self.seeds!r}"
                )
        for m in _split(self.methods):
            check_method(m)
        for flag, spec in (("--tasks", self.tasks), ("--methods", self.methods), ("--seeds", self.seeds)):
            if spec is not None and not _split(spec):
                raise UserError(f"{flag} names nothing: {spec!r}")
        for flag, path in (("--work", self.work), ("--report", self.report)):
            if path is not None and path.exists() and not path.is_dir():
                raise UserError(f"{flag} {str(path)!r} exists and is not a folder")

    def resolved(self) -> Reproduction:
        """The preset on this suite, with this command's overrides applied."""
        overrides: dict[str, Any] = {
            "tasks": self.tasks,
            "train_seeds": tuple(int(s) for s in _split(self.seeds)) or None,
            "demos": tuple(int(n) for n in _split(self.demos)) or None,
            "methods": tuple(_split(self.methods)) or None,
            "ablations": () if self.skip_ablations else None,
            "rollouts": self.rollouts,
            "steps": self.steps,
        }
        return resolve(self.suite, check_preset(self.preset), **overrides)

    @property
    def work_dir(self) -> Path:
        return self.work or Path("out") / f"reproduce-{self.suite}-{self.preset}"

    @property
    def report_dir(self) -> Path:
        return self.report or Path("results") / f"{self.suite}-{self.preset}"


def _split(spec: str | None) -> list[str]:
    return [s.strip() for s in (spec or "").split(",") if s.strip()]


def _in_progress(label: str, finished: int, runs: int) -> str:
    """How the report names a group in progress."""
    return f"{label}, {finished} of {runs} runs"


def _write_report(r: Reproduction, cmd: ReproduceCmd, cells: list, progress: dict) -> Path:
    from raea.eval.report import write_report

    return write_report(
        cells,
        r,
        spec=r.spec,
        work=cmd.work_dir,
        out=cmd.report_dir,
        main_methods=r.methods,
        ablations=ABLATIONS,
        notes=METHOD_NOTES,
        progress=progress,
    )


def report_only(cmd: ReproduceCmd) -> int:
    """Rewrites the report as the run wrote it last: finished groups, and a group in progress as far as it got."""
    r, work = cmd.resolved(), cmd.work_dir
    cells, done, left, partial = [], [], [], []
    for label, jobs in plan(r, work):
        found = group_cells(r, work, cmd.report_dir, jobs)
        cells += found
        if len(found) == len(jobs):
            done.append(label)
        else:
            left.append(label)
            partial += [_in_progress(label, len(found), len(jobs))] if found else []
    if not cells:
        raise UserError(
            f"--report-only: no group of this preset is finished or started in {work / 'eval'} "
            f"or in the record {cmd.report_dir / 'cells'}; run the reproduction first"
        )
    report = _write_report(r, cmd, cells, {"groups_done": done, "groups_left": left, "partial": partial})
    print(report.read_text())
    print(f"[reproduce] report from {len(cells)} finished cells: {report}", file=sys.stderr)
    return 0


def _check_robots(work: Path, r: Reproduction) -> None:
    """Refuses to resume a work folder whose other-robot banks hold another set of robots (the registered
    simulators installed differ between environments: ManiSkill has its own)."""
    try:
        before = json.loads((work / "preset.json").read_text()).get("robot_suites", [])
    except (OSError, ValueError, AttributeError):
        return
    if r.robot_suites and before and list(before) != list(r.robot_suites):
        raise UserError(
            f"{work}: its banks of other robots hold {', '.join(before)}, but this environment's other robots "
            f"are {', '.join(r.robot_suites)}; resume it in the environment that started it, or use a new --work"
        )


def reproduce(cmd: ReproduceCmd) -> int:
    """The ``raea reproduce`` stage: every stage of the experiment, rewriting the report after each batch."""
    if cmd.report_only:
        return report_only(cmd)
    r, work = cmd.resolved(), cmd.work_dir
    _check_robots(work, r)
    work.mkdir(parents=True, exist_ok=True)
    cmd.report_dir.mkdir(parents=True, exist_ok=True)
    (work / "preset.json").write_text(json.dumps(asdict(r), indent=2))
    t0 = time.time()
    groups = plan(r, work)
    # runs in the record are not redone, unless their run folder is here and finished (then re-evaluated,
    # which reuses the work folder's cell, and recorded again)
    recorded = recorded_cells(
        r, cmd.report_dir, [j for _, jobs in groups for j in jobs if not (j.run / DONE_MARKER).exists()]
    )
    if recorded:
        print(
            f"[reproduce] {len(recorded)} runs have their cell in the record {cmd.report_dir / 'cells'}: "
            "not trained or evaluated again",
            file=sys.stderr,
        )
    if any(j not in recorded for _, jobs in groups for j in jobs):
        collect_stage(r, work, cmd.workers)
    labels = [g for g, _ in groups]

    def write(cells: list, finished: int, partial: list[str] | None = None) -> Path:
        progress: dict[str, Any] = {"groups_done": labels[:finished], "groups_left": labels[finished:]}
        if partial:
            progress["partial"] = partial
        return _write_report(r, cmd, cells, progress)

    cells: list = []
    report = cmd.report_dir / "report.md"
    for i, (label, jobs) in enumerate(groups):
        print(f"\n[reproduce] group {i + 1}/{len(groups)}: {label} ({len(jobs)} runs)", file=sys.stderr)
        group = [recorded[j] for j in jobs if j in recorded]
        todo = [j for j in jobs if j not in recorded]
        for start in range(0, len(todo), cmd.batch_runs):
            batch = todo[start : start + cmd.batch_runs]
            train_group(r, work, batch, cmd.train_threads, cmd.train_workers)
            done = eval_group(r, work, batch, cmd.workers)
            record_cells(cmd.report_dir, done)
            group += done
            if len(group) < len(jobs):  # the report shows a group in progress as far as it has got
                write(cells + group, i, [_in_progress(label, len(group), len(jobs))])
        cells += group
        report = write(cells, i + 1)
    print(report.read_text())
    print(f"[reproduce] finished in {(time.time() - t0) / 60:.1f} min; report: {report}", file=sys.stderr)
    return 0
