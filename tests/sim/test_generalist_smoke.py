"""`raea reproduce SUITE-generalist` end to end on the toy suite: every stage, every method, a report."""

from __future__ import annotations

import json

import pytest
import toy_suite

from raea.cli import main
from raea.eval.reproduce.generalist_presets import on_state
from raea.sim.base import register_suite, unregister_suite


@pytest.fixture
def toy():
    register_suite(toy_suite.SUITE)
    yield toy_suite.SUITE
    unregister_suite("toy")


def test_the_generalist_comparison_runs_end_to_end(toy, tmp_path) -> None:
    work, report = tmp_path / "work", tmp_path / "report"
    args = ["reproduce", "toy-generalist", "--preset", "smoke", "--work", str(work), "--report", str(report)]
    assert main([*args, "--workers", "1"]) == 0
    text = (report / "REPORT.md").read_text()
    methods = (
        "gen",
        "gen-instr",
        "gen-anchor",
        "gen-ft",
        "gen-ft-anchor",
        "gen-interp",
        "gen-blind",
        "gen-rel",
        "gen-few",
        "gen-few-interp",
        "mtbc",
        "mtbc-ft",
        "bc",
        "raea",
        "play",
        "gen-rel-state",
        "gen-state",
        "gen-state-anchor",
        "gen-state-interp",
        "gen-state-ft",
        "gen-state-ft-anchor",
        "gen-state-ft-long",
        "gen-state-ft-long-anchor",
        "mtbc-state",
        "mtbc-state-ft",
        "mtbc-state-ft-anchor",
        "mtbc-state-ft-long",
        "mtbc-state-ft-long-anchor",
        "mtbc-state-ft-rehearse",
        "mtbc-state-ft-rehearse-anchor",
        "mtbc-state-long",
        "mtbc-state-long-ft",
        "mtbc-state-long-ft-anchor",
        "mtbc-state-wide",
        "mtbc-state-wide-ft",
        "mtbc-state-wide-ft-anchor",
        "bc-state",
        "bc-state-anchor",
        "play-state",
    )
    for method in methods:
        assert f"| {method} |" in text, method
    assert "normalised return" in text and (report / "success_vs_n.png").is_file()
    # the memory of N = 2 holds the held-out task's two demos on top of the training tasks'
    manifest = json.loads((work / "banks" / "train+heldout-2" / "manifest.json").read_text())
    assert set(manifest["tasks"]) == {"reach-left", "reach-right", "reach-up"}
    gen = json.loads((work / "runs" / "gen" / "reach-left-2-seed0" / "config.json").read_text())
    assert (
        gen["num_demos"] == 2 and gen["memory_tasks"] == ["reach-left"] and gen["retrieval_scope"] == "task"
    )
    cells = list((report / "cells").rglob("*.json"))
    assert len(cells) == 2 * 35 + 4 + 2  # 35 methods at each N, zero-shot MT-BC (4 networks) once, references
    interp = json.loads((work / "runs" / "gen-interp" / "reach-left-2-seed0" / "config.json").read_text())
    assert interp["generator"]["anchor_lambda"] > 0 and interp["init"]["path"].endswith("gen-interp/seed0")
    blind_kinds = (
        ("gen-blind", "status"),
        ("gen-rel", "relative"),
        ("gen-few", "relative"),
        ("gen-few-interp", "relative"),
    )
    for kind, tokens in blind_kinds:
        blind = json.loads((work / "runs" / kind / "reach-left-2-seed0" / "config.json").read_text())
        g = blind["generator"]
        assert g["fragment_tokens"] == tokens and not g["use_observation"] and not g["use_instruction"]
    for kind in ("gen-few", "gen-few-interp"):  # trained with a memory of 1-5 demos per episode
        net = json.loads((work / kind / "seed0" / "config.json").read_text())
        assert net["train"]["memory_demos"] == "1-5"
        assert (net["generator"]["anchor_lambda"] > 0) == (kind == "gen-few-interp")
    # each network's training summary is kept with the report (the work folder is not)
    assert {p.name for p in (report / "networks").iterdir()} == {
        f"{kind}__seed-0.json"
        for kind in (
            "gen",
            "gen-interp",
            "gen-blind",
            "gen-rel",
            "gen-few",
            "gen-few-interp",
            "mtbc",
            "mtbc-state",
            "mtbc-state-long",
            "mtbc-state-wide",
            "gen-rel-state",
            "gen-state",
            "gen-state-interp",
        )
    }
    # the -state methods see the simulator state, not the cameras, and retrieve from a bank of it
    state_bank = json.loads((work / "banks" / "train-state+heldout-2" / "manifest.json").read_text())
    assert state_bank["cameras"] == ["state"] and "state" in state_bank["encoder"]["encoders"]
    for method in (m for m in methods if on_state(m)):
        n = 0 if method in ("mtbc-state", "mtbc-state-long", "mtbc-state-wide") else 2  # zero-shot
        run = json.loads((work / "runs" / method / f"reach-left-{n}-seed0" / "config.json").read_text())
        assert run["cameras"] == ["state"], method
        reads = not method.startswith(("bc-state", "mtbc-state")) or method.endswith("anchor")
        assert (run.get("bank_path") or "").endswith("train-state+heldout-2") == reads, method
    # a retrieval-off network anchored to the task's memory: the same weights, the memory for the anchor
    for base in (
        "bc-state",
        "mtbc-state-ft",
        "mtbc-state-ft-long",
        "mtbc-state-ft-rehearse",
        "mtbc-state-long-ft",
        "mtbc-state-wide-ft",
    ):
        plain = json.loads((work / "runs" / base / "reach-left-2-seed0" / "config.json").read_text())
        anchored = json.loads(
            (work / "runs" / f"{base}-anchor" / "reach-left-2-seed0" / "config.json").read_text()
        )
        assert anchored["files"] == plain["files"] and anchored["generator"]["k"] == 0
        assert anchored["anchor"] == 3.4 and anchored["retrieval_scope"] == "task"
        assert anchored["memory_tasks"] == ["reach-left"] and plain.get("anchor") is None
        assert f"{base}-anchor vs {base}" in text.replace("`", "")
    assert text.replace("`", "").count("N = 2: bc-state-anchor vs bc-state ") == 1  # BC is its own base
    mtbc_ft = json.loads((work / "runs" / "mtbc-state-ft" / "reach-left-2-seed0" / "config.json").read_text())
    assert mtbc_ft["init"]["path"].endswith("mtbc-state/seed0") and mtbc_ft["generator"]["use_instruction"]
    # mtbc-state-ft-rehearse: the same fine-tune, twice the steps, half of each batch the training tasks'
    rehearsed = json.loads(
        (work / "runs" / "mtbc-state-ft-rehearse" / "reach-left-2-seed0" / "config.json").read_text()
    )
    assert rehearsed["train"]["steps"] == 2 * mtbc_ft["train"]["steps"] == 4
    assert rehearsed["rehearse"]["tasks"] == ["reach-right", "reach-up"] and "rehearse" not in mtbc_ft
    assert "mtbc-state-ft-rehearse vs mtbc-state-ft" in text.replace("`", "")
    long_ft = json.loads(
        (work / "runs" / "mtbc-state-ft-long" / "reach-left-2-seed0" / "config.json").read_text()
    )
    assert long_ft["train"]["steps"] == 3 and "mtbc-state-ft-long vs mtbc-state-ft" in text.replace("`", "")
    # mtbc-state-long: the same network trained the preset's long_steps, not gen_steps
    steps = {
        k: json.loads((work / k / "seed0" / "train_summary.json").read_text())["step"]
        for k in ("mtbc-state", "mtbc-state-long")
    }
    assert steps == {"mtbc-state": 4, "mtbc-state-long": 6}
    assert "mtbc-state-long-ft vs mtbc-state-ft" in text.replace("`", "")
    # mtbc-state-wide: trained on wide_episodes (3) demos a training task, the training set's 2 first
    from raea.datasets import open_dataset

    train, wide = (open_dataset(work / "demos" / name) for name in ("train", "train-wide"))
    assert len(wide) == 3 * len(train) // 2
    ours = {e.episode_id: (e.seed, e.actions.tobytes()) for e in train}
    theirs = {e.episode_id: (e.seed, e.actions.tobytes()) for e in wide}
    assert {i: theirs[i] for i in ours} == ours and len(theirs) == len(wide)
    net = json.loads((work / "mtbc-state-wide" / "seed0" / "config.json").read_text())
    assert net["train"]["demos"].endswith("demos/train-wide") and net["train"]["steps"] == 4
    assert "mtbc-state-wide-ft vs mtbc-state-ft" in text.replace("`", "")
    sees = json.loads((work / "runs" / "gen-state" / "reach-left-2-seed0" / "config.json").read_text())[
        "generator"
    ]
    assert sees["use_observation"] and not sees["use_instruction"] and sees["fragment_tokens"] == "relative"
    anchored = json.loads(
        (work / "runs" / "gen-state-anchor" / "reach-left-2-seed0" / "config.json").read_text()
    )
    interp = json.loads(
        (work / "runs" / "gen-state-interp" / "reach-left-2-seed0" / "config.json").read_text()
    )
    assert anchored["anchor"] == interp["generator"]["anchor_lambda"] == 3.4
    assert "gen-rel-state vs bc-state" in text.replace("`", "")
    # gen-state-ft: gen-state's weights trained on the N demos, its memory and inputs kept
    ft = json.loads((work / "runs" / "gen-state-ft" / "reach-left-2-seed0" / "config.json").read_text())
    assert ft["init"]["path"].endswith("gen-state/seed0") and ft["train"]["steps"] == 2
    assert ft["train"]["instruction_dropout"] == 1.0 and not ft["generator"]["use_instruction"]
    # gen-state-ft-anchor: the same weights, anchored at inference
    ft_anchor = json.loads(
        (work / "runs" / "gen-state-ft-anchor" / "reach-left-2-seed0" / "config.json").read_text()
    )
    assert ft_anchor["anchor"] == 3.4 and ft.get("anchor") is None
    assert ft_anchor["files"] == ft["files"] and ft_anchor["method"] == "gen-state-ft-anchor"
    assert "gen-state-ft-anchor vs gen-state-ft" in text.replace("`", "")  # the anchoring's effect alone
    # gen-state-ft-long: the same fine-tune for per-task BC's steps (3 in the smoke preset, not 2)
    long = json.loads(
        (work / "runs" / "gen-state-ft-long" / "reach-left-2-seed0" / "config.json").read_text()
    )
    assert long["init"]["path"].endswith("gen-state/seed0") and long["train"]["steps"] == 3
    long_anchor = json.loads(
        (work / "runs" / "gen-state-ft-long-anchor" / "reach-left-2-seed0" / "config.json").read_text()
    )
    assert long_anchor["anchor"] == 3.4 and long_anchor["files"] == long["files"]
    assert "gen-state-ft-long vs gen-state-ft" in text.replace("`", "")
    assert "gen-state-ft-long-anchor vs gen-state-ft-long" in text.replace("`", "")
    # gen-ft-anchor: gen-ft's weights, anchored with the image view's lambda (gen-interp's)
    gen_ft = json.loads((work / "runs" / "gen-ft" / "reach-left-2-seed0" / "config.json").read_text())
    gen_ft_anchor = json.loads(
        (work / "runs" / "gen-ft-anchor" / "reach-left-2-seed0" / "config.json").read_text()
    )
    assert gen_ft_anchor["anchor"] == 1.5 and gen_ft_anchor["files"] == gen_ft["files"]
    assert "gen-ft-anchor vs gen-ft" in text.replace("`", "")
    precision = [
        r["retrieval_precision"]
        for p in cells
        if "gen__" in p.name
        for r in json.loads(p.read_text())["rollouts"]
    ]
    assert precision and all(v == 1.0 for v in precision)  # the task filter: only the task's memory
    # rerunning skips every finished stage and cell
    assert main([*args, "--workers", "1"]) == 0
    # --report-only writes the same report from the recorded cells, and runs nothing
    full = (report / "REPORT.md").read_text().split("\n", 3)[3]  # after the dated header
    before = sorted(str(p) for p in work.rglob("*"))
    (report / "REPORT.md").unlink()
    assert main([*args, "--report-only", "--rollouts", "9"]) == 0
    rewritten = (report / "REPORT.md").read_text()
    assert rewritten.split("\n", 3)[3] == full  # the rollouts counted from the cells, not the flag
    assert "Rewritten" in rewritten and "from cells measured" in rewritten
    assert sorted(str(p) for p in work.rglob("*")) == before
    assert main([*args, "--report-only", "--methods", "gen,bc"]) == 0
    text = (report / "REPORT.md").read_text()
    assert "| gen |" in text and "| bc |" in text and "| play |" not in text
    assert "| gen | 0 | 4 |" in text and "| gen-state | 0 |" not in text  # only the methods' networks
    assert main([*args, "--report-only", "--seeds", "7"]) == 2  # nothing recorded for that seed
