"""`raea train --val-demos`: held-out action-chunk MSE, known answer, and refusal of shared episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from train_synth import CAMS, EMB, build_toy_bank, fake_encoder, make_episode, write_demos

from raea.datasets import LeRobotDataset, LeRobotWriter
from raea.errors import UserError
from raea.testing import tiny_config
from raea.train.batches import DemoBatchSource, validation_mse
from raea.train.commands import TrainCmd, run_training
from raea.train.features import cache_features, demo_normalizer


def _write(root, ks):
    with LeRobotWriter(root, embodiment=EMB, fps=10.0, robot_type="sawyer", source="toy", cameras=CAMS) as w:
        for k in ks:
            w.add_episode(make_episode("drawer-open-v3", k))
    return root


class ZeroGenerator(torch.nn.Module):
    """Predicts the normalised mean action (0) everywhere: val MSE = mean squared normalised target."""

    def __init__(self, chunk: int) -> None:
        super().__init__()
        self.chunk = chunk

    def predict(self, batch):
        return torch.zeros(batch["action"].shape[0], self.chunk, 9)


def test_validation_mse_has_the_known_answer(tmp_path):
    enc = fake_encoder()
    demos = write_demos(tmp_path / "demos")
    feats = cache_features(LeRobotDataset(demos), enc, list(CAMS), tmp_path / "cache", progress=False)
    config = tiny_config(k=0, chunk=3)
    norm = demo_normalizer(feats)
    source = DemoBatchSource(feats, config, norm, training=False)
    gen = ZeroGenerator(3)
    gen.train()
    got = validation_mse(gen, source, batch_size=7)
    assert gen.training, "the generator's mode is restored"
    sq, raw, n = 0.0, 0.0, 0
    mean = norm.get("action", feats[0].embodiment).mean[feats[0].action_mask]
    for f in feats:
        a = norm.normalize("action", f.actions, f.embodiment)[:, f.action_mask]
        r = f.actions[:, f.action_mask] - mean  # predicting 0 (normalised) = predicting the mean (raw)
        for t in range(f.length):  # chunk t..t+2, steps past the end masked
            sq += float((a[t : t + 3] ** 2).sum())
            raw += float((r[t : t + 3] ** 2).sum())
            n += a[t : t + 3].size
    assert got["val_samples"] == sum(f.length for f in feats)
    assert got["val_mse"] == pytest.approx(sq / n, rel=1e-5)
    assert got["val_mse_raw"] == pytest.approx(raw / n, rel=1e-4)


def test_train_writes_val_mse_and_refuses_shared_episodes(tmp_path):
    enc = fake_encoder()
    demos = write_demos(tmp_path / "demos")  # k = 0, 1, 2
    bank = build_toy_bank(tmp_path / "bank", enc)
    common = dict(demos=demos, bank=bank, k=2, steps=2, batch_size=2, chunk=2, d_model=32)
    common |= dict(cache_dir=tmp_path / "cache", progress=False)
    val = _write(tmp_path / "val", [10, 11])
    summary = run_training(TrainCmd(out=tmp_path / "run", val_demos=val, **common), encoder=enc)
    assert np.isfinite(summary["val_mse"]) and summary["val_samples"] == 20
    assert json.loads((tmp_path / "run" / "train_summary.json").read_text())["val_mse"] == summary["val_mse"]
    shared = _write(tmp_path / "shared", [2, 12])
    from raea.cli import main
    from raea.train.validate import validate_run

    again = validate_run(tmp_path / "run", val, cache_dir=tmp_path / "cache", progress=False, encoder=enc)
    assert again["val_mse"] == pytest.approx(summary["val_mse"], rel=1e-5)  # the saved run gives the same
    assert main(["validate", "--policy", str(tmp_path / "run"), "--demos", str(tmp_path / "nope")]) == 2
    with pytest.raises(UserError, match="share"):
        run_training(TrainCmd(out=tmp_path / "run2", val_demos=shared, **common), encoder=enc)
    with pytest.raises(UserError, match="--val-demos"):
        TrainCmd(out=tmp_path / "run3", val_demos=tmp_path / "nope", **common)


def test_validation_rollouts_start_from_the_held_out_demos_seed(tmp_path):
    from raea.eval.rollout import validation_seeds
    from raea.train.validate import validation_rollouts

    run = tmp_path / "expert"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"policy_type": "expert", "image_size": 32}))
    kw = dict(embodiment=EMB, fps=10.0, robot_type="sawyer", source="toy", cameras=CAMS)
    with LeRobotWriter(tmp_path / "val", fingerprint={"seed": 5}, **kw) as w:
        w.add_episode(make_episode("drawer-open-v3", 0))
    got = validation_rollouts(run, tmp_path / "val", 2, workers=1, progress=False)
    seeds = validation_seeds(
        "metaworld", "drawer-open-v3", 2, 5
    )  # the demos' collection seed, not the default 2
    assert seeds != validation_seeds("metaworld", "drawer-open-v3", 2)
    assert got["seed_base"] == 5 and got["success_rate"] == 1.0
    assert got["per_task"] == {"drawer-open-v3": {"successes": 2, "n": 2, "env_seeds": seeds}}
    with pytest.raises(UserError, match="no collection seed"):
        validation_rollouts(run, _write(tmp_path / "plain", [1]), 2, workers=1, progress=False)
