"""Evaluation harness (paper §4): rollouts in the simulator, resumable cells, success statistics.

``raea eval`` (:mod:`raea.eval.commands`) rolls policies out; :mod:`raea.eval.rollout` runs them on a
process pool; :mod:`raea.eval.cells` stores each finished cell; :mod:`raea.eval.stats` aggregates;
:mod:`raea.eval.policies` holds the policy contract, ``load_policy`` and the leakage guard.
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
from raea.eval.policies import (
    POLICY_TYPES,
    ExpertPolicy,
    LeakageError,
    Policy,
    RandomPolicy,
    RunConfig,
    check_leakage,
    load_policy,
    policy_checksum,
    read_run_config,
    write_run_config,
)
from raea.eval.rollout import (
    EvalRun,
    eval_env_seed,
    evaluate_policy,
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
    "POLICY_TYPES",
    "CellKey",
    "CellParams",
    "CellResult",
    "Comparison",
    "EvalRun",
    "ExpertPolicy",
    "LeakageError",
    "Outcome",
    "Policy",
    "RandomPolicy",
    "RolloutRecord",
    "RunConfig",
    "Spread",
    "Summary",
    "cell_path",
    "check_leakage",
    "compare",
    "difference_interval",
    "eval_env_seed",
    "evaluate_policy",
    "format_comparison",
    "format_table",
    "load_cell",
    "load_cells",
    "load_policy",
    "mcnemar_exact",
    "paired_difference_interval",
    "policy_checksum",
    "read_run_config",
    "rollout_from_seeds",
    "run_episode",
    "save_cell",
    "spread",
    "summarise",
    "validation_seeds",
    "wilson_interval",
    "write_run_config",
]
