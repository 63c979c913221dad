"""``raea eval``: roll trained policies out in Meta-World and print success rates (paper §4, Fig. 6).

Example::

    raea eval --policy RUN --suite metaworld --tasks drawer-open-v3 --rollouts 2 --seeds 0

Each ``--policy`` RUN is evaluated on every task; finished cells land in ``--out`` and are reused when the
command is run again with the same parameters. Per task and overall, it prints the pooled success rate
with a 95% Wilson interval, and the mean and spread over the policies' training seeds.
"""

from __future__ import annotations

import difflib
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from raea.eval.cells import CellResult
from raea.eval.stats import Comparison, compare, format_comparison, format_table, summarise

SUITES = ("metaworld",)
DEFAULT_TASKS = {"metaworld": "r3m5"}


def parse_seeds(spec: str) -> tuple[int, ...]:
    """Parses ``"0,1,2"`` or a range ``"0-4"`` (or a mix) into distinct non-negative seed indices."""
    seeds: list[int] = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        try:
            if "-" in part[1:]:
                lo, hi = part.split("-", 1)
                seeds += range(int(lo), int(hi) + 1)
            else:
                seeds.append(int(part))
        except ValueError:
            raise ValueError(f"--seeds: cannot parse {part!r} in {spec!r}; use e.g. 0,1,2 or 0-4") from None
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds must name distinct non-negative evaluation seed indices, got {spec!r}")
    return tuple(seeds)


@dataclass(frozen=True)
class EvalConfig:
    """Evaluate policies by rolling them out in the simulator.

    Attributes:
        policy: RUN directory of a policy (config.json + weights); repeat the flag for several.
        suite: benchmark suite.
        tasks: comma-separated tasks or a suite name ("r3m5", "all"); default: the suite's evaluation tasks.
        rollouts: rollouts per evaluation seed index.
        seeds: evaluation seed indices, e.g. "0,1,2" or "0-4" (env seeds are EVAL_SEED_BASE + offsets).
        out: output folder for cell JSONs and videos.
        videos: rollouts per cell saved as mp4.
        workers: processes running rollouts, shared by every policy (each worker loads a policy once).
        max_steps: step limit per rollout.
        progress: show progress bars.
    """

    policy: Annotated[tuple[str, ...], tyro.conf.UseAppendAction]
    suite: str = "metaworld"
    tasks: str | None = None
    rollouts: int = 30
    seeds: str = "0"
    out: Path = Path("runs/eval")
    videos: int = 2
    workers: int = 2
    max_steps: int = 500
    progress: bool = True

    def __post_init__(self) -> None:
        if not self.policy:
            raise ValueError("give at least one --policy RUN")
        if self.suite not in SUITES:
            close = difflib.get_close_matches(self.suite, SUITES, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"unknown --suite {self.suite!r} (known: {', '.join(SUITES)}){hint}")
        if self.rollouts < 1:
            raise ValueError(f"--rollouts must be >= 1, got {self.rollouts}")
        if not 1 <= self.max_steps <= 500:
            raise ValueError(f"--max-steps must be in 1..500 (Meta-World's limit), got {self.max_steps}")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        if self.videos < 0:
            raise ValueError(f"--videos must be >= 0, got {self.videos}")
        parse_seeds(self.seeds)


def run(cfg: EvalConfig) -> int:
    """Evaluates every policy of ``cfg`` and prints the per-task and overall success table."""
    from raea.eval.rollout import evaluate_runs
    from raea.sim.metaworld import resolve_tasks

    tasks = resolve_tasks(cfg.tasks or DEFAULT_TASKS[cfg.suite])
    seeds = parse_seeds(cfg.seeds)
    result = evaluate_runs(  # every policy in one process pool
        [(run_dir, tasks) for run_dir in cfg.policy],
        out=cfg.out,
        rollouts=cfg.rollouts,
        seeds=seeds,
        suite=cfg.suite,
        videos=cfg.videos,
        workers=cfg.workers,
        max_steps=cfg.max_steps,
        progress=cfg.progress,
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


def cli(argv: list[str], prog: str) -> int:
    """Entry point of ``raea eval``."""
    try:
        cfg = tyro.cli(EvalConfig, args=argv, prog=prog)
        return run(cfg)
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
