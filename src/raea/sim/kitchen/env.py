"""One Franka Kitchen task as a raea environment (:class:`KitchenEnv`): seeded, randomised resets, free
cameras rendered fast, depth, point clouds, the task's completion test and its scripted expert."""

from __future__ import annotations

import atexit
import copy
from collections.abc import Sequence
from typing import Any

import numpy as np

from raea.sim.base import RenderedEnv, SimError, crop_and_sample
from raea.sim.kitchen.expert import make_expert
from raea.sim.kitchen.scene import Layout, draw_layout, free_camera
from raea.sim.kitchen.tasks import (
    ARM_JOINT_RANGE,
    BONUS_THRESH,
    COMPLETION,
    DEFAULT_CAMERAS,
    MAX_STEPS,
    POINTCLOUD_BOUNDS,
    check_task,
    gym_kitchen,
    resolve_cameras,
)
from raea.sim.mujoco_render import backproject, fast_renderer, mujoco


class _Sim:
    """What takes a second to build and is the same for every task: gymnasium-robotics' kitchen (no task
    of its own: :class:`KitchenEnv` tests completion itself), its :class:`Layout`, a copy of the model in
    its default placement for the experts, and offscreen renderers by image size."""

    def __init__(self) -> None:
        self.gym = gym_kitchen.KitchenEnv(
            tasks_to_complete=[],
            terminate_on_tasks_completed=False,
            remove_task_when_completed=False,
            robot_noise_ratio=0.0,
            object_noise_ratio=0.0,
        )
        self.model, self.data = self.gym.model, self.gym.data
        self.layout = Layout(self.model)
        self.default_model = copy.deepcopy(self.model)
        # robot_env.init_qpos is a view of data.qpos: copy the start before anything moves
        self.init_qpos = np.asarray(self.gym.robot_env.init_qpos, dtype=np.float64).copy()
        self.renderers: dict[int, Any] = {}

    def renderer(self, size: int) -> Any:
        if size not in self.renderers:
            # an offscreen buffer of the image's size: gymnasium-robotics asks for 2560 x 1920, which costs
            # ~1 ms a frame (and 40 MB) for the same pixels
            self.model.vis.global_.offwidth = self.model.vis.global_.offheight = size
            self.renderers[size] = fast_renderer(self.model, size)
        return self.renderers[size]

    def free(self) -> None:
        for r in self.renderers.values():
            r.close()
        self.renderers.clear()
        self.gym.close()


_SPARE: list[_Sim] = []
"""The simulator of the last closed :class:`KitchenEnv` of this process, which the next one reuses
(collection builds one env per task in each worker)."""


def _take_sim() -> _Sim:
    return _SPARE.pop() if _SPARE else _Sim()


def _keep_sim(sim: _Sim) -> None:
    sim.layout.apply(np.zeros_like(sim.layout.current))
    if _SPARE:
        sim.free()
        return
    if sim.renderers and not _SPARE_AT_EXIT:
        # registered after MuJoCo's GL module (imported with the first renderer), so that it runs before
        # that module's own exit handler ends the GL display
        atexit.register(release_spare)
        _SPARE_AT_EXIT.append(True)
    _SPARE.append(sim)


_SPARE_AT_EXIT: list[bool] = []


def release_spare() -> None:
    """Frees the simulator and renderers that a closed :class:`KitchenEnv` left for reuse."""
    while _SPARE:
        _SPARE.pop().free()


class KitchenEnv(RenderedEnv):
    """One Franka Kitchen task with seeded, randomised resets, free cameras and a scripted expert.

    Args:
        task: one of :data:`TASKS`.
        cameras: camera names from :data:`CAMERAS` (None: :data:`DEFAULT_CAMERAS`).
        size: square image size in pixels.
        depth: also return depth maps (metres) per camera.
        pointcloud: also return a world-frame point cloud fused from the cameras' depth, cropped to
            :data:`POINTCLOUD_BOUNDS` and subsampled to ``pointcloud_points`` (deterministic per step).
        pointcloud_points: number of points per cloud.
        render: render images at all; ``False`` gives state-only observations (fast).
    """

    max_steps: int = MAX_STEPS

    def __init__(
        self,
        task: str,
        *,
        cameras: Sequence[str] | None = DEFAULT_CAMERAS,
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
        self.cameras = resolve_cameras(DEFAULT_CAMERAS if cameras is None else cameras) if render else []
        self._completion = COMPLETION[task]
        self._sim: _Sim | None = _take_sim()
        self._env, self._model, self._data = self._sim.gym, self._sim.model, self._sim.data
        self._layout = self._sim.layout
        self._expert = make_expert(task, model=copy.deepcopy(self._sim.default_model))
        self._init_qpos = self._sim.init_qpos
        self._arm_low = self._model.jnt_range[:7, 0] + 0.05
        self._arm_high = self._model.jnt_range[:7, 1] - 0.05
        self._seed = 0
        self._steps = 0
        self._reset_done = False
        self._renderer: Any = None
        self._render_enabled = bool(render)
        self._cams = {c: free_camera(c) for c in self.cameras}
        if render:
            self._renderer = self._sim.renderer(self.size)

    @property
    def layout(self) -> np.ndarray:
        """The current episode's scene placement (:data:`LAYOUT_NAMES`)."""
        return self._layout.current.copy()

    def reset(self, seed: int) -> dict:
        """Resets to the kitchen's start, randomised from ``seed``; returns the observation dict."""
        seed = self.check_seed(seed)
        self._check_open()
        self._seed, self._steps, self._reset_done = seed, 0, True
        rng = np.random.default_rng(self._seed)
        layout = draw_layout(self.task, rng)
        arm = rng.uniform(-ARM_JOINT_RANGE, ARM_JOINT_RANGE, size=7)
        self._layout.apply(layout)
        self._env.reset(seed=self._seed)
        qpos = self._init_qpos.copy()
        qpos[:7] = np.clip(qpos[:7] + arm, self._arm_low, self._arm_high)
        qpos[7:9] = np.clip(qpos[7:9], 0.0, 0.04)
        qpos[23:25] += layout[:2]  # the kettle sits on the stove, which moves with the kitchen
        self._data.qpos[:] = qpos
        self._data.qvel[:] = 0.0
        self._data.ctrl[:] = 0.0
        mujoco.mj_forward(self._model, self._data)
        robot_obs = self._env.robot_env._get_obs()  # also the control reference of the first step
        state = self._env._get_obs(robot_obs)["observation"]
        self._expert.reset()
        return self._observe(state)

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, dict]:
        """Applies a 9-d joint-velocity action; success (and the reward, 0 or 1) is the task's completion
        test (:data:`~raea.sim.kitchen.tasks.COMPLETION`)."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (9,) or not np.all(np.isfinite(a)):
            raise SimError(
                f"action must be 9 finite numbers (7 joint and 2 finger velocities in [-1, 1]), "
                f"got shape {a.shape}: {np.asarray(action)!r}"
            )
        self._check_open()
        if not self._reset_done:
            raise SimError(f"{self.task}: call reset(seed) before step()")
        if self._steps >= self.max_steps:
            raise RuntimeError(f"{self.task}: episode is over after {self.max_steps} steps; call reset()")
        obs, _, _, _, _ = self._env.step(np.clip(a, -1.0, 1.0))
        self._steps += 1
        distance = self.task_distance()
        success = distance < BONUS_THRESH
        info = {"step": self._steps, "truncated": self._steps >= self.max_steps, "task_distance": distance}
        return self._observe(obs["observation"]), float(success), success, info

    def task_distance(self) -> float:
        """Distance of the task's joints from their goal (success below ``BONUS_THRESH``)."""
        return self._completion.distance(self._data.qpos)

    def expert_action(self, obs: dict) -> np.ndarray:
        """The task's scripted expert's action for ``obs`` (reset with every episode)."""
        return self._expert.act(obs)

    def close(self) -> None:
        """Ends this env. Its simulator and renderer are kept for the next :class:`KitchenEnv` built in
        this process (building them takes ~1 s), or freed if one is kept already (:func:`release_spare`)."""
        if self._sim is not None:
            _keep_sim(self._sim)
            self._sim, self._renderer = None, None

    def _check_open(self) -> None:
        if self._sim is None:
            raise SimError(f"{self.task}: this env is closed")

    def _observe(self, gym_obs: np.ndarray) -> dict:
        state = np.concatenate([np.asarray(gym_obs, dtype=np.float64), self._layout.current]).astype(
            np.float32
        )
        obs: dict[str, Any] = {"proprio": state[:9].copy(), "state": state, "images": {}}
        if self._renderer is None or not self._render_enabled:
            return obs
        r, data = self._renderer, self._data
        depths, clouds = {}, []
        for cam in self.cameras:
            r.update_scene(data, camera=self._cams[cam])
            obs["images"][cam] = np.ascontiguousarray(r.render())
            if self.depth or self.pointcloud:
                r.enable_depth_rendering()
                d = np.ascontiguousarray(r.render(), dtype=np.float32)
                r.disable_depth_rendering()
                depths[cam] = d
                if self.pointcloud:
                    clouds.append(self._backproject(d))
        if self.depth:
            obs["depth"] = depths
        if self.pointcloud:
            rng = np.random.default_rng([self._seed, self._steps])
            low, high = (np.asarray(b, dtype=np.float32) for b in POINTCLOUD_BOUNDS)
            obs["pointcloud"] = crop_and_sample(
                np.concatenate(clouds), low, high, self.pointcloud_points, rng
            )
        return obs

    def _backproject(self, depth: np.ndarray) -> np.ndarray:
        """World points of the depth map just rendered (the scene's GL camera holds its pose)."""
        gl = self._renderer.scene.camera
        pos = 0.5 * (np.asarray(gl[0].pos) + np.asarray(gl[1].pos))
        forward, up = np.asarray(gl[0].forward), np.asarray(gl[0].up)
        right = np.cross(forward, up)
        cam_mat = np.stack([right, up, -forward], axis=1)
        half_height = (gl[0].frustum_top - gl[0].frustum_bottom) / 2.0
        focal = 0.5 * self.size * gl[0].frustum_near / half_height
        return backproject(depth, focal, pos, cam_mat)
