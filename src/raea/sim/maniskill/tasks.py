"""The ManiSkill3 tasks raea runs, their instructions, cameras, limits and embodiment (no ManiSkill import).

Five rigid-body tasks of ManiSkill3's Panda whose motion-planning solutions ship with ManiSkill and run
offline on the CPU: PickCube, StackCube (the paper's Table 1 tasks), PushCube, PullCube and
LiftPegUpright. PlugCharger, PullCubeTool, StackPyramid, PlaceSphere and PegInsertionSide have solutions
too, but their tracked experts succeeded on only 3-7 of 10 seeds here (``benchmarks/bench_maniskill.py
--candidates all``); PickSingleYCB needs a model download and ManiSkill2's soft-body tasks
(Fill, Hang, Excavate) a GPU renderer and CUDA: neither can run on this kind of machine.
"""

from __future__ import annotations

from raea.errors import suggest
from raea.schema import EmbodimentSpec
from raea.sim.base import SimError

ENV_IDS: dict[str, str] = {
    "pick-cube": "PickCube-v1",
    "stack-cube": "StackCube-v1",
    "push-cube": "PushCube-v1",
    "pull-cube": "PullCube-v1",
    "lift-peg-upright": "LiftPegUpright-v1",
}
"""raea task name -> ManiSkill environment id."""

SOLUTIONS: dict[str, str] = {
    "pick-cube": "solvePickCube",
    "stack-cube": "solveStackCube",
    "push-cube": "solvePushCube",
    "pull-cube": "solvePullCube",
    "lift-peg-upright": "solveLiftPegUpright",
}
"""raea task name -> its solution in ``mani_skill.examples.motionplanning.panda.solutions``."""

TASKS: tuple[str, ...] = tuple(ENV_IDS)

TASK_SETS: dict[str, tuple[str, ...]] = {
    "table1": ("pick-cube", "stack-cube"),  # the paper's Table 1 tasks
    "rigid5": TASKS,
    "quick": ("pick-cube",),
    "quick-bank": ("push-cube", "pull-cube"),
    "smoke": ("pick-cube",),
    "smoke-bank": ("push-cube",),
}

CAMERAS: tuple[str, ...] = ("base_camera", "render_camera")
"""``base_camera``: the task's own sensor camera (looking at the table from the
robot's side); ``render_camera``: its human-render camera, from the far side and above (ManiSkill's names)."""

DEFAULT_CAMERAS: tuple[str, ...] = CAMERAS

CONTROL_MODE = "pd_ee_delta_pose"
"""Actions: end-effector deltas (position +-0.1 m, axis-angle rotation +-0.1 rad per step, both scaled to
[-1, 1]) in the robot base's frame, and the gripper's target (-1 closed, 1 open)."""

FPS: float = 20.0
"""ManiSkill's control frequency for these tasks (5 physics steps of 10 ms per action)."""

MAX_STEPS: int = 250
"""The episode limit: the planners' longest solutions take ~200 steps (LiftPegUpright), the others 50-120."""

STATE_DIM: int = 64
"""ManiSkill's flat ``state`` observation (42 values for PickCube, more for two-object tasks), zero-padded
to this size so that every task stores the same ``observation.environment_state``."""

POINTCLOUD_BOUNDS: tuple[tuple[float, float, float], tuple[float, float, float]] = (
    (-0.8, -0.6, 0.005),
    (0.6, 0.6, 1.0),
)
"""The workspace box of the point clouds, in ManiSkill's world frame (metres; the table top at z = 0, the
robot's base at x = -0.615): the arm and the objects, without the table's surface and the floor."""

EVAL_SEED_BASE: int = 1_000_000_000
"""Evaluation seeds are at or above it; demonstration seeds below (ManiSkill seeds are below 2**32)."""

EMBODIMENT = EmbodimentSpec(
    name="panda-maniskill",
    action_names=("ee_dx", "ee_dy", "ee_dz", "ee_drot_x", "ee_drot_y", "ee_drot_z", "gripper"),
    proprio_names=(
        "joint1",
        "joint2",
        "joint3",
        "joint4",
        "joint5",
        "joint6",
        "joint7",
        "finger_left",
        "finger_right",
    ),
)

INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "pick-cube": (
        "pick up the red cube and move it to the green goal",
        "grasp the cube and lift it to the target point",
        "pick the red block up and hold it at the goal",
        "lift the cube off the table to the marked position",
        "grab the small red cube and carry it to the green marker",
    ),
    "stack-cube": (
        "stack the red cube on the green cube",
        "put the red block on top of the green block",
        "pick up the red cube and place it onto the green one",
        "build a tower: the red cube on the green cube",
        "place the red block on the other block",
    ),
    "push-cube": (
        "push the cube to the goal region",
        "slide the blue cube forward onto the target",
        "push the block across the table to the marked circle",
        "nudge the cube until it reaches the goal",
        "shove the cube away from you onto the target",
    ),
    "pull-cube": (
        "pull the cube back to the goal region",
        "drag the cube towards you onto the target",
        "pull the block across the table to the marked circle",
        "reach behind the cube and pull it to the goal",
        "bring the cube back towards the robot onto the target",
    ),
    "lift-peg-upright": (
        "lift the peg and stand it upright",
        "pick up the lying peg and set it upright",
        "turn the peg so that it stands on its end",
        "grab the peg and place it standing up",
        "stand the fallen peg up on the table",
    ),
}


def check_task(task: str) -> str:
    """``task`` if it is one of :data:`TASKS`, else :class:`SimError` with close matches."""
    if task not in ENV_IDS:
        raise SimError(f"unknown ManiSkill task {task!r}.{suggest(task, TASKS)} Known: {', '.join(TASKS)}")
    return task


def instructions(task: str) -> tuple[str, ...]:
    """The task's five instruction paraphrases."""
    return INSTRUCTIONS[check_task(task)]


def resolve_cameras(cameras: tuple[str, ...] | list[str]) -> list[str]:
    """``cameras`` checked against :data:`CAMERAS` (no repeats)."""
    bad = [c for c in cameras if c not in CAMERAS]
    if bad:
        raise SimError(
            f"unknown ManiSkill camera {bad[0]!r}.{suggest(bad[0], CAMERAS)} Known: {', '.join(CAMERAS)}"
        )
    if len(set(cameras)) != len(cameras):
        raise SimError(f"camera list {list(cameras)} names a camera twice")
    return list(cameras)
