"""The policy retriever R: r(q, m) = E_Q(q)^T E_M(m), top-k with the paper's diversity rule (paper §3.2).

- Relevance: maximum inner product search between the fused query and the bank's memory vectors.
- Input modality: the query is the instruction, the observation, or both (any subset; missing modalities
  are skipped by the fusion, as in the bank).
- Diversity: a candidate is skipped when its relevance to the query exceeds ``diversity_threshold`` (a
  near-duplicate of the query) or when its memory vector's cosine with an already kept fragment exceeds it;
  the search over-fetches ``k * overfetch`` candidates and re-searches with a larger k until ``k`` survive
  or the allowed set is exhausted.
- Query dropout ("random token dropout of the query ... approximately 70% of tokens"): the query has no
  tokens here (pooled encoder vectors), so we read "tokens" as the query's feature elements: in training a
  random ``query_dropout`` fraction of each feature vector's elements is zeroed before fusion (then the
  projection re-normalises). Given already fused queries, the same is applied to the fused vector's
  elements, which are re-normalised.
- Leakage guard: include/exclude :class:`~raea.bank.filters.Filter`; training passes the query's own episode
  in ``exclude``.

The diversity threshold defaults to the paper's 0.9; what it does to retrieval precision and episode
coverage is measured in BENCHMARKS.md ("Retrieval quality").
"""

from __future__ import annotations

import json
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from raea.bank.filters import Filter
from raea.bank.index import EMPTY_SCORE
from raea.bank.manifest import BankError
from raea.bank.store import MemoryBank
from raea.encoders.fusion import observation_modality

QUERY_KEYS = ("instr_vec", "obs_vec")
MAX_K = 1024
"""The most fragments one query may ask for (a bigger k is a mistake, and costs memory and time)."""
SMALL_SUBSET = 4096
"""A filtered retrieval whose allowed set has at most this many fragments scores them all at once (the
task filter of a generalist; same results as the general path, without its re-fetching)."""


REFETCH_GROWTH = 4
"""How much longer each re-search's candidate list is than the one before."""

FEW_QUERIES = 4
"""Batches of at most this many queries (a policy's control step) start with the list one re-search
would fetch: a flat scan costs nearly the same for 128 candidates as for 32, and about half of a
policy's steps needed the second scan for the diversity rule. The rule walks the candidates in rank
order, so the longer first list keeps the same fragments."""


@dataclass(frozen=True)
class RetrieverConfig:
    """Retrieval parameters.

    Attributes:
        k: fragments returned per query.
        diversity_threshold: skip a candidate whose similarity to the query or to a kept fragment exceeds
            this (paper: 0.9); ``None`` turns the rule off (plain top-k).
        overfetch: candidates fetched per wanted result before the diversity rule.
        query_dropout: fraction of query feature elements dropped when ``training=True`` (paper: ~0.7).
    """

    k: int = 4
    diversity_threshold: float | None = 0.9
    overfetch: int = 8
    query_dropout: float = 0.7

    def __post_init__(self) -> None:
        if not 1 <= self.k <= MAX_K:
            raise BankError(f"RetrieverConfig.k must be in 1..{MAX_K}, got {self.k}")
        if not 1 <= self.overfetch <= 64:
            raise BankError(f"RetrieverConfig.overfetch must be in 1..64, got {self.overfetch}")
        if not 0.0 <= self.query_dropout < 1.0:
            raise BankError(f"RetrieverConfig.query_dropout must be in [0, 1), got {self.query_dropout}")
        if self.diversity_threshold is not None and not -1.0 <= self.diversity_threshold <= 1.0:
            raise BankError(
                f"RetrieverConfig.diversity_threshold must be in [-1, 1] or None, got {self.diversity_threshold}"
            )


def drop_elements(x: np.ndarray, rate: float, rng: np.random.Generator) -> np.ndarray:
    """Zeroes ``round(rate * d)`` randomly chosen elements of each row of ``x`` ``(B, d)`` (a copy)."""
    x = np.array(x, dtype=np.float32, copy=True)
    n_drop = int(round(rate * x.shape[1]))
    if n_drop == 0:
        return x
    cols = np.argsort(rng.random(x.shape), axis=1)[:, :n_drop]
    np.put_along_axis(x, cols, 0.0, axis=1)
    return x


def select_diverse(
    scores: np.ndarray, ids: np.ndarray, vectors: np.ndarray, k: int, threshold: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy diversity rule over one query's ranked candidates.

    Args:
        scores: ``(K,)`` relevance to the query, best first.
        ids: ``(K,)`` candidate ids (``-1`` = none).
        vectors: ``(K, dim)`` the candidates' memory vectors.
        k: results wanted.
        threshold: similarity above which a candidate is skipped; ``None`` = keep the top ``k``.

    Returns:
        the kept candidates' positions in ``ids`` (at most ``k``), and their ids.
    """
    blocked = ids < 0
    if threshold is not None:
        blocked = blocked | (scores > threshold)  # near-duplicates of the query
    kept: list[int] = []
    while len(kept) < k:
        free = np.flatnonzero(~blocked)
        if not len(free):
            break
        j = int(free[0])  # the best remaining candidate
        kept.append(j)
        blocked[j] = True
        if threshold is not None:
            blocked |= (vectors @ vectors[j]) > threshold  # near-duplicates of a kept fragment
    pos = np.asarray(kept, dtype=np.int64)
    return pos, ids[pos]


class Retriever:
    """Top-k diverse retrieval from a :class:`MemoryBank` with the encoder that built it.

    Raises:
        BankError: the encoder's identity differs from the bank's (both are named).
    """

    def __init__(self, bank: MemoryBank, encoder: Any, config: RetrieverConfig = RetrieverConfig()) -> None:
        mine = json.loads(json.dumps(encoder.identity(), sort_keys=True))
        theirs = bank.manifest["encoder"]
        if mine != theirs:
            raise BankError(
                f"encoder identity mismatch: the bank at {bank.root} was built with {theirs}, but the query "
                f"encoder is {mine}; rebuild the bank or load the bank's encoders"
            )
        self.bank, self.encoder, self.config = bank, encoder, config
        self._subsets: dict[tuple, tuple[np.ndarray, np.ndarray] | None] = {}
        self._subsets_lock = threading.Lock()  # policy sessions on several server threads share it

    def query_vectors(
        self, *, instr_vec: np.ndarray | None = None, obs_vec: np.ndarray | None = None
    ) -> np.ndarray:
        """Fused ``(B, dim)`` queries from raw cached features, with the bank's projection.

        Args:
            instr_vec: ``(B, 384)`` text-encoder vectors of the instruction (an all-zero row = absent).
            obs_vec: ``(B, 1280)`` image-encoder pooled vectors (mean over cameras; all-zero row = absent),
                or ``(B, 512)`` state vectors for a bank of the state view.
        """
        parts: dict[str, np.ndarray] = {}
        if instr_vec is not None:
            parts["text"] = self.encoder.project("text", np.asarray(instr_vec, np.float32))
        if obs_vec is not None:
            modality = observation_modality(self.encoder)
            parts[modality] = self.encoder.project(modality, np.asarray(obs_vec, np.float32))
        if not parts:
            raise ValueError("query_vectors needs instr_vec, obs_vec or both; got neither")
        rows = {k: v.shape[0] for k, v in parts.items()}
        if len(set(rows.values())) != 1:
            raise ValueError(f"instr_vec and obs_vec must have the same batch size, got {rows}")
        return np.asarray(self.encoder.fuse(parts), np.float32)

    def _training_queries(
        self, queries: np.ndarray | Mapping[str, np.ndarray], rng: np.random.Generator
    ) -> np.ndarray:
        rate = self.config.query_dropout
        if isinstance(queries, Mapping):
            dropped = {key: drop_elements(np.asarray(v), rate, rng) for key, v in queries.items()}
            return self.query_vectors(**dropped)
        q = drop_elements(np.asarray(queries), rate, rng)
        norms = np.linalg.norm(q, axis=1, keepdims=True)
        return np.where(norms > 0, q / np.maximum(norms, 1e-12), 0.0).astype(np.float32)

    def _as_queries(self, queries: np.ndarray | Mapping[str, np.ndarray]) -> np.ndarray:
        if isinstance(queries, Mapping):
            unknown = set(queries) - set(QUERY_KEYS)
            if unknown:
                raise ValueError(f"query features {sorted(unknown)} are unknown; use {QUERY_KEYS}")
            return self.query_vectors(**queries)
        q = np.asarray(queries, np.float32)
        if q.ndim != 2 or q.shape[1] != self.bank.dim:
            raise ValueError(f"queries must be (B, {self.bank.dim}) fused vectors, got shape {q.shape}")
        return q

    def retrieve(
        self,
        queries: np.ndarray | Mapping[str, np.ndarray],
        *,
        include: Filter | None = None,
        exclude: Filter | None = None,
        training: bool = False,
        rng: np.random.Generator | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Top-``k`` diverse fragments for each query.

        Args:
            queries: ``(B, dim)`` fused queries, or ``{"instr_vec": (B, 384), "obs_vec": (B, 1280)}`` raw
                features (any subset), in which case training dropout acts before fusion.
            include: only fragments matching it.
            exclude: never fragments matching it (pass the query's own episode in training).
            training: apply query dropout (needs ``rng`` for reproducibility; default a fresh generator).
            rng: random generator for the dropout.

        Returns:
            scores ``(B, k)`` float32 (inner product with the searched query, after dropout in training) and ids ``(B, k)``
            int64, best first; ``-1`` / ``-inf`` where fewer than ``k`` fragments survive.
        """
        if training and self.config.query_dropout > 0:
            q = self._training_queries(queries, rng if rng is not None else np.random.default_rng())
        else:
            q = self._as_queries(queries)
        k, thr = self.config.k, self.config.diversity_threshold
        out_s = np.full((len(q), k), EMPTY_SCORE, np.float32)
        out_i = np.full((len(q), k), -1, np.int64)
        subset = self._subset(include, exclude)
        if subset is not None:
            return self._retrieve_subset(q, *subset, out_s, out_i)
        todo = np.arange(len(q))
        fetch = k if thr is None else k * self.config.overfetch
        if thr is not None and len(q) <= FEW_QUERIES:
            fetch *= REFETCH_GROWTH  # skips the second scan (see FEW_QUERIES)
        while len(todo):
            fetch = min(fetch, max(len(self.bank), 1))
            scores, ids = self.bank.search(q[todo], fetch, include=include, exclude=exclude)
            vecs = self.bank.vectors_of(ids)
            again = []
            for row, b in enumerate(todo):
                pos, kept = select_diverse(scores[row], ids[row], vecs[row], k, thr)
                out_s[b, : len(pos)], out_i[b, : len(pos)] = scores[row, pos], kept
                exhausted = ids[row, -1] < 0 or fetch >= len(self.bank)
                if len(pos) < k and not exhausted:
                    again.append(b)
            todo, fetch = np.asarray(again, dtype=np.int64), fetch * REFETCH_GROWTH
        return out_s, out_i

    def _subset(self, include: Filter | None, exclude: Filter | None) -> tuple[np.ndarray, np.ndarray] | None:
        """The allowed rows and their vectors when the filters leave at most :data:`SMALL_SUBSET` of them
        (else ``None``); the last few filters' subsets are kept (a policy asks for one task every step)."""
        if (include is None or include.is_empty()) and (exclude is None or exclude.is_empty()):
            return None
        key = (include, exclude, len(self.bank))
        with self._subsets_lock:
            if key in self._subsets:
                return self._subsets[key]
            mask = self.bank.allowed(include, exclude)
            found = None
            if mask is not None and int(mask.sum()) <= SMALL_SUBSET:
                rows = np.flatnonzero(mask)
                found = rows, np.asarray(self.bank.vectors[rows], np.float32)
            if len(self._subsets) >= 8:
                self._subsets.pop(next(iter(self._subsets)))
            self._subsets[key] = found
        return found

    def _retrieve_subset(
        self, q: np.ndarray, rows: np.ndarray, vecs: np.ndarray, out_s: np.ndarray, out_i: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`retrieve` over a small allowed set (e.g. one task's fragments) held in memory: every
        allowed row is scored; the diversity rule walks each query's best ``k * overfetch`` candidates, and
        its whole ranking only if fewer than ``k`` of those survive."""
        if not len(rows):
            return out_s, out_i
        scores = q @ vecs.T  # (B, n)
        k, thr = self.config.k, self.config.diversity_threshold
        top = min(len(rows), k if thr is None else k * self.config.overfetch)
        part = np.argpartition(-scores, top - 1, axis=1)[:, :top] if top < len(rows) else None
        for b in range(len(q)):
            if part is None:
                ranked = np.argsort(-scores[b], kind="stable")
            else:
                ranked = part[b][np.argsort(-scores[b, part[b]], kind="stable")]
            pos, kept = select_diverse(scores[b, ranked], rows[ranked], vecs[ranked], k, thr)
            if len(pos) < k and part is not None and thr is not None:  # too few survived: the whole ranking
                ranked = np.argsort(-scores[b], kind="stable")
                pos, kept = select_diverse(scores[b, ranked], rows[ranked], vecs[ranked], k, thr)
            out_s[b, : len(pos)], out_i[b, : len(pos)] = scores[b, ranked[pos]], kept
        return out_s, out_i
