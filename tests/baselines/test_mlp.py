"""The pretrained-feature MLP: learns a known map, trains on collected demos, save/load, CLI, roll-out."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from raea.baselines.features import DemoFeatures
from raea.baselines.mlp import MLPConfig, MLPPolicy, fit_mlp
from raea.cli import main
from raea.datasets import LeRobotDataset
from raea.errors import UserError
from raea.eval.rollout import evaluate_policy
from raea.run import RunError, load_policy


def _synthetic(n=512, seed=0) -> tuple[DemoFeatures, np.ndarray]:
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(n, 8)).astype(np.float32)
    p = rng.normal(size=(n, 4)).astype(np.float32)
    w = rng.normal(size=(12, 4)).astype(np.float32) * 0.3
    a = np.tanh(np.concatenate([f, p], 1) @ w).astype(np.float32)
    z = np.zeros(n, np.int64)
    return DemoFeatures(f, p, a, z, z, ("t-v3",), ("corner",), 64, {"t-v3": 1}, "fake", {}), a


def test_fit_learns_a_known_map():
    feats, a = _synthetic()
    net, stats, loss = fit_mlp(feats, MLPConfig(steps=600, batch_size=128, seed=0), progress=False)
    x = (np.concatenate([feats.features, feats.proprio], 1) - stats["x_mean"]) / stats["x_std"]
    with torch.no_grad():
        pred = net(torch.from_numpy(x.astype(np.float32))).numpy() * stats["a_std"] + stats["a_mean"]
    baseline = np.mean((a - a.mean(0)) ** 2)
    assert np.mean((pred - a) ** 2) < 0.05 * baseline  # far better than predicting the mean
    assert loss < 0.1


def test_fit_reads_the_point_cloud_features():
    """A target only the point-cloud vectors carry is learnt with them; features and config must agree."""
    feats, _ = _synthetic()
    rng = np.random.default_rng(1)
    clouds = rng.normal(size=(len(feats.actions), 6)).astype(np.float32)
    a = np.tanh(clouds @ rng.normal(size=(6, 4)).astype(np.float32) * 0.3)
    feats = replace(feats, actions=a, pointcloud=clouds, pointcloud_points=64)
    cfg = MLPConfig(steps=600, batch_size=128, observation="image+pointcloud")
    net, stats, _ = fit_mlp(feats, cfg, progress=False)
    x = np.concatenate([feats.features, clouds, feats.proprio], 1)
    with torch.no_grad():
        pred = net(torch.from_numpy((x - stats["x_mean"]) / stats["x_std"])).numpy()
    pred = pred * stats["a_std"] + stats["a_mean"]
    assert np.mean((pred - a) ** 2) < 0.1 * np.mean((a - a.mean(0)) ** 2)
    with pytest.raises(UserError, match="observation is 'image', but the demo features hold point clouds"):
        fit_mlp(feats, MLPConfig(steps=1), progress=False)
    with pytest.raises(UserError, match="hold no point clouds"):
        fit_mlp(replace(feats, pointcloud=None), cfg, progress=False)
    with pytest.raises(UserError, match="Did you mean 'image\\+pointcloud'"):
        MLPConfig(observation="image+pointclod")


def test_point_cloud_mlp_trains_acts_and_rolls_out(tiny_cloud_demos, tiny_demos, tmp_path, cache, capsys):
    out = tmp_path / "mlp-pc"
    argv = ["baseline", "mlp", "--demos", str(tiny_cloud_demos), "--out", str(out), "--steps", "50"]
    argv += ["--observation", "image+pointcloud", "--cache-dir", str(cache), "--no-progress"]
    assert main(argv) == 0
    policy = load_policy(out)
    assert isinstance(policy, MLPPolicy) and policy.cfg.pointcloud_points == 256
    ep = LeRobotDataset(tiny_cloud_demos).load_episode(0)
    obs = {"images": {"corner": ep.images["corner"][0]}, "proprio": ep.proprio[0], "task": ep.task}
    with pytest.raises(UserError, match="has no 'pointcloud'"):
        policy.select_action(obs)
    a = policy.select_action({**obs, "pointcloud": ep.pointcloud[0]})
    assert a.shape == (4,) and np.isfinite(a).all()
    res = evaluate_policy(
        out, ["drawer-open-v3"], out=tmp_path / "eval", rollouts=1, seeds=[0], videos=0, workers=1,
        max_steps=5, progress=False, suite="metaworld",
    )  # fmt: skip
    assert res.cells[0].n == 1  # the env was built with point clouds, as the run's config asks
    # another workspace box is another run: it is trained again, not kept
    from raea.sim.base import get_suite

    lo, hi = get_suite("metaworld").pointcloud_bounds
    box = ",".join(str(v) for v in (*(x - 0.1 for x in lo), *(x + 0.1 for x in hi)))
    assert main([*argv, "--pointcloud-bounds", box]) == 0
    assert load_policy(out).cfg.require("pointcloud_bounds")[0][0] == pytest.approx(lo[0] - 0.1)
    # demos without point clouds are refused by name, and nothing is written
    argv = ["baseline", "mlp", "--demos", str(tiny_demos), "--out", str(tmp_path / "no"), "--steps", "5"]
    assert main([*argv, "--observation", "image+pointcloud", "--cache-dir", str(cache)]) == 2
    assert "--pointcloud" in capsys.readouterr().err and not (tmp_path / "no").exists()


def test_config_validation():
    with pytest.raises(UserError, match="steps must be >= 1, got 0"):
        MLPConfig(steps=0)
    with pytest.raises(UserError, match="lr"):
        MLPConfig(lr=-1.0)


def test_train_load_act_and_roll_out(tiny_demos, tmp_path, cache, monkeypatch):
    monkeypatch.setenv("RAEA_CACHE", str(tmp_path / "raea-cache"))
    out = tmp_path / "mlp"
    rc = main(
        [
            "baseline",
            "mlp",
            "--demos",
            str(tiny_demos),
            "--out",
            str(out),
            "--steps",
            "300",
            "--seed",
            "1",
            "--cache-dir",
            str(cache),
            "--no-progress",
        ],
    )
    assert rc == 0 and (out / "model.safetensors").is_file()
    p1, p2 = load_policy(out), MLPPolicy.from_pretrained(out)
    assert isinstance(p1, MLPPolicy)
    ep = LeRobotDataset(tiny_demos).load_episode(0)
    errs = []
    for t in range(0, ep.length, 10):
        obs = {"images": {c: ep.images[c][t] for c in ep.images}, "proprio": ep.proprio[t], "task": ep.task}
        a1, a2 = p1.select_action(obs), p2.select_action(obs)
        assert a1.dtype == np.float32 and a1.shape == (4,)
        np.testing.assert_array_equal(a1, a2)  # save -> load is exact
        errs.append(np.mean((a1 - ep.actions[t]) ** 2))
    assert np.mean(errs) < 0.25 * np.mean(ep.actions.var(0)) + 1e-3  # it fits its training frames
    res = evaluate_policy(
        out,
        ["drawer-open-v3"],
        out=tmp_path / "eval",
        rollouts=1,
        seeds=[0],
        videos=0,
        workers=1,
        max_steps=15,
        progress=False,
        suite="metaworld",
    )
    assert res.cells[0].n == 1 and res.cells[0].key.method == "mlp" and res.cells[0].key.train_seed == 1
    with pytest.raises(RunError, match="policy_type is 'mlp', expected 'vinn'"):
        from raea.baselines.vinn import VINNPolicy

        VINNPolicy.from_pretrained(out)


def test_cli_errors(tmp_path, capsys):
    assert main(["baseline", "mlp", "--demos", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert "none" in " ".join(capsys.readouterr().err.split())
