"""The generalist comparison trains its networks ``--workers`` at a time and skips the finished ones."""

from __future__ import annotations

import json
from dataclasses import replace

from raea.eval.reproduce import generalist as G
from raea.eval.reproduce import stages
from raea.eval.reproduce.generalist_presets import PRESETS


def _fake_train(g, kind, seed, extra, threads) -> None:
    out = g.generalist(kind, seed)
    out.mkdir(parents=True)
    (out / "train_summary.json").write_text(json.dumps({"kind": kind, "threads": threads, **extra}))
    (out / G.DONE).write_text("now")


def test_pending_networks_train_in_a_pool_and_finished_ones_are_kept(tmp_path, monkeypatch) -> None:
    preset = replace(PRESETS["smoke"], methods=("gen-few", "gen-rel", "mtbc", "bc"))
    g = G.Generalist("metaworld", preset, tmp_path / "work", workers=2)
    _fake_train(g, "gen-rel", 0, {}, None)  # finished before: not trained again
    pooled: list[tuple] = []

    def in_pool(fn, calls, workers) -> None:
        assert fn is G._train_network and workers == 2
        pooled.extend(calls)
        for args in calls:
            _fake_train(*args)

    monkeypatch.setattr(stages, "in_pool", in_pool)
    G.train_generalists(g, 0, tmp_path / "report")
    assert sorted((c[1], c[4]) for c in pooled) == [("gen-few", 1), ("mtbc", 1)]  # one thread each
    few = next(c[3] for c in pooled if c[1] == "gen-few")
    assert few["memory_demos"] == "1-5" and few["fragment_tokens"] == "relative"
    records = {p.name for p in (tmp_path / "report" / "networks").iterdir()}
    assert records == {"gen-few__seed-0.json", "gen-rel__seed-0.json", "mtbc__seed-0.json"}
    # one network left: trained in this process, with the given threads
    monkeypatch.setattr(G, "_train_network", _fake_train)
    g1 = replace(g, preset=replace(preset, methods=("gen-blind",)))
    G.train_generalists(g1, 0, tmp_path / "report", threads=2)
    assert json.loads((g.generalist("gen-blind", 0) / "train_summary.json").read_text())["threads"] == 2


def test_the_long_network_keeps_its_steps_where_gen_steps_shortens_the_others(tmp_path, monkeypatch) -> None:
    from raea.eval.reproduce.generalist_command import resolve
    from raea.eval.reproduce.generalist_presets import METHODS, ON_REQUEST
    from raea.train import commands

    paper = PRESETS["paper"]
    assert not set(ON_REQUEST) & set(paper.methods) and set(ON_REQUEST) <= set(METHODS)
    g = resolve(
        "metaworld", "paper", tmp_path / "work", 1, gen_steps=4000, methods=("mtbc-state-ft", *ON_REQUEST)
    )
    for name in ("train", "val", G.WIDE):
        (g.work / "demos" / name).mkdir(parents=True)
    trained: dict[str, int] = {}
    demos: dict[str, str] = {}

    def run_training(cmd) -> None:
        trained[cmd.method], demos[cmd.method] = cmd.steps, cmd.demos.name
        cmd.out.mkdir(parents=True)
        (cmd.out / "train_summary.json").write_text("{}")

    monkeypatch.setattr(commands, "run_training", run_training)
    G.train_generalists(g, 0, tmp_path / "report")
    assert trained == {"mtbc-state": 4000, "mtbc-state-long": paper.long_steps, "mtbc-state-wide": 4000}
    assert paper.long_steps == 20_000
    # the wide network alone trains on the wide training set, for the others' steps
    assert demos == {"mtbc-state": "train", "mtbc-state-long": "train", "mtbc-state-wide": G.WIDE}


def test_fine_tune_options_rehearse_for_twice_the_steps() -> None:
    import pytest

    from raea.eval.reproduce.generalist_presets import fine_tune_options

    p = PRESETS["paper"]
    assert fine_tune_options(p, "mtbc-state-ft") == {"steps": 300, "lr": 3e-4, "checkpoint_every": 300}
    assert fine_tune_options(p, "mtbc-state")["steps"] == 0
    assert fine_tune_options(p, "gen-state-ft-long")["steps"] == p.task_steps
    assert fine_tune_options(p, "mtbc-state-ft-long")["steps"] == p.task_steps
    rehearsed = fine_tune_options(p, "mtbc-state-ft-rehearse", tmp := G.Path("train"))
    assert rehearsed == {
        "steps": 600,
        "lr": 3e-4,
        "checkpoint_every": 600,
        "rehearse": tmp,
        "rehearse_fraction": 0.5,
    }
    with pytest.raises(ValueError, match="rehearses"):
        fine_tune_options(p, "mtbc-state-ft-rehearse")
