"""One schema for every source: episodes, their fragments, and what an embodiment's dims mean.

Paper §3.1: a retrieved policy is m = {i, o, a, p} (instruction, observation, action, proprioception).
An :class:`Episode` holds a whole demonstration; a :class:`Fragment` is a window of one, with its
action and proprio chunks padded to :data:`MAX_DIM` (the paper caps both at nine) and validity masks.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from raea.errors import UserError

MAX_DIM = 9
"""Action and proprio vectors are padded to this many dims (paper §3.3: "capped at nine")."""
STATE_VIEW = "state"
"""A pseudo-camera whose frames are the simulator's environment state vector
(``observation.environment_state``; 39-d in Meta-World): ``--cameras state`` trains, banks and runs a
policy on the state in place of images, as REGENT does. Encoded by :class:`raea.encoders.StateEncoder`."""


class SchemaError(UserError):
    """A value does not fit the schema; the message names the field and the value."""


def check_views(views: Sequence[str]) -> None:
    """Refuses :data:`STATE_VIEW` beside cameras: a policy or bank sees the state or images, not both
    (their encoders differ in size and space)."""
    if STATE_VIEW in views and len(views) > 1:
        raise SchemaError(
            f"cameras {','.join(views)}: {STATE_VIEW!r} (the environment state) cannot be combined with cameras"
        )


@dataclass(frozen=True)
class EmbodimentSpec:
    """What each action and proprio dim of one robot means.

    Attributes:
        name: embodiment name, e.g. ``"sawyer-metaworld"``.
        action_names: one name per raw action dim.
        proprio_names: one name per raw proprio dim.
        action_map: for each raw action dim, the slot (0..8) it is padded into. Required when the robot
            has more than :data:`MAX_DIM` action dims (then some raw dims map to ``-1`` = dropped, on
            purpose). ``None`` means identity.
        proprio_map: same for proprio.
    """

    name: str
    action_names: tuple[str, ...]
    proprio_names: tuple[str, ...]
    action_map: tuple[int, ...] | None = None
    proprio_map: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if not self.name:
            raise SchemaError("EmbodimentSpec.name must be a non-empty string")
        for kind, names, mapping in (
            ("action", self.action_names, self.action_map),
            ("proprio", self.proprio_names, self.proprio_map),
        ):
            if mapping is None:
                if len(names) > MAX_DIM:
                    raise SchemaError(
                        f"embodiment {self.name!r} has {len(names)} {kind} dims {list(names)}, more than "
                        f"MAX_DIM={MAX_DIM}; give an explicit {kind}_map (raw dim -> slot 0..{MAX_DIM - 1} "
                        f"or -1 to drop) instead of relying on truncation"
                    )
                continue
            if len(mapping) != len(names):
                raise SchemaError(
                    f"embodiment {self.name!r}: {kind}_map has {len(mapping)} entries but there are "
                    f"{len(names)} {kind} dims {list(names)}"
                )
            kept = [m for m in mapping if m != -1]
            bad = [m for m in kept if not 0 <= m < MAX_DIM]
            if bad:
                raise SchemaError(
                    f"embodiment {self.name!r}: {kind}_map slots {bad} are outside 0..{MAX_DIM - 1}"
                )
            if len(set(kept)) != len(kept):
                raise SchemaError(f"embodiment {self.name!r}: {kind}_map {list(mapping)} reuses a slot")

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    @property
    def proprio_dim(self) -> int:
        return len(self.proprio_names)

    def pad_action(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pads raw actions ``(..., action_dim)`` to ``(..., 9)``; returns (values, mask)."""
        return _pad(x, self.action_map, self.action_dim, f"{self.name} action")

    def pad_proprio(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pads raw proprio ``(..., proprio_dim)`` to ``(..., 9)``; returns (values, mask)."""
        return _pad(x, self.proprio_map, self.proprio_dim, f"{self.name} proprio")

    def unpad_action(self, x: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`pad_action` for the kept dims: ``(..., 9)`` -> ``(..., action_dim)``.

        Raw dims that the map drops come back as 0.
        """
        x = np.asarray(x)
        if x.shape[-1] != MAX_DIM:
            raise SchemaError(
                f"{self.name}: expected padded actions with last dim {MAX_DIM}, got shape {x.shape}"
            )
        mapping = self.action_map if self.action_map is not None else tuple(range(self.action_dim))
        out = np.zeros((*x.shape[:-1], self.action_dim), dtype=x.dtype)
        for raw, slot in enumerate(mapping):
            if slot >= 0:
                out[..., raw] = x[..., slot]
        return out

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "action_names": list(self.action_names),
            "proprio_names": list(self.proprio_names),
            "action_map": None if self.action_map is None else list(self.action_map),
            "proprio_map": None if self.proprio_map is None else list(self.proprio_map),
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> EmbodimentSpec:
        return cls(
            name=str(d["name"]),
            action_names=tuple(d["action_names"]),
            proprio_names=tuple(d["proprio_names"]),
            action_map=None if d.get("action_map") is None else tuple(int(v) for v in d["action_map"]),
            proprio_map=None if d.get("proprio_map") is None else tuple(int(v) for v in d["proprio_map"]),
        )


def _pad(
    x: np.ndarray, mapping: tuple[int, ...] | None, raw_dim: int, what: str
) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(x, dtype=np.float32)
    if x.shape[-1] != raw_dim:
        raise SchemaError(f"{what}: expected last dim {raw_dim}, got shape {x.shape}")
    slots = mapping if mapping is not None else tuple(range(raw_dim))
    out = np.zeros((*x.shape[:-1], MAX_DIM), dtype=np.float32)
    mask = np.zeros(MAX_DIM, dtype=bool)
    for raw, slot in enumerate(slots):
        if slot >= 0:
            out[..., slot] = x[..., raw]
            mask[slot] = True
    return out, mask


@dataclass
class Episode:
    """One demonstration of one robot doing one task.

    Attributes:
        source: dataset name, e.g. ``"metaworld"`` or a LeRobot repo id.
        embodiment: what the action/proprio dims mean.
        episode_id: unique within ``source`` (e.g. ``"<task>/000007"``).
        task: task name, as its suite names it.
        instructions: natural-language paraphrases of the task (at least one).
        images: camera name -> ``(T, H, W, 3)`` uint8 RGB.
        proprio: ``(T, proprio_dim)`` float32.
        actions: ``(T, action_dim)`` float32; ``actions[t]`` is taken after observing step ``t``.
        depth: optional camera name -> ``(T, H, W)`` float32 metres.
        pointcloud: optional ``(T, N, 3)`` float32 points in the world frame.
        audio: optional spoken instructions: list of (sample_rate, mono float32 waveform).
        success: optional ``(T,)`` bool, the environment's own success flag per step.
        seed: the seed that produced the episode (simulators), or ``None``.
        fps: control frequency in Hz.
    """

    source: str
    embodiment: EmbodimentSpec
    episode_id: str
    task: str
    instructions: list[str]
    images: dict[str, np.ndarray]
    proprio: np.ndarray
    actions: np.ndarray
    depth: dict[str, np.ndarray] | None = None
    pointcloud: np.ndarray | None = None
    audio: list[tuple[int, np.ndarray]] | None = None
    success: np.ndarray | None = None
    seed: int | None = None
    fps: float = 80.0
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])

    @property
    def cameras(self) -> list[str]:
        return list(self.images)

    def view(self, name: str) -> np.ndarray:
        """The frames of camera ``name``, or for :data:`STATE_VIEW` the ``(T, n)`` environment state.

        Raises:
            SchemaError: the episode has no such camera, or no stored environment state.
        """
        if name == STATE_VIEW:
            state = self.extra.get("environment_state")
            if state is None:
                raise SchemaError(
                    f"episode {self.episode_id!r} has no environment state (observation.environment_state), "
                    f"so no {STATE_VIEW!r} view"
                )
            return np.asarray(state, np.float32)
        if name not in self.images:
            raise SchemaError(f"episode {self.episode_id!r} has no camera {name!r}; it has {self.cameras}")
        return self.images[name]

    def validate(self) -> None:
        """Raises :class:`SchemaError` naming the field when shapes or dtypes disagree."""
        eid = f"episode {self.episode_id!r}"
        if not self.instructions or not all(isinstance(s, str) and s.strip() for s in self.instructions):
            raise SchemaError(
                f"{eid}: instructions must be a non-empty list of non-empty strings, got {self.instructions!r}"
            )
        a = self.actions
        if a.ndim != 2 or a.shape[1] != self.embodiment.action_dim:
            raise SchemaError(
                f"{eid}: actions must be (T, {self.embodiment.action_dim}) for embodiment "
                f"{self.embodiment.name!r}, got shape {a.shape}"
            )
        T = a.shape[0]
        if T == 0:
            raise SchemaError(f"{eid}: an episode needs at least one step")
        p = self.proprio
        if p.shape != (T, self.embodiment.proprio_dim):
            raise SchemaError(
                f"{eid}: proprio must be ({T}, {self.embodiment.proprio_dim}), got shape {p.shape}"
            )
        for cam, img in self.images.items():
            if img.dtype != np.uint8 or img.ndim != 4 or img.shape[0] != T or img.shape[3] != 3:
                raise SchemaError(
                    f"{eid}: images[{cam!r}] must be uint8 ({T}, H, W, 3), got {img.dtype} {img.shape}"
                )
        for cam, d in (self.depth or {}).items():
            if d.ndim != 3 or d.shape[0] != T:
                raise SchemaError(f"{eid}: depth[{cam!r}] must be ({T}, H, W), got {d.shape}")
        if self.pointcloud is not None and (
            self.pointcloud.ndim != 3 or self.pointcloud.shape[0] != T or self.pointcloud.shape[2] != 3
        ):
            raise SchemaError(f"{eid}: pointcloud must be ({T}, N, 3), got {self.pointcloud.shape}")
        if self.success is not None and self.success.shape != (T,):
            raise SchemaError(f"{eid}: success must be ({T},), got {self.success.shape}")


@dataclass(frozen=True)
class Fragment:
    """A window ``[start, start + length)`` of an episode: one entry m = {i, o, a, p} of the memory bank.

    Attributes:
        source, episode_id, task, embodiment: where it comes from.
        start: first step of the window in the episode.
        length: number of valid steps (``<= actions.shape[0]``; the rest is padding at the episode end).
        instruction: the instruction text used for this fragment.
        keyframe: camera name -> ``(H, W, 3)`` uint8, the observation at ``start``.
        actions: ``(L, 9)`` float32 padded actions; ``action_mask``: ``(9,)`` bool, valid dims.
        proprio: ``(L, 9)`` float32 padded proprio; ``proprio_mask``: ``(9,)`` bool.
        step_mask: ``(L,)`` bool, valid steps.
    """

    source: str
    episode_id: str
    task: str
    embodiment: str
    start: int
    length: int
    instruction: str
    keyframe: Mapping[str, np.ndarray]
    actions: np.ndarray
    action_mask: np.ndarray
    proprio: np.ndarray
    proprio_mask: np.ndarray
    step_mask: np.ndarray


def make_fragments(
    episode: Episode,
    length: int,
    stride: int,
    instruction_index: int | None = None,
    cameras: Sequence[str] | None = None,
) -> list[Fragment]:
    """Cuts an episode into fragments of ``length`` steps every ``stride`` steps.

    The last window is padded (``step_mask`` False) rather than dropped, so every step is covered.
    ``instruction_index`` picks the paraphrase (default: cycle through them by fragment number).
    """
    if length < 1 or stride < 1:
        raise SchemaError(f"fragment length and stride must be >= 1, got length={length}, stride={stride}")
    cams = list(cameras) if cameras is not None else episode.cameras
    unknown = [c for c in cams if c not in episode.images and c != STATE_VIEW]
    if unknown:
        raise SchemaError(
            f"episode {episode.episode_id!r} has no camera(s) {unknown}; it has {episode.cameras}"
        )
    views = {c: episode.view(c) for c in cams}
    acts, amask = episode.embodiment.pad_action(episode.actions)
    prop, pmask = episode.embodiment.pad_proprio(episode.proprio)
    T = episode.length
    out = []
    for n, start in enumerate(range(0, T, stride)):
        stop = min(start + length, T)
        valid = stop - start
        a = np.zeros((length, MAX_DIM), np.float32)
        p = np.zeros((length, MAX_DIM), np.float32)
        a[:valid] = acts[start:stop]
        p[:valid] = prop[start:stop]
        step_mask = np.zeros(length, bool)
        step_mask[:valid] = True
        k = instruction_index if instruction_index is not None else n % len(episode.instructions)
        out.append(
            Fragment(
                source=episode.source,
                episode_id=episode.episode_id,
                task=episode.task,
                embodiment=episode.embodiment.name,
                start=start,
                length=valid,
                instruction=episode.instructions[k],
                keyframe={c: v[start] for c, v in views.items()},
                actions=a,
                action_mask=amask.copy(),
                proprio=p,
                proprio_mask=pmask.copy(),
                step_mask=step_mask,
            )
        )
        if stop == T:
            break
    return out
