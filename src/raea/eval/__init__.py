"""Evaluation harness (paper §4): rollouts in the simulator, resumable cells, success statistics.

``raea eval`` (:mod:`raea.eval.commands`) rolls policies out; :mod:`raea.eval.rollout` runs them on a
process pool; :mod:`raea.eval.cells` stores each finished cell; :mod:`raea.eval.stats` aggregates;
:mod:`raea.eval.leakage` is the leakage guard; :mod:`raea.eval.reference` holds the scripted-expert and
random reference policies; :mod:`raea.eval.report` and :mod:`raea.eval.reproduce` make the paper's report.
"""

from raea.eval.cells import (
    CellKey,
    CellParams,
    CellResult,
    RolloutRecord,
    cell_path,
    load_cell,
    load_cells,
    save_cell,
)
from raea.eval.leakage import LeakageError, check_leakage
from raea.eval.reference import ExpertPolicy, RandomPolicy
from raea.eval.rollout import (
    EvalRun,
    evaluate_policy,
    evaluate_runs,
    rollout_from_seeds,
    run_episode,
    validation_seeds,
)
from raea.eval.stats import (
    Comparison,
    Outcome,
    Spread,
    Summary,
    compare,
    difference_interval,
    format_comparison,
    format_table,
    mcnemar_exact,
    paired_difference_interval,
    spread,
    summarise,
    wilson_interval,
)

__all__ = [
    "CellKey",
    "CellParams",
    "CellResult",
    "Comparison",
    "EvalRun",
    "ExpertPolicy",
    "LeakageError",
    "Outcome",
    "RandomPolicy",
    "RolloutRecord",
    "Spread",
    "Summary",
    "cell_path",
    "check_leakage",
    "compare",
    "difference_interval",
    "evaluate_policy",
    "evaluate_runs",
    "format_comparison",
    "format_table",
    "load_cell",
    "load_cells",
    "mcnemar_exact",
    "paired_difference_interval",
    "rollout_from_seeds",
    "run_episode",
    "save_cell",
    "spread",
    "summarise",
    "validation_seeds",
    "wilson_interval",
]
