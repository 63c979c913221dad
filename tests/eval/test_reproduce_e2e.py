"""The whole loop inside the default test run: collect -> bank -> train a few steps -> eval 2 rollouts -> report.

Runs ``raea reproduce metaworld --preset smoke`` (real simulator, real encoders, real bank and training) and
then runs it again to check that nothing finished is redone.
"""

from __future__ import annotations

import json

import pytest

from raea.cli import main
from raea.eval.cells import load_cells
from raea.eval.reproduce import DONE_MARKER, PRESETS, ReproduceConfig, bank_tasks


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    root = tmp_path_factory.mktemp("repro")
    work, report = root / "work", root / "report"
    args = ["reproduce", "metaworld", "--preset", "smoke", "--work", str(work), "--report", str(report)]
    args += ["--workers", "1"]
    assert main(args) == 0
    return work, report, args


def test_end_to_end_writes_a_report_with_both_methods(smoke):
    work, report, _ = smoke
    text = (report / "report.md").read_text()
    assert "| raea |" in text and "| bc |" in text
    assert "Does retrieval help here?" in text
    rows = json.loads((report / "summary.json").read_text())
    assert {r["method"] for r in rows} == {"raea", "bc"}
    assert all(r["rollouts"] == 2 for r in rows)
    assert (report / "metaworld_2demos.png").stat().st_size > 1000
    manifest = json.loads((work / "bank" / "manifest.json").read_text())
    assert "drawer-open-v3" not in manifest["tasks"]


def test_rerun_skips_finished_work(smoke, capsys):
    work, _, args = smoke
    before = {p: p.stat().st_mtime_ns for p in (work / "eval" / "cells").rglob("*.json")}
    runs = sorted((work / "runs").glob("*/*"))
    assert runs and all((r / DONE_MARKER).exists() for r in runs)
    assert main(args) == 0
    after = {p: p.stat().st_mtime_ns for p in (work / "eval" / "cells").rglob("*.json")}
    assert before == after  # no cell recomputed
    assert "[reproduce] raea train" not in capsys.readouterr().err
    assert len(load_cells(work / "eval")) == 2


def test_bank_never_holds_an_evaluated_task():
    from dataclasses import replace

    bad = replace(PRESETS["smoke"], bank_tasks=("drawer-open-v3", "reach-v3"))
    with pytest.raises(ValueError, match="drawer-open-v3"):
        bank_tasks(bad)
    assert "drawer-open-v3" not in bank_tasks(replace(PRESETS["paper"]))
    assert len(bank_tasks(PRESETS["paper"])) == 45


def test_unknown_preset_and_method_are_refused():
    with pytest.raises(ValueError, match="did you mean 'quick'"):
        ReproduceConfig(preset="quik")
    with pytest.raises(ValueError, match="did you mean 'raea'"):
        ReproduceConfig(methods="rae")
