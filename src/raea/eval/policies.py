"""The policy contract the evaluation harness rolls out, loading a RUN dir, and the leakage guard (paper §4).

Every policy kind (RAEA's generator, the retrieval-off generator, the MLP and VINN baselines, the scripted
expert and a random policy used to check the harness) implements :class:`Policy`. A RUN directory holds a
``config.json`` with ``policy_type`` and what the policy expects (``cameras``, ``image_size``), what it was
trained on (``train_tasks``, ``num_demos``, ``seed``) and which memory bank it retrieves from
(``bank_path`` or null). :func:`load_policy` dispatches on ``policy_type``.

The leakage guard (DESIGN.md: "the bank never holds data of the evaluated tasks") refuses to evaluate a
policy whose bank holds an evaluated task, or whose bank or demonstrations hold an evaluated episode.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

POLICY_TYPES = ("raea", "mlp", "vinn", "expert", "random")
CONFIG_NAME = "config.json"


@runtime_checkable
class Policy(Protocol):
    """What the harness needs from a policy."""

    def reset(self) -> None:
        """Starts a new episode: clears action queues and retrieval state."""
        ...

    def select_action(self, observation: dict) -> np.ndarray:
        """Returns the raw action (the embodiment's action_dim, 4 for Meta-World) as float32."""
        ...


@runtime_checkable
class ObservationAwarePolicy(Policy, Protocol):
    """A :class:`Policy` that can say ahead of a step whether it will look at the camera images.

    The method is optional: :func:`needs_observation` treats a policy without it as always looking. The
    harness uses it to render the cameras only for the steps whose observation the policy reads (a
    chunking policy reads one every ``n_action_steps`` steps); results are unchanged.
    """

    def needs_observation(self) -> bool:
        """True if the next :meth:`select_action` call will read ``observation["images"]``.

        Answers for an unchanged instruction: a caller that changes the instruction mid-episode must
        pass rendered images with the new one.
        """
        ...


def needs_observation(policy: Policy) -> bool:
    """Whether ``policy``'s next ``select_action`` reads the images; True for policies that cannot say."""
    method = getattr(policy, "needs_observation", None)
    return True if method is None else bool(method())


class LeakageError(RuntimeError):
    """The policy's memory bank or demonstrations contain data of what is being evaluated."""


@dataclass(frozen=True)
class RunConfig:
    """The parts of ``RUN/config.json`` the harness reads.

    Attributes:
        run_dir: the RUN directory.
        policy_type: one of :data:`POLICY_TYPES`.
        cameras: cameras the policy expects, in order (may be empty for state-based policies).
        image_size: rendered image side the policy expects.
        pointcloud_points: points per cloud the policy expects in each observation, or ``None`` (it reads
            no point cloud).
        train_tasks: tasks the policy was trained on.
        bank_path: the memory bank the policy retrieves from, or ``None``.
        demos_path: the demonstration dataset it was trained on, or ``None``.
        num_demos: demonstrations per task it was trained on, or ``None``.
        seed: training seed.
        method: label used in cell keys and tables (``config["method"]``, else ``policy_type``, with
            ``"-noretrieval"`` appended for a RAEA run whose config says ``"retrieval": false``).
        raw: the whole config dict.
    """

    run_dir: Path
    policy_type: str
    cameras: tuple[str, ...]
    image_size: int
    pointcloud_points: int | None
    train_tasks: tuple[str, ...]
    bank_path: Path | None
    demos_path: Path | None
    num_demos: int | None
    seed: int
    method: str
    raw: dict

    def __post_init__(self) -> None:
        if self.policy_type not in POLICY_TYPES:
            close = difflib.get_close_matches(self.policy_type, POLICY_TYPES, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ValueError(
                f"{self.run_dir / CONFIG_NAME}: unknown policy_type {self.policy_type!r} "
                f"(known: {', '.join(POLICY_TYPES)}){hint}"
            )
        if self.image_size < 1:
            raise ValueError(f"{self.run_dir / CONFIG_NAME}: image_size must be >= 1, got {self.image_size}")


def _optional_path(run_dir: Path, value: Any) -> Path | None:
    if value in (None, ""):
        return None
    p = Path(str(value))
    return p if p.is_absolute() else (run_dir / p if (run_dir / p).exists() else p)


def read_run_config(run_dir: str | Path) -> RunConfig:
    """Reads and validates ``RUN/config.json``.

    Raises:
        FileNotFoundError: no such RUN dir or no config.json in it.
        ValueError: the config is not valid JSON or has bad values.
    """
    run_dir = Path(run_dir)
    path = run_dir / CONFIG_NAME
    if not path.is_file():
        what = "directory" if not run_dir.is_dir() else CONFIG_NAME
        raise FileNotFoundError(f"policy run {str(run_dir)!r}: no {what} (expected {path})")
    try:
        cfg = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON: {e}") from e
    if not isinstance(cfg, dict) or "policy_type" not in cfg:
        raise ValueError(
            f"{path}: needs a JSON object with a 'policy_type' (one of {', '.join(POLICY_TYPES)})"
        )
    ptype = str(cfg["policy_type"])
    method = cfg.get("method") or (
        ptype + ("-noretrieval" if ptype == "raea" and cfg.get("retrieval") is False else "")
    )
    demos = cfg.get("num_demos")
    return RunConfig(
        run_dir=run_dir,
        policy_type=ptype,
        cameras=tuple(str(c) for c in cfg.get("cameras", ())),
        image_size=int(cfg.get("image_size", 128)),
        pointcloud_points=None if cfg.get("pointcloud_points") is None else int(cfg["pointcloud_points"]),
        train_tasks=tuple(str(t) for t in cfg.get("train_tasks", ())),
        bank_path=_optional_path(run_dir, cfg.get("bank_path")),
        demos_path=_optional_path(run_dir, cfg.get("demos_path", cfg.get("demos"))),
        num_demos=None if demos is None else int(demos),
        seed=int(cfg.get("seed", 0)),
        method=str(method),
        raw=cfg,
    )


def policy_checksum(run_dir: str | Path) -> str:
    """sha256 (first 16 hex) over the RUN dir's top-level files and its bank's manifest.

    Any change to the weights, the config or the bank gives a new checksum, so stale cells are recomputed.
    Sub-folders (evaluation outputs, logs, intermediate checkpoints) and dot/temp files are not included.
    """
    run_dir = Path(run_dir)
    h = hashlib.sha256()
    for f in sorted(p for p in run_dir.iterdir() if p.is_file()):
        if f.name.startswith(".") or f.name.endswith(".tmp"):
            continue
        h.update(f.name.encode() + b"\0")
        with f.open("rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    bank = read_run_config(run_dir).bank_path
    if bank is not None and (bank / "manifest.json").is_file():
        h.update(b"bank\0" + (bank / "manifest.json").read_bytes())
    return h.hexdigest()[:16]


class ExpertPolicy:
    """Meta-World's scripted expert (``metaworld.policies``) behind the :class:`Policy` contract.

    It reads the task from ``observation["task"]`` and acts on the raw state ``observation["state"]``.
    """

    def __init__(self) -> None:
        self._experts: dict[str, Any] = {}

    def reset(self) -> None:
        """The scripted experts are stateless; nothing to clear."""

    def needs_observation(self) -> bool:
        """Never: the experts act on ``observation["state"]``."""
        return False

    def select_action(self, observation: dict) -> np.ndarray:
        from metaworld.policies import ENV_POLICY_MAP

        task = str(observation["task"])
        if task not in self._experts:
            if task not in ENV_POLICY_MAP:
                close = difflib.get_close_matches(task, list(ENV_POLICY_MAP), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise ValueError(f"no Meta-World scripted expert for task {task!r}{hint}")
            expert_cls: Any = ENV_POLICY_MAP[task]
            self._experts[task] = expert_cls()
        state = np.asarray(observation["state"], dtype=np.float64)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Constant(s) may be too high" on every call
            action = self._experts[task].get_action(state)
        return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)


class RandomPolicy:
    """Uniform random actions in [-1, 1]^action_dim: the harness's known-zero reference."""

    def __init__(self, action_dim: int = 4, seed: int = 0) -> None:
        if action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {action_dim}")
        self.action_dim = action_dim
        self._rng = np.random.default_rng(seed)

    def reset(self) -> None:
        """Random actions carry no episode state."""

    def needs_observation(self) -> bool:
        """Never: the actions ignore the observation."""
        return False

    def select_action(self, observation: dict) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, self.action_dim).astype(np.float32)


def write_run_config(run_dir: str | Path, config: dict) -> Path:
    """Writes ``RUN/config.json`` atomically (used by the baselines and tests); returns its path."""
    from raea.atomic import write_json_atomic

    path = Path(run_dir) / CONFIG_NAME
    write_json_atomic(path, config)
    return path


def load_policy(run_dir: str | Path) -> Policy:
    """Loads the policy a RUN dir describes, dispatching on ``config.json``'s ``policy_type``."""
    cfg = read_run_config(run_dir)
    if cfg.policy_type == "expert":
        return ExpertPolicy()
    if cfg.policy_type == "random":
        return RandomPolicy(action_dim=int(cfg.raw.get("action_dim", 4)), seed=cfg.seed)
    if cfg.policy_type == "mlp":
        from raea.baselines.mlp import MLPPolicy

        return MLPPolicy.from_pretrained(cfg.run_dir)
    if cfg.policy_type == "vinn":
        from raea.baselines.vinn import VINNPolicy

        return VINNPolicy.from_pretrained(cfg.run_dir)
    assert cfg.policy_type == "raea", cfg.policy_type
    from raea.policy.policy import RAEAPolicy

    policy: Policy = RAEAPolicy.from_pretrained(cfg.run_dir)
    return policy


def bank_contents(bank: Path) -> tuple[set[str], set[str]]:
    """(tasks, episode ids) of a memory bank: from ``raea.bank.MemoryBank`` if that module is present,
    else from the bank's ``manifest.json`` ("tasks" list or task -> count map; "episodes" list if any)."""
    if not bank.exists():
        raise FileNotFoundError(f"bank_path {str(bank)!r} does not exist; cannot check it for leakage")
    try:
        from raea.bank import MemoryBank

        mb = MemoryBank.open(bank)
        return {str(t) for t in mb.tasks()}, {str(e) for e in mb.episodes()}
    except ImportError:
        pass  # no bank module in this install: read the manifest
    manifest = bank / "manifest.json"
    if not manifest.is_file():
        raise FileNotFoundError(f"bank {str(bank)!r} has no manifest.json; cannot check it for leakage")
    m = json.loads(manifest.read_text())
    eps = m.get("episodes", [])
    ids = (
        {str(e["episode_id"] if isinstance(e, dict) else e) for e in eps} if isinstance(eps, list) else set()
    )
    return {str(t) for t in m.get("tasks", [])}, ids


def _demo_episodes(demos: Path) -> set[tuple[str, int]]:
    from raea.datasets.lerobot import LeRobotDataset

    ds = LeRobotDataset(demos)
    out = set()
    for i in range(len(ds)):
        meta = ds.episode_meta(i)
        if meta.get("seed") is not None:
            out.add((str(meta["task"]), int(meta["seed"])))
    return out


def bank_source_datasets(bank: Path) -> list[Path]:
    """The dataset folders a memory bank was built from (its manifest's ``sources.*.datasets``)."""
    manifest = bank / "manifest.json"
    if not manifest.is_file():
        raise FileNotFoundError(f"bank {str(bank)!r} has no manifest.json; cannot check it for leakage")
    sources = json.loads(manifest.read_text()).get("sources", {})
    return [Path(d) for src in sources.values() for d in src.get("datasets", {})]


def check_leakage(
    cfg: RunConfig, tasks: Sequence[str], env_seeds: Iterable[int], *, task_in_bank: bool = False
) -> None:
    """Refuses an evaluation whose data leaks into the policy.

    Args:
        cfg: the policy's run config.
        tasks: evaluated tasks.
        env_seeds: environment seeds of the evaluation rollouts.
        task_in_bank: for validation rollouts only (:func:`raea.eval.rollout_from_seeds`), never for an
            evaluation: the bank may hold the evaluated tasks (the positive control of a memory of the
            task's own demonstrations), but none of the datasets it was built from may hold an episode
            started at one of ``env_seeds``.

    Raises:
        LeakageError: naming the overlapping tasks or (task, seed) episodes.
        FileNotFoundError: the bank, or with ``task_in_bank`` one of its source datasets, is missing.
    """
    evaluated = {(t, s) for t in tasks for s in env_seeds}
    if cfg.bank_path is not None and task_in_bank:
        for ds in bank_source_datasets(cfg.bank_path):
            if not ds.exists():
                raise FileNotFoundError(
                    f"bank {str(cfg.bank_path)!r}: its source dataset {str(ds)!r} does not exist; cannot "
                    "check the bank's episodes against the rollout starts"
                )
            started = sorted(_demo_episodes(ds) & evaluated)
            if started:
                raise LeakageError(
                    f"policy {str(cfg.run_dir)!r}: its memory bank {str(cfg.bank_path)!r} holds episode(s) "
                    f"(task, env seed) {started[:5]} from {str(ds)!r}, started where the rollouts start"
                )
    elif cfg.bank_path is not None:
        bank_tasks, bank_eps = bank_contents(cfg.bank_path)
        overlap = sorted(bank_tasks & set(tasks))
        if overlap:
            raise LeakageError(
                f"policy {str(cfg.run_dir)!r}: its memory bank {str(cfg.bank_path)!r} holds evaluated task(s) "
                f"{overlap}; build the bank without them (DESIGN.md: the bank never holds evaluated tasks)"
            )
        eps = sorted(e for e in bank_eps if set(e.split("/")) & set(tasks))
        if eps:
            raise LeakageError(
                f"policy {str(cfg.run_dir)!r}: its memory bank {str(cfg.bank_path)!r} holds episode(s) of evaluated "
                f"task(s): {eps[:5]}{' ...' if len(eps) > 5 else ''}"
            )
    if cfg.demos_path is not None and cfg.demos_path.exists():
        demo_eps = sorted(_demo_episodes(cfg.demos_path) & evaluated)
        if demo_eps:
            raise LeakageError(
                f"policy {str(cfg.run_dir)!r}: its demonstrations {str(cfg.demos_path)!r} hold evaluated "
                f"episode(s) (task, env seed) {demo_eps[:5]}; demo seeds must stay below the evaluation seeds"
            )
