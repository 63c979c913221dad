"""Tests for the Meta-World adapter: tasks, seeded resets, upright images, depth, point clouds, experts."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from raea.sim.base import SimError, crop_and_sample
from raea.sim.metaworld import SUITE
from raea.sim.metaworld.env import (
    ALL_TASKS,
    EMBODIMENT,
    EVAL_SEED_BASE,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
    MetaWorldEnv,
)
from raea.sim.mujoco_render import backproject

SUITES = SUITE.task_sets
resolve_tasks, resolve_cameras = SUITE.resolve_tasks, SUITE.resolve_cameras


def test_task_lists() -> None:
    assert len(ALL_TASKS) == 50 and len(set(ALL_TASKS)) == 50
    assert all(t.endswith("-v3") for t in ALL_TASKS)
    assert SUITES["r3m5"] == (
        "assembly-v3",
        "bin-picking-v3",
        "button-press-topdown-v3",
        "drawer-open-v3",
        "hammer-v3",
    )
    assert SUITES["all"] == ALL_TASKS
    assert EVAL_SEED_BASE == 1_000_000_000
    assert EMBODIMENT.action_dim == 4 and EMBODIMENT.proprio_dim == 4


def test_resolve_tasks_names_suites_all() -> None:
    assert resolve_tasks("drawer-open-v3,hammer-v3") == ["drawer-open-v3", "hammer-v3"]
    assert resolve_tasks(" hammer-v3 , drawer-open-v3 ") == ["hammer-v3", "drawer-open-v3"]
    assert resolve_tasks("all") == list(ALL_TASKS)
    assert resolve_tasks("r3m5") == list(SUITES["r3m5"])
    # mixed and duplicated items keep first-seen order without repeats
    assert resolve_tasks("hammer-v3,r3m5,reach-v3") == [
        "hammer-v3",
        "assembly-v3",
        "bin-picking-v3",
        "button-press-topdown-v3",
        "drawer-open-v3",
        "reach-v3",
    ]


def test_resolve_tasks_unknown_suggests() -> None:
    with pytest.raises(SimError, match=r"'drawer-opn-v3'.*Did you mean 'drawer-open-v3'"):
        resolve_tasks("hammer-v3,drawer-opn-v3")
    with pytest.raises(SimError, match="no tasks"):
        resolve_tasks(" , ")


def test_resolve_cameras() -> None:
    assert resolve_cameras("corner,topview") == ["corner", "topview"]
    with pytest.raises(SimError, match=r"'cornr'.*Did you mean 'corner'"):
        resolve_cameras("cornr")
    with pytest.raises(SimError, match="twice"):
        resolve_cameras("corner,corner")


@pytest.mark.parametrize("task", ALL_TASKS)
def test_every_task_constructs_and_steps(task: str) -> None:
    with MetaWorldEnv(task, render=False) as env:
        obs = env.reset(seed=0)
        assert obs["state"].shape == (39,) and obs["state"].dtype == np.float32
        assert obs["proprio"].shape == (4,) and np.array_equal(obs["proprio"], obs["state"][:4])
        assert obs["images"] == {}
        for _ in range(3):
            action = env.expert_action(obs)
            assert action.shape == (4,) and action.dtype == np.float32 and np.all(np.abs(action) <= 1)
            obs, reward, success, info = env.step(action)
        assert np.isfinite(reward) and isinstance(success, bool) and info["step"] == 3


@pytest.mark.parametrize("task", ["drawer-open-v3", "pick-place-v3", "hammer-v3"])
def test_reset_is_deterministic_per_seed_and_varies_across_seeds(task: str) -> None:
    with MetaWorldEnv(task, render=False) as env, MetaWorldEnv(task, render=False) as other:
        a = env.reset(seed=7)["state"]
        env.step(np.ones(4, np.float32))
        b = env.reset(seed=7)["state"]
        c = other.reset(seed=7)["state"]
        assert np.array_equal(a, b) and np.array_equal(a, c)
        states = [env.reset(seed=s)["state"] for s in range(5)]
    # object position (4:7) or goal (36:39) must change from seed to seed
    keys = {tuple(np.round(np.r_[s[4:7], s[36:39]], 5)) for s in states}
    assert len(keys) == 5


def _is_wood(img: np.ndarray) -> np.ndarray:
    """Brown table-top pixels: red > green > blue with a wood-like green/red ratio."""
    rgb = img.astype(np.float32) + 1.0
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return (r > 60) & (g / r > 0.45) & (g / r < 0.85) & (b / g < 0.85)


@pytest.mark.parametrize("camera", ["corner", "corner2"])
def test_corner_images_are_upright(camera: str) -> None:
    with MetaWorldEnv("reach-v3", cameras=(camera,), size=96) as env:
        img = env.reset(seed=1)["images"][camera]
        # known answer: the table top fills the lower half of an upright view, not the upper
        wood = _is_wood(img)
        assert wood[48:].mean() > 0.25 and wood[48:].mean() > 3 * wood[:48].mean()
        # and the adapter's image is exactly MuJoCo's raw render rotated by 180 degrees
        raw = mujoco.Renderer(env.unwrapped.model, 96, 96)
        raw.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        raw.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        raw.update_scene(env.unwrapped.data, camera=camera)
        assert np.array_equal(img, raw.render()[::-1, ::-1])
        raw.close()


def test_topview_is_not_flipped_and_images_have_requested_shape() -> None:
    with MetaWorldEnv("reach-v3", cameras=("topview", "corner"), size=40) as env:
        obs = env.reset(seed=1)
        assert set(obs["images"]) == {"topview", "corner"}
        for img in obs["images"].values():
            assert img.shape == (40, 40, 3) and img.dtype == np.uint8 and img.flags.c_contiguous
        assert env._upside_down == {"topview": False, "corner": True}


def test_backproject_known_plane() -> None:
    # a camera 1 m above the origin looking straight down (its z axis, "backwards", points up)
    depth = np.ones((4, 6), np.float32)
    cam_mat = np.eye(3)
    pts = backproject(depth, focal=2.0, cam_pos=np.array([0.0, 0.0, 1.0]), cam_mat=cam_mat)
    assert pts.shape == (24, 3)
    np.testing.assert_allclose(pts[:, 2], 0.0, atol=1e-6)
    # first pixel is top-left: x negative (left), y positive (up in the image)
    np.testing.assert_allclose(pts[0, :2], [(0.5 - 3) / 2.0, -(0.5 - 2) / 2.0], atol=1e-6)
    np.testing.assert_allclose(pts[-1, :2], [(5.5 - 3) / 2.0, -(3.5 - 2) / 2.0], atol=1e-6)


def test_crop_and_sample() -> None:
    rng = np.random.default_rng(0)
    inside = np.array([[0.0, 0.6, 0.1], [0.1, 0.7, 0.2]], np.float32)
    outside = np.array([[5.0, 0.6, 0.1], [0.0, 0.6, -0.5]], np.float32)
    out = crop_and_sample(np.concatenate([inside, outside]), WORKSPACE_LOW, WORKSPACE_HIGH, 5, rng)
    assert out.shape == (5, 3)
    assert all(any(np.array_equal(p, q) for q in inside) for p in out)


def test_depth_and_pointcloud() -> None:
    cams = ("corner", "topview")
    with MetaWorldEnv(
        "drawer-open-v3", cameras=cams, size=64, depth=True, pointcloud=True, pointcloud_points=4096
    ) as env:
        obs = env.reset(seed=3)
        again = env.reset(seed=3)
        for c in cams:
            assert obs["depth"][c].shape == (64, 64) and obs["depth"][c].dtype == np.float32
        # the topview camera hangs 1.5 m above the table (z = 0): nothing is farther than that below it
        assert 0.3 < float(np.median(obs["depth"]["topview"])) < 1.6
        pc = obs["pointcloud"]
        assert pc.shape == (4096, 3) and pc.dtype == np.float32
        assert np.all(pc >= WORKSPACE_LOW) and np.all(pc <= WORKSPACE_HIGH)
        assert np.array_equal(pc, again["pointcloud"])  # deterministic for the seed
        # known answer: the gripper's finger pads are visible, so the cloud has points on them
        pad = env.unwrapped.data.body("leftpad").xpos
        assert np.linalg.norm(pc - pad, axis=1).min() < 0.03
        obs2, *_ = env.step(env.expert_action(obs))
        assert not np.array_equal(obs2["pointcloud"], pc)


def test_rendering_toggle_keeps_physics() -> None:
    with MetaWorldEnv("button-press-topdown-v3", cameras=("corner",), size=32) as env:
        env.set_rendering(False)
        o = env.reset(5)
        assert o["images"] == {}
        states_dry = []
        for _ in range(20):
            o, *_ = env.step(env.expert_action(o))
            states_dry.append(o["state"])
        env.set_rendering(True)
        o = env.reset(5)
        for s in states_dry:
            o, *_ = env.step(env.expert_action(o))
            assert np.array_equal(o["state"], s) and o["images"]["corner"].shape == (32, 32, 3)


def test_bad_inputs() -> None:
    with pytest.raises(SimError, match=r"'drawer-open-v2'.*Did you mean 'drawer-open-v3'"):
        MetaWorldEnv("drawer-open-v2", render=False)
    with pytest.raises(SimError, match="render=True"):
        MetaWorldEnv("reach-v3", depth=True, render=False)
    with MetaWorldEnv("reach-v3", render=False) as env:
        env.reset(0)
        with pytest.raises(SimError, match="4 finite numbers"):
            env.step(np.zeros(3))
        with pytest.raises(SimError, match="non-negative"):
            env.reset(-1)
        with pytest.raises(SimError, match="render=False"):
            env.set_rendering(True)


def test_episode_ends_at_max_steps() -> None:
    with MetaWorldEnv("reach-v3", render=False) as env:
        env.reset(0)
        zero = np.zeros(4, np.float32)
        for _ in range(env.max_steps):
            _, _, _, info = env.step(zero)
        assert info["truncated"] and info["step"] == 500
        with pytest.raises(RuntimeError, match="500 steps"):
            env.step(zero)


def _expert_succeeds(task: str, seed: int) -> bool:
    with MetaWorldEnv(task, render=False) as env:
        obs = env.reset(seed)
        for _ in range(env.max_steps):
            obs, _, success, _ = env.step(env.expert_action(obs))
            if success:
                return True
    return False


@pytest.mark.parametrize("task", ["drawer-open-v3", "button-press-topdown-v3", "reach-v3"])
def test_expert_succeeds_quick(task: str) -> None:
    assert _expert_succeeds(task, seed=0)


@pytest.mark.slow
@pytest.mark.parametrize("task", SUITES["r3m5"])
def test_expert_succeeds_on_suite(task: str) -> None:
    assert sum(_expert_succeeds(task, seed) for seed in range(5)) >= 4


@pytest.mark.parametrize("camera", ["topview", "corner", "corner2"])
def test_backprojected_table_lies_on_the_plane_z0(camera: str) -> None:
    """Known answer: the table top is the plane z = 0, seen straight down (topview) or obliquely (corners)."""
    from raea.sim.mujoco_render import focal_length as _intrinsics

    with MetaWorldEnv("reach-v3", cameras=(camera,), size=64, depth=True) as env:
        env.reset(seed=0)
        model, data, r = env.unwrapped.model, env.unwrapped.data, env._renderer
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        r.update_scene(data, camera=camera)
        r.enable_depth_rendering()
        depth = r.render()
        r.disable_depth_rendering()
        pts = backproject(
            depth, _intrinsics(model, cid, 64), data.cam_xpos[cid], data.cam_xmat[cid].reshape(3, 3)
        )
    # points over the table area, near its height (the floor, 0.9 m lower, shows past the table's edge)
    xy = (np.abs(pts[:, 0]) < 0.4) & (pts[:, 1] > 0.45) & (pts[:, 1] < 0.85)
    table = xy & (pts[:, 2] < 0.05) & (pts[:, 2] > -0.2)
    assert table.sum() > 100
    z = pts[table, 2]
    assert abs(float(np.median(z))) < 1e-3 and float(z.min()) > -5e-3
