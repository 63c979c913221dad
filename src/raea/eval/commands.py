"""``raea eval SUITE``: roll trained policies out in a simulator and print success rates (paper §4, Fig. 6).

Example::

    raea eval metaworld --policy RUN --tasks TASK --rollouts 2 --seeds 0

Each ``--policy`` RUN is evaluated on every task; finished cells land in ``--out`` and are reused when the
command is run again with the same parameters. Per task and overall, it prints the pooled success rate
with a 95% Wilson interval, and the mean and spread over the policies' training seeds.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from raea.device import resolve_device
from raea.errors import UserError
from raea.eval.cells import CellResult
from raea.eval.stats import Comparison, compare, format_comparison, format_table, summarise
from raea.sim.base import SEED_STRIDE, get_suite

MAX_SEED_INDICES = 1000
"""Evaluation seed indices one command may name."""


def parse_seeds(spec: str) -> tuple[int, ...]:
    """Parses ``"0,1,2"`` or a range ``"0-4"`` (or a mix) into distinct non-negative seed indices."""
    seeds: list[int] = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        try:
            if "-" in part[1:]:
                lo, hi = part.split("-", 1)
                if int(hi) - int(lo) >= MAX_SEED_INDICES:
                    raise UserError(f"--seeds range {part!r} names more than {MAX_SEED_INDICES} seed indices")
                seeds += range(int(lo), int(hi) + 1)
            else:
                seeds.append(int(part))
        except ValueError:
            raise UserError(f"--seeds: cannot parse {part!r} in {spec!r}; use e.g. 0,1,2 or 0-4") from None
    if (
        not seeds
        or any(s < 0 for s in seeds)
        or len(set(seeds)) != len(seeds)
        or len(seeds) > MAX_SEED_INDICES
    ):
        raise UserError(
            f"--seeds must name 1..{MAX_SEED_INDICES} distinct non-negative evaluation seed indices, got {spec!r}"
        )
    return tuple(seeds)


@dataclass(frozen=True)
class EvalCmd:
    """Evaluate policies by rolling them out in the simulator.

    Attributes:
        suite: the simulator (``metaworld``).
        policy: run folder of a policy (config.json + weights); repeat the flag for several.
        tasks: comma-separated tasks or task sets (``r3m5``, ``all``); default: the suite's evaluation tasks.
        rollouts: rollouts per evaluation seed index.
        seeds: evaluation seed indices, e.g. "0,1,2" or "0-4" (env seeds are the suite's eval_seed_base + offsets).
        out: output folder for cell JSONs and videos.
        videos: rollouts per cell saved as mp4.
        workers: processes running rollouts, shared by every policy (each worker loads a policy once).
        max_steps: step limit per rollout (default: the suite's).
        device: where the policies run: cpu (default), cuda, cuda:N or auto.
        progress: show progress bars.
    """

    suite: Annotated[str, tyro.conf.Positional]
    policy: Annotated[tuple[str, ...], tyro.conf.UseAppendAction]
    tasks: str | None = None
    rollouts: int = 30
    seeds: str = "0"
    out: Path = Path("runs/eval")
    videos: int = 2
    workers: int = 2
    max_steps: int | None = None
    device: str = "cpu"
    progress: bool = True

    def __post_init__(self) -> None:
        spec = get_suite(self.suite)
        if not self.policy:
            raise UserError("give at least one --policy RUN")
        for run in self.policy:
            if not Path(run).is_dir():
                what = "is a file, not a run folder" if Path(run).exists() else "does not exist"
                raise UserError(f"--policy {run!r} {what}")
        spec.resolve_tasks(spec.eval_tasks if self.tasks is None else self.tasks)
        if not 1 <= self.rollouts <= SEED_STRIDE:
            raise UserError(f"--rollouts must be in 1..{SEED_STRIDE}, got {self.rollouts}")
        if self.max_steps is not None and not 1 <= self.max_steps <= spec.max_steps:
            raise UserError(
                f"--max-steps must be in 1..{spec.max_steps} ({spec.title}'s limit), got {self.max_steps}"
            )
        if not 1 <= self.workers <= 64:
            raise UserError(f"--workers must be in 1..64, got {self.workers}")
        if not 0 <= self.videos <= 1000:
            raise UserError(f"--videos must be in 0..1000, got {self.videos}")
        if self.out.exists() and not self.out.is_dir():
            raise UserError(f"--out {str(self.out)!r} exists and is not a folder")
        parse_seeds(self.seeds)


def run_eval(cfg: EvalCmd) -> int:
    """The ``raea eval`` stage: evaluates every policy and prints the per-task and overall success table."""
    from raea.eval.rollout import evaluate_runs

    spec = get_suite(cfg.suite)
    tasks = spec.resolve_tasks(spec.eval_tasks if cfg.tasks is None else cfg.tasks)
    result = evaluate_runs(  # every policy in one process pool
        [(run_dir, tasks) for run_dir in cfg.policy],
        out=cfg.out,
        rollouts=cfg.rollouts,
        seeds=parse_seeds(cfg.seeds),
        suite=spec.name,
        videos=cfg.videos,
        workers=cfg.workers,
        max_steps=cfg.max_steps,
        progress=cfg.progress,
        device=resolve_device(cfg.device),
    )
    print(
        f"[eval] {len(cfg.policy)} policies: {result.executed_rollouts} rollouts run, "
        f"{result.reused_cells} finished cell(s) reused",
        file=sys.stderr,
    )
    cells: list[CellResult] = list(result.cells)
    for c in cells:
        print(
            f"{c.key.task:<28} {c.key.method:<18} seed {c.key.train_seed}: success rate {c.rate:.3f} ({c.successes}/{c.n})"
        )
    print()
    print(format_table(summarise([c.outcome() for c in cells])))
    comparisons = _comparisons(cells)
    if comparisons:
        print(f"\n{comparisons[0].ours} against each other policy (95% intervals; paired by start):")
        print("\n".join(f"- {c.demos} demos, {format_comparison(c)}" for c in comparisons))
    print(f"\ncells: {Path(cfg.out) / 'cells'}")
    return 0


def _comparisons(cells: Sequence[CellResult]) -> list[Comparison]:
    """The first policy's method against every other method, at each demo count both were evaluated at."""
    methods = list(dict.fromkeys(c.key.method for c in cells))
    by_start = {c.cell_id: c.by_start() for c in cells}
    demos = list(dict.fromkeys(c.key.demos for c in cells if c.key.method == methods[0])) if cells else []
    found = (compare(by_start, methods[0], m, n) for n in demos for m in methods[1:])
    return [c for c in found if c is not None]
