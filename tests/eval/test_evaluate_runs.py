"""Many policy runs in one process pool: same cells as one run at a time, resume, lazy loading, errors."""

from __future__ import annotations

import pytest
from eval_synth import make_bank, make_run, write_demos

import raea.eval.pool as pool
from raea.errors import UserError
from raea.eval.cells import CellKey
from raea.eval.leakage import LeakageError
from raea.eval.pool import POLICIES_PER_WORKER, RolloutJob
from raea.eval.rollout import evaluate_policy, evaluate_runs
from raea.run import load_policy

TASK, OTHER = "drawer-open-v3", "button-press-topdown-v3"
KW = dict(rollouts=2, seeds=[0], videos=0, max_steps=120, progress=False)


def _strip(cells) -> list:
    return [
        (c.key, c.params, c.policy, [(r.env_seed, r.success, r.steps, r.instruction) for r in c.rollouts])
        for c in cells
    ]


@pytest.fixture
def seeing_expert(tmp_path):
    """The expert, configured with a camera: its env renders, lazily (the expert never looks)."""
    return make_run(
        tmp_path, "seeing-expert", {"policy_type": "expert", "cameras": ["corner"], "image_size": 32}
    )


def test_two_runs_in_one_pool_match_separate_evaluations(tmp_path, seeing_expert, random_run, monkeypatch):
    pools: list[int] = []

    class CountingPool(pool.ProcessPoolExecutor):
        def __init__(self, *args, **kwargs):
            pools.append(1)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(pool, "ProcessPoolExecutor", CountingPool)
    runs = [(seeing_expert, [TASK, OTHER]), (random_run, [TASK])]
    together = evaluate_runs(runs, out=tmp_path / "together", workers=2, **KW)
    assert pools == [1]  # one pool for both runs
    alone = [evaluate_policy(r, t, out=tmp_path / "alone", workers=1, **KW) for r, t in runs]
    assert _strip(together.cells) == _strip([c for a in alone for c in a.cells])
    assert [(c.key.method, c.key.task) for c in together.cells] == [
        ("expert", TASK),
        ("expert", OTHER),
        ("random", TASK),
    ]
    assert (together.executed_rollouts, together.reused_cells) == (6, 0)
    assert [c.successes for c in together.cells] == [2, 2, 0]
    again = evaluate_runs(runs, out=tmp_path / "together", workers=2, **KW)
    assert (again.executed_rollouts, again.reused_cells) == (0, 3)
    assert _strip(again.cells) == _strip(together.cells)
    every = evaluate_runs(runs, out=tmp_path / "every", workers=1, render="every", **KW)
    assert _strip(every.cells) == _strip(together.cells)  # rendering every step: same rollouts


def test_reuses_finished_cells_of_some_runs_and_runs_the_rest(tmp_path, expert_run, random_run):
    out = tmp_path / "out"
    first = evaluate_runs([(expert_run, [TASK])], out=out, workers=1, **KW)
    both = evaluate_runs([(random_run, [TASK]), (expert_run, [TASK])], out=out, workers=1, **KW)
    assert (both.executed_rollouts, both.reused_cells) == (2, 1)
    assert [c.key.method for c in both.cells] == ["random", "expert"]  # input order, not finishing order
    assert both.cells[1].rollouts == first.cells[0].rollouts


def test_worker_loads_policies_lazily_and_keeps_the_most_recent(
    tmp_path, expert_run, random_run, monkeypatch
):
    other = make_run(tmp_path, "expert-b", {"policy_type": "expert", "image_size": 64, "seed": 1})
    loads: list[str] = []

    def counting(run_dir, **kw):
        loads.append(str(run_dir))
        return load_policy(run_dir)

    monkeypatch.setattr(pool, "load_policy", counting)
    key = CellKey("metaworld", TASK, None, 0, "expert")
    worker = pool._Worker(max_steps=3)
    order = [expert_run, expert_run, random_run, other, expert_run]
    try:
        for run in order:
            job = RolloutJob(
                "metaworld", str(run), (), 64, None, key, 0, 0, 1_000_000_000, "Open the drawer.", None, None
            )
            worker.run(job)
            assert len(worker.policies) <= POLICIES_PER_WORKER
    finally:
        worker.close()
    assert POLICIES_PER_WORKER == 2
    assert loads == [str(expert_run), str(random_run), str(other), str(expert_run)]


def test_one_leaky_run_stops_every_run_before_any_rollout(tmp_path, expert_run):
    bank = make_bank(tmp_path, [write_demos(tmp_path / "d", [(TASK, 5)])])
    leaky = make_run(tmp_path, "leaky", {"policy_type": "random", "bank_path": str(bank)})
    with pytest.raises(LeakageError, match=TASK):
        evaluate_runs([(expert_run, [TASK]), (leaky, [TASK])], out=tmp_path / "out", workers=1, **KW)
    assert not (tmp_path / "out" / "cells").exists()


def test_bad_arguments_are_named(tmp_path, expert_run):
    twin = make_run(tmp_path, "twin", {"policy_type": "expert", "image_size": 64})
    with pytest.raises(UserError, match="both fill cell"):
        evaluate_runs([(expert_run, [TASK]), (twin, [TASK])], out=tmp_path / "o", workers=1, **KW)
    with pytest.raises(UserError, match="twice"):
        evaluate_runs([(expert_run, [TASK, TASK])], out=tmp_path / "o", workers=1, **KW)
    with pytest.raises(UserError, match="some tasks for every run"):
        evaluate_runs([(expert_run, [TASK]), (twin, [])], out=tmp_path / "o", workers=1, **KW)
    with pytest.raises(UserError, match="some tasks"):
        evaluate_runs([], out=tmp_path / "o", workers=1, **KW)
    with pytest.raises(UserError, match="'lazy'"):
        evaluate_runs([(expert_run, [TASK])], out=tmp_path / "o", workers=1, render="sometimes", **KW)
    assert not (tmp_path / "o").exists()


def test_a_cell_grown_to_more_rollouts_runs_only_the_new_starts(tmp_path, random_run):
    out = tmp_path / "out"
    small = evaluate_runs([(random_run, [TASK])], out=out, workers=1, **KW)
    grown = evaluate_runs([(random_run, [TASK])], out=out, workers=1, **{**KW, "rollouts": 3})
    assert (grown.executed_rollouts, grown.reused_cells) == (1, 0)
    assert grown.cells[0].rollouts[:2] == small.cells[0].rollouts  # kept, not rerun
    fresh = evaluate_runs([(random_run, [TASK])], out=tmp_path / "fresh", workers=1, **{**KW, "rollouts": 3})
    assert _strip(grown.cells) == _strip(fresh.cells)  # the same cell as one run from scratch
