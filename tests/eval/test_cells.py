"""Cell files: atomic round trip, reuse only with identical parameters (or more rollouts: grown)."""

import json

import pytest

from raea.eval.cells import (
    CellKey,
    CellParams,
    CellResult,
    RolloutRecord,
    cell_path,
    kept_rollouts,
    load_cell,
    load_cells,
    save_cell,
)

KEY = CellKey("metaworld", "drawer-open-v3", 10, 1, "mlp")
PARAMS = CellParams(
    rollouts=2, seeds=(0, 1), policy_checksum="abc", max_steps=500, cameras=("corner",), image_size=64
)


def _result(params=PARAMS, successes=(True, False, True, True)) -> CellResult:
    recs = tuple(
        RolloutRecord(s, r, 1_000_000_000 + s * 100_000 + r, ok, 40 if ok else 500, "Open the drawer.", 0.5)
        for (s, r), ok in zip(
            [(s, r) for s in params.seeds for r in range(params.rollouts)], successes, strict=True
        )
    )
    return CellResult(KEY, params, recs, "runs/mlp")


def test_round_trip_and_counts(tmp_path):
    path = save_cell(tmp_path, _result())
    assert path == cell_path(tmp_path, KEY) and path.is_file()
    assert not list(path.parent.glob("*.tmp")), "temp file left behind"
    stored, why = load_cell(tmp_path, KEY, PARAMS)
    assert why == "reused"
    assert stored is not None and (stored.successes, stored.n, stored.rate) == (3, 4, 0.75)
    assert stored.rollouts == _result().rollouts and stored.finished_at
    assert json.loads(path.read_text())["success_rate"] == 0.75
    assert [c.key for c in load_cells(tmp_path)] == [KEY]


@pytest.mark.parametrize(
    "changed",
    [
        CellParams(3, (0, 1), "abc", 500, ("corner",), 64),
        CellParams(2, (0, 2), "abc", 500, ("corner",), 64),
        CellParams(2, (0, 1), "def", 500, ("corner",), 64),
        CellParams(2, (0, 1), "abc", 200, ("corner",), 64),
        CellParams(2, (0, 1), "abc", 500, ("corner", "corner2"), 64),
    ],
)
def test_changed_parameters_are_not_reused(tmp_path, changed):
    save_cell(tmp_path, _result())
    stored, why = load_cell(tmp_path, KEY, changed)
    assert stored is None and why.startswith("parameters differ")


def test_missing_and_corrupt_cells(tmp_path):
    assert load_cell(tmp_path, KEY, PARAMS) == (None, "missing")
    path = cell_path(tmp_path, KEY)
    path.parent.mkdir(parents=True)
    for text in (
        "{not json",
        json.dumps({"schema_version": 1, "key": {}}),
        json.dumps({"schema_version": 99}),
    ):
        path.write_text(text)
        stored, why = load_cell(tmp_path, KEY, PARAMS)
        assert stored is None and why.startswith("unreadable"), why


def test_save_refuses_an_incomplete_cell(tmp_path):
    r = _result()
    short = CellResult(r.key, r.params, r.rollouts[:3], r.policy)
    with pytest.raises(ValueError, match="3 rollouts"):
        save_cell(tmp_path, short)


def test_bad_params_and_keys():
    with pytest.raises(ValueError, match="rollouts"):
        CellParams(0, (0,), "x", 500, (), 64)
    with pytest.raises(ValueError, match="seed"):
        CellParams(1, (0, 0), "x", 500, (), 64)
    with pytest.raises(ValueError, match="demos"):
        CellKey("metaworld", "t", -1, 0, "m")


def test_a_cell_asked_for_more_rollouts_keeps_its_own_and_nothing_else_does(tmp_path):
    save_cell(tmp_path, _result())
    more = CellParams(3, (0, 1), "abc", 500, ("corner",), 64)
    assert kept_rollouts(tmp_path, KEY, more) == _result().rollouts
    assert kept_rollouts(tmp_path, KEY, PARAMS) == ()  # the same size: reused whole, nothing to grow
    for other in (
        CellParams(1, (0, 1), "abc", 500, ("corner",), 64),  # fewer
        CellParams(3, (0, 2), "abc", 500, ("corner",), 64),  # other evaluation seeds
        CellParams(3, (0, 1), "def", 500, ("corner",), 64),  # another policy
        CellParams(3, (0, 1), "abc", 200, ("corner",), 64),  # another step limit
    ):
        assert kept_rollouts(tmp_path, KEY, other) == (), other
    assert kept_rollouts(tmp_path, CellKey("metaworld", "drawer-open-v3", 10, 2, "mlp"), more) == ()
    cell_path(tmp_path, KEY).write_text("{not json")
    assert kept_rollouts(tmp_path, KEY, more) == ()
