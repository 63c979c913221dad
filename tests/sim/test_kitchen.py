"""Tests for the Franka Kitchen suite (``raea.sim.kitchen``): the suite spec and task sets, the completion
tests (gymnasium-robotics' own, and the left door's), seeded randomised resets, rendering, depth and point
clouds, the reuse of a closed env's simulator, input checks and the scripted experts (one fixed seed per
task here; many seeds under ``slow``)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip(
    "gymnasium_robotics",
    reason="Franka Kitchen needs gymnasium-robotics (pip install gymnasium-robotics==1.4.2)",
)

from raea.sim.base import Env, SimError  # noqa: E402
from raea.sim.kitchen import (  # noqa: E402
    BONUS_THRESH,
    CAMERAS,
    COMPLETION,
    DEFAULT_CAMERAS,
    EMBODIMENT,
    GYM_STATE_DIM,
    LAYOUT_CENTRES,
    LAYOUT_NAMES,
    LAYOUT_RANGES,
    LEFT_DOOR_GOAL,
    LEFT_DOOR_JOINT,
    MAX_STEPS,
    POINTCLOUD_BOUNDS,
    STATE_DIM,
    SUITE,
    TASKS,
    KitchenEnv,
    instructions,
    make_expert,
    release_spare,
)
from raea.sim.kitchen.tasks import gym_kitchen  # noqa: E402

SMOKE_SEED = 7
FRONT, SIDE = DEFAULT_CAMERAS


def run_expert(
    env: KitchenEnv, seed: int, steps: int | None = None
) -> tuple[list[dict], list[np.ndarray], int | None]:
    """Rolls the expert out from ``seed``; stops at the first success unless ``steps`` is given."""
    obs = env.reset(seed)
    observations, actions, first = [obs], [], None
    for t in range(steps or env.max_steps):
        action = env.expert_action(obs)
        obs, _, success, _ = env.step(action)
        observations.append(obs)
        actions.append(action)
        if success and first is None:
            first = t + 1
            if steps is None:
                break
    return observations, actions, first


@pytest.fixture(scope="module")
def state_envs():
    envs = {task: KitchenEnv(task, render=False) for task in TASKS}
    yield envs
    for env in envs.values():
        env.close()


@pytest.fixture(scope="module")
def render_env():
    env = KitchenEnv("microwave", cameras=DEFAULT_CAMERAS, size=64)
    yield env
    env.close()


# -- the suite -----------------------------------------------------------------------------------------


def test_suite_spec() -> None:
    assert SUITE.name == "kitchen" and SUITE.title == "Franka Kitchen"
    assert (
        SUITE.tasks
        == TASKS
        == ("slide-cabinet", "left-hinge-door", "microwave", "light-switch", "bottom-burner")
    )
    assert SUITE.task_sets["r3m5"] == TASKS and SUITE.eval_tasks == "r3m5" and SUITE.task_sets["all"] == TASKS
    assert SUITE.default_cameras == DEFAULT_CAMERAS and len(DEFAULT_CAMERAS) == 2
    assert set(DEFAULT_CAMERAS) <= set(CAMERAS) == set(SUITE.cameras)
    assert SUITE.image_size == 128 and SUITE.max_steps == MAX_STEPS == 280
    assert SUITE.fps == pytest.approx(12.5)
    assert SUITE.eval_seed_base == 1_000_000_000
    assert SUITE.environment_state_dim == STATE_DIM == GYM_STATE_DIM + len(LAYOUT_NAMES) == 72
    assert SUITE.embodiment is EMBODIMENT and EMBODIMENT.action_dim == 9 and EMBODIMENT.proprio_dim == 9
    assert SUITE.pointcloud_bounds == POINTCLOUD_BOUNDS
    fp = SUITE.fingerprint()
    assert fp["gymnasium_robotics"] == "1.4.2" and fp["state_dim"] == STATE_DIM
    assert fp["completion"]["left-hinge-door"] == {"qpos": [20], "goal": [LEFT_DOOR_GOAL]}
    assert all(SUITE.short_name(t) for t in TASKS)
    assert SUITE.resolve_tasks("r3m5") == list(TASKS)
    assert SUITE.resolve_cameras(None) == list(DEFAULT_CAMERAS)


def test_task_sets_of_the_small_presets() -> None:
    sets = SUITE.task_sets
    for target, bank in (("quick", "quick-bank"), ("smoke", "smoke-bank")):
        assert len(sets[target]) == 1 and sets[bank]
        assert not set(sets[target]) & set(sets[bank])  # the bank holds other tasks than the target
    assert len(sets["quick-bank"]) == 2 and len(sets["smoke-bank"]) == 1
    assert SUITE.resolve_tasks("quick,quick-bank") == ["microwave", "slide-cabinet", "left-hinge-door"]


def test_instructions_are_paraphrases() -> None:
    seen = set()
    for task in TASKS:
        texts = instructions(task)
        assert len(texts) == 5 and len(set(texts)) == 5
        for text in texts:
            assert text == text.strip() and text.islower() and "-" not in text  # words, not task ids
            seen.add(text)
    assert len(seen) == 25  # no paraphrase shared between tasks
    assert all("left" in text for text in instructions("left-hinge-door"))


def test_unknown_task_suggests() -> None:
    with pytest.raises(SimError, match=r"'microwav'.*Did you mean 'microwave'"):
        instructions("microwav")
    with pytest.raises(SimError, match=r"'left-hinge-dor'.*Did you mean 'left-hinge-door'"):
        KitchenEnv("left-hinge-dor", render=False)
    with pytest.raises(SimError, match="unknown Franka Kitchen task 'hinge-cabinet'"):
        KitchenEnv("hinge-cabinet", render=False)  # gymnasium's right door is not a task here
    with pytest.raises(SimError, match="unknown Franka Kitchen task"):
        make_expert("kettle")
    with pytest.raises(SimError, match=r"Did you mean 'light-switch'"):
        SUITE.check_task("light-swtich")


# -- completion ----------------------------------------------------------------------------------------


def test_gymnasium_tasks_use_gymnasiums_own_test() -> None:
    gym = {"slide-cabinet": "slide cabinet", "microwave": "microwave", "light-switch": "light switch"}
    gym["bottom-burner"] = "bottom burner"
    assert BONUS_THRESH == gym_kitchen.BONUS_THRESH == 0.3
    for task, name in gym.items():
        c = COMPLETION[task]
        assert c.gym_task == name
        np.testing.assert_array_equal(c.index, gym_kitchen.OBS_ELEMENT_INDICES[name])
        np.testing.assert_array_equal(c.goal, gym_kitchen.OBS_ELEMENT_GOALS[name])
    assert COMPLETION["left-hinge-door"].gym_task is None


def test_left_door_completion(state_envs) -> None:
    """R3M's left door: ``|q_left - (-1.25)| < 0.3`` whatever the right door does; gymnasium's ``hinge
    cabinet`` (the right door open, the left shut) is a different test."""
    env = state_envs["left-hinge-door"]
    env.reset(0)
    model, data = env.unwrapped.model, env.unwrapped.data
    assert model.jnt_qposadr[model.joint(LEFT_DOOR_JOINT).id] == 20 and LEFT_DOOR_GOAL == -1.25
    c = COMPLETION["left-hinge-door"]
    qpos = data.qpos.copy()
    for left, right, done in ((-1.0, 0.0, True), (-1.0, 1.2, True), (-1.5, 0.0, True), (-0.9, 0.0, False)):
        qpos[20], qpos[21] = left, right
        assert c.done(qpos) is done, (left, right)
        assert c.distance(qpos) == pytest.approx(abs(left - LEFT_DOOR_GOAL))
    hinge = gym_kitchen.OBS_ELEMENT_INDICES["hinge cabinet"], gym_kitchen.OBS_ELEMENT_GOALS["hinge cabinet"]
    qpos[20], qpos[21] = -1.25, 0.0  # our goal: not gymnasium's hinge cabinet
    assert c.done(qpos) and np.linalg.norm(qpos[hinge[0]] - hinge[1]) >= BONUS_THRESH
    qpos[20], qpos[21] = 0.0, 1.45  # gymnasium's goal: not ours
    assert not c.done(qpos) and np.linalg.norm(qpos[hinge[0]] - hinge[1]) < BONUS_THRESH


# -- resets --------------------------------------------------------------------------------------------


def test_observation_layout(state_envs) -> None:
    env = state_envs["slide-cabinet"]
    assert isinstance(env, Env) and env.cameras == [] and not env.rendering
    obs = env.reset(0)
    assert obs["images"] == {}
    assert obs["proprio"].shape == (9,) and obs["proprio"].dtype == np.float32
    assert obs["state"].shape == (STATE_DIM,) and obs["state"].dtype == np.float32
    np.testing.assert_array_equal(obs["proprio"], obs["state"][:9])
    np.testing.assert_array_equal(obs["state"][GYM_STATE_DIM:], env.layout.astype(np.float32))


def test_reset_is_deterministic(state_envs) -> None:
    env = state_envs["left-hinge-door"]
    first = run_expert(env, 3, steps=12)
    second = run_expert(env, 3, steps=12)
    for a, b in zip(first[0], second[0], strict=True):
        np.testing.assert_array_equal(a["state"], b["state"])
    np.testing.assert_array_equal(np.stack(first[1]), np.stack(second[1]))


def test_seeds_give_different_starts(state_envs) -> None:
    env = state_envs["microwave"]
    starts = [env.reset(s)["state"] for s in range(5)]
    for i in range(5):
        for j in range(i + 1, 5):
            assert np.abs(starts[i][:7] - starts[j][:7]).max() > 0.01  # the arm
            assert np.abs(starts[i][GYM_STATE_DIM:] - starts[j][GYM_STATE_DIM:]).max() > 0.002  # the layout
    np.testing.assert_array_equal(env.reset(2)["state"], starts[2])  # a reset after others is the same


@pytest.mark.parametrize("task", TASKS)
def test_layout_moves_only_the_kitchen_and_the_task_appliance(task: str, state_envs) -> None:
    env = state_envs[task]
    allowed = {**LAYOUT_RANGES["all"], **LAYOUT_RANGES[task]}
    centre = LAYOUT_CENTRES.get(task, {})
    for seed in range(4):
        layout = env.reset(seed)["state"][GYM_STATE_DIM:]
        for name, value in zip(LAYOUT_NAMES, layout, strict=True):
            assert abs(value - centre.get(name, 0.0)) <= allowed.get(name, 0.0) + 1e-7, (task, name, value)


# -- experts -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("task", TASKS)
def test_expert_smoke(task: str, state_envs) -> None:
    env = state_envs[task]
    _, actions, first = run_expert(env, SMOKE_SEED)
    assert first is not None, f"{task}: the expert failed from seed {SMOKE_SEED}"
    assert first < 0.6 * env.max_steps
    acts = np.stack(actions)
    assert acts.dtype == np.float32 and acts.shape[1] == 9 and np.all(np.abs(acts) <= 1.0)


def test_standalone_expert_matches_env_expert(state_envs) -> None:
    """``SUITE.make_expert(task)`` acting on ``obs["state"]`` alone gives the env's expert actions."""
    env = state_envs["bottom-burner"]
    expert = SUITE.make_expert("bottom-burner")
    obs = env.reset(11)
    expert.reset()
    for _ in range(25):
        ours = expert.act({"state": obs["state"]})
        np.testing.assert_array_equal(ours, env.expert_action(obs))
        obs, *_ = env.step(ours)


# -- rendering -----------------------------------------------------------------------------------------


def test_rendering_on_and_off(render_env, state_envs) -> None:
    env = render_env
    assert env.cameras == list(DEFAULT_CAMERAS) and env.rendering
    obs = env.reset(5)
    assert set(obs["images"]) == set(DEFAULT_CAMERAS)
    for img in obs["images"].values():
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8 and img.flags["C_CONTIGUOUS"]
        assert img.std() > 10  # a scene, not a blank frame
    assert not np.array_equal(*obs["images"].values())
    rendered = run_expert(env, 5, steps=10)
    env.set_rendering(False)
    assert not env.rendering
    blind = run_expert(env, 5, steps=10)
    assert all(o["images"] == {} for o in blind[0])
    for a, b in zip(rendered[0], blind[0], strict=True):
        np.testing.assert_array_equal(a["state"], b["state"])  # physics does not depend on rendering
    env.set_rendering(True)
    again = env.reset(5)
    for cam in DEFAULT_CAMERAS:
        np.testing.assert_array_equal(again["images"][cam], obs["images"][cam])
    with pytest.raises(SimError, match="render=False"):
        state_envs["microwave"].set_rendering(True)


def test_images_differ_between_seeds(render_env) -> None:
    a = render_env.reset(0)["images"][FRONT].astype(int)
    b = render_env.reset(1)["images"][FRONT].astype(int)
    assert np.abs(a - b).mean() > 1.0


def test_depth_and_pointcloud() -> None:
    env = KitchenEnv(
        "light-switch", cameras=[FRONT], size=32, depth=True, pointcloud=True, pointcloud_points=256
    )
    try:
        obs = env.reset(0)
        depth = obs["depth"][FRONT]
        assert depth.shape == (32, 32) and depth.dtype == np.float32
        assert np.all(np.isfinite(depth)) and depth.min() > 0.3  # metres; the sky is at the far plane
        assert np.median(depth) < 5.0
        cloud = obs["pointcloud"]
        assert cloud.shape == (256, 3) and cloud.dtype == np.float32
        low, high = np.asarray(POINTCLOUD_BOUNDS, dtype=np.float32)
        assert np.all(cloud >= low) and np.all(cloud <= high)
        np.testing.assert_array_equal(env.reset(0)["pointcloud"], cloud)
    finally:
        env.close()


def test_a_closed_envs_simulator_is_reused_unchanged() -> None:
    """A closed env leaves its simulator and renderer to the next one (collection builds one env per task
    and worker); the episodes are the same as from a newly built one."""
    release_spare()
    fresh = KitchenEnv("light-switch", cameras=[SIDE], size=32)
    ref = run_expert(fresh, 9, steps=6)[0]
    fresh.close()
    other = KitchenEnv("microwave", cameras=[SIDE], size=32)  # reuses it, moves its microwave
    assert other.unwrapped is fresh.unwrapped
    run_expert(other, 4, steps=3)
    other.close()
    again = KitchenEnv("light-switch", cameras=[SIDE], size=32)
    try:
        for a, b in zip(ref, run_expert(again, 9, steps=6)[0], strict=True):
            np.testing.assert_array_equal(a["state"], b["state"])
            np.testing.assert_array_equal(a["images"][SIDE], b["images"][SIDE])
    finally:
        again.close()
    with pytest.raises(SimError, match="closed"):
        again.reset(0)
    release_spare()


# -- bad input -----------------------------------------------------------------------------------------


def test_bad_input_is_rejected(state_envs) -> None:
    env = state_envs["light-switch"]
    env.reset(0)
    with pytest.raises(SimError, match="9 finite numbers"):
        env.step(np.zeros(4))
    with pytest.raises(SimError, match="9 finite numbers"):
        env.step(np.full(9, np.nan))
    with pytest.raises(SimError, match="9 finite numbers"):
        env.step(np.zeros((1, 9)))
    for seed in (-1, 1.5, "3", True):
        with pytest.raises(SimError, match="seed"):
            env.reset(seed)  # type: ignore[arg-type]
    with pytest.raises(
        SimError, match=rf"unknown Franka Kitchen camera 'kitchen_frnt'.*Did you mean '{FRONT}'"
    ):
        KitchenEnv("microwave", cameras=["kitchen_frnt"])
    with pytest.raises(SimError, match="twice"):
        KitchenEnv("microwave", cameras=[FRONT, FRONT])
    with pytest.raises(SimError, match="need render=True"):
        KitchenEnv("microwave", depth=True, render=False)
    with pytest.raises(SimError, match="image size"):
        KitchenEnv("microwave", size=4)
    with pytest.raises(SimError, match="state of 72"):
        make_expert("microwave", model=env.unwrapped.model).act({"state": np.zeros(59, np.float32)})


def test_step_before_reset_and_after_the_limit() -> None:
    env = KitchenEnv("slide-cabinet", render=False)
    try:
        with pytest.raises(SimError, match="reset"):
            env.step(np.zeros(9))
        env.reset(0)
        for _ in range(env.max_steps):
            _, _, _, info = env.step(np.zeros(9))
        assert info["truncated"] and info["step"] == env.max_steps
        with pytest.raises(RuntimeError, match="episode is over"):
            env.step(np.zeros(9))
    finally:
        env.close()


# -- slow: the experts over many seeds -------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_on_most_seeds(task: str, state_envs) -> None:
    env = state_envs[task]
    seeds = [SUITE.eval_seed_base + s for s in range(10)] + list(range(100, 110))
    firsts = [run_expert(env, s)[2] for s in seeds]
    ok = [f for f in firsts if f is not None]
    assert len(ok) >= 18, f"{task}: {len(ok)}/20 successes ({firsts})"
    assert max(ok) < 0.75 * env.max_steps


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_task_stays_done_after_the_expert_lets_go(task: str, state_envs) -> None:
    env = state_envs[task]
    obs = env.reset(21)
    flags = []
    for _ in range(env.max_steps):
        obs, _, success, _ = env.step(env.expert_action(obs))
        flags.append(success)
    first = flags.index(True)
    assert all(flags[first + 15 :]), f"{task}: success lost after step {first}"


@pytest.mark.slow
def test_rendered_expert_episode_matches_dry_run() -> None:
    """What collection does: a dry run without images, then the same episode rendered."""
    env = KitchenEnv("left-hinge-door")
    try:
        env.set_rendering(False)
        dry = run_expert(env, 4)
        env.set_rendering(True)
        wet = run_expert(env, 4)
        assert dry[2] is not None and dry[2] == wet[2]
        assert all(o["images"][FRONT].shape == (128, 128, 3) for o in wet[0])
    finally:
        env.close()
