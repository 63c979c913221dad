"""``raea reproduce metaworld-generalist``'s command: its options, checked, and the preset they resolve to
(the stages are in :mod:`raea.eval.reproduce.generalist`)."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from raea.errors import UserError, suggest
from raea.eval.reproduce.generalist import Generalist, rewrite_report, run
from raea.eval.reproduce.generalist_presets import METHODS, check_preset
from raea.sim.base import get_suite


def resolve(suite: str, preset: str, work: Path | None, workers: int, **overrides: Any) -> Generalist:
    """The preset on ``suite`` with overrides (``None`` values keep the preset's)."""
    p = check_preset(preset)
    p = replace(p, **{k: v for k, v in overrides.items() if v is not None})
    for m in p.methods:
        if m not in METHODS:
            raise UserError(
                f"unknown generalist method {m!r}.{suggest(m, METHODS)} Known: {', '.join(METHODS)}"
            )
    g = Generalist(suite, p, work or Path("out") / f"reproduce-{suite}-generalist-{preset}", workers)
    overlap = sorted(set(g.train_tasks) & set(g.heldout))
    if overlap:
        raise UserError(f"the held-out tasks {overlap} are also training tasks")
    return g


@dataclass(frozen=True)
class GeneralistCmd:
    """Train a generalist across many tasks, give it a new task's demos in memory, and compare it with
    per-task BC on the same demos (``raea reproduce metaworld-generalist``).

    Attributes:
        preset: ``quick`` (one seed, N in {1, 5}, 10 rollouts), ``paper`` (N in {1, 3, 5, 10}, 3 seeds,
            30 rollouts) or ``smoke`` (the tests' tiny run).
        work: folder for demos, banks, runs and evaluation cells (large; not committed).
        report: folder for the report and the record of finished cells (committed).
        seeds: override the training seeds, e.g. ``0``.
        demos: override the N values, e.g. ``1,5``.
        rollouts: override rollouts per cell.
        methods: override the methods (comma-separated).
        gen_steps: override the generalist's (and multi-task BC's) training steps.
        ft_steps: override the fine-tune steps of ``gen-ft``, ``gen-state-ft`` and ``mtbc-ft``.
        workers: processes for collection and rollouts.
        threads: torch threads of every training run (default: the trainer's).
        report_only: rewrite the report from the cells recorded with it (``REPORT/cells``), for the
            seeds, N and methods asked, running nothing (e.g. after a run was cut off, or after
            methods were run by separate commands).
        cells_from: with ``--report-only``, other comparisons' report folders (comma-separated) whose
            recorded cells the preset covers are first copied into this report's record (refused if
            they were evaluated under another protocol, or contradict a recorded cell).
    """

    suite: str = "metaworld"
    preset: str = "quick"
    work: Path | None = None
    report: Path | None = None
    seeds: str | None = None
    demos: str | None = None
    rollouts: int | None = None
    methods: str | None = None
    gen_steps: int | None = None
    ft_steps: int | None = None
    workers: int = 2
    threads: int | None = None
    report_only: bool = False
    cells_from: str | None = None

    def __post_init__(self) -> None:
        get_suite(self.suite)
        check_preset(self.preset)
        if not 1 <= self.workers <= 64:
            raise UserError(f"--workers must be in 1..64, got {self.workers}")
        if self.rollouts is not None and not 1 <= self.rollouts <= 1000:
            raise UserError(f"--rollouts must be in 1..1000, got {self.rollouts}")
        if self.threads is not None and not 1 <= self.threads <= 256:
            raise UserError(f"--threads must be in 1..256, got {self.threads}")
        for flag, steps in (("--gen-steps", self.gen_steps), ("--ft-steps", self.ft_steps)):
            if steps is not None and not 1 <= steps <= 10_000_000:
                raise UserError(f"{flag} must be in 1..10000000, got {steps}")
        for flag, spec in (("--seeds", self.seeds), ("--demos", self.demos)):
            for v in _split(spec):
                if not v.isdigit() or int(v) > 100_000 or (flag == "--demos" and int(v) < 1):
                    raise UserError(f"{flag} takes non-negative integers (N >= 1), got {v!r} in {spec!r}")
        for flag, path in (("--work", self.work), ("--report", self.report)):
            if path is not None and path.exists() and not path.is_dir():
                raise UserError(f"{flag} {str(path)!r} exists and is not a folder")
        sources = _split(self.cells_from)
        if sources and not self.report_only:
            raise UserError("--cells-from gathers recorded cells into a report: it needs --report-only")
        if len(sources) > 64:
            raise UserError(f"--cells-from takes at most 64 folders, got {len(sources)}")
        for source in sources:
            if not Path(source).is_dir():
                raise UserError(f"--cells-from {source!r} is not a folder")
        self.resolved()

    def resolved(self) -> Generalist:
        return resolve(
            self.suite,
            self.preset,
            self.work,
            self.workers,
            train_seeds=tuple(int(s) for s in _split(self.seeds)) or None,
            demos=tuple(int(n) for n in _split(self.demos)) or None,
            rollouts=self.rollouts,
            methods=tuple(_split(self.methods)) or None,
            gen_steps=self.gen_steps,
            ft_steps=self.ft_steps,
        )

    @property
    def report_dir(self) -> Path:
        return self.report or Path("results") / f"{self.suite}-generalist-{self.preset}"


def _split(spec: str | None) -> list[str]:
    return [s.strip() for s in (spec or "").split(",") if s.strip()]


def reproduce_generalist(cmd: GeneralistCmd) -> int:
    """The ``raea reproduce SUITE-generalist`` stage: every stage, then the report's text."""
    t0 = time.time()
    if cmd.report_only:
        sources = [Path(s) for s in _split(cmd.cells_from)]
        path = rewrite_report(cmd.resolved(), cmd.report_dir, sources)
    else:
        path = run(cmd.resolved(), cmd.report_dir, cmd.threads)
    print(path.read_text())
    print(f"[generalist] done in {(time.time() - t0) / 60:.1f} min; report {path}", file=sys.stderr)
    return 0
