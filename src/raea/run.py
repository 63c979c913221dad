"""A run folder: one trained (or built) policy on disk, and the one way to read, write and load it.

A run folder holds ``config.json`` (a :class:`RunConfig`), the weights (``model.safetensors``), the
normalisation statistics (``stats.json``), for trained runs ``train_summary.json`` and ``checkpoints/``,
and for the evaluation harness nothing else. ``config.json`` is written after the files it records the
checksums of, so a folder with one is a finished run. Every policy kind (RAEA and its retrieval-off network, the MLP and VINN baselines, the
scripted expert, random actions) is loaded through :func:`load_policy`, which dispatches on the run's
``policy_type`` through :data:`POLICY_KINDS`.

Adding a policy kind: write its loader (``RunConfig -> Policy``), then add its name to :data:`POLICY_TYPES`,
its loader to :data:`POLICY_KINDS` and the files and fields its folder needs to :data:`REQUIRED`.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from raea.atomic import write_json_atomic
from raea.errors import UserError, suggest
from raea.schema import EmbodimentSpec, SchemaError

CONFIG_NAME = "config.json"
MODEL_NAME = "model.safetensors"
STATS_NAME = "stats.json"
SUMMARY_NAME = "train_summary.json"
CHECKPOINTS_DIR = "checkpoints"
LOCK_NAME = ".raea-run.lock"

SCHEMA_VERSION = 1
"""Version of ``config.json``'s layout; a config without one was written before versioning (read as 1)."""

POLICY_TYPES = ("raea", "mlp", "vinn", "play", "expert", "random")
"""The policy kinds a run folder can hold (the keys of :data:`POLICY_KINDS`)."""

_TYPED = (
    "schema_version",
    "policy_type",
    "method",
    "suite",
    "cameras",
    "image_size",
    "pointcloud_points",
    "train_tasks",
    "num_demos",
    "seed",
    "demos_path",
    "bank_path",
)


class RunError(UserError):
    """A run folder is missing, incomplete, corrupt or of another kind; the message names the file."""


@runtime_checkable
class Policy(Protocol):
    """What the evaluation harness needs from a policy."""

    def reset(self) -> None:
        """Starts a new episode: clears action queues and retrieval state."""
        ...

    def select_action(self, observation: dict) -> np.ndarray:
        """Returns one raw action (the embodiment's ``action_dim``) as float32."""
        ...


def needs_observation(policy: Policy) -> bool:
    """Whether ``policy``'s next ``select_action`` reads the camera images.

    A policy may say so ahead of a step with a ``needs_observation()`` method (a chunking policy reads one
    observation per chunk); one without it is taken to look every step. The harness renders the cameras
    only for the steps whose observation the policy reads; results are unchanged.
    """
    method = getattr(policy, "needs_observation", None)
    return True if method is None else bool(method())


@dataclass(frozen=True)
class RunConfig:
    """``config.json`` of a run folder.

    Attributes:
        policy_type: the policy kind, one of :data:`POLICY_TYPES`.
        method: label in evaluation cells and tables (``raea``, ``bc``, ``mlp``, ...).
        suite: the simulator the policy acts in (``metaworld``), or ``None`` when it was trained on data
            of no registered suite.
        cameras: cameras the policy expects, in order (empty for policies that see none).
        image_size: rendered image side the policy expects.
        pointcloud_points: points per cloud the policy reads, or ``None`` (no point cloud).
        train_tasks: tasks it was trained on.
        num_demos: demonstrations per task it was trained on, or ``None``.
        seed: training seed.
        demos_path: the demonstrations it was trained on, or ``None``.
        bank_path: the memory bank it retrieves from, or ``None``.
        extra: everything kind-specific (the generator's config, retrieval settings, training arguments).
        run_dir: the folder it was read from (not written).
        schema_version: :data:`SCHEMA_VERSION`.
    """

    policy_type: str
    method: str = ""
    suite: str | None = None
    cameras: tuple[str, ...] = ()
    image_size: int = 128
    pointcloud_points: int | None = None
    train_tasks: tuple[str, ...] = ()
    num_demos: int | None = None
    seed: int = 0
    demos_path: Path | None = None
    bank_path: Path | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)
    run_dir: Path | None = field(default=None, compare=False)
    schema_version: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        where = f"{self.run_dir / CONFIG_NAME}: " if self.run_dir is not None else ""
        if self.policy_type not in POLICY_TYPES:
            raise RunError(
                f"{where}unknown policy_type {self.policy_type!r}.{suggest(self.policy_type, POLICY_TYPES)} "
                f"Known: {', '.join(POLICY_TYPES)}"
            )
        if not self.method:
            object.__setattr__(self, "method", self.policy_type)
        if not 1 <= self.image_size <= 4096:
            raise RunError(f"{where}image_size must be in 1..4096, got {self.image_size}")
        if self.num_demos is not None and self.num_demos < 0:
            raise RunError(f"{where}num_demos must be >= 0, got {self.num_demos}")
        clash = sorted(set(self.extra) & set(_TYPED))
        if clash:
            raise RunError(f"{where}extra fields {clash} shadow typed fields of RunConfig")

    @property
    def embodiment(self) -> EmbodimentSpec | None:
        """The embodiment the policy drives (``extra["embodiment"]``), if recorded."""
        spec = self.extra.get("embodiment")
        if spec is None:
            return None
        try:
            return EmbodimentSpec.from_dict(spec)
        except (KeyError, TypeError, SchemaError) as e:
            raise RunError(f"{self.path}: 'embodiment' is malformed ({e})") from e

    @property
    def path(self) -> Path:
        """``config.json``'s path (when read from a folder)."""
        return (self.run_dir or Path(".")) / CONFIG_NAME

    def get(self, key: str, default: Any = None) -> Any:
        """A kind-specific field of ``extra``."""
        return self.extra.get(key, default)

    def require(self, key: str) -> Any:
        """A kind-specific field that must be there; :class:`RunError` naming it otherwise."""
        if key not in self.extra:
            raise RunError(f"{self.path}: lacks the field {key!r} that a {self.policy_type!r} run needs")
        return self.extra[key]

    def with_updates(self, **changes: Any) -> RunConfig:
        """A copy with typed fields and/or ``extra`` fields changed (unknown names go to ``extra``)."""
        typed = {k: v for k, v in changes.items() if k in _TYPED}
        rest = {k: v for k, v in changes.items() if k not in _TYPED}
        return replace(self, **typed, extra={**self.extra, **rest})

    def to_json(self) -> dict[str, Any]:
        """The JSON object of ``config.json``: typed fields first, then ``extra``, flat."""

        def plain(p: Path | None) -> str | None:
            return None if p is None else str(p)

        return {
            "schema_version": self.schema_version,
            "policy_type": self.policy_type,
            "method": self.method,
            "suite": self.suite,
            "cameras": list(self.cameras),
            "image_size": self.image_size,
            "pointcloud_points": self.pointcloud_points,
            "train_tasks": list(self.train_tasks),
            "num_demos": self.num_demos,
            "seed": self.seed,
            "demos_path": plain(self.demos_path),
            "bank_path": plain(self.bank_path),
            **self.extra,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any], run_dir: Path | None = None) -> RunConfig:
        """Parses ``config.json``'s object; :class:`RunError` names a missing, bad or newer field."""
        where = run_dir / CONFIG_NAME if run_dir is not None else CONFIG_NAME
        if not isinstance(data, Mapping) or "policy_type" not in data:
            raise RunError(
                f"{where}: needs a JSON object with a 'policy_type' (one of {', '.join(POLICY_TYPES)})"
            )
        version = data.get("schema_version", 1)
        if not isinstance(version, int) or version < 1:
            raise RunError(f"{where}: schema_version must be a positive integer, got {version!r}")
        if version > SCHEMA_VERSION:
            raise RunError(
                f"{where}: schema_version {version} is newer than this raea reads ({SCHEMA_VERSION}); "
                "upgrade raea to load this run"
            )
        try:
            ptype = str(data["policy_type"])
            method = data.get("method") or (
                ptype + ("-noretrieval" if ptype == "raea" and data.get("retrieval") is False else "")
            )
            demos = data.get("num_demos")
            points = data.get("pointcloud_points")
            return cls(
                policy_type=ptype,
                method=str(method),
                suite=_suite(data),
                cameras=tuple(str(c) for c in data.get("cameras") or ()),
                image_size=int(data.get("image_size", 128)),
                pointcloud_points=None if points is None else int(points),
                train_tasks=tuple(str(t) for t in data.get("train_tasks") or ()),
                num_demos=None if demos is None else int(demos),
                seed=int(data.get("seed", 0)),
                demos_path=_optional_path(run_dir, data.get("demos_path", data.get("demos"))),
                bank_path=_optional_path(run_dir, data.get("bank_path")),
                extra={
                    k: v for k, v in data.items() if k not in _TYPED and k not in ("demos", "config_sha256")
                },
                run_dir=run_dir,
                schema_version=version,
            )
        except (TypeError, ValueError) as e:
            raise RunError(f"{where}: a field has the wrong type ({e})") from e


def _suite(data: Mapping[str, Any]) -> str | None:
    if "suite" not in data and "schema_version" not in data:
        return "metaworld"  # written before versioning, when Meta-World was the only suite
    value = data.get("suite")
    return None if value in (None, "") else str(value)


def _optional_path(run_dir: Path | None, value: Any) -> Path | None:
    if value in (None, ""):
        return None
    p = Path(str(value))
    if p.is_absolute() or run_dir is None:
        return p
    return run_dir / p if (run_dir / p).exists() else p


def read_run_config(run_dir: str | Path) -> RunConfig:
    """Reads and validates ``RUN/config.json``.

    Raises:
        RunError: no such folder, no config.json in it, invalid JSON or a bad field (each named).
    """
    run_dir = Path(run_dir)
    path = run_dir / CONFIG_NAME
    if not run_dir.is_dir():
        what = "is a file, not a run folder" if run_dir.exists() else "does not exist"
        raise RunError(f"policy run {str(run_dir)!r} {what}")
    if not path.is_file():
        raise RunError(f"policy run {str(run_dir)!r} has no {CONFIG_NAME}: not a finished run folder")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RunError(f"{path}: not valid JSON ({e})") from e
    if isinstance(data, dict) and "config_sha256" in data and data["config_sha256"] != _config_sha256(data):
        raise RunError(
            f"{path}: changed after raea wrote it (its config_sha256 does not match); if the edit was yours, "
            "delete the config_sha256 line to accept it"
        )
    return RunConfig.from_json(data, run_dir)


def write_run_config(run_dir: str | Path, config: RunConfig) -> Path:
    """Writes ``RUN/config.json`` atomically (the run's commit point); returns its path.

    It records the sha256 and size of the run's files (its kind's :data:`REQUIRED` files that are there),
    so that a changed weights file is refused, and a checksum of itself (``config_sha256``).
    """
    from raea.integrity import Stamps, sha256_file

    run_dir = Path(run_dir)
    stamps = Stamps(run_dir)
    files = {}
    for name in REQUIRED.get(config.policy_type, ((), ()))[0]:
        if (run_dir / name).is_file():
            sha = sha256_file(run_dir / name)
            files[name] = {"sha256": sha, "size": (run_dir / name).stat().st_size}
            stamps.record(run_dir / name, sha)
    stamps.save()
    data = {**config.to_json(), "files": files}
    data["config_sha256"] = _config_sha256(data)
    path = run_dir / CONFIG_NAME
    write_json_atomic(path, data)
    return path


def _config_sha256(data: Mapping[str, Any]) -> str:
    body = {k: v for k, v in data.items() if k != "config_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def policy_checksum(run_dir: str | Path) -> str:
    """sha256 (first 16 hex) over the run folder's top-level files and its bank's manifest.

    Any change to the weights, the config or the bank gives a new checksum, so stale evaluation cells are
    recomputed. Sub-folders (checkpoints, logs) and dot or temp files are not included.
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


def load_state_dict_checked(module: Any, path: Path, tensors: Mapping[str, Any] | None = None) -> None:
    """Loads safetensors weights into a torch module, naming what does not fit instead of dumping keys.

    Args:
        module: the ``torch.nn.Module`` built from the run's config.
        path: the weights file (for messages, and read unless ``tensors`` is given).
        tensors: the state dict to load (default: read ``path``).

    Raises:
        RunError: the file is missing or corrupt, or its tensors do not fit the module.
    """
    if tensors is None:
        tensors = read_safetensors(path)
    want = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    missing, unexpected = sorted(set(want) - set(got)), sorted(set(got) - set(want))
    shapes = [(k, got[k], want[k]) for k in sorted(set(want) & set(got)) if got[k] != want[k]]
    if missing or unexpected or shapes:
        parts = []
        if shapes:
            k, g, w = shapes[0]
            parts.append(
                f"{len(shapes)} tensor(s) of another shape (e.g. {k}: {g} in the file, {w} from the config)"
            )
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[0]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
        raise RunError(f"{path} does not match its run's config.json: {'; '.join(parts)}")
    module.load_state_dict(dict(tensors))


def read_safetensors(path: Path) -> dict[str, Any]:
    """A safetensors file as torch tensors; :class:`RunError` for a missing, truncated or corrupt file."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    if not path.is_file():
        raise RunError(f"{path}: weights file not found")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise RunError(f"{path}: unreadable weights (truncated or corrupt?): {e}") from e


REQUIRED: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "raea": ((MODEL_NAME, STATS_NAME), ("generator", "embodiment")),
    "mlp": ((MODEL_NAME,), ("mlp", "encoder_identity")),
    "vinn": (("vinn.npz",), ("vinn", "encoder_identity")),
    "play": ((), ("embodiment", "encoder_identity")),
    "expert": ((), ()),
    "random": ((), ()),
}
"""Policy kind -> (files its run folder must hold, config fields it must have)."""


def check_run(cfg: RunConfig) -> None:
    """Cheap checks that a run folder is complete and intact, before any work uses it: its kind's files
    and config fields are there, the files match the checksums config.json recorded (unchanged files are
    trusted by their stamps), and its safetensors weights have a readable header.

    Raises:
        RunError: naming the missing file or field, or the unreadable weights file.
    """
    from raea.integrity import Stamps, check_file

    folder = cfg.run_dir or Path(".")
    files, fields = REQUIRED[cfg.policy_type]
    for name in files:
        if not (folder / name).is_file():
            raise RunError(f"{cfg.policy_type} run {str(folder)!r} has no {name}: it is incomplete")
    for key in fields:
        cfg.require(key)
    stamps = Stamps(folder)
    for name, stored in (cfg.get("files") or {}).items():
        problem = check_file(folder / name, stored["sha256"], size=stored.get("size"), stamps=stamps)
        if problem:
            raise RunError(f"{problem}; the run folder is corrupt (train it again)")
    stamps.save()
    if MODEL_NAME in files:
        from safetensors import SafetensorError, safe_open

        try:
            with safe_open(str(folder / MODEL_NAME), framework="pt") as f:
                f.keys()
        except (SafetensorError, OSError, ValueError) as e:
            raise RunError(f"{folder / MODEL_NAME}: unreadable weights (truncated or corrupt?): {e}") from e


# ------------------------------------------------------------------------------------------ policy kinds
def _load_raea(cfg: RunConfig, **kwargs: Any) -> Policy:
    from raea.policy.policy import RAEAPolicy

    return RAEAPolicy.from_run(cfg, **kwargs)


def _load_mlp(cfg: RunConfig, **kwargs: Any) -> Policy:
    from raea.baselines.mlp import MLPPolicy

    return MLPPolicy.from_run(cfg)


def _load_vinn(cfg: RunConfig, **kwargs: Any) -> Policy:
    from raea.baselines.vinn import VINNPolicy

    return VINNPolicy.from_run(cfg)


def _load_play(cfg: RunConfig, **kwargs: Any) -> Policy:
    from raea.baselines.play import RetrievePlayPolicy

    return RetrievePlayPolicy(cfg, bank=kwargs.get("bank"), encoder=kwargs.get("encoder"))


def _load_expert(cfg: RunConfig, **kwargs: Any) -> Policy:
    from raea.eval.reference import ExpertPolicy

    if cfg.suite is None:
        raise RunError(f"{cfg.path}: an expert run must name its 'suite'")
    return ExpertPolicy(cfg.suite)


def _load_random(cfg: RunConfig, **kwargs: Any) -> Policy:
    from raea.eval.reference import RandomPolicy

    return RandomPolicy(action_dim=int(cfg.get("action_dim", 4)), seed=cfg.seed)


POLICY_KINDS: dict[str, Callable[..., Policy]] = {
    "raea": _load_raea,
    "mlp": _load_mlp,
    "vinn": _load_vinn,
    "play": _load_play,
    "expert": _load_expert,
    "random": _load_random,
}
"""Policy kind -> its loader (``RunConfig``, keyword options -> policy)."""


def load_policy(run_dir: str | Path, **kwargs: Any) -> Policy:
    """Loads the policy a run folder holds, dispatching on its ``policy_type``.

    Keyword arguments go to the kind's loader (RAEA: ``bank``, ``encoder``, ``device``, ``exclude``, ...).

    Raises:
        RunError: the folder, its config or its weights are missing, corrupt or do not fit.
    """
    cfg = read_run_config(run_dir)
    check_run(cfg)
    return POLICY_KINDS[cfg.policy_type](cfg, **kwargs)
