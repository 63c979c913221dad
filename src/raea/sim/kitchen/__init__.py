"""Franka Kitchen (gymnasium-robotics ``FrankaKitchen-v1``) as a raea suite (paper §4, Franka Kitchen):
its :class:`~raea.sim.base.SuiteSpec`.

Paper §4 evaluates on the R3M benchmarks; besides Meta-World, R3M's Franka Kitchen has five tasks of a
Franka Panda, one at a time, each with its own success test of the form gymnasium-robotics uses
(the task's joints within ``BONUS_THRESH`` = 0.3 of a goal, :data:`~raea.sim.kitchen.tasks.COMPLETION`):

- ``slide-cabinet``: slide the right wall cabinet's door open (gymnasium's ``slide cabinet``: joint
  ``slide_cabinet`` at 0.37 m, so from 0.07 m).
- ``left-hinge-door``: open the left door of the hinged wall cabinet, R3M's ``kitchen_ldoor_open``. The
  test is ``|q - (-1.25)| < 0.3`` on joint ``left_hinge_cabinet`` (``qpos[20]``) alone, i.e. the door
  swung outwards past -0.95 rad, whatever the right door does. gymnasium-robotics has no task for this
  door: its ``hinge cabinet`` opens the *right* door, testing ``||(q_left, q_right) - (0, 1.45)|| < 0.3``
  (the right door to 1.45 rad *and* the left door shut). R3M (relay-policy-learning / mj_envs) opens
  the left door (``leftdoorhinge``) to -1.25 rad instead, so this task keeps gymnasium-robotics' form of
  test (distance below ``BONUS_THRESH``) with R3M's joint and goal, leaving the other door free as
  gymnasium's single-joint tests (slide cabinet, microwave) leave every other joint free.
- ``microwave``: pull the microwave's door open (gymnasium's ``microwave``: -0.75 rad, so from -0.45).
- ``light-switch``: push the light switch to the left (gymnasium's ``light switch``: the lever at -0.69
  rad, the light's slide at -0.05 m).
- ``bottom-burner``: turn the lower-left stove knob (gymnasium's ``bottom burner``: ``knob_Joint_2`` at
  -0.88 rad, its burner at -0.01 m).

Randomisation: the kitchen's own start barely depends on the seed, so every reset draws, from
``np.random.default_rng(seed)``, a perturbation of the arm's seven joints (+-0.1 rad), a shift of the whole
kitchen relative to the robot (+-4 cm, +-3 cm) and a small placement of the task's own appliance
(:data:`~raea.sim.kitchen.tasks.LAYOUT_RANGES`; e.g. the microwave +-4 cm, +-3 cm and +-0.15 rad of yaw).
For ``left-hinge-door`` the kitchen's shift is centred 6 cm to the robot's right: in gymnasium-robotics'
placement that door's handle is at the edge of the arm's reach
(:data:`~raea.sim.kitchen.tasks.LAYOUT_CENTRES`).
The placement is appended to gymnasium's 59-d observation, so ``"state"`` (72 values) describes the
episode fully and the scripted experts act on it alone. Observation noise is off.

- :mod:`raea.sim.kitchen.tasks`: the tasks, task sets, completion tests, ranges, cameras, embodiment.
- :mod:`raea.sim.kitchen.scene`: the seeded placement of the kitchen and the free cameras.
- :mod:`raea.sim.kitchen.env`: :class:`KitchenEnv` (one task, seeded resets, fast cameras, depth,
  point clouds).
- :mod:`raea.sim.kitchen.ik` and :mod:`raea.sim.kitchen.expert`: the scripted experts (damped
  least-squares IK on the ``end_effector`` site, phase machines relative to the handles).
- :mod:`raea.sim.kitchen.paraphrases`: five instruction paraphrases per task.

Task sets: ``r3m5`` (the five tasks, the default evaluation set), ``quick``/``quick-bank`` and
``smoke``/``smoke-bank`` (the small reproduction presets' tasks and banks), and ``all``. Importing this
package imports MuJoCo and gymnasium-robotics.
"""

from __future__ import annotations

from raea.sim.base import SeedBases, SuiteSpec
from raea.sim.kitchen.env import KitchenEnv, release_spare
from raea.sim.kitchen.expert import make_expert
from raea.sim.kitchen.paraphrases import instructions
from raea.sim.kitchen.tasks import (
    ARM_JOINT_RANGE,
    BONUS_THRESH,
    CAMERAS,
    COMPLETION,
    DEFAULT_CAMERAS,
    EMBODIMENT,
    EVAL_SEED_BASE,
    FPS,
    GYM_STATE_DIM,
    LAYOUT_CENTRES,
    LAYOUT_NAMES,
    LAYOUT_RANGES,
    LEFT_DOOR_GOAL,
    LEFT_DOOR_JOINT,
    MAX_STEPS,
    POINTCLOUD_BOUNDS,
    STATE_DIM,
    TASK_SETS,
    TASKS,
    versions,
)


def _fingerprint() -> dict:
    return {
        **versions(),
        "env": "FrankaKitchen-v1",
        "max_steps": MAX_STEPS,
        "state_dim": STATE_DIM,
        "layout_ranges": {k: dict(v) for k, v in LAYOUT_RANGES.items()},
        "layout_centres": {k: dict(v) for k, v in LAYOUT_CENTRES.items()},
        "arm_joint_range": ARM_JOINT_RANGE,
        "completion": {t: {"qpos": list(c.index), "goal": list(c.goal)} for t, c in COMPLETION.items()},
    }


def short_name(task: str) -> str:
    """A task's label in plots (the task names are already short)."""
    return task


SUITE = SuiteSpec(
    name="kitchen",
    title="Franka Kitchen",
    source="kitchen",
    robot_type="franka",
    embodiment=EMBODIMENT,
    fps=FPS,
    tasks=TASKS,
    task_sets=TASK_SETS,
    eval_tasks="r3m5",
    cameras=CAMERAS,
    default_cameras=DEFAULT_CAMERAS,
    image_size=128,
    max_steps=MAX_STEPS,
    eval_seed_base=EVAL_SEED_BASE,
    make_env=KitchenEnv,
    make_expert=make_expert,
    instructions=instructions,
    seed_bases=SeedBases(demos=0, bank=1, validation=2),
    pointcloud_bounds=POINTCLOUD_BOUNDS,
    environment_state_dim=STATE_DIM,
    fingerprint=_fingerprint,
    short_name=short_name,
)
"""Franka Kitchen: R3M's five tasks of a Franka Panda, two free cameras at 128² by default, 280 steps."""

__all__ = [
    "BONUS_THRESH",
    "CAMERAS",
    "COMPLETION",
    "DEFAULT_CAMERAS",
    "EMBODIMENT",
    "EVAL_SEED_BASE",
    "GYM_STATE_DIM",
    "LAYOUT_CENTRES",
    "LAYOUT_NAMES",
    "LAYOUT_RANGES",
    "LEFT_DOOR_GOAL",
    "LEFT_DOOR_JOINT",
    "MAX_STEPS",
    "POINTCLOUD_BOUNDS",
    "STATE_DIM",
    "SUITE",
    "TASKS",
    "KitchenEnv",
    "instructions",
    "make_expert",
    "release_spare",
]
