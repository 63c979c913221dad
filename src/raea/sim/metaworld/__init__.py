"""Meta-World v3 as a raea suite (paper §4, Meta-World; Figure 5): its :class:`~raea.sim.base.SuiteSpec`.

- :mod:`raea.sim.metaworld.env`: :class:`MetaWorldEnv` (one task, seeded resets, fast cameras, depth,
  point clouds) and :class:`MetaWorldExpert` (the scripted experts that ship with Meta-World).
- :mod:`raea.sim.metaworld.paraphrases`: five instruction paraphrases per task.

Task sets: ``r3m5`` (the paper's five evaluated tasks, after R3M), ``regent5`` (the five tasks REGENT holds
out) and ``regent45`` (the 45 others, a generalist's training tasks), ``quick``/``quick-bank`` and
``smoke``/``smoke-bank`` (the small reproduction presets' tasks and banks), and ``all``. Importing this
package imports MuJoCo and Meta-World.
"""

from __future__ import annotations

from raea.sim.base import SeedBases, SuiteSpec
from raea.sim.metaworld.env import (
    ALL_TASKS,
    CAMERAS,
    DEFAULT_CAMERAS,
    EMBODIMENT,
    EVAL_SEED_BASE,
    FPS,
    MAX_STEPS,
    POINTCLOUD_BOUNDS,
    R3M5,
    REGENT_HELD_OUT,
    STATE_DIM,
    MetaWorldEnv,
    MetaWorldExpert,
)
from raea.sim.metaworld.paraphrases import instructions


def _fingerprint() -> dict:
    import metaworld

    return {"metaworld_version": getattr(metaworld, "__version__", "3.1.1"), "max_steps": MAX_STEPS}


def short_name(task: str) -> str:
    """A task's label in plots: ``"drawer-open-v3"`` -> ``"drawer-open"``."""
    return task.removesuffix("-v3")


SUITE = SuiteSpec(
    name="metaworld",
    title="Meta-World",
    source="metaworld",
    robot_type="sawyer",
    embodiment=EMBODIMENT,
    fps=FPS,
    tasks=ALL_TASKS,
    task_sets={
        "r3m5": R3M5,
        "regent5": REGENT_HELD_OUT,
        "regent45": tuple(t for t in ALL_TASKS if t not in REGENT_HELD_OUT),
        # the reproduction presets' small runs: one task, and a bank of a few others
        "quick": ("drawer-open-v3",),
        "quick-bank": (
            "drawer-close-v3",
            "window-open-v3",
            "door-open-v3",
            "button-press-topdown-wall-v3",
            "faucet-open-v3",
            "reach-v3",
        ),
        "smoke": ("drawer-open-v3",),
        "smoke-bank": ("drawer-close-v3",),
    },
    eval_tasks="r3m5",
    cameras=CAMERAS,
    default_cameras=DEFAULT_CAMERAS,
    image_size=128,
    max_steps=MAX_STEPS,
    eval_seed_base=EVAL_SEED_BASE,
    make_env=MetaWorldEnv,
    make_expert=MetaWorldExpert,
    instructions=instructions,
    seed_bases=SeedBases(demos=0, bank=1, validation=2),
    pointcloud_bounds=POINTCLOUD_BOUNDS,
    environment_state_dim=STATE_DIM,
    fingerprint=_fingerprint,
    short_name=short_name,
)
"""Meta-World v3: 50 tasks of a Sawyer arm, two cameras at 128² by default, 500 steps."""

__all__ = [
    "ALL_TASKS",
    "CAMERAS",
    "EMBODIMENT",
    "EVAL_SEED_BASE",
    "SUITE",
    "MetaWorldEnv",
    "MetaWorldExpert",
    "instructions",
]
