"""The simulator registry: every registered suite honours the Env protocol, and nothing else knows a suite.

- Conformance: each registered suite (and the in-memory toy suite) resets deterministically from a seed,
  its expert reaches success, rendering can be turned off without changing the physics.
- Independence: the toy suite, which shares nothing with Meta-World, runs through the whole harness
  (collect, bank, train, evaluate, report), and no module outside a suite's own names its tasks, cameras,
  task-name suffix or evaluation seed base.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import toy_suite

from raea.cli import main
from raea.sim.base import (
    REGISTRY,
    SimError,
    SimUnavailable,
    SuiteSpec,
    get_suite,
    register_suite,
    suite_available,
    unregister_suite,
)

SRC = Path(__file__).resolve().parents[2] / "src" / "raea"


@pytest.fixture
def toy():
    register_suite(toy_suite.SUITE)
    yield toy_suite.SUITE
    unregister_suite("toy")


def _suites() -> list[SuiteSpec]:
    """The registered suites installed in this environment (ManiSkill has its own), and the toy suite."""
    return [*(get_suite(n) for n in REGISTRY if suite_available(n)), toy_suite.SUITE]


def test_a_suite_that_is_not_installed_says_how_to_install_it(monkeypatch) -> None:
    import importlib.util

    from raea.sim.maniskill import runtime

    real = importlib.util.find_spec
    monkeypatch.setattr(runtime, "_DONE", [])
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "mani_skill" else real(n, *a))
    monkeypatch.setattr("raea.sim.base._LOADED", {})
    with pytest.raises(SimUnavailable, match="make install-maniskill"):
        get_suite("maniskill")
    assert not suite_available("maniskill")


@pytest.mark.parametrize("spec", _suites(), ids=lambda s: s.name)
def test_every_suite_honours_the_env_protocol(spec: SuiteSpec) -> None:
    task = spec.resolve_tasks(spec.eval_tasks)[0]
    cams = spec.default_cameras
    env = spec.make_env(task, cameras=cams, size=spec.image_size)
    try:
        first = env.reset(seed=3)
        again = env.reset(seed=3)
        for key in ("proprio", "state"):
            np.testing.assert_array_equal(first[key], again[key])  # deterministic for the seed
        for cam in cams:
            assert first["images"][cam].shape == (spec.image_size, spec.image_size, 3)
            assert first["images"][cam].dtype == np.uint8
            np.testing.assert_array_equal(first["images"][cam], again["images"][cam])
        assert first["proprio"].shape == (spec.embodiment.proprio_dim,)
        if spec.environment_state_dim is not None:
            assert first["state"].shape == (spec.environment_state_dim,)
        success, obs, actions = False, first, []
        for _ in range(env.max_steps):
            action = env.expert_action(obs)
            assert action.shape == (spec.embodiment.action_dim,)
            actions.append(action)
            obs, _, success, _ = env.step(action)
            if success:
                break
        assert success, f"{spec.name}: the expert did not solve {task} from seed 3"
        env.reset(seed=3)
        env.set_rendering(False)
        for action in actions:
            quiet, _, done, _ = env.step(action)
            assert quiet["images"] == {}
        np.testing.assert_array_equal(quiet["state"], obs["state"])  # rendering does not move the physics
        assert done
        env.set_rendering(True)
        assert set(env.reset(seed=3)["images"]) == set(cams)
    finally:
        env.close()
    with pytest.raises(SimError):
        spec.check_task(task + "x")
    assert spec.eval_env_seed(0, 0) == spec.eval_seed_base


def _suite_words(spec: SuiteSpec, seeds: bool) -> set[str]:
    words = set(spec.tasks) | set(spec.cameras)
    if seeds:  # another suite may use the same evaluation seed base: only the harness must not name it
        words |= {f"{spec.eval_seed_base:_}", str(spec.eval_seed_base)}
    suffixes = {t.rsplit("-", 1)[-1] for t in spec.tasks if re.fullmatch(r"v\d+", t.rsplit("-", 1)[-1])}
    return words | {f"-{s}" for s in suffixes}


def test_no_module_outside_a_suite_names_its_tasks_cameras_or_seeds() -> None:
    leaks = []
    for name in REGISTRY:
        if not suite_available(name):
            continue
        spec = get_suite(name)
        home = SRC / "sim" / name
        for path in SRC.rglob("*.py"):
            if path.is_relative_to(home) or path == home.with_suffix(".py"):
                continue
            words = _suite_words(spec, seeds=not path.is_relative_to(SRC / "sim"))
            text = path.read_text()
            found = sorted(w for w in words if re.search(rf"(?<![\w-]){re.escape(w)}(?![\w])", text))
            if found:
                leaks.append(f"{path.relative_to(SRC)}: {found}")
    assert not leaks, "suite-specific names outside their suite's module:\n" + "\n".join(leaks)


def test_the_harness_runs_a_suite_that_is_not_meta_world(toy, tmp_path) -> None:
    work, report = tmp_path / "work", tmp_path / "report"
    args = [
        "reproduce",
        "toy",
        "--preset",
        "smoke",
        "--work",
        str(work),
        "--report",
        str(report),
        "--workers",
        "1",
    ]
    assert main(args) == 0
    text = (report / "report.md").read_text()
    assert text.startswith("# RAEA on Toy") and "| raea |" in text and "| bc |" in text
    assert (report / "toy_2demos.png").is_file()
    manifest = json.loads((work / "bank" / "manifest.json").read_text())
    assert set(manifest["tasks"]) == {"reach-right", "reach-up"} and "toy-point" in manifest["embodiments"]
    cells = sorted(p.name for p in (report / "cells" / "toy").rglob("*.json"))
    assert cells == ["bc__demos-2__seed-0.json", "raea__demos-2__seed-0.json"]
    run = json.loads((work / "runs" / "raea" / "reach-left-2-seed0" / "config.json").read_text())
    assert run["suite"] == "toy" and run["cameras"] == ["above"] and run["image_size"] == 64
    assert (
        main(
            [
                "eval",
                "toy",
                "--policy",
                str(work / "runs" / "bc" / "reach-left-2-seed0"),
                "--tasks",
                "smoke",
                "--rollouts",
                "2",
                "--workers",
                "1",
                "--out",
                str(tmp_path / "eval"),
                "--no-progress",
            ]
        )
        == 0
    )
