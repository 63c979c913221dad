"""`raea train --observation image+pointcloud|image+video` (paper Table 2's observation rows).

Known answers: a target that only the point-cloud (or video) tokens carry is learnt with them and not
without; the video frames are the ones ``j * stride`` steps back; training and the policy use the same
tokens; demos without point clouds and policies fed no point cloud are refused by name.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from train_synth import CAMS, EMB, build_toy_bank, fake_encoder, make_episode, train_cmd

from raea.datasets import LeRobotDataset
from raea.errors import UserError
from raea.policy.batch import video_indices
from raea.policy.configuration_raea import RAEAConfig, parse_observation
from raea.policy.modeling_raea import RAEAGenerator
from raea.policy.policy import RAEAPolicy
from raea.testing import SyntheticCopyTask, tiny_config
from raea.train.commands import TrainCmd, run_training
from raea.train.features import cache_features, with_observation_modality
from raea.train.trainer import TrainConfig, Trainer

POINTS = 64
BOUNDS = ((-0.6, 0.2, -0.05), (0.6, 1.1, 0.55))
"""The workspace the toy clouds move in (Meta-World's table top)."""


def _cloud_episode(task: str, k: int, T: int = 10):
    """A toy episode whose point cloud is a blob that moves across the workspace over time."""
    ep = make_episode(task, k, T)
    rng = np.random.default_rng(k)
    centre = np.linspace([-0.3, 0.4, 0.0], [0.3, 0.9, 0.3], T)[:, None, :]
    ep.pointcloud = (centre + 0.03 * rng.standard_normal((T, POINTS, 3))).astype(np.float32)
    ep.validate()
    return ep


def _write_cloud_demos(root, n: int = 3, T: int = 10):
    from raea.datasets import LeRobotWriter

    with LeRobotWriter(
        root,
        embodiment=EMB,
        fps=10.0,
        robot_type="sawyer",
        source="toy",
        cameras=CAMS,
        pointcloud_points=POINTS,
    ) as w:
        for k in range(n):
            w.add_episode(_cloud_episode("drawer-open-v3", k, T))
    return root


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("observation-world")
    enc = fake_encoder()
    return root, enc, _write_cloud_demos(root / "demos"), build_toy_bank(root / "bank", enc)


# ----------------------------------------------------------------------------------------------------
# configuration and generator


def test_observation_spec_is_parsed_and_checked() -> None:
    assert parse_observation("image+pointcloud+video") == ("image", "pointcloud", "video")
    assert RAEAConfig(use_pointcloud=True, video_frames=2).observation == "image+pointcloud+video"
    with pytest.raises(UserError, match="Did you mean 'pointcloud'"):
        parse_observation("image+pointclod")
    with pytest.raises(UserError, match="no 'image'"):
        parse_observation("pointcloud")
    with pytest.raises(UserError, match="twice"):
        parse_observation("image+video+video")
    assert parse_observation("none") == () and RAEAConfig(use_observation=False).observation == "none"
    with pytest.raises(UserError, match="'none'"):
        parse_observation("none+video")
    with pytest.raises(UserError, match="video_frames"):
        RAEAConfig(video_frames=-1)


def test_pointcloud_and_video_tokens_enter_the_main_branch() -> None:
    cfg = tiny_config(use_pointcloud=True, pointcloud_views=3, video_frames=2)
    torch.manual_seed(0)
    model = RAEAGenerator(cfg).eval()
    assert model.main_tokens() == RAEAGenerator(tiny_config()).main_tokens() + 3 + 2 * cfg.n_cameras
    batch = SyntheticCopyTask(cfg).batch(0, 4)
    out = model.predict(batch)
    for key in ("pc_tokens", "video_vec"):
        changed = dict(batch, **{key: batch[key] + 1.0})
        assert not torch.allclose(model.predict(changed), out), key
        with pytest.raises(ValueError, match=key):
            model.predict({k: v for k, v in batch.items() if k != key})
    with pytest.raises(ValueError, match=r"pc_tokens.*\(4, 3, 32\)"):
        model.predict(dict(batch, pc_tokens=batch["pc_tokens"][:, :2]))


@dataclass(frozen=True)
class _OnlyIn:
    """The copy task's batches, but the target is a slice of ``key``: only that input carries it."""

    task: SyntheticCopyTask
    key: str

    def batch(self, step: int, batch_size: int) -> dict[str, torch.Tensor]:
        b = self.task.batch(step, batch_size)
        src = b[self.key].flatten(1)[:, : self.task.config.chunk * 2]
        action = torch.zeros_like(b["action"])
        action[..., :2] = src.view(batch_size, self.task.config.chunk, 2)
        return dict(b, action=action)


def _fit(tmp_path, key: str, with_modality: bool) -> float:
    extra = {"use_pointcloud": True} if key == "pc_tokens" else {"video_frames": 2}
    data_cfg = tiny_config(k=0, d_model=32, chunk=1, obs_dim=8, **extra)
    cfg = data_cfg if with_modality else tiny_config(k=0, d_model=32, chunk=1, obs_dim=8)
    torch.manual_seed(0)
    model = RAEAGenerator(cfg)
    task = _OnlyIn(SyntheticCopyTask(data_cfg, action_dims=2), key)
    tc = TrainConfig(steps=300, batch_size=32, lr=3e-3, progress=False, checkpoint_every=10**6, threads=1)
    Trainer(model, task, tc, tmp_path / f"{key}-{with_modality}", tensorboard=False).train()
    model.eval()
    with torch.no_grad():
        return sum(float(model(task.batch(10**6 + i, 64))[0]) for i in range(4)) / 4


@pytest.mark.parametrize("key", ["pc_tokens", "video_vec"])
def test_a_target_only_the_modality_carries_is_learnt_only_with_it(tmp_path, key: str) -> None:
    """Target variance 1 (standard-normal inputs); the mean predictor scores ~1."""
    with_it, without = _fit(tmp_path, key, True), _fit(tmp_path, key, False)
    assert with_it < 0.35, with_it
    assert without > 0.7, without


def test_video_frames_are_stride_steps_back_clipped_at_the_first() -> None:
    np.testing.assert_array_equal(video_indices(9, 3, 4), [5, 1, 0])
    np.testing.assert_array_equal(video_indices(0, 2, 4), [0, 0])


# ----------------------------------------------------------------------------------------------------
# features, training, the policy


def test_demos_without_point_clouds_are_refused_by_name(tmp_path) -> None:
    from train_synth import write_demos

    enc = fake_encoder()
    demos = LeRobotDataset(write_demos(tmp_path / "plain", n=1))
    feats = cache_features(demos, enc, list(CAMS), tmp_path / "cache", progress=False)
    assert with_observation_modality(feats, demos, ("image", "video"), None, tmp_path / "cache") is feats
    with pytest.raises(UserError, match="--pointcloud"):
        with_observation_modality(
            feats, demos, ("image", "pointcloud"), enc.encoders["image"], tmp_path / "c"
        )


def test_point_cloud_features_are_cached_per_view(world) -> None:
    root, enc, demos, _ = world
    ds = LeRobotDataset(demos)
    feats = cache_features(ds, enc, list(CAMS), root / "cache", progress=False)
    image = enc.encoders["image"]
    first = with_observation_modality(
        feats, ds, ("image", "pointcloud"), image, root / "cache", pointcloud_bounds=BOUNDS, progress=False
    )
    calls = image.calls
    again = with_observation_modality(
        feats, ds, ("image", "pointcloud"), image, root / "cache", pointcloud_bounds=BOUNDS, progress=False
    )
    assert image.calls == calls, "the second pass must read the cache"
    for f, g in zip(first, again, strict=True):
        assert f.pointcloud is not None and f.pointcloud.shape == (f.length, 3, 1280)
        np.testing.assert_array_equal(f.pointcloud, g.pointcloud)
    # the blob moves over the episode, so the first and last steps' tokens differ
    assert not np.allclose(first[0].pointcloud[0], first[0].pointcloud[-1])


def _cmd(world, name: str, **kw) -> TrainCmd:
    root, _, demos, bank = world
    return train_cmd(root, demos, bank, name, **{"steps": 2, **kw})


def _observation(ep, t: int, cloud: bool = True) -> dict:
    obs = {"images": {c: ep.images[c][t] for c in CAMS}, "proprio": ep.proprio[t], "instruction": "do it"}
    if cloud:
        obs["pointcloud"] = ep.pointcloud[t]
    return obs


def test_training_and_the_policy_see_the_same_tokens(world) -> None:
    root, enc, _, _ = world
    bounds = ",".join(str(v) for v in (*BOUNDS[0], *BOUNDS[1]))
    cmd = _cmd(
        world, "pc-video", observation="image+pointcloud+video", video_frames=2, pointcloud_bounds=bounds
    )
    run_training(cmd, encoder=enc)
    meta = json.loads((cmd.out / "config.json").read_text())
    assert meta["observation"] == "image+pointcloud+video" and meta["pointcloud_points"] == POINTS
    assert meta["generator"]["use_pointcloud"] and meta["generator"]["video_frames"] == 2
    assert meta["generator"]["video_stride"] == cmd.chunk

    policy = RAEAPolicy.from_pretrained(cmd.out, encoder=enc)
    ep = _cloud_episode("drawer-open-v3", 0)
    seen: list[dict] = []
    original = policy.generator.predict

    def spy(batch):
        seen.append({k: v.clone() for k, v in batch.items()})
        return original(batch)

    policy.generator.predict = spy  # type: ignore[method-assign]
    policy.reset()
    for t in range(7):
        policy.select_action(_observation(ep, t))
    assert len(seen) == 4  # predictions at steps 0, 2, 4, 6 (chunk 2)

    feats = with_observation_modality(
        cache_features(LeRobotDataset(cmd.demos), enc, list(CAMS), root / "cache", progress=False),
        LeRobotDataset(cmd.demos),
        ("image", "pointcloud"),
        enc.encoders["image"],
        root / "cache",
        pointcloud_bounds=BOUNDS,
        progress=False,
    )
    f = next(f for f in feats if f.episode_id == ep.episode_id)
    last = seen[-1]  # step 6: frames 4 and 2
    np.testing.assert_allclose(last["pc_tokens"][0].numpy(), f.pointcloud[6], atol=1e-5)
    np.testing.assert_allclose(last["video_vec"][0].numpy(), f.pooled[[4, 2]], atol=1e-5)
    first = seen[0]  # step 0: both frames clip to the first
    np.testing.assert_allclose(first["video_vec"][0].numpy(), f.pooled[[0, 0]], atol=1e-5)

    policy.reset()
    with pytest.raises(UserError, match="no 'pointcloud'"):
        policy.select_action(_observation(ep, 0, cloud=False))
    with pytest.raises(UserError, match="n_action_steps must be 2"):
        RAEAPolicy.from_pretrained(cmd.out, encoder=enc, n_action_steps=1)


def test_eval_harness_gives_the_policy_point_clouds(tmp_path) -> None:
    """A run whose config.json names pointcloud_points gets a Meta-World env that returns such clouds."""
    from raea.eval.pool import _Worker
    from raea.run import read_run_config
    from raea.sim.base import get_suite

    (tmp_path / "config.json").write_text(
        json.dumps(
            {"policy_type": "expert", "cameras": ["corner"], "image_size": 64, "pointcloud_points": 128}
        )
    )
    cfg = read_run_config(tmp_path)
    assert cfg.pointcloud_points == 128
    worker = _Worker(max_steps=5)
    try:
        spec = get_suite("metaworld")
        env = worker.env(spec, "drawer-open-v3", cfg.cameras, cfg.image_size, cfg.pointcloud_points)
        obs = env.reset(1_000_000_000)
        assert obs["pointcloud"].shape == (128, 3)
        plain = worker.env(spec, "drawer-open-v3", cfg.cameras, cfg.image_size, None)
        assert "pointcloud" not in plain.reset(1_000_000_000)
    finally:
        worker.close()
