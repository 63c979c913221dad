"""The kitchen's tasks, their completion tests, the randomisation ranges, cameras and the embodiment.

Every task's success is a test in gymnasium-robotics' own form: the Euclidean distance of some of the
kitchen's joint positions (``qpos``) from a goal is below ``BONUS_THRESH`` (0.3) (:class:`Completion`).
Four tasks use gymnasium-robotics' own test (``OBS_ELEMENT_INDICES`` / ``OBS_ELEMENT_GOALS``); the left
hinge door, which gymnasium-robotics has no task for, uses R3M's goal for that door (see
:data:`LEFT_DOOR_GOAL`).

Importing this module imports gymnasium-robotics (and so MuJoCo, after :mod:`raea.sim.mujoco_render`
has picked the GL backend).
"""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from raea.errors import suggest
from raea.schema import EmbodimentSpec
from raea.sim.base import SimError

# mujoco_render picks the GL backend before MuJoCo, which gymnasium-robotics imports, is loaded
# isort: off
import raea.sim.mujoco_render  # noqa: F401

# gymnasium_robotics' import prints a notice about its Adroit environments on stderr
with contextlib.redirect_stderr(io.StringIO()):
    import gymnasium_robotics
    from gymnasium_robotics.envs.franka_kitchen import kitchen_env as gym_kitchen
# isort: on

TASKS: tuple[str, ...] = ("slide-cabinet", "left-hinge-door", "microwave", "light-switch", "bottom-burner")
"""R3M's five kitchen tasks, in R3M's order of appliances (``sdoor``, ``ldoor``, ``micro``, ``light``,
``knob``)."""

TASK_SETS: dict[str, tuple[str, ...]] = {
    "r3m5": TASKS,
    # the reproduction presets' small runs: one task, and a bank of other tasks
    "quick": ("microwave",),
    "quick-bank": ("slide-cabinet", "left-hinge-door"),
    "smoke": ("microwave",),
    "smoke-bank": ("slide-cabinet",),
}

BONUS_THRESH: float = float(gym_kitchen.BONUS_THRESH)
"""gymnasium-robotics' completion threshold on the distance of a task's joints from their goal (0.3)."""

LEFT_DOOR_JOINT: str = "left_hinge_cabinet"
"""The left door of the wall cabinet: hinged on its left edge, opens outwards to negative angles."""

LEFT_DOOR_GOAL: float = -1.25
"""R3M's goal angle of the left door (radians): relay-policy-learning / mj_envs ``kitchen_ldoor_open``
sets ``leftdoorhinge`` to -1.25."""


@dataclass(frozen=True)
class Completion:
    """A task's completion test: ``||qpos[index] - goal|| < BONUS_THRESH``.

    Attributes:
        index: the joint positions tested (indices into the model's ``qpos``).
        goal: their goal values.
        gym_task: gymnasium-robotics' ``tasks_to_complete`` name whose test this is (None: not one of
            gymnasium-robotics' tasks).
    """

    index: tuple[int, ...]
    goal: tuple[float, ...]
    gym_task: str | None = None

    def distance(self, qpos: np.ndarray) -> float:
        """Distance of the tested joints from their goal."""
        return float(np.linalg.norm(np.asarray(qpos)[list(self.index)] - np.asarray(self.goal)))

    def done(self, qpos: np.ndarray) -> bool:
        """Whether the task is complete."""
        return self.distance(qpos) < BONUS_THRESH


def _gym_completion(gym_task: str) -> Completion:
    index = tuple(int(i) for i in gym_kitchen.OBS_ELEMENT_INDICES[gym_task])
    goal = tuple(float(g) for g in gym_kitchen.OBS_ELEMENT_GOALS[gym_task])
    return Completion(index, goal, gym_task)


COMPLETION: dict[str, Completion] = {
    "slide-cabinet": _gym_completion("slide cabinet"),
    "left-hinge-door": Completion((20,), (LEFT_DOOR_GOAL,)),  # qpos[20] is left_hinge_cabinet's angle
    "microwave": _gym_completion("microwave"),
    "light-switch": _gym_completion("light switch"),
    "bottom-burner": _gym_completion("bottom burner"),
}
"""Task -> its completion test. ``left-hinge-door`` tests the left door alone: its angle within 0.3 rad of
-1.25 (i.e. opened past -0.95 rad), whatever the right door does."""

EVAL_SEED_BASE: int = 1_000_000_000
"""Evaluation seeds are at or above it; demonstration seeds below."""

FPS: float = 12.5
"""Control frequency: 40 physics steps of 2 ms per action."""

MAX_STEPS: int = 280
"""gymnasium-robotics' own episode limit for FrankaKitchen-v1 (22.4 s); the experts need at most ~130."""

GYM_STATE_DIM: int = 59
"""gymnasium-robotics' observation: robot qpos (9) and qvel (9), object qpos (21) and qvel (20)."""

LAYOUT_NAMES: tuple[str, ...] = (
    "kitchen_dx",
    "kitchen_dy",
    "slide_cabinet_dx",
    "slide_cabinet_dz",
    "hinge_cabinet_dx",
    "hinge_cabinet_dz",
    "microwave_dx",
    "microwave_dy",
    "microwave_dyaw",
    "light_switch_dx",
    "light_switch_dz",
    "knob_dx",
    "knob_dz",
)
"""The scene placement appended to the state: offsets (metres, radians) from the default kitchen."""

STATE_DIM: int = GYM_STATE_DIM + len(LAYOUT_NAMES)
"""Length of ``obs["state"]``: gymnasium's 59-d observation, then :data:`LAYOUT_NAMES` (72)."""

ARM_JOINT_RANGE: float = 0.1
"""Each arm joint starts uniformly within +-this many radians of the kitchen's default pose."""

LAYOUT_RANGES: dict[str, dict[str, float]] = {
    "all": {"kitchen_dx": 0.04, "kitchen_dy": 0.03},
    "slide-cabinet": {"slide_cabinet_dx": 0.03, "slide_cabinet_dz": 0.03},
    "left-hinge-door": {"hinge_cabinet_dx": 0.03, "hinge_cabinet_dz": 0.03},
    "microwave": {"microwave_dx": 0.04, "microwave_dy": 0.03, "microwave_dyaw": 0.15},
    "light-switch": {"light_switch_dx": 0.025, "light_switch_dz": 0.015},
    "bottom-burner": {"knob_dx": 0.01, "knob_dz": 0.005},
}
"""Half-widths of the uniform draws: the whole kitchen (every task) and the task's own appliance."""

LAYOUT_CENTRES: dict[str, dict[str, float]] = {"left-hinge-door": {"kitchen_dx": 0.06}}
"""Centres of the draws where not zero. For ``left-hinge-door`` the whole kitchen stands 6 cm further to
the robot's right (``kitchen_dx`` in 0.02..0.10 m instead of -0.04..0.04 m): in gymnasium-robotics'
placement the left door's handle is 1.01 m from the Panda's shoulder (the lowest part of its bar a hand can
close on, 0.98 m) while the arm reaches ~0.95 m with its ``end_effector`` site, so the scripted expert
opened the door from only 41 of 50 seeds there, and from 50 of 50 with the kitchen 6 cm to the right."""

CAMERA_POSES: dict[str, dict[str, Any]] = {
    "kitchen_front": {"lookat": (-0.3, 0.5, 2.15), "distance": 2.1, "azimuth": 90.0, "elevation": -22.0},
    "kitchen_side": {"lookat": (-0.35, 0.45, 2.1), "distance": 2.1, "azimuth": 125.0, "elevation": -32.0},
    "kitchen_overhead": {"lookat": (-0.35, 0.4, 2.0), "distance": 2.0, "azimuth": 90.0, "elevation": -62.0},
}
"""Free cameras (MuJoCo ``mjvCamera``: look-at point, distance, azimuth, elevation in degrees): from
behind the robot, from its right, and from above."""

CAMERAS: tuple[str, ...] = tuple(CAMERA_POSES)
DEFAULT_CAMERAS: tuple[str, ...] = ("kitchen_front", "kitchen_side")

POINTCLOUD_BOUNDS: tuple[tuple[float, float, float], tuple[float, float, float]] = (
    (-1.2, -0.3, 1.55),
    (0.8, 1.0, 3.0),
)
"""World-frame box (metres) that point clouds are cropped to: the robot and the appliances, no walls."""

EMBODIMENT = EmbodimentSpec(
    name="franka-kitchen",
    action_names=(
        "joint1_vel",
        "joint2_vel",
        "joint3_vel",
        "joint4_vel",
        "joint5_vel",
        "joint6_vel",
        "joint7_vel",
        "finger_right_vel",
        "finger_left_vel",
    ),
    proprio_names=(
        "joint1",
        "joint2",
        "joint3",
        "joint4",
        "joint5",
        "joint6",
        "joint7",
        "finger_right",
        "finger_left",
    ),
)
"""Franka Panda in the kitchen: 7 arm joint velocities + 2 finger velocities (each in [-1, 1], scaled by
2 rad/s or m/s); proprio is the 9 joint positions."""

HOME_QPOS = np.array(
    [
        0.148388023,
        -1.76848573,
        1.84390296,
        -2.4768576,
        0.260252026,
        0.712533105,
        1.59515394,
        0.0479267505,
        0.0371350919,
    ]
)
"""gymnasium-robotics' start posture of the arm and fingers (``KitchenEnv.robot_env.init_qpos[:9]``)."""


def check_task(task: str) -> str:
    """``task`` if it is a kitchen task, else :class:`SimError` with a close match."""
    if task not in TASKS:
        raise SimError(
            f"unknown Franka Kitchen task {task!r}.{suggest(task, TASKS)} Known: {', '.join(TASKS)}"
        )
    return task


def resolve_cameras(spec: str | Sequence[str]) -> list[str]:
    """Validates camera names (a comma-separated string or a sequence); unknown -> :class:`SimError`."""
    items = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else [str(s) for s in spec]
    items = [s for s in items if s]
    if not items:
        raise SimError(f"no cameras given in {spec!r}; choose from {', '.join(CAMERAS)}")
    for cam in items:
        if cam not in CAMERAS:
            raise SimError(
                f"unknown Franka Kitchen camera {cam!r}.{suggest(cam, CAMERAS)} Known: {', '.join(CAMERAS)}"
            )
    if len(set(items)) != len(items):
        raise SimError(f"camera list {items} names a camera twice")
    return items


def model_path() -> str:
    """gymnasium-robotics' kitchen model (MJCF)."""
    return os.path.join(
        os.path.dirname(os.path.realpath(gym_kitchen.__file__)),
        "..",
        "assets",
        "kitchen_franka",
        "kitchen_assets",
        "kitchen_env_model.xml",
    )


def versions() -> dict[str, str]:
    """The simulator's versions (for the suite's fingerprint)."""
    import mujoco

    return {
        "gymnasium_robotics": getattr(gymnasium_robotics, "__version__", "unknown"),
        "mujoco": mujoco.__version__,
    }
