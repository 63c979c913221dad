"""Robot-side observation keys -> a run's cameras, proprio and instruction, and the checks of a request.

A robot names its observation keys its own way (openpi's DROID client sends
``observation/exterior_image_1_left``, ``observation/wrist_image_left``, ``observation/joint_position``,
``prompt``). A :class:`KeyMap` says which request key feeds which input of the run; it is read from a JSON
file (:func:`load_keymap`) and checked against the run at start-up::

    {"cameras": {"observation/exterior_image_1_left": "cam_a", "observation/wrist_image_left": "cam_b"},
     "proprio": "observation/joint_position",
     "instruction": "prompt",
     "task": "task"}

``cameras`` maps a request key to one of the run's cameras (every run camera exactly once); ``proprio``
and ``instruction`` name one request key each; ``task`` (optional) names the key of the task name, which a
run with retrieval scope ``task`` needs. The default map (:func:`default_keymap`) uses the run's own camera
names, ``"proprio"`` and openpi's ``"prompt"``.

:meth:`KeyMap.observation` turns a decoded request into the policy's observation dict, refusing missing
keys, wrong shapes and dtypes, NaN or inf values; images of another size are resized the way training's
were (:func:`raea.policy.batch.resize_image`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from raea.errors import UserError, suggest
from raea.policy.batch import resize_image

MAX_IMAGE_SIDE = 4096
"""Largest image side a request may send (larger: refused before resizing)."""

MAX_INSTRUCTION_CHARS = 2000
"""Longest instruction a request may send."""

FIELDS = ("cameras", "proprio", "instruction", "task")


class RequestError(UserError):
    """A decoded request that does not fit the run (a missing key, a wrong shape, a NaN...)."""


@dataclass(frozen=True)
class KeyMap:
    """Which request key feeds which run input.

    Attributes:
        cameras: ``(request key, run camera)`` pairs, in the run's camera order.
        proprio: the request key of the proprio vector.
        instruction: the request key of the instruction string.
        task: the request key of the task name, or ``None`` (not read).
    """

    cameras: tuple[tuple[str, str], ...]
    proprio: str = "proprio"
    instruction: str = "prompt"
    task: str | None = None

    def __post_init__(self) -> None:
        keys = [k for k, _ in self.cameras] + [self.proprio, self.instruction]
        keys += [self.task] if self.task is not None else []
        dup = sorted({k for k in keys if keys.count(k) > 1})
        if dup:
            raise UserError(f"key map: request key(s) {dup} feed more than one input")
        bad = [k for k in keys if not isinstance(k, str) or not k]
        if bad:
            raise UserError(f"key map: request keys must be non-empty strings, got {bad}")

    def to_json(self) -> dict[str, Any]:
        """The map in its file format."""
        out: dict[str, Any] = {
            "cameras": dict(self.cameras),
            "proprio": self.proprio,
            "instruction": self.instruction,
        }
        if self.task is not None:
            out["task"] = self.task
        return out

    def observation(
        self, request: Any, image_hw: tuple[int, int], proprio_dim: int
    ) -> tuple[dict[str, Any], str]:
        """The policy's observation dict and the instruction of a decoded request.

        Args:
            request: the decoded msgpack message (must be a map).
            image_hw: the run's image size; images of another size are resized to it.
            proprio_dim: the embodiment's proprio size.

        Raises:
            RequestError: naming the missing key, the wrong shape, dtype or value.
        """
        if not isinstance(request, dict):
            raise RequestError(f"a request must be a msgpack map of observation keys, got {_kind(request)}")
        missing = [k for k in self.required() if k not in request]
        if missing:
            hint = "".join(suggest(k, [str(r) for r in request]) for k in missing[:1])
            raise RequestError(f"request lacks key(s) {missing}; it has {sorted(map(str, request))}.{hint}")
        images = {cam: _image(request[key], key, image_hw) for key, cam in self.cameras}
        obs: dict[str, Any] = {
            "images": images,
            "proprio": _proprio(request[self.proprio], self.proprio, proprio_dim),
        }
        instruction = request[self.instruction]
        if not isinstance(instruction, str) or not instruction.strip():
            raise RequestError(f"{self.instruction!r} must be a non-empty string, got {_kind(instruction)}")
        if len(instruction) > MAX_INSTRUCTION_CHARS:
            raise RequestError(
                f"{self.instruction!r} has {len(instruction)} characters, over {MAX_INSTRUCTION_CHARS}"
            )
        obs["instruction"] = instruction
        if self.task is not None:
            task = request[self.task]
            if not isinstance(task, str) or not task:
                raise RequestError(f"{self.task!r} must be a non-empty task name, got {_kind(task)}")
            obs["task"] = task
        return obs, instruction

    def required(self) -> list[str]:
        """The request keys every request must hold."""
        keys = [k for k, _ in self.cameras] + [self.proprio, self.instruction]
        return keys + ([self.task] if self.task is not None else [])


def default_keymap(cameras: Sequence[str], task: bool = False) -> KeyMap:
    """The run's own camera names, ``"proprio"``, ``"prompt"`` (and ``"task"`` when ``task``)."""
    return KeyMap(tuple((c, c) for c in cameras), task="task" if task else None)


def load_keymap(path: str | Path, cameras: Sequence[str]) -> KeyMap:
    """Reads a key-map JSON file and checks it against the run's ``cameras``.

    Raises:
        UserError: the file is missing or not JSON, has unknown fields, or its cameras are not exactly the
            run's (naming the unknown and the missing ones).
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"key map {str(path)!r} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"key map {str(path)!r} is not a readable JSON file ({e})") from None
    return keymap_from_json(data, cameras, where=str(path))


def keymap_from_json(data: Any, cameras: Sequence[str], where: str = "key map") -> KeyMap:
    """A :class:`KeyMap` from its JSON object, checked against the run's ``cameras`` (see :func:`load_keymap`)."""
    if not isinstance(data, Mapping):
        raise UserError(f"{where}: must be a JSON object with fields {list(FIELDS)}, got {_kind(data)}")
    unknown = sorted(set(data) - set(FIELDS))
    if unknown:
        raise UserError(f"{where}: unknown field(s) {unknown}; known: {list(FIELDS)}")
    cams = data.get("cameras", {c: c for c in cameras})
    if not isinstance(cams, Mapping) or not all(isinstance(v, str) for v in cams.values()):
        raise UserError(f"{where}: 'cameras' must map request keys to run camera names, got {cams!r}")
    named = list(cams.values())
    strange = sorted(set(named) - set(cameras))
    if strange:
        raise UserError(
            f"{where}: camera(s) {strange} are not cameras of the run, which has {list(cameras)}."
            f"{suggest(strange[0], cameras)}"
        )
    absent = [c for c in cameras if c not in named]
    twice = sorted({c for c in named if named.count(c) > 1})
    if absent or twice:
        raise UserError(
            f"{where}: every run camera must be fed by exactly one request key; "
            f"missing {absent}, fed twice {twice} (the run's cameras: {list(cameras)})"
        )
    by_cam = {v: k for k, v in cams.items()}
    for field in ("proprio", "instruction", "task"):
        value = data.get(field)
        if value is not None and not isinstance(value, str):
            raise UserError(f"{where}: {field!r} must be a request key (a string), got {value!r}")
    return KeyMap(
        tuple((by_cam[c], c) for c in cameras),
        proprio=data.get("proprio", "proprio"),
        instruction=data.get("instruction", "prompt"),
        task=data.get("task"),
    )


def _kind(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape} and dtype {value.dtype}"
    return f"a {type(value).__name__} ({value!r:.40})"


def _image(value: Any, key: str, hw: tuple[int, int]) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise RequestError(f"image {key!r} must be an (H, W, 3) uint8 array, got {_kind(value)}")
    if value.dtype != np.uint8:
        raise RequestError(f"image {key!r} must be uint8 (0-255), got dtype {value.dtype}")
    if value.ndim != 3 or value.shape[2] != 3:
        extra = " (channels first? send H, W, 3)" if value.ndim == 3 and value.shape[0] == 3 else ""
        raise RequestError(f"image {key!r} must be (H, W, 3) RGB, got shape {value.shape}{extra}")
    h, w = value.shape[:2]
    if not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE):
        raise RequestError(f"image {key!r} has size {h}x{w}; each side must be in 1..{MAX_IMAGE_SIDE}")
    return resize_image(np.ascontiguousarray(value), hw)


def _proprio(value: Any, key: str, dim: int) -> np.ndarray:
    if isinstance(value, list) and all(type(v) in (int, float) for v in value):
        value = np.asarray(value, np.float64)
    if not isinstance(value, np.ndarray):
        raise RequestError(f"proprio {key!r} must be a ({dim},) float array, got {_kind(value)}")
    if value.dtype.kind != "f":
        raise RequestError(f"proprio {key!r} must be a float array, got dtype {value.dtype}")
    if value.shape != (dim,):
        raise RequestError(f"proprio {key!r} must have shape ({dim},), got {value.shape}")
    if not np.isfinite(value).all():
        raise RequestError(f"proprio {key!r} holds NaN or inf: {value.tolist()}")
    return value.astype(np.float32)
