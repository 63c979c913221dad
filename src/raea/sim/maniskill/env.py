"""One ManiSkill3 task as a raea environment (:class:`ManiSkillEnv`): seeded resets, two cameras, the
task's own success test, and its motion-planning expert."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from raea.sim.base import RenderedEnv, SimError, crop_and_sample
from raea.sim.maniskill.expert import PlanExpert
from raea.sim.maniskill.meshes import ROBOT_MESH_KEEP, check_keep, coarsen_ground, simplify_robot_meshes
from raea.sim.maniskill.runtime import setup
from raea.sim.maniskill.tasks import (
    CONTROL_MODE,
    DEFAULT_CAMERAS,
    ENV_IDS,
    MAX_STEPS,
    POINTCLOUD_BOUNDS,
    STATE_DIM,
    check_task,
    resolve_cameras,
)


def _numpy(x: Any) -> np.ndarray:
    """A ManiSkill value (a batched torch tensor, or an array) as the numpy array of its one env."""
    arr = x.cpu().numpy() if hasattr(x, "cpu") else np.asarray(x)
    return arr[0] if arr.ndim > 0 and arr.shape[0] == 1 else arr


class ManiSkillEnv(RenderedEnv):
    """One ManiSkill3 task of the Panda arm, acting in ``pd_ee_delta_pose``, on the CPU.

    Args:
        task: one of :data:`~raea.sim.maniskill.tasks.TASKS`.
        cameras: names from :data:`~raea.sim.maniskill.tasks.CAMERAS` (None: both).
        size: square image size in pixels.
        depth: also return the ``base_camera``'s depth map (metres along its optical axis).
        pointcloud: also return a world-frame point cloud from the ``base_camera``'s depth, cropped to
            :data:`~raea.sim.maniskill.tasks.POINTCLOUD_BOUNDS` and subsampled to ``pointcloud_points``
            (deterministic per step).
        pointcloud_points: number of points per cloud.
        render: render images at all; ``False`` gives state-only observations (fast).
        robot_mesh_keep: fraction of the robot's visual-mesh triangles drawn, with the ground drawn
            coarser (1.0: ManiSkill's own meshes, robot and ground; see :mod:`raea.sim.maniskill.meshes`).
            Applied before the first rendered frame.
    """

    max_steps: int = MAX_STEPS
    renders_snapshots = True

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
        robot_mesh_keep: float = ROBOT_MESH_KEEP,
    ) -> None:
        check_task(task)
        self.robot_mesh_keep = check_keep(robot_mesh_keep)
        self._set_options(
            task,
            size=size,
            depth=depth,
            pointcloud=pointcloud,
            pointcloud_points=pointcloud_points,
            render=render,
            max_size=1024,
        )
        setup()
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers ManiSkill's environments)

        self.cameras = (
            resolve_cameras(list(DEFAULT_CAMERAS if cameras is None else cameras)) if render else []
        )
        camera = {"width": self.size, "height": self.size}
        self._env = gym.make(
            ENV_IDS[task],
            obs_mode="state",
            control_mode=CONTROL_MODE,
            render_mode="rgb_array" if "render_camera" in self.cameras else None,
            sim_backend="cpu",
            max_episode_steps=MAX_STEPS,
            sensor_configs=camera,
            human_render_camera_configs=camera,
        )
        self._renderer = self._env if render else None
        self._render_enabled = bool(render)
        self._meshes_ready = self.robot_mesh_keep >= 1.0
        self._expert = PlanExpert(task)
        self._seed = 0
        self._steps = 0
        self._reset_done = False
        self._closed = False

    def reset(self, seed: int) -> dict:
        """Resets to the task's start drawn from ``seed`` (ManiSkill's own randomisation)."""
        seed = self.check_seed(seed)
        if seed >= 2**32:
            raise SimError(f"ManiSkill seeds must be below 2**32, got {seed}")
        self._check_open()
        obs, _ = self._env.reset(seed=seed)
        self._seed, self._steps, self._reset_done = seed, 0, True
        self._expert.reset()
        return self._observe(obs)

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, dict]:
        """Applies a 7-d ``pd_ee_delta_pose`` action (clipped to [-1, 1]); success is the task's own."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            raise SimError(
                "action must be 7 finite numbers (end-effector position and rotation deltas and the "
                f"gripper, each in [-1, 1]), got shape {a.shape}: {np.asarray(action)!r}"
            )
        self._check_open()
        if not self._reset_done:
            raise SimError(f"{self.task}: call reset(seed) before step()")
        if self._steps >= self.max_steps:
            raise RuntimeError(f"{self.task}: episode is over after {self.max_steps} steps; call reset()")
        obs, _, _, _, info = self._env.step(np.clip(a, -1.0, 1.0).astype(np.float32))
        self._steps += 1
        success = bool(_numpy(info["success"]))
        out = {"step": self._steps, "truncated": self._steps >= self.max_steps}
        return self._observe(obs), float(success), success, out

    def expert_action(self, obs: dict) -> np.ndarray:
        """ManiSkill's motion-planning solution for this episode, tracked in end-effector deltas."""
        self._check_open()
        return self._expert.act(self._env, self._seed)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._expert.close()
            self._env.close()

    def _check_open(self) -> None:
        if self._closed:
            raise SimError(f"{self.task}: this env is closed")

    def _observe(self, state_obs: Any) -> dict:
        flat = _numpy(state_obs).astype(np.float32).reshape(-1)
        if flat.size > STATE_DIM:
            raise SimError(f"{self.task}: ManiSkill's state has {flat.size} values, more than {STATE_DIM}")
        state = np.zeros(STATE_DIM, np.float32)
        state[: flat.size] = flat
        u = self._env.unwrapped
        proprio = _numpy(u.agent.robot.get_qpos()).astype(np.float32).reshape(-1)[:9]
        obs: dict[str, Any] = {"proprio": proprio, "state": state, "images": {}}
        if self._renderer is not None and self._render_enabled:
            self._render_into(obs)
        return obs

    def snapshot(self) -> dict:
        """The simulator's state now (every actor's and the robot's pose, velocities and joints), from which
        :meth:`render_snapshot` draws this step's frame."""
        self._check_open()
        return self._env.unwrapped.get_state_dict()

    def render_snapshot(self, snapshot: dict, step: int) -> dict:
        """The rendered part of the observation (``images``, and ``depth`` / ``pointcloud`` as configured)
        of the step ``step`` whose :meth:`snapshot` this is, drawn without stepping the physics.

        The simulator is left in that state and the episode ends: call :meth:`reset` before stepping again.
        The robot's links are placed from its joints, so they lie within float32 rounding (1e-7 m) of where
        the stepped simulation put them; a frame can differ from the stepped one in a few pixels.
        """
        self._check_open()
        if self._renderer is None:
            raise SimError(f"{self.task}: this env was built with render=False; it cannot render")
        self._reset_done = False
        self._env.unwrapped.set_state_dict(snapshot)
        self._steps = int(step)  # the point cloud's subsample is seeded by (seed, step)
        out: dict[str, Any] = {}
        self._render_into(out)
        return out

    def _render_into(self, obs: dict) -> None:
        """Sets ``obs``'s images (and depth / point cloud) from the simulator's current state."""
        u = self._env.unwrapped
        if not self._meshes_ready:
            simplify_robot_meshes(u, self.robot_mesh_keep)
            coarsen_ground(u)
            self._meshes_ready = True
        images = {}
        geometry = self.depth or self.pointcloud
        if "base_camera" in self.cameras or geometry:
            # the sensor camera sees what ManiSkill's own image observations see (goal markers hidden), and
            # only what is asked for is read back (ManiSkill's state mode reads depth too: twice the cost)
            for obj in u._hidden_objects:
                obj.hide_visual()
            u.scene.update_render(update_sensors=True, update_human_render_cameras=False)
            cam = u.scene.sensors["base_camera"]
            cam.capture()
            seen = cam.get_obs(rgb=True, depth=False, position=geometry, segmentation=False)
            images["base_camera"] = np.ascontiguousarray(_numpy(seen["rgb"]))
            if geometry:
                self._geometry(obs, _numpy(seen["position"]), _numpy(cam.get_params()["cam2world_gl"]))
        if "render_camera" in self.cameras:
            images["render_camera"] = np.ascontiguousarray(_numpy(u.render_rgb_array()))  # goal markers shown
        obs["images"] = {c: images[c] for c in self.cameras}

    def _geometry(self, obs: dict, position: np.ndarray, cam2world: np.ndarray) -> None:
        """Depth and the point cloud from the camera-frame positions (OpenGL axes, millimetres)."""
        xyz = position.astype(np.float32) / 1000.0
        if self.depth:
            obs["depth"] = {"base_camera": np.ascontiguousarray(-xyz[..., 2])}
        if self.pointcloud:
            pts = xyz.reshape(-1, 3)
            pts = pts[pts[:, 2] < 0]  # pixels that saw nothing have no depth
            world = pts @ cam2world[:3, :3].T.astype(np.float32) + cam2world[:3, 3].astype(np.float32)
            rng = np.random.default_rng([self._seed, self._steps])
            low, high = (np.asarray(b, dtype=np.float32) for b in POINTCLOUD_BOUNDS)
            obs["pointcloud"] = crop_and_sample(world, low, high, self.pointcloud_points, rng)
