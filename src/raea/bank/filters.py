"""Include/exclude filters over the memory bank's fragments: the leakage guard (paper §3.2, §4).

The evaluation never lets the bank return fragments of the evaluated tasks, and training excludes the
query's own episode; both are expressed as a :class:`Filter` and turned into a boolean row mask here.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields

import numpy as np

from raea.bank.manifest import BankError
from raea.errors import suggest

FILTER_FIELDS = ("sources", "tasks", "embodiments", "episodes", "episode_keys")
_COLUMN = {
    "sources": "source",
    "tasks": "task",
    "embodiments": "embodiment",
    "episodes": "episode_id",
    "episode_keys": "episode_key",
}


def _as_names(name: str, value: object) -> frozenset[str] | None:
    if value is None:
        return None
    if isinstance(value, str):
        raise TypeError(
            f"Filter.{name} must be a set of names, not the single string {value!r}; use {{{value!r}}}"
        )
    if not isinstance(value, Iterable):
        raise TypeError(f"Filter.{name} must be an iterable of str or None, got {type(value).__name__}")
    names = frozenset(value)
    bad = [v for v in names if not isinstance(v, str)]
    if bad:
        raise TypeError(f"Filter.{name} must hold str names, got {bad[:3]!r}")
    return names


@dataclass(frozen=True)
class Filter:
    """A constraint on which fragments may be returned; a field left ``None`` constrains nothing.

    As ``include``, a fragment must match every given field; as ``exclude``, a fragment matching ANY given
    field is removed. ``episodes`` holds ``Episode.episode_id`` values; ``episode_keys`` holds episodes'
    content identities (:meth:`raea.datasets.EpisodeSource.episode_key`), which no two episodes share.
    """

    sources: frozenset[str] | None = None
    tasks: frozenset[str] | None = None
    embodiments: frozenset[str] | None = None
    episodes: frozenset[str] | None = None
    episode_keys: frozenset[str] | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, _as_names(f.name, getattr(self, f.name)))

    def is_empty(self) -> bool:
        return all(getattr(self, name) is None for name in FILTER_FIELDS)


class Categorical:
    """A string column stored as integer codes, for fast set-membership masks."""

    def __init__(self, values: np.ndarray) -> None:
        uniq, codes = np.unique(np.asarray(values, dtype=object).astype(str), return_inverse=True)
        self.categories: list[str] = [str(u) for u in uniq]
        self.lookup = {c: i for i, c in enumerate(self.categories)}
        self.codes = codes.astype(np.int64)

    def isin(self, names: frozenset[str]) -> np.ndarray:
        wanted = np.asarray([self.lookup[n] for n in names if n in self.lookup], dtype=np.int64)
        return np.isin(self.codes, wanted)

    def values(self) -> np.ndarray:
        return np.asarray(self.categories, dtype=object)[self.codes]


def _unknown_error(field: str, names: Iterable[str], known: list[str]) -> BankError:
    parts = [f"{n!r}.{suggest(n, known)}" for n in sorted(names)]
    return BankError(f"include filter names {field} not in the bank: {' '.join(parts)}")


def allowed_mask(
    columns: Mapping[str, Categorical], n: int, include: Filter | None, exclude: Filter | None
) -> np.ndarray | None:
    """Boolean ``(n,)`` mask of rows that pass ``include`` and not ``exclude``; ``None`` when unfiltered.

    Raises:
        BankError: an ``include`` name that no fragment carries (with close matches); exclusions of names
            the bank does not hold are fine (nothing to remove).
    """
    if (include is None or include.is_empty()) and (exclude is None or exclude.is_empty()):
        return None
    mask = np.ones(n, dtype=bool)
    for name in FILTER_FIELDS:
        col = columns[_COLUMN[name]]
        inc = None if include is None else getattr(include, name)
        if inc is not None:
            missing = [v for v in inc if v not in col.lookup]
            if missing:
                raise _unknown_error(name, missing, col.categories)
            mask &= col.isin(inc)
        exc = None if exclude is None else getattr(exclude, name)
        if exc:
            mask &= ~col.isin(exc)
    return mask
