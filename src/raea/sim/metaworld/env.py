"""Meta-World v3 adapter: seeded resets, fast offscreen cameras, depth, point clouds and scripted experts.

Paper §4 (Meta-World evaluation, after R3M): five manipulation tasks, two camera views, expert
demonstrations from seeds disjoint from the evaluation seeds, success = the environment's own flag.
This module wraps one Meta-World v3 task as :class:`MetaWorldEnv`, whose observation dict holds upright
uint8 images per camera, optional depth (metres) and a workspace-cropped point cloud, the Sawyer's
proprioception (hand xyz + gripper opening) and the raw 39-d state.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from raea.errors import suggest
from raea.schema import EmbodimentSpec
from raea.sim.base import RenderedEnv, SimError, crop_and_sample

# mujoco_render picks the GL backend before MuJoCo, which metaworld imports, is loaded
# isort: off
from raea.sim.mujoco_render import backproject, fast_renderer, focal_length, mujoco
from metaworld.env_dict import ALL_V3_ENVIRONMENTS
from metaworld.policies import ENV_POLICY_MAP

# isort: on

ALL_TASKS: tuple[str, ...] = tuple(sorted(ALL_V3_ENVIRONMENTS))
"""The 50 Meta-World v3 task names, e.g. ``"drawer-open-v3"``."""

R3M5: tuple[str, ...] = (
    "assembly-v3",
    "bin-picking-v3",
    "button-press-topdown-v3",
    "drawer-open-v3",
    "hammer-v3",
)
"""The five tasks R3M evaluates on, which the paper compares against: the default evaluation set."""

REGENT_HELD_OUT: tuple[str, ...] = (
    "bin-picking-v3",
    "box-close-v3",
    "door-lock-v3",
    "door-unlock-v3",
    "hand-insert-v3",
)
"""The five tasks REGENT holds out of its 45 training tasks (its unseen-task evaluation)."""

EVAL_SEED_BASE: int = 1_000_000_000
"""Evaluation seeds are ``EVAL_SEED_BASE + i``; demonstration seeds are always below it."""

CAMERAS: tuple[str, ...] = (
    "corner",
    "corner2",
    "corner3",
    "corner4",
    "topview",
    "gripperPOV",
    "behindGripper",
)
"""Cameras defined in Meta-World's Sawyer scene."""

DEFAULT_CAMERAS: tuple[str, ...] = ("corner", "topview")

WORKSPACE_LOW = np.array([-0.6, 0.2, 0.005], dtype=np.float32)
WORKSPACE_HIGH = np.array([0.6, 1.1, 0.8], dtype=np.float32)
"""World-frame box (metres) that point clouds are cropped to: the table top above its surface."""

POINTCLOUD_BOUNDS: tuple[tuple[float, float, float], tuple[float, float, float]] = (
    (-0.6, 0.2, -0.05),
    (0.6, 1.1, 0.55),
)
"""World-frame box around the table top and the reach of the Sawyer arm that the point-cloud encoder renders."""

EMBODIMENT = EmbodimentSpec(
    name="sawyer-metaworld",
    action_names=("dx", "dy", "dz", "gripper"),
    proprio_names=("hand_x", "hand_y", "hand_z", "gripper_opening"),
)
"""Sawyer in Meta-World: end-effector deltas plus gripper effort; hand position plus gripper opening."""

FPS: float = 80.0
"""Meta-World's control frequency (frame_skip 5 x 2.5 ms)."""

MAX_STEPS: int = 500
"""Meta-World's step limit."""

STATE_DIM: int = 39
"""Size of Meta-World's state vector (hand, gripper, objects, goal)."""


def check_task(task: str) -> str:
    """``task`` if it is a Meta-World v3 task, else :class:`SimError` with a close match."""
    if task not in ALL_V3_ENVIRONMENTS:
        raise SimError(f"unknown Meta-World task {task!r}.{suggest(task, ALL_TASKS)}")
    return task


class MetaWorldExpert:
    """Meta-World's scripted policy for one task (``metaworld.policies``), acting on ``obs["state"]``."""

    def __init__(self, task: str) -> None:
        policy_cls: Any = ENV_POLICY_MAP[check_task(task)]  # the map is typed with the abstract base
        self._policy = policy_cls()

    def reset(self) -> None:
        """Meta-World's experts are stateless."""

    def act(self, obs: dict) -> np.ndarray:
        """The expert's action, clipped to the action space, as float32."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Constant(s) may be too high" on every call
            action = self._policy.get_action(np.asarray(obs["state"], dtype=np.float64))
        return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)


class MetaWorldEnv(RenderedEnv):
    """One Meta-World v3 task with seeded resets, upright camera images and a scripted expert.

    Args:
        task: a Meta-World v3 task name, e.g. ``"drawer-open-v3"``.
        cameras: camera names from :data:`CAMERAS`.
        size: square image size in pixels.
        depth: also return depth maps (metres) per camera.
        pointcloud: also return a world-frame point cloud fused from the cameras' depth, cropped to the
            workspace and subsampled to ``pointcloud_points`` (deterministic for the reset seed).
        pointcloud_points: number of points per cloud.
        render: render images at all; ``False`` gives state-only observations (fast).
    """

    max_steps: int = MAX_STEPS

    def __init__(
        self,
        task: str,
        cameras: Sequence[str] = ("corner",),
        size: int = 128,
        depth: bool = False,
        pointcloud: bool = False,
        pointcloud_points: int = 1024,
        render: bool = True,
    ) -> None:
        check_task(task)
        self._set_options(
            task,
            size=size,
            depth=depth,
            pointcloud=pointcloud,
            pointcloud_points=pointcloud_points,
            render=render,
        )
        self.cameras = _check_cameras(cameras) if render else []
        self._env = self._make_env(task)
        self._expert = MetaWorldExpert(task)
        self._seed = 0
        self._steps = 0
        self._renderer: mujoco.Renderer | None = None
        self._render_enabled = render
        self._upside_down: dict[str, bool] = {}
        if render:
            self._renderer = fast_renderer(self._env.model, size)

    @staticmethod
    def _make_env(task: str) -> Any:
        """Builds the raw Meta-World env with the goal observable and seeded task randomisation."""
        env = ALL_V3_ENVIRONMENTS[task]()
        env._partially_observable = False  # the experts read the goal from obs[36:39]
        env.__dict__.pop("sawyer_observation_space", None)  # cached_property: recompute for new observability
        env._set_task_called = True
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True  # _get_state_rand_vec draws from env.np_random, which reset() seeds
        env.max_path_length = MetaWorldEnv.max_steps
        return env

    def reset(self, seed: int) -> dict:
        """Resets to the task's own randomisation drawn from ``seed``; returns the observation dict."""
        self._seed, self._steps = self.check_seed(seed), 0
        self._expert.reset()
        self._env.seed(self._seed)
        state, _ = self._env.reset()
        if self._renderer is not None and not self._upside_down:
            self._upside_down = self._find_upside_down()
        return self._observe(state)

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, dict]:
        """Applies a 4-d action; returns (obs, reward, success, info) with Meta-World's own success flag."""
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (4,) or not np.all(np.isfinite(a)):
            raise SimError(f"action must be 4 finite numbers (dx, dy, dz, gripper), got {action!r}")
        if self._steps >= self.max_steps:
            raise RuntimeError(f"{self.task}: episode is over after {self.max_steps} steps; call reset()")
        state, reward, _, truncated, info = self._env.step(np.clip(a, -1.0, 1.0))
        self._steps += 1
        info = {**info, "truncated": bool(truncated), "step": self._steps}
        return self._observe(state), float(reward), bool(info["success"]), info

    def expert_action(self, obs: dict) -> np.ndarray:
        """Meta-World's scripted policy for this task, clipped to the action space, as float32."""
        return self._expert.act(obs)

    def close(self) -> None:
        """Frees the renderer and the simulator."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()

    def _find_upside_down(self) -> dict[str, bool]:
        """A camera whose image-up axis points below the horizon renders upside-down (corner, corner2...)."""
        data, model = self._env.data, self._env.model
        out = {}
        for cam in self.cameras:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam)
            up = data.cam_xmat[cid].reshape(3, 3)[:, 1]
            out[cam] = bool(up[2] < 0.0)
        return out

    def _observe(self, state: np.ndarray) -> dict:
        state32 = np.asarray(state, dtype=np.float32)
        obs: dict[str, Any] = {"proprio": state32[:4].copy(), "state": state32, "images": {}}
        if self._renderer is None or not self._render_enabled:
            return obs
        r, data, model = self._renderer, self._env.data, self._env.model
        depths, clouds = {}, []
        for cam in self.cameras:
            r.update_scene(data, camera=cam)
            img = r.render()
            flip = self._upside_down[cam]
            obs["images"][cam] = np.ascontiguousarray(img[::-1, ::-1] if flip else img)
            if self.depth or self.pointcloud:
                r.enable_depth_rendering()
                d = r.render().astype(np.float32)
                r.disable_depth_rendering()
                depths[cam] = np.ascontiguousarray(d[::-1, ::-1] if flip else d)
                if self.pointcloud:
                    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam)
                    focal = focal_length(model, cid, self.size)
                    clouds.append(backproject(d, focal, data.cam_xpos[cid], data.cam_xmat[cid].reshape(3, 3)))
        if self.depth:
            obs["depth"] = depths
        if self.pointcloud:
            rng = np.random.default_rng([self._seed, self._steps])
            obs["pointcloud"] = crop_and_sample(
                np.concatenate(clouds), WORKSPACE_LOW, WORKSPACE_HIGH, self.pointcloud_points, rng
            )
        return obs


def _check_cameras(cameras: Sequence[str]) -> list[str]:
    items = [str(c) for c in cameras]
    for cam in items:
        if cam not in CAMERAS:
            raise SimError(
                f"unknown Meta-World camera {cam!r}.{suggest(cam, CAMERAS)} Known: {', '.join(CAMERAS)}"
            )
    if not items or len(set(items)) != len(items):
        raise SimError(f"cameras must name at least one camera, each once; got {items}")
    return items
