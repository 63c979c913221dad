"""A tiny in-memory suite: a point on a plane that must reach a goal, with a camera that draws them.

It has everything a :class:`raea.sim.base.SuiteSpec` asks for and nothing of Meta-World, so running the
harness on it (collect, bank, train, evaluate, reproduce) shows that the harness asks the registry for
everything suite-specific. Register it with :func:`raea.sim.base.register_suite` and use one worker
process (spawned workers do not see a suite registered in memory).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from raea.schema import EmbodimentSpec
from raea.sim.base import SeedBases, SimError, SuiteSpec

TASKS = ("reach-left", "reach-right", "reach-up", "reach-down")
GOALS = {
    "reach-left": (-0.6, 0.0),
    "reach-right": (0.6, 0.0),
    "reach-up": (0.0, 0.6),
    "reach-down": (0.0, -0.6),
}
CAMERAS = ("above", "tilted")
EMBODIMENT = EmbodimentSpec("toy-point", ("vx", "vy"), ("x", "y"))
MAX_STEPS = 60


class ToyExpert:
    """Moves straight at the goal, at most 0.1 per step."""

    def __init__(self, task: str) -> None:
        self.goal = np.asarray(GOALS[task], np.float32)

    def reset(self) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:
        return np.clip((self.goal - obs["proprio"]) * 4.0, -1.0, 1.0).astype(np.float32)


class ToyEnv:
    """One task of the toy suite; the state is the point's position and the goal."""

    max_steps = MAX_STEPS

    def __init__(
        self,
        task: str,
        *,
        cameras: Sequence[str] = ("above",),
        size: int = 32,
        depth: bool = False,
        pointcloud: bool = False,
        pointcloud_points: int = 1024,
        render: bool = True,
    ) -> None:
        if task not in GOALS:
            raise SimError(f"unknown toy task {task!r}")
        if depth or pointcloud:
            raise SimError("the toy suite renders no depth or point clouds")
        self.task, self.size = task, size
        self.cameras = list(cameras) if render else []
        self._render, self._can_render = render, render
        self._expert = ToyExpert(task)
        self._pos = np.zeros(2, np.float32)
        self._steps = 0

    @property
    def rendering(self) -> bool:
        return self._render

    def set_rendering(self, enabled: bool) -> None:
        if enabled and not self._can_render:
            raise SimError("built with render=False")
        self._render = bool(enabled)

    def reset(self, seed: int) -> dict:
        self._pos = np.random.default_rng(seed).uniform(-0.2, 0.2, 2).astype(np.float32)
        self._steps = 0
        self._expert.reset()
        return self._observe()

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, dict]:
        a = np.asarray(action, np.float32).reshape(-1)
        if a.shape != (2,) or not np.isfinite(a).all():
            raise SimError(f"action must be 2 finite numbers, got {action!r}")
        self._pos = np.clip(self._pos + 0.1 * np.clip(a, -1.0, 1.0), -1.0, 1.0).astype(np.float32)
        self._steps += 1
        dist = float(np.linalg.norm(self._pos - np.asarray(GOALS[self.task])))
        return self._observe(), -dist, dist < 0.05, {"step": self._steps}

    def expert_action(self, obs: dict) -> np.ndarray:
        return self._expert.act(obs)

    def close(self) -> None:
        pass

    def _observe(self) -> dict:
        goal = np.asarray(GOALS[self.task], np.float32)
        obs: dict = {"proprio": self._pos.copy(), "state": np.concatenate([self._pos, goal]), "images": {}}
        if self._render:
            obs["images"] = {c: self._draw(c, goal) for c in self.cameras}
        return obs

    def _draw(self, camera: str, goal: np.ndarray) -> np.ndarray:
        img = np.zeros((self.size, self.size, 3), np.uint8)
        scale = 0.5 if camera == "tilted" else 1.0
        for point, channel in ((self._pos, 0), (goal, 1)):
            x, y = ((point * [1.0, scale] + 1.0) / 2.0 * (self.size - 1)).astype(int)
            img[max(0, y - 1) : y + 2, max(0, x - 1) : x + 2, channel] = 255
        return img


SUITE = SuiteSpec(
    name="toy",
    title="Toy",
    source="toy",
    robot_type="point",
    embodiment=EMBODIMENT,
    fps=10.0,
    tasks=TASKS,
    task_sets={"four": TASKS, "smoke": ("reach-left",), "smoke-bank": ("reach-right", "reach-up")},
    eval_tasks="four",
    cameras=CAMERAS,
    default_cameras=CAMERAS,
    image_size=32,
    max_steps=MAX_STEPS,
    eval_seed_base=10_000_000,
    make_env=ToyEnv,
    make_expert=ToyExpert,
    instructions=lambda task: (f"move the point {task.split('-')[1]}", f"go {task.split('-')[1]}"),
    seed_bases=SeedBases(demos=0, bank=1, validation=2),
    pointcloud_bounds=((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),
    environment_state_dim=4,
    fingerprint=lambda: {"toy": 1},
    short_name=lambda task: task.removeprefix("reach-"),
)
