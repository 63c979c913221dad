"""Tests for the ManiSkill suite (``raea.sim.maniskill``): the suite's tasks, cameras and instructions
(everywhere), and, where ManiSkill is installed (``.venv-maniskill``), one smoke episode of the
motion-planning expert, the observations, the input checks and a collection through the CLI."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from raea.sim.base import SimError
from raea.sim.maniskill import CAMERAS, EMBODIMENT, SUITE, TASKS, instructions
from raea.sim.maniskill.tasks import ENV_IDS, SOLUTIONS, STATE_DIM, check_task, resolve_cameras

needs_maniskill = pytest.mark.skipif(
    importlib.util.find_spec("mani_skill") is None,
    reason="ManiSkill runs in .venv-maniskill (make install-maniskill)",
)


def test_the_suite_names_its_tasks_and_sets() -> None:
    assert SUITE.name == SUITE.source == "maniskill"
    assert set(TASKS) == set(ENV_IDS) == set(SOLUTIONS)
    assert SUITE.resolve_tasks("table1") == ["pick-cube", "stack-cube"]
    assert SUITE.resolve_tasks(SUITE.eval_tasks) == list(TASKS)
    assert EMBODIMENT.action_dim == 7 and EMBODIMENT.proprio_dim == 9
    assert SUITE.default_cameras == CAMERAS


def test_instructions_are_five_paraphrases_per_task() -> None:
    for task in TASKS:
        said = instructions(task)
        assert len(said) == len(set(said)) == 5
    with pytest.raises(SimError, match="Did you mean 'pick-cube'"):
        check_task("pick-cub")
    with pytest.raises(SimError, match="unknown ManiSkill camera 'hand'"):
        resolve_cameras(["hand"])
    with pytest.raises(SimError, match="twice"):
        resolve_cameras(list(CAMERAS[:1]) * 2)


@pytest.fixture(scope="module")
def env64():
    from raea.sim.maniskill import ManiSkillEnv

    env = ManiSkillEnv("pick-cube", size=64)
    yield env
    env.close()


@needs_maniskill
def test_the_expert_solves_a_task_and_rendering_leaves_the_physics_alone(env64) -> None:
    env64.set_rendering(False)
    obs = env64.reset(3)
    assert obs["images"] == {} and obs["proprio"].shape == (9,) and obs["state"].shape == (STATE_DIM,)
    actions, success = [], False
    for _ in range(env64.max_steps):
        action = env64.expert_action(obs)
        assert action.shape == (7,) and np.all(np.abs(action) <= 1.0)
        actions.append(action)
        obs, reward, success, _ = env64.step(action)
        if success:
            break
    assert success and reward == 1.0 and len(actions) < 150
    env64.set_rendering(True)
    seen = env64.reset(3)
    assert {c: im.shape for c, im in seen["images"].items()} == {c: (64, 64, 3) for c in CAMERAS}
    for action in actions:
        seen, _, done, _ = env64.step(action)
    assert done
    np.testing.assert_array_equal(seen["state"], obs["state"])


@needs_maniskill
def test_a_saved_state_draws_the_frame_the_stepped_simulation_drew(env64) -> None:
    env64.set_rendering(True)
    obs = env64.reset(4)
    stepped, snaps = [], []
    for _ in range(12):
        stepped.append(obs)
        snaps.append(env64.snapshot())
        obs, *_ = env64.step(env64.expert_action(obs))
    for t in (11, 0, 6):  # in any order: a snapshot holds the whole state
        drawn = env64.render_snapshot(snaps[t], t)
        for cam in CAMERAS:
            a, b = stepped[t]["images"][cam].astype(int), drawn["images"][cam].astype(int)
            assert (np.abs(a - b).max(axis=-1) > 0).sum() <= 8  # of 4,096 pixels: float32 link poses
    moved = np.abs(stepped[11]["images"]["base_camera"].astype(int) - stepped[0]["images"]["base_camera"])
    assert (moved.max(axis=-1) > 0).sum() > 50  # the frames compared differ from each other
    with pytest.raises(SimError, match="call reset"):
        env64.step(np.zeros(7))


@needs_maniskill
def test_resets_are_seeded(env64) -> None:
    a, b, c = env64.reset(5), env64.reset(5), env64.reset(6)
    np.testing.assert_array_equal(a["state"], b["state"])
    np.testing.assert_array_equal(a["images"]["base_camera"], b["images"]["base_camera"])
    assert not np.array_equal(a["state"], c["state"])


@needs_maniskill
def test_bad_input_is_refused(env64) -> None:
    from raea.sim.maniskill import ManiSkillEnv

    env64.reset(0)
    with pytest.raises(SimError, match="7 finite numbers"):
        env64.step(np.zeros(4))
    with pytest.raises(SimError, match="7 finite numbers"):
        env64.step(np.full(7, np.nan))
    with pytest.raises(SimError, match="below 2\\*\\*32"):
        env64.reset(2**32)
    with pytest.raises(SimError, match="need render=True"):
        ManiSkillEnv("pick-cube", pointcloud=True, render=False)
    with pytest.raises(SimError, match="pointcloud_points must be >= 1"):
        ManiSkillEnv("pick-cube", pointcloud=True, pointcloud_points=0)
    with pytest.raises(SimError, match=r"robot_mesh_keep must be in \(0, 1\].*got 0"):
        ManiSkillEnv("pick-cube", robot_mesh_keep=0)


@needs_maniskill
def test_the_simplified_robot_and_ground_draw_few_triangles_and_look_the_same() -> None:
    from raea.sim.maniskill import ManiSkillEnv
    from raea.sim.maniskill.meshes import GROUND_QUADS, ROBOT_MESH_KEEP, coarsen_ground, robot_triangles

    def ground_triangles(u) -> int:
        bodies = u.scene.sub_scenes[0].render_system.render_bodies
        return sum(
            len(p.get_triangles())
            for b in bodies
            if b.entity.name.endswith("ground") and b.is_enabled
            for s in b.render_shapes
            for p in s.parts
        )

    seen, triangles = {}, {}
    for keep in (1.0, ROBOT_MESH_KEEP):
        with ManiSkillEnv("pick-cube", cameras=["base_camera"], size=96, robot_mesh_keep=keep) as env:
            seen[keep] = env.reset(5)["images"]["base_camera"].astype(np.float64)
            u = env.unwrapped.unwrapped
            triangles[keep] = robot_triangles(u)
            if keep == 1.0:  # ManiSkill's own ground, then the coarse one: the same image
                assert ground_triangles(u) == 20_000
                assert coarsen_ground(u) == 1 and ground_triangles(u) == 2 * GROUND_QUADS**2
                coarse = env.reset(5)["images"]["base_camera"].astype(np.float64)
                assert np.abs(coarse - seen[keep]).mean() < 0.01
                assert coarsen_ground(u) == 0  # nothing left to coarsen
    assert triangles[1.0] > 100_000  # ManiSkill's Panda
    assert triangles[ROBOT_MESH_KEEP] < 0.15 * triangles[1.0]
    diff = np.abs(seen[1.0] - seen[ROBOT_MESH_KEEP])
    assert diff.mean() < 2.0 and (diff.max(axis=-1) > 32).mean() < 0.02  # of 255 levels
    assert diff.max() > 0  # the simplified meshes were drawn


@needs_maniskill
def test_the_point_cloud_sees_the_cube_where_it_is() -> None:
    from raea.sim.maniskill import POINTCLOUD_BOUNDS, ManiSkillEnv

    with ManiSkillEnv("pick-cube", cameras=["base_camera"], size=96, depth=True, pointcloud=True) as env:
        obs = env.reset(5)
        snap = env.snapshot()
        again = env.reset(5)
        cube = env.unwrapped.unwrapped.cube.pose.p.numpy()[0]
        drawn = env.render_snapshot(snap, 0)  # depth and cloud from a saved state, as collection draws them
    pc = obs["pointcloud"]
    assert pc.shape == (1024, 3) and pc.dtype == np.float32
    low, high = (np.asarray(b) for b in POINTCLOUD_BOUNDS)
    assert np.all(pc >= low) and np.all(pc <= high)
    assert (np.linalg.norm(pc - cube, axis=1) < 0.03).sum() >= 3  # the 4-cm cube is in the cloud
    np.testing.assert_array_equal(pc, again["pointcloud"])
    depth = obs["depth"]["base_camera"]
    assert depth.shape == (96, 96) and 0.1 < depth.min() < 1.0
    assert (np.abs(drawn["depth"]["base_camera"] - depth) > 1e-3).sum() <= 8
    assert drawn["pointcloud"].shape == pc.shape
    assert np.median(np.linalg.norm(drawn["pointcloud"] - pc, axis=1)) < 1e-3


@needs_maniskill
def test_collect_through_the_cli(tmp_path) -> None:
    from raea.cli import main

    out = tmp_path / "demos"
    args = ["collect", "maniskill", "--tasks", "push-cube", "--episodes", "1", "--size", "32"]
    assert main([*args, "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 1 and info["robot_type"] == "panda"
    assert main([*args, "--out", str(out), "--workers", "1", "--no-progress"]) == 0  # resumed: nothing new
    assert json.loads((out / "meta" / "info.json").read_text())["total_episodes"] == 1


@needs_maniskill
def test_the_smoke_reproduction_runs_end_to_end(tmp_path) -> None:
    from raea.cli import main

    work, report = tmp_path / "work", tmp_path / "report"
    args = ["reproduce", "maniskill", "--preset", "smoke", "--work", str(work), "--report", str(report)]
    assert main([*args, "--workers", "1"]) == 0
    text = (report / "report.md").read_text()
    assert "# RAEA on ManiSkill" in text and "| raea | " in text and "| bc | " in text
    assert (work / "bank").is_dir() and list((work / "runs").iterdir())
