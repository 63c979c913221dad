"""VINN: the softmax(-distance) k-NN rule with known answers, build -> load -> act -> roll out."""

import numpy as np
import pytest

from raea.baselines.vinn import VINNConfig, VINNPolicy, build_vinn, knn_action
from raea.datasets import LeRobotDataset
from raea.errors import UserError
from raea.eval.rollout import evaluate_policy
from raea.run import load_policy


def test_knn_action_known_answer():
    feats = np.array([[0.0], [1.0], [3.0], [10.0]], np.float32)
    acts = np.array([[1.0, 0.0], [0.0, 1.0], [5.0, 5.0], [9.0, 9.0]], np.float32)
    action, idx, w = knn_action(np.array([0.0], np.float32), feats, acts, k=2, temperature=1.0)
    expected_w = np.exp([0.0, -1.0]) / np.exp([0.0, -1.0]).sum()
    assert list(idx) == [0, 1]
    np.testing.assert_allclose(w, expected_w, rtol=1e-6)
    np.testing.assert_allclose(action, expected_w[0] * acts[0] + expected_w[1] * acts[1], rtol=1e-6)
    a1, idx1, _ = knn_action(np.array([9.0], np.float32), feats, acts, k=1, temperature=1.0)
    assert list(idx1) == [3] and np.allclose(a1, acts[3])
    _, idx_all, w_all = knn_action(np.array([0.0], np.float32), feats, acts, k=10, temperature=1e3)
    assert len(idx_all) == 4 and np.allclose(w_all, 0.25, atol=1e-2)  # high temperature -> plain mean


def test_config_validation():
    with pytest.raises(UserError, match="k must be >= 1, got 0"):
        VINNConfig(k=0)
    with pytest.raises(UserError, match="temperature"):
        VINNConfig(temperature=0.0)


def test_build_load_act_and_roll_out(tiny_demos, tmp_path, cache):
    run = build_vinn(tiny_demos, tmp_path / "vinn", config=VINNConfig(k=1), cache_dir=cache, progress=False)
    policy = load_policy(run)
    assert isinstance(policy, VINNPolicy)
    ep = LeRobotDataset(tiny_demos).load_episode(1)
    for t in (0, ep.length // 2, ep.length - 1):  # k=1: a demo frame retrieves itself (distance 0)
        obs = {"images": {c: ep.images[c][t] for c in ep.images}, "proprio": ep.proprio[t], "task": ep.task}
        got = policy.select_action(obs)
        assert got.dtype == np.float32
        np.testing.assert_allclose(got, np.clip(ep.actions[t], -1, 1), atol=1e-6)
    mtime = (run / "config.json").stat().st_mtime_ns
    assert build_vinn(tiny_demos, run, config=VINNConfig(k=1), cache_dir=cache, progress=False) == run
    assert (run / "config.json").stat().st_mtime_ns == mtime, "identical finished run was rebuilt"
    res = evaluate_policy(
        run,
        ["drawer-open-v3"],
        out=tmp_path / "eval",
        rollouts=1,
        seeds=[0],
        videos=1,
        workers=1,
        max_steps=15,
        progress=False,
    )
    (cell,) = res.cells
    assert (
        cell.n == 1
        and cell.key.method == "vinn"
        and cell.key.demos == 2
        and 1 <= cell.rollouts[0].steps <= 15
    )
