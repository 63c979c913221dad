"""``raea reproduce SUITE-generalist --report-only --cells-from A,B``: other comparisons' recorded cells are
gathered into one report's record, only when they share its protocol and agree with it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from raea.cli import main
from raea.eval.cells import CellKey, CellParams, CellResult, RolloutRecord, load_cells, save_cell

TASK = "box-close-v3"  # one of REGENT's held-out five
ARGS = ["--preset", "paper", "--seeds", "0", "--demos", "1", "--rollouts", "4"]


def _cell(method: str, wins: str, demos: int = 1, rollouts: int = 4, task: str = TASK) -> CellResult:
    params = CellParams(rollouts, (0,), "x", 500, ("state",), 64)
    recs = tuple(RolloutRecord(0, i, 1000 + i, w == "1", 10, "do it", 0.1) for i, w in enumerate(wins))
    return CellResult(CellKey("metaworld", task, demos, 0, method), params, recs, "run")


def _record(folder: Path, *cells: CellResult) -> Path:
    for c in cells:
        save_cell(folder, c)
    return folder


def _main(report: Path, *extra: str) -> int:
    return main(
        ["reproduce", "metaworld-generalist", *ARGS, "--report", str(report), "--report-only", *extra]
    )


def test_cells_of_other_records_are_gathered_and_paired(tmp_path, capsys) -> None:
    refs = (_cell("expert", "1111", demos=0), _cell("random", "0000", demos=0))
    a = _record(tmp_path / "a", *refs, _cell("bc-state", "1000"))
    b = _record(
        tmp_path / "b",
        *refs,
        _cell("mtbc-state-ft", "1110"),
        _cell("mtbc-state-ft", "1", rollouts=1, task="hammer-v3"),
    )
    (b / "networks").mkdir()
    summary = {"step": 4000, "params": 5, "val_mse_raw": 0.04, "total_seconds": 60}
    (b / "networks" / "mtbc-state__seed-0.json").write_text(json.dumps(summary))
    report = _record(tmp_path / "report", _cell("bc-state", "1000"))  # the same cell: no conflict
    methods = ["--methods", "bc-state,mtbc-state-ft"]
    assert _main(report, *methods, "--cells-from", f"{a},{b}") == 0
    keys = {(c.key.method, c.key.task) for c in load_cells(report)}
    assert keys == {("bc-state", TASK), ("mtbc-state-ft", TASK), ("expert", TASK), ("random", TASK)}
    text = (report / "REPORT.md").read_text()
    assert "| mtbc-state-ft | 75.0" in text and "mtbc-state-ft vs bc-state" in text
    assert "| mtbc-state | 0 | 4000 |" in text  # its network's training summary came with it
    capsys.readouterr()


@pytest.mark.parametrize(
    ("cell", "message"),
    [
        (_cell("bc-state", "0000"), "differs from the one already recorded"),
        (_cell("mtbc-state-ft", "10", rollouts=2), "different protocols"),
    ],
)
def test_a_contradicting_or_foreign_cell_is_refused_and_nothing_is_written(
    tmp_path, capsys, cell, message
) -> None:
    report = _record(tmp_path / "report", _cell("bc-state", "1000"))
    other = _record(tmp_path / "other", cell)
    before = sorted(p.read_bytes() for p in (report / "cells").rglob("*.json"))
    assert _main(report, "--methods", "bc-state,mtbc-state-ft", "--cells-from", str(other)) == 2
    assert message in capsys.readouterr().err
    assert sorted(p.read_bytes() for p in (report / "cells").rglob("*.json")) == before


def test_cells_from_needs_report_only_and_folders(tmp_path, capsys) -> None:
    base = ["reproduce", "metaworld-generalist", *ARGS, "--report", str(tmp_path / "r")]
    assert main([*base, "--cells-from", str(tmp_path)]) == 2
    assert "needs --report-only" in capsys.readouterr().err
    assert main([*base, "--report-only", "--cells-from", str(tmp_path / "missing")]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert main([*base, "--report-only", "--cells-from", str(tmp_path)]) == 2
    assert "no cells/ folder" in capsys.readouterr().err


def test_a_corrupt_training_summary_is_refused_before_any_cell_is_written(tmp_path, capsys) -> None:
    other = _record(tmp_path / "other", _cell("mtbc-state-ft", "1110"))
    (other / "networks").mkdir()
    (other / "networks" / "mtbc-state__seed-0.json").write_text('{"step": 40')  # cut off
    report = _record(tmp_path / "report", _cell("bc-state", "1000"))
    assert _main(report, "--methods", "bc-state,mtbc-state-ft", "--cells-from", str(other)) == 2
    assert "not a readable training summary" in capsys.readouterr().err
    assert [c.key.method for c in load_cells(report)] == ["bc-state"] and not (report / "networks").exists()
