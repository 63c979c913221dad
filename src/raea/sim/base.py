"""The simulator registry: one :class:`Env` protocol and one frozen :class:`SuiteSpec` per simulator.

Paper §4 evaluates on several simulated benchmarks. Everything raea needs to know about one of them
(tasks and named task sets, how to build an environment, the scripted expert, instruction paraphrases,
the robot's :class:`~raea.schema.EmbodimentSpec`, cameras, image size, step limit, seed bases, point-cloud
bounds) lives in that simulator's ``SuiteSpec``; collection, evaluation, reproduction and reports ask
:func:`get_suite` and never name a simulator's tasks or cameras themselves.

"Suite" means one simulator (``metaworld``); a named list of its tasks (``r3m5``) is a *task set*.

Adding a simulator: write a module or package ``raea/sim/<name>`` with a ``SUITE = SuiteSpec(...)`` (its
``source`` equal to its ``name``) and add one line to
:data:`REGISTRY`. The registry is a plain dict of loader functions, so importing this module loads no
simulator.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, Self, runtime_checkable

import numpy as np

from raea.errors import UserError, suggest
from raea.schema import EmbodimentSpec


class SimError(UserError):
    """An unknown suite, task or camera, or a bad simulator setting; the message names the value."""


class SimUnavailable(SimError):
    """A registered simulator whose packages are not installed in this environment."""


@runtime_checkable
class Env(Protocol):
    """One task of one simulator, reset from a seed.

    Observations are dicts: ``"images"`` (camera -> ``(H, W, 3)`` uint8, empty while rendering is off),
    ``"proprio"`` (the embodiment's proprio vector), ``"state"`` (the simulator's full state vector), and
    ``"depth"`` (camera -> ``(H, W)`` float32 metres) / ``"pointcloud"`` (``(N, 3)`` float32) when the
    environment was built with them.

    Attributes:
        task: the task name.
        max_steps: the step limit of an episode.
        cameras: the cameras rendered into ``"images"``.
    """

    task: str
    max_steps: int
    cameras: list[str]

    def reset(self, seed: int) -> dict:
        """Starts an episode from ``seed`` (deterministic); returns the first observation."""
        ...

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, dict]:
        """Applies one raw action; returns (observation, reward, success, info)."""
        ...

    def expert_action(self, obs: dict) -> np.ndarray:
        """The scripted expert's action for ``obs`` (the expert is reset with the episode)."""
        ...

    @property
    def rendering(self) -> bool:
        """Whether observations currently carry images."""
        ...

    def set_rendering(self, enabled: bool) -> None:
        """Turns rendering on or off (physics is unaffected)."""
        ...

    def close(self) -> None:
        """Frees the renderer and the simulator."""
        ...


class RenderedEnv(abc.ABC):
    """What the MuJoCo environments share: the rendering switch, the seed check, the wrapped simulator
    env (``unwrapped``) and the context manager that closes them.

    A subclass sets ``task``, ``_env`` (the wrapped environment), ``_renderer`` (``None`` when built with
    ``render=False``) and ``_render_enabled``, and defines ``close()``.
    """

    task: str
    size: int
    depth: bool
    pointcloud: bool
    pointcloud_points: int
    _env: Any
    _renderer: Any
    _render_enabled: bool
    renders_snapshots: bool = False
    """Whether the env draws a past step's frame from its saved state (``snapshot()`` during the step,
    ``render_snapshot(snapshot, step)`` later), so collection renders a dry run's own states instead of
    stepping its actions again."""

    @property
    def rendering(self) -> bool:
        """Whether observations currently include images (and depth / point clouds when configured)."""
        return self._render_enabled

    def set_rendering(self, enabled: bool) -> None:
        """Turns rendering on or off, e.g. for a fast state-only dry run; physics is unaffected."""
        if enabled and self._renderer is None:
            raise SimError(f"{self.task}: this env was built with render=False; it cannot render")
        self._render_enabled = bool(enabled)

    @property
    def unwrapped(self) -> Any:
        """The simulator's own environment object (for inspection)."""
        return self._env

    def _set_options(
        self,
        task: str,
        *,
        size: int,
        depth: bool,
        pointcloud: bool,
        pointcloud_points: int,
        render: bool,
        max_size: int = 2048,
    ) -> None:
        """Checks the constructor's shared options and sets ``task``, ``size``, ``depth``,
        ``pointcloud`` and ``pointcloud_points``; :class:`SimError` names the bad value."""
        if not 8 <= int(size) <= max_size:
            raise SimError(f"image size must be in 8..{max_size} pixels, got {size}")
        if pointcloud_points < 1:
            raise SimError(f"pointcloud_points must be >= 1, got {pointcloud_points}")
        if not render and (depth or pointcloud):
            raise SimError(f"depth={depth} / pointcloud={pointcloud} need render=True")
        self.task = task
        self.size, self.depth, self.pointcloud = int(size), bool(depth), bool(pointcloud)
        self.pointcloud_points = int(pointcloud_points)

    @staticmethod
    def check_seed(seed: object) -> int:
        """``seed`` as an int; :class:`SimError` unless it is a non-negative integer (not a bool)."""
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise SimError(f"seed must be a non-negative int, got {seed!r}")
        return int(seed)

    @abc.abstractmethod
    def close(self) -> None:
        """Frees the renderer and the simulator."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Expert(Protocol):
    """A scripted expert for one task: ``reset()`` at an episode's start, then ``act(obs)`` per step."""

    def reset(self) -> None: ...

    def act(self, obs: dict) -> np.ndarray: ...


EnvFactory = Callable[..., Env]
"""``make_env(task, *, cameras, size, depth=False, pointcloud=False, pointcloud_points=1024,
render=True) -> Env``."""


@dataclass(frozen=True)
class SeedBases:
    """Base collection seeds of a suite's protocol; every demo seed derived from them lies below
    :attr:`SuiteSpec.eval_seed_base`.

    Attributes:
        demos: the target demonstrations of the evaluated tasks.
        bank: the demonstrations that fill the memory bank.
        validation: held-out demonstrations and validation rollouts (choose settings on these).
    """

    demos: int = 0
    bank: int = 1
    validation: int = 2


@dataclass(frozen=True)
class SuiteSpec:
    """Everything raea knows about one simulator.

    Attributes:
        name: the suite's name on the command line (``raea collect NAME``).
        title: its name in reports (``"Meta-World"``).
        source: the ``source`` of the episodes it produces.
        robot_type: LeRobot's ``robot_type`` of its datasets.
        embodiment: what its action and proprio dims mean.
        fps: control frequency in Hz.
        tasks: every task name.
        task_sets: named task lists (e.g. ``"r3m5"``); ``"all"`` is always added.
        eval_tasks: the task set evaluated by default.
        cameras: every camera name.
        default_cameras: the cameras used unless others are asked for.
        image_size: the default square image size in pixels.
        max_steps: the step limit of an episode.
        eval_seed_base: evaluation environment seeds are at or above it, demonstration seeds below.
        seed_bases: base collection seeds of the protocol's datasets.
        pointcloud_bounds: ``((xmin, ymin, zmin), (xmax, ymax, zmax))``, the workspace box the point-cloud
            encoder renders.
        environment_state_dim: size of the ``"state"`` vector stored with demonstrations (None: not stored).
        make_env: builds an :class:`Env` (see :data:`EnvFactory`).
        make_expert: ``make_expert(task) -> Expert``, the scripted expert.
        instructions: ``instructions(task) -> tuple[str, ...]``, natural-language paraphrases.
        fingerprint: ``fingerprint() -> dict``, what produced its data (simulator versions), stored in
            datasets so that a resumed collection matches.
        short_name: ``short_name(task) -> str``, a task's label in plots.
    """

    name: str
    title: str
    source: str
    robot_type: str
    embodiment: EmbodimentSpec
    fps: float
    tasks: tuple[str, ...]
    task_sets: Mapping[str, tuple[str, ...]]
    eval_tasks: str
    cameras: tuple[str, ...]
    default_cameras: tuple[str, ...]
    image_size: int
    max_steps: int
    eval_seed_base: int
    make_env: EnvFactory
    make_expert: Callable[[str], Expert]
    instructions: Callable[[str], tuple[str, ...]]
    seed_bases: SeedBases = field(default_factory=SeedBases)
    pointcloud_bounds: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    environment_state_dim: int | None = None
    fingerprint: Callable[[], dict] = dict
    short_name: Callable[[str], str] = str

    def __post_init__(self) -> None:
        if "all" not in self.task_sets:
            object.__setattr__(self, "task_sets", {**self.task_sets, "all": self.tasks})
        unknown = sorted({t for ts in self.task_sets.values() for t in ts} - set(self.tasks))
        if unknown:
            raise SimError(f"suite {self.name!r}: task sets name unknown tasks {unknown}")
        if self.source != self.name:  # runs find their suite by their demos' source
            raise SimError(f"suite {self.name!r}: its episodes' source must be its name, got {self.source!r}")
        if self.eval_tasks not in self.task_sets:
            raise SimError(f"suite {self.name!r}: eval_tasks {self.eval_tasks!r} is not a task set")
        bad = [c for c in self.default_cameras if c not in self.cameras]
        if bad or not self.default_cameras:
            raise SimError(
                f"suite {self.name!r}: default cameras {list(self.default_cameras)} not in {self.cameras}"
            )

    def resolve_tasks(self, spec: str | Sequence[str]) -> list[str]:
        """Task names from a comma list of tasks and task-set names, in order, without duplicates.

        Raises:
            SimError: an empty list or an unknown name (with close matches).
        """
        items = _items(spec)
        if not items:
            raise SimError(
                f"no tasks given in {spec!r}; name {self.title} tasks or a task set "
                f"({', '.join(self.task_sets)})"
            )
        out: list[str] = []
        for item in items:
            if item in self.task_sets:
                names: Sequence[str] = self.task_sets[item]
            elif item in self.tasks:
                names = [item]
            else:
                raise SimError(
                    f"unknown {self.title} task or task set {item!r}.{suggest(item, [*self.task_sets, *self.tasks])} "
                    f"Known: the task sets {', '.join(self.task_sets)}, and {len(self.tasks)} tasks"
                )
            out += [n for n in names if n not in out]
        return out

    def resolve_cameras(self, spec: str | Sequence[str] | None) -> list[str]:
        """Camera names from a comma list (``None``: the default cameras).

        Raises:
            SimError: no camera, an unknown one (with close matches) or one named twice.
        """
        if spec is None:
            return list(self.default_cameras)
        items = _items(spec)
        if not items:
            raise SimError(f"no cameras given in {spec!r}; choose from {', '.join(self.cameras)}")
        for cam in items:
            if cam not in self.cameras:
                raise SimError(
                    f"unknown {self.title} camera {cam!r}.{suggest(cam, self.cameras)} Known: {', '.join(self.cameras)}"
                )
        if len(set(items)) != len(items):
            raise SimError(f"camera list {items} names a camera twice")
        return items

    def check_task(self, task: str) -> str:
        """``task`` if the suite has it, else :class:`SimError` with close matches."""
        if task not in self.tasks:
            raise SimError(f"unknown {self.title} task {task!r}.{suggest(task, self.tasks)}")
        return task

    def eval_env_seed(self, seed_index: int, rollout_index: int) -> int:
        """The environment seed of rollout ``rollout_index`` of evaluation seed index ``seed_index``."""
        if seed_index < 0 or not 0 <= rollout_index < SEED_STRIDE:
            raise SimError(
                f"need seed_index >= 0 and 0 <= rollout_index < {SEED_STRIDE}, got seed_index={seed_index}, "
                f"rollout_index={rollout_index}"
            )
        return self.eval_seed_base + seed_index * SEED_STRIDE + rollout_index


def crop_and_sample(
    points: np.ndarray, low: np.ndarray, high: np.ndarray, n: int, rng: np.random.Generator
) -> np.ndarray:
    """Keeps points inside the box ``[low, high]`` and draws exactly ``n`` of them (with replacement if few)."""
    inside = np.all((points >= low) & (points <= high), axis=1)
    kept = points[inside]
    if len(kept) == 0:
        return np.zeros((n, 3), np.float32)
    idx = rng.choice(len(kept), size=n, replace=len(kept) < n)
    return np.ascontiguousarray(kept[np.sort(idx)], dtype=np.float32)


SEED_STRIDE = 100_000
"""Environment seeds per evaluation seed index (so seed indices never share a rollout)."""


def _items(spec: str | Sequence[str]) -> list[str]:
    parts = spec.split(",") if isinstance(spec, str) else [str(s) for s in spec]
    return [s.strip() for s in parts if s.strip()]


def _metaworld() -> SuiteSpec:
    from raea.sim.metaworld import SUITE

    return SUITE


def _kitchen() -> SuiteSpec:
    from raea.sim.kitchen import SUITE

    return SUITE


def _maniskill() -> SuiteSpec:
    from raea.sim.maniskill.runtime import setup

    setup()  # SimUnavailable (with the install command) where ManiSkill is not installed
    from raea.sim.maniskill import SUITE

    return SUITE


REGISTRY: dict[str, Callable[[], SuiteSpec]] = {
    "metaworld": _metaworld,
    "kitchen": _kitchen,
    "maniskill": _maniskill,
}
"""Suite name -> a function that imports the simulator and returns its :class:`SuiteSpec`."""

_LOADED: dict[str, SuiteSpec] = {}


def suite_names() -> list[str]:
    """The registered suites' names."""
    return list(REGISTRY)


def get_suite(name: str) -> SuiteSpec:
    """The registered suite ``name`` (its simulator is imported on first use).

    Raises:
        SimError: an unknown name (with a close match).
    """
    if name not in REGISTRY:
        raise SimError(f"unknown suite {name!r}.{suggest(name, REGISTRY)} Known: {', '.join(REGISTRY)}")
    if name not in _LOADED:
        _LOADED[name] = REGISTRY[name]()
    return _LOADED[name]


def suite_available(name: str) -> bool:
    """Whether suite ``name``'s simulator is installed in this environment (ManiSkill has its own)."""
    try:
        get_suite(name)
    except SimUnavailable:
        return False
    return True


def suite_of(spec: SuiteSpec | str) -> SuiteSpec:
    """``spec`` itself, or the registered suite of that name."""
    return spec if isinstance(spec, SuiteSpec) else get_suite(spec)


def register_suite(spec: SuiteSpec) -> None:
    """Registers an in-memory suite under ``spec.name`` for this process (tests, notebooks).

    Spawned worker processes do not see it: use one worker with such a suite.
    """
    REGISTRY[spec.name] = lambda: spec
    _LOADED[spec.name] = spec


def unregister_suite(name: str) -> None:
    """Removes a suite added by :func:`register_suite`."""
    REGISTRY.pop(name, None)
    _LOADED.pop(name, None)
