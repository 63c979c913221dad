"""ManiSkill3 as a raea suite (paper §4, ManiSkill; Table 1): its :class:`~raea.sim.base.SuiteSpec`.

ManiSkill runs in its own environment, ``.venv-maniskill`` (``make install-maniskill``): its motion
planner, mplib, crashes under numpy 2, which the main environment has. This package imports without
ManiSkill; the registry's loader (``get_suite("maniskill")``) and :class:`ManiSkillEnv` raise
:class:`~raea.sim.base.SimUnavailable` with the install command where it is missing.

- :mod:`raea.sim.maniskill.tasks`: the five tasks, task sets, cameras, limits, embodiment, instructions.
- :mod:`raea.sim.maniskill.runtime`: the private software Vulkan driver SAPIEN needs without a GPU.
- :mod:`raea.sim.maniskill.env`: :class:`ManiSkillEnv` (one task, seeded resets, two cameras).
- :mod:`raea.sim.maniskill.meshes`: the robot's visual meshes simplified for software rendering.
- :mod:`raea.sim.maniskill.expert`: ManiSkill's motion-planning solutions, tracked in
  ``pd_ee_delta_pose``.

Task sets: ``table1`` (PickCube and StackCube, the paper's), ``rigid5`` (all five, the default evaluation
set), ``quick``/``quick-bank`` and ``smoke``/``smoke-bank``, and ``all``.
"""

from __future__ import annotations

from raea.sim.base import Expert, SeedBases, SimError, SuiteSpec
from raea.sim.maniskill.env import ManiSkillEnv
from raea.sim.maniskill.meshes import GROUND_QUADS, MAX_PART_TRIANGLES, ROBOT_MESH_KEEP
from raea.sim.maniskill.tasks import (
    CAMERAS,
    CONTROL_MODE,
    DEFAULT_CAMERAS,
    EMBODIMENT,
    ENV_IDS,
    EVAL_SEED_BASE,
    FPS,
    MAX_STEPS,
    POINTCLOUD_BOUNDS,
    STATE_DIM,
    TASK_SETS,
    TASKS,
    instructions,
)


def _fingerprint() -> dict:
    import importlib.metadata as md

    return {
        "mani_skill": md.version("mani-skill"),
        "sapien": md.version("sapien"),
        "control_mode": CONTROL_MODE,
        "max_steps": MAX_STEPS,
        "state_dim": STATE_DIM,
        "env_ids": dict(ENV_IDS),
        # images are rendered from a simplified robot and ground (raea.sim.maniskill.meshes)
        "robot_mesh_keep": ROBOT_MESH_KEEP,
        "max_part_triangles": MAX_PART_TRIANGLES,
        "ground_quads": GROUND_QUADS,
        "fast_simplification": md.version("fast-simplification"),
        # a demo's frames are drawn from its dry run's saved states (ManiSkillEnv.render_snapshot)
        "images_from": "dry-run states",
    }


def _make_expert(task: str) -> Expert:
    raise SimError(
        f"ManiSkill's expert for {task!r} plans in the simulator itself, so it has no state-only form: "
        "collection runs it through ManiSkillEnv.expert_action"
    )


SUITE = SuiteSpec(
    name="maniskill",
    title="ManiSkill",
    source="maniskill",
    robot_type="panda",
    embodiment=EMBODIMENT,
    fps=FPS,
    tasks=TASKS,
    task_sets=TASK_SETS,
    eval_tasks="rigid5",
    cameras=CAMERAS,
    default_cameras=DEFAULT_CAMERAS,
    image_size=128,
    max_steps=MAX_STEPS,
    eval_seed_base=EVAL_SEED_BASE,
    make_env=ManiSkillEnv,
    make_expert=_make_expert,
    instructions=instructions,
    seed_bases=SeedBases(demos=0, bank=1, validation=2),
    pointcloud_bounds=POINTCLOUD_BOUNDS,
    environment_state_dim=STATE_DIM,
    fingerprint=_fingerprint,
)
"""ManiSkill3: five rigid-body tasks of a Panda in end-effector deltas, two cameras at 128², 250 steps."""

__all__ = ["CAMERAS", "EMBODIMENT", "POINTCLOUD_BOUNDS", "SUITE", "TASKS", "ManiSkillEnv", "instructions"]
