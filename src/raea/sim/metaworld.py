"""Meta-World v3 adapter: seeded resets, fast offscreen cameras, depth, point clouds and scripted experts.

Paper §4 (Meta-World evaluation, after R3M): five manipulation tasks, two camera views, expert
demonstrations from seeds disjoint from the evaluation seeds, success = the environment's own flag.
This module wraps one Meta-World v3 task as :class:`MetaWorldEnv`, whose observation dict holds upright
uint8 images per camera, optional depth (metres) and a workspace-cropped point cloud, the Sawyer's
proprioception (hand xyz + gripper opening) and the raw 39-d state.
"""

from __future__ import annotations

import difflib
import os
import subprocess
import sys
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from raea.schema import EmbodimentSpec


def _configure_gl() -> None:
    """Picks the offscreen GL backend before MuJoCo is imported: EGL, else OSMesa.

    A user's ``MUJOCO_GL`` is respected. Otherwise EGL is probed once in a subprocess (a failed EGL
    context cannot be undone in-process); the choice is stored in ``os.environ`` so that worker
    processes inherit it without probing again.
    """
    if os.environ.get("MUJOCO_GL") or "mujoco" in sys.modules:
        return
    probe = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    try:
        ok = (
            subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, timeout=60).returncode
            == 0
        )
    except (OSError, subprocess.TimeoutExpired):
        ok = False
    os.environ["MUJOCO_GL"] = "egl" if ok else "osmesa"


_configure_gl()

import mujoco  # noqa: E402  (must follow _configure_gl)
from metaworld.env_dict import ALL_V3_ENVIRONMENTS  # noqa: E402
from metaworld.policies import ENV_POLICY_MAP  # noqa: E402

ALL_TASKS: tuple[str, ...] = tuple(sorted(ALL_V3_ENVIRONMENTS))
"""The 50 Meta-World v3 task names, e.g. ``"drawer-open-v3"``."""

SUITES: dict[str, tuple[str, ...]] = {
    "r3m5": ("assembly-v3", "bin-picking-v3", "button-press-topdown-v3", "drawer-open-v3", "hammer-v3"),
    "all": ALL_TASKS,
}
"""Named task sets: ``r3m5`` is the DESIGN.md evaluation suite (R3M's five tasks)."""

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

WORKSPACE_LOW = np.array([-0.6, 0.2, 0.005], dtype=np.float32)
WORKSPACE_HIGH = np.array([0.6, 1.1, 0.8], dtype=np.float32)
"""World-frame box (metres) that point clouds are cropped to: the table top above its surface."""

EMBODIMENT = EmbodimentSpec(
    name="sawyer-metaworld",
    action_names=("dx", "dy", "dz", "gripper"),
    proprio_names=("hand_x", "hand_y", "hand_z", "gripper_opening"),
)
"""Sawyer in Meta-World: end-effector deltas plus gripper effort; hand position plus gripper opening."""

FPS: float = 80.0
"""Meta-World's control frequency (frame_skip 5 x 2.5 ms)."""


def _unknown(kind: str, name: str, known: Sequence[str], listing: str | None = None) -> ValueError:
    close = difflib.get_close_matches(name, list(known), n=3)
    hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    return ValueError(f"unknown {kind} {name!r}.{hint} Known: {listing or ', '.join(known)}")


_TASK_LISTING = f"suites {', '.join(SUITES)} and the {len(ALL_TASKS)} tasks in raea.sim.metaworld.ALL_TASKS"


def resolve_tasks(spec: str) -> list[str]:
    """Turns a comma-separated task spec into task names, in order and without duplicates.

    Args:
        spec: task names (``"drawer-open-v3,hammer-v3"``), ``"all"``, or suite names (``"r3m5"``);
            items may be mixed.

    Returns:
        The task names.

    Raises:
        ValueError: for an empty spec or an unknown name (the message suggests close matches).
    """
    items = [s.strip() for s in spec.split(",") if s.strip()]
    if not items:
        raise ValueError(f"no tasks given in {spec!r}; name tasks, a suite ({', '.join(SUITES)}) or 'all'")
    out: list[str] = []
    for item in items:
        if item in SUITES:
            names: Sequence[str] = SUITES[item]
        elif item in ALL_V3_ENVIRONMENTS:
            names = [item]
        else:
            raise _unknown("Meta-World task or suite", item, [*SUITES, *ALL_TASKS], _TASK_LISTING)
        out += [n for n in names if n not in out]
    return out


def resolve_cameras(spec: str | Sequence[str]) -> list[str]:
    """Validates camera names (a comma-separated string or a sequence); unknown -> ValueError."""
    items = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else [str(s) for s in spec]
    items = [s for s in items if s]
    if not items:
        raise ValueError(f"no cameras given in {spec!r}; choose from {', '.join(CAMERAS)}")
    for cam in items:
        if cam not in CAMERAS:
            raise _unknown("camera", cam, CAMERAS)
    if len(set(items)) != len(items):
        raise ValueError(f"camera list {items} names a camera twice")
    return items


def _intrinsics(model: Any, cam_id: int, size: int) -> float:
    """Focal length in pixels of a square ``size`` render of camera ``cam_id``."""
    fovy = float(model.cam_fovy[cam_id])
    return 0.5 * size / np.tan(np.deg2rad(fovy) / 2.0)


def backproject(depth: np.ndarray, focal: float, cam_pos: np.ndarray, cam_mat: np.ndarray) -> np.ndarray:
    """Back-projects a raw (not flipped) MuJoCo depth map to world-frame points.

    Args:
        depth: ``(H, W)`` distances along the optical axis in metres, as MuJoCo renders them.
        focal: focal length in pixels.
        cam_pos: ``(3,)`` camera position (``data.cam_xpos``).
        cam_mat: ``(3, 3)`` camera orientation (``data.cam_xmat`` reshaped); columns are the camera's
            x (right), y (up) and z (backwards) axes in the world frame.

    Returns:
        ``(H * W, 3)`` float32 points.
    """
    h, w = depth.shape
    u = (np.arange(w, dtype=np.float32) + 0.5 - w / 2.0) / focal
    v = (np.arange(h, dtype=np.float32) + 0.5 - h / 2.0) / focal
    uu, vv = np.meshgrid(u, v)
    d = depth.astype(np.float32)
    cam = np.stack([uu * d, -vv * d, -d], axis=-1).reshape(-1, 3)  # (H*W, 3) camera frame
    return (cam @ cam_mat.T.astype(np.float32) + cam_pos.astype(np.float32)).astype(np.float32)


def crop_and_sample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Keeps points inside the workspace box and draws exactly ``n`` of them (with replacement if few)."""
    inside = np.all((points >= WORKSPACE_LOW) & (points <= WORKSPACE_HIGH), axis=1)
    kept = points[inside]
    if len(kept) == 0:
        return np.zeros((n, 3), np.float32)
    idx = rng.choice(len(kept), size=n, replace=len(kept) < n)
    return np.ascontiguousarray(kept[np.sort(idx)], dtype=np.float32)


class MetaWorldEnv:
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

    max_steps: int = 500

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
        if task not in ALL_V3_ENVIRONMENTS:
            raise _unknown("Meta-World task", task, ALL_TASKS, _TASK_LISTING)
        if not 8 <= size <= 2048:
            raise ValueError(f"image size must be in 8..2048 pixels, got {size}")
        if pointcloud_points < 1:
            raise ValueError(f"pointcloud_points must be >= 1, got {pointcloud_points}")
        if not render and (depth or pointcloud):
            raise ValueError(f"depth={depth} / pointcloud={pointcloud} need render=True")
        self.task = task
        self.cameras = resolve_cameras(cameras) if render else []
        self.size, self.depth, self.pointcloud = size, depth, pointcloud
        self.pointcloud_points = pointcloud_points
        self._env = self._make_env(task)
        policy_cls: Any = ENV_POLICY_MAP[task]  # concrete per task; the map is typed with the abstract base
        self._policy = policy_cls()
        self._seed = 0
        self._steps = 0
        self._renderer: mujoco.Renderer | None = None
        self._render_enabled = render
        self._upside_down: dict[str, bool] = {}
        if render:
            model = self._env.model
            model.vis.quality.offsamples = 0
            model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), size)
            model.vis.global_.offheight = max(int(model.vis.global_.offheight), size)
            try:
                self._renderer = mujoco.Renderer(model, size, size)
            except mujoco.FatalError as e:
                raise RuntimeError(
                    f"cannot create an offscreen MuJoCo renderer with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} "
                    f"({e}); set MUJOCO_GL=egl or MUJOCO_GL=osmesa before mujoco is first imported"
                ) from e
            flags = self._renderer.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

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

    @property
    def rendering(self) -> bool:
        """Whether observations currently include images (and depth / point clouds when configured)."""
        return self._render_enabled

    def set_rendering(self, enabled: bool) -> None:
        """Turns rendering on or off, e.g. for a fast state-only dry run; physics is unaffected."""
        if enabled and self._renderer is None:
            raise ValueError(f"{self.task}: this env was built with render=False; it cannot render")
        self._render_enabled = bool(enabled)

    @property
    def unwrapped(self) -> Any:
        """The underlying Meta-World environment (for inspection)."""
        return self._env

    def reset(self, seed: int) -> dict:
        """Resets to the task's own randomisation drawn from ``seed``; returns the observation dict."""
        if not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        self._seed, self._steps = int(seed), 0
        self._env.seed(int(seed))
        state, _ = self._env.reset()
        if self._renderer is not None and not self._upside_down:
            self._upside_down = self._find_upside_down()
        return self._observe(state)

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, dict]:
        """Applies a 4-d action; returns (obs, reward, success, info) with Meta-World's own success flag."""
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (4,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 4 finite numbers (dx, dy, dz, gripper), got {action!r}")
        if self._steps >= self.max_steps:
            raise RuntimeError(f"{self.task}: episode is over after {self.max_steps} steps; call reset()")
        state, reward, _, truncated, info = self._env.step(np.clip(a, -1.0, 1.0))
        self._steps += 1
        info = {**info, "truncated": bool(truncated), "step": self._steps}
        return self._observe(state), float(reward), bool(info["success"]), info

    def expert_action(self, obs: dict) -> np.ndarray:
        """Meta-World's scripted policy for this task, clipped to the action space, as float32."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Constant(s) may be too high" on every call
            action = self._policy.get_action(np.asarray(obs["state"], dtype=np.float64))
        return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)

    def close(self) -> None:
        """Frees the renderer and the simulator."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()

    def __enter__(self) -> MetaWorldEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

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
                    focal = _intrinsics(model, cid, self.size)
                    clouds.append(backproject(d, focal, data.cam_xpos[cid], data.cam_xmat[cid].reshape(3, 3)))
        if self.depth:
            obs["depth"] = depths
        if self.pointcloud:
            rng = np.random.default_rng([self._seed, self._steps])
            obs["pointcloud"] = crop_and_sample(np.concatenate(clouds), self.pointcloud_points, rng)
        return obs


def instructions(task: str) -> tuple[str, ...]:
    """Five natural-language paraphrases of ``task`` (see :mod:`raea.sim.instructions`)."""
    from raea.sim.instructions import instructions as _instructions

    return _instructions(task)
