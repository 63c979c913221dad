"""``benchmarks/pool_paired.py``: paired counts from two sources add up to the comparison of all the cells."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from raea.eval.cells import CellKey, CellParams, CellResult, RolloutRecord, save_cell
from raea.eval.stats import compare

_spec = importlib.util.spec_from_file_location(
    "pool_paired", Path(__file__).parents[2] / "benchmarks" / "pool_paired.py"
)
assert _spec and _spec.loader
pool = importlib.util.module_from_spec(_spec)
sys.modules["pool_paired"] = pool  # dataclasses look their module up
_spec.loader.exec_module(pool)

N = 40  # starts per (task, seed)


def _cell(method: str, seed: int, wins: np.ndarray) -> CellResult:
    params = CellParams(N, (0,), "x", 500, ("corner",), 64)
    rollouts = tuple(RolloutRecord(0, i, 1000 + i, bool(w), 10, "do it", 1.0) for i, w in enumerate(wins))
    return CellResult(CellKey("metaworld", "hammer-v3", 10, seed, method), params, rollouts, "run")


def test_earlier_counts_plus_the_record_equal_the_comparison_of_all_cells(tmp_path):
    rng = np.random.default_rng(0)
    wins = {(m, s): rng.random(N) < p for m, p in (("raea", 0.6), ("bc", 0.5)) for s in (0, 1, 2)}
    cells = {k: _cell(*k, w) for k, w in wins.items()}
    whole = compare({c.cell_id: c.by_start() for c in cells.values()}, "raea", "bc", 10)
    assert whole is not None and whole.paired_interval
    # seeds 0 and 1 only as counts (as transcribed from a report), seed 2 as a record of cells
    early = [cells[(m, s)] for m in ("raea", "bc") for s in (0, 1)]
    part = compare({c.cell_id: c.by_start() for c in early}, "raea", "bc", 10)
    assert part is not None
    doc = {
        "demos": 10,
        "starts_per_seed": N,
        "successes": {str(s): {m: cells[(m, s)].successes for m in ("raea", "bc")} for s in (0, 1)},
        "comparisons": [
            {
                "variant": "raea",
                "reference": "bc",
                "only_variant": part.only_ours,
                "only_reference": part.only_theirs,
            }
        ],
    }
    (tmp_path / "early.json").write_text(json.dumps(doc))
    for m in ("raea", "bc"):
        save_cell(tmp_path / "record", cells[(m, 2)])
    demos, earlier = pool.earlier_counts(tmp_path / "early.json")
    pooled = earlier[("raea", "bc")] + pool.record_counts(tmp_path / "record", demos)[("raea", "bc")]
    assert (pooled.pairs, pooled.variant, pooled.reference) == (
        3 * N,
        whole.ours_successes,
        whole.theirs_successes,
    )
    assert (pooled.only_variant, pooled.only_reference) == (whole.only_ours, whole.only_theirs)
    row = pooled.row("raea", "bc")
    assert f"[{100 * whole.diff_low:+.1f}, {100 * whole.diff_high:+.1f}]" in row
    assert sorted(pooled.per_seed) == [0, 1, 2]


def test_inconsistent_or_overlapping_counts_are_refused():
    with pytest.raises(ValueError, match="inconsistent counts"):
        pool.Paired(100, 60, 50, 5, 5, {0: 0.1})
    a = pool.Paired(100, 60, 50, 15, 5, {0: 0.1})
    with pytest.raises(ValueError, match=r"seed\(s\) \[0\] counted twice"):
        a + a
