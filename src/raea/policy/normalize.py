"""Per-embodiment normalisation of actions and proprio (paper §3.3: dims padded to nine, per robot).

Each embodiment gets a mean and a standard deviation per padded dim for actions and for proprio,
computed from demonstrations and saved beside the checkpoint (``stats.json``). Asking for an embodiment
without stats is an error (never a silent skip). Padded (invalid) dims get mean 0 and std 1, so they pass
through unchanged.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from raea.atomic import write_json_atomic
from raea.errors import UserError, suggest
from raea.schema import MAX_DIM

STD_FLOOR = 1e-2
"""Smallest std used: a dim that is (near) constant in the demos must not blow up at run time."""

KINDS = ("action", "proprio")


@dataclass(frozen=True)
class Stats:
    """Mean / std of one quantity of one embodiment in padded (9-dim) space."""

    mean: np.ndarray
    std: np.ndarray
    mask: np.ndarray
    count: int

    def __post_init__(self) -> None:
        for name in ("mean", "std", "mask"):
            if np.shape(getattr(self, name)) != (MAX_DIM,):
                raise ValueError(
                    f"Stats.{name} must have shape ({MAX_DIM},), got {np.shape(getattr(self, name))}"
                )
        if np.any(np.asarray(self.std) <= 0) or not np.all(np.isfinite(self.std)):
            raise ValueError(f"Stats.std must be positive and finite, got {np.asarray(self.std).tolist()}")

    @classmethod
    def compute(cls, values: np.ndarray, mask: np.ndarray) -> Stats:
        """Stats of ``values (n, 9)`` over rows; dims where ``mask (9,)`` is False get mean 0, std 1."""
        values = np.asarray(values, dtype=np.float64).reshape(-1, MAX_DIM)
        mask = np.asarray(mask, dtype=bool).reshape(MAX_DIM)
        if values.shape[0] == 0:
            raise ValueError("cannot compute normalisation stats from zero rows")
        if not np.all(np.isfinite(values[:, mask])):
            raise ValueError("normalisation stats: the valid dims hold NaN or inf values")
        mean = np.where(mask, values.mean(axis=0), 0.0)
        std = np.where(mask, np.maximum(values.std(axis=0), STD_FLOOR), 1.0)
        return cls(mean.astype(np.float32), std.astype(np.float32), mask, int(values.shape[0]))

    def to_dict(self) -> dict:
        return {
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "mask": self.mask.tolist(),
            "count": self.count,
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> Stats:
        return cls(
            np.asarray(d["mean"], np.float32),
            np.asarray(d["std"], np.float32),
            np.asarray(d["mask"], bool),
            int(d["count"]),
        )


RETRIEVED_KEY = "@retrieved"
"""Key in stats.json of the stats that normalise retrieved fragments (not an embodiment name)."""


class Normalizer:
    """Holds :class:`Stats` for ``("action" | "proprio", embodiment)`` and applies them.

    A normaliser may also carry separate stats for retrieved fragments (:meth:`retrieved`): the bank's
    own statistics. A few target demos can hold a (near) constant dimension, e.g. the gripper command of
    drawer-open is always -1; normalising other tasks' fragments with those stats (std floored at
    ``STD_FLOOR``) would turn their gripper values into ±200. Each source is normalised with its own stats.
    """

    def __init__(
        self,
        stats: Mapping[str, Mapping[str, Stats]],
        retrieved: Mapping[str, Mapping[str, Stats]] | None = None,
    ) -> None:
        """Args: stats: embodiment name -> {"action": Stats, "proprio": Stats}; retrieved: the same for
        retrieved fragments (``None``: retrieved fragments use ``stats``)."""
        for emb, per_kind in {**stats, **(retrieved or {})}.items():
            missing = [k for k in KINDS if k not in per_kind]
            if missing:
                raise ValueError(f"normalisation stats for embodiment {emb!r} lack {missing}")
        self.stats: dict[str, dict[str, Stats]] = {e: dict(v) for e, v in stats.items()}
        self.retrieved_stats = {e: dict(v) for e, v in retrieved.items()} if retrieved is not None else None

    def retrieved(self) -> Normalizer:
        """The normaliser of retrieved fragments: the bank's stats if this one carries them, else itself."""
        return Normalizer(self.retrieved_stats) if self.retrieved_stats is not None else self

    @property
    def embodiments(self) -> list[str]:
        return sorted(self.stats)

    def get(self, kind: str, embodiment: str) -> Stats:
        """The stats of ``kind`` for ``embodiment``; a missing embodiment is a ``KeyError`` naming it."""
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {list(KINDS)}, got {kind!r}")
        if embodiment not in self.stats:
            raise UserError(
                f"no normalisation stats for embodiment {embodiment!r}; stats exist for {self.embodiments}."
                f"{suggest(embodiment, self.embodiments)}"
            )
        return self.stats[embodiment][kind]

    def _vectors(self, kind: str, embodiments: Iterable[str]) -> tuple[np.ndarray, np.ndarray]:
        names = list(embodiments)
        cache = {e: self.get(kind, e) for e in set(names)}
        mean = np.stack([cache[e].mean for e in names]) if names else np.zeros((0, MAX_DIM), np.float32)
        std = np.stack([cache[e].std for e in names]) if names else np.ones((0, MAX_DIM), np.float32)
        return mean, std

    def normalize(self, kind: str, x: np.ndarray, embodiment: str | np.ndarray) -> np.ndarray:
        """``(x - mean) / std`` of padded ``x (..., 9)``.

        ``embodiment`` is one name, or an array of names with the shape of ``x``'s leading axes up to
        some depth (e.g. ``(B, k)`` for ``x (B, k, L, 9)``); rows are broadcast over the remaining axes.
        """
        mean, std = self._broadcast(kind, x, embodiment)
        return ((np.asarray(x, np.float32) - mean) / std).astype(np.float32)

    def denormalize(self, kind: str, x: np.ndarray, embodiment: str | np.ndarray) -> np.ndarray:
        """Inverse of :meth:`normalize`."""
        mean, std = self._broadcast(kind, x, embodiment)
        return (np.asarray(x, np.float32) * std + mean).astype(np.float32)

    def _broadcast(
        self, kind: str, x: np.ndarray, embodiment: str | np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x)
        if x.shape[-1] != MAX_DIM:
            raise ValueError(f"expected padded {kind} with last dim {MAX_DIM}, got shape {x.shape}")
        if isinstance(embodiment, str):
            s = self.get(kind, embodiment)
            return s.mean, s.std
        names = np.asarray(embodiment)
        if x.shape[: names.ndim] != names.shape:
            raise ValueError(f"embodiment array shape {names.shape} does not lead {kind} shape {x.shape}")
        mean, std = self._vectors(kind, names.reshape(-1).tolist())
        extra = (1,) * (x.ndim - names.ndim - 1)
        shape = (*names.shape, *extra, MAX_DIM)
        return mean.reshape(shape), std.reshape(shape)

    def to_dict(self) -> dict:
        def dump(stats: Mapping[str, Mapping[str, Stats]]) -> dict:
            return {e: {k: s.to_dict() for k, s in per.items()} for e, per in sorted(stats.items())}

        out = dump(self.stats)
        if self.retrieved_stats is not None:
            out[RETRIEVED_KEY] = dump(self.retrieved_stats)
        return out

    @classmethod
    def from_dict(cls, d: Mapping) -> Normalizer:
        def load(stats: Mapping) -> dict[str, dict[str, Stats]]:
            return {e: {k: Stats.from_dict(s) for k, s in per.items()} for e, per in stats.items()}

        main = {e: v for e, v in d.items() if e != RETRIEVED_KEY}
        return cls(load(main), load(d[RETRIEVED_KEY]) if RETRIEVED_KEY in d else None)

    def merged(self, other: Normalizer) -> Normalizer:
        """Union of two normalisers; ``self`` wins for embodiments both hold (retrieved stats likewise)."""
        if self.retrieved_stats is None and other.retrieved_stats is None:
            retrieved = None
        else:
            retrieved = {**other.retrieved().stats, **self.retrieved().stats}
        return Normalizer({**other.stats, **self.stats}, retrieved)

    def save(self, path: str | Path) -> None:
        """Writes JSON atomically."""
        write_json_atomic(Path(path), self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> Normalizer:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"normalisation stats file {str(path)!r} does not exist")
        return cls.from_dict(json.loads(path.read_text()))


def compute_normalizer(groups: Mapping[str, Mapping[str, tuple[np.ndarray, np.ndarray]]]) -> Normalizer:
    """Builds a :class:`Normalizer` from raw padded arrays.

    Args:
        groups: embodiment -> {"action": (values (n, 9), mask (9,)), "proprio": (values, mask)}.
    """
    return Normalizer({e: {k: Stats.compute(*per[k]) for k in KINDS} for e, per in groups.items()})
