"""Maximum inner product search over the memory bank's vectors (paper §3.2, "Maximum Inner Product Search").

The bank's memory vectors are L2-normalised, so inner product is cosine similarity. Small banks use an exact
``faiss.IndexFlatIP``; above :attr:`IndexConfig.flat_threshold` rows an approximate index (IVF-Flat by
default, HNSW as the alternative) is built (the trade-offs are measured in BENCHMARKS.md, "Vector index").

Filtering (faiss has no metadata filter) is done with an ``IDSelectorBitmap`` passed to the search, a
post-filter that drops any id outside the allowed set (so nothing can leak even if the index misbehaves),
and an exact fallback over the allowed rows when the allowed set is small or the approximate search came
back short.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import faiss
import numpy as np

from raea.atomic import atomic_path

INDEX_KINDS = ("auto", "flat", "hnsw", "ivf")
EMPTY_SCORE = -np.inf
"""Score reported next to id ``-1`` (fewer than ``k`` results)."""


@dataclass(frozen=True)
class IndexConfig:
    """How the bank's FAISS index is built and searched.

    Attributes:
        kind: ``"auto"`` (flat below ``flat_threshold`` rows, else ``ann_kind``), ``"flat"``, ``"ivf"``
            or ``"hnsw"``.
        flat_threshold: row count from which ``"auto"`` switches to the approximate index.
        ann_kind: the approximate index ``"auto"`` uses above the threshold (``"hnsw"`` or ``"ivf"``).
        hnsw_m: HNSW graph degree.
        hnsw_ef_construction: HNSW build-time beam width.
        hnsw_ef_search: HNSW search-time beam width.
        ivf_nlist: IVF cells; ``None`` = ``sqrt(N)``.
        ivf_train_per_cell: training points per IVF cell (k-means cost grows with it; faiss needs >= 39).
        ivf_nprobe: IVF cells visited per query.
        exact_subset_max: a filtered search whose allowed set has at most this many rows is answered exactly
            over those rows instead of through the approximate index.
    """

    kind: str = "auto"
    flat_threshold: int = 20_000  # exact search stays near 4 ms per single query up to here
    ann_kind: str = "ivf"  # at 1M: recall@10 1.0 at p50 0.64 ms; HNSW missed the recall aim
    hnsw_m: int = 32
    hnsw_ef_construction: int = 40
    hnsw_ef_search: int = 64
    ivf_nlist: int | None = None
    ivf_train_per_cell: int = 64
    ivf_nprobe: int = 4
    exact_subset_max: int = 20_000

    def __post_init__(self) -> None:
        if self.kind not in INDEX_KINDS:
            raise ValueError(f"IndexConfig.kind must be one of {INDEX_KINDS}, got {self.kind!r}")
        if self.ann_kind not in ("hnsw", "ivf"):
            raise ValueError(f"IndexConfig.ann_kind must be 'hnsw' or 'ivf', got {self.ann_kind!r}")
        for name in ("flat_threshold", "hnsw_m", "hnsw_ef_construction", "hnsw_ef_search", "ivf_nprobe"):
            if getattr(self, name) < 1:
                raise ValueError(f"IndexConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.ivf_train_per_cell < 39:
            raise ValueError(
                f"IndexConfig.ivf_train_per_cell must be >= 39 (faiss), got {self.ivf_train_per_cell}"
            )
        if self.ivf_nlist is not None and self.ivf_nlist < 1:
            raise ValueError(f"IndexConfig.ivf_nlist must be >= 1 or None, got {self.ivf_nlist}")
        if self.exact_subset_max < 0:
            raise ValueError(f"IndexConfig.exact_subset_max must be >= 0, got {self.exact_subset_max}")

    def resolve_kind(self, n: int) -> str:
        """The concrete index kind for a bank of ``n`` rows."""
        if self.kind != "auto":
            return self.kind
        return "flat" if n < self.flat_threshold else self.ann_kind

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def _as_queries(queries: np.ndarray, dim: int) -> np.ndarray:
    q = np.ascontiguousarray(np.asarray(queries, dtype=np.float32))
    if q.ndim != 2 or q.shape[1] != dim:
        raise ValueError(f"queries must have shape (B, {dim}), got {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError("queries contain NaN or inf values")
    return q


def exact_search(
    vectors: np.ndarray, queries: np.ndarray, k: int, rows: np.ndarray | None = None, chunk: int = 65_536
) -> tuple[np.ndarray, np.ndarray]:
    """Exact top-``k`` inner product search, chunked so memory stays bounded.

    Args:
        vectors: ``(N, d)`` float32 (may be a memory map).
        queries: ``(B, d)`` float32.
        k: results per query.
        rows: optional sorted int64 subset of row ids to search; ``None`` = all rows.
        chunk: rows scored at a time.

    Returns:
        scores ``(B, k)`` float32 and ids ``(B, k)`` int64 (global row ids), best first; ``-1`` /
        ``-inf`` where fewer than ``k`` rows exist.
    """
    q = _as_queries(queries, vectors.shape[1])
    n = vectors.shape[0] if rows is None else len(rows)
    best_s = np.full((q.shape[0], k), EMPTY_SCORE, np.float32)
    best_i = np.full((q.shape[0], k), -1, np.int64)
    for lo in range(0, n, chunk):
        ids = np.arange(lo, min(lo + chunk, n), dtype=np.int64) if rows is None else rows[lo : lo + chunk]
        block = np.asarray(vectors[ids[0] : ids[-1] + 1] if rows is None else vectors[ids], np.float32)
        scores = q @ block.T  # (B, c)
        cand = np.broadcast_to(ids, scores.shape)
        if scores.shape[1] > k:  # keep the chunk's top k before the (small) merge
            part = np.argpartition(-scores, k - 1, axis=1)[:, :k]
            scores, cand = np.take_along_axis(scores, part, axis=1), np.take_along_axis(cand, part, axis=1)
        best_s, best_i = _merge(best_s, best_i, scores, cand, k)
    best_i[~np.isfinite(best_s)] = -1
    return best_s, best_i


def build_index(vectors: np.ndarray, config: IndexConfig, kind: str | None = None) -> faiss.Index:
    """Builds a FAISS inner-product index over all rows of ``vectors`` (row i gets id i)."""
    n, d = vectors.shape
    kind = kind or config.resolve_kind(n)
    if kind == "flat":
        index: faiss.Index = faiss.IndexFlatIP(d)
    elif kind == "hnsw":
        index = faiss.IndexHNSWFlat(d, config.hnsw_m, faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efConstruction = config.hnsw_ef_construction
    elif kind == "ivf":
        nlist = config.ivf_nlist or max(1, int(np.sqrt(max(n, 1))))
        nlist = min(nlist, max(1, n // 39))  # faiss wants >= 39 training points per centroid
        quantizer = faiss.IndexFlatIP(d)
        index = faiss.IndexIVFFlat(quantizer, d, nlist, faiss.METRIC_INNER_PRODUCT)
        m = config.ivf_train_per_cell * nlist
        sample = vectors if n <= m else vectors[np.linspace(0, n - 1, m).astype(np.int64)]
        index.train(np.ascontiguousarray(sample, dtype=np.float32))
    else:
        raise ValueError(f"unknown index kind {kind!r}; expected one of {INDEX_KINDS[1:]}")
    add_rows(index, vectors, 0)
    return index


def add_rows(index: faiss.Index, vectors: np.ndarray, start: int, chunk: int = 100_000) -> None:
    """Adds ``vectors[start:]`` to ``index`` in chunks (ids are implicit: the index's next row numbers)."""
    assert index.ntotal == start, f"index holds {index.ntotal} rows, expected {start}"
    for lo in range(start, vectors.shape[0], chunk):
        index.add(np.ascontiguousarray(vectors[lo : lo + chunk], dtype=np.float32))


def index_kind(index: faiss.Index) -> str:
    """``"flat"``, ``"hnsw"`` or ``"ivf"`` for an index made by :func:`build_index`."""
    if isinstance(index, faiss.IndexHNSW):
        return "hnsw"
    if isinstance(index, faiss.IndexIVF):
        return "ivf"
    return "flat"


def _search_params(
    index: faiss.Index, config: IndexConfig, sel: faiss.IDSelector | None
) -> faiss.SearchParameters:
    kind = index_kind(index)
    params: faiss.SearchParameters
    if kind == "hnsw":
        hnsw = faiss.SearchParametersHNSW()
        hnsw.efSearch = config.hnsw_ef_search
        params = hnsw
    elif kind == "ivf":
        ivf = faiss.SearchParametersIVF()
        ivf.nprobe = config.ivf_nprobe
        params = ivf
    else:
        params = faiss.SearchParameters()
    if sel is not None:
        params.sel = sel
    return params


def search(
    index: faiss.Index,
    vectors: np.ndarray,
    queries: np.ndarray,
    k: int,
    config: IndexConfig,
    allowed: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Top-``k`` search over the rows of ``vectors``, restricted to ``allowed``.

    Rows ``[index.ntotal, N)`` (appended but not yet indexed) are searched exactly and merged in.

    Args:
        index: a FAISS index over the first ``index.ntotal`` rows of ``vectors``.
        vectors: ``(N, d)`` float32 memory vectors.
        queries: ``(B, d)`` float32.
        k: results per query (>= 1).
        config: search-time parameters.
        allowed: optional ``(N,)`` bool mask; rows where it is False are never returned.

    Returns:
        scores ``(B, k)`` float32, ids ``(B, k)`` int64; ``-1`` / ``-inf`` where fewer than ``k`` allowed rows.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    n = vectors.shape[0]
    q = _as_queries(queries, vectors.shape[1])
    if allowed is not None and allowed.shape != (n,):
        raise ValueError(f"allowed mask must have shape ({n},), got {allowed.shape}")
    n_allowed = n if allowed is None else int(allowed.sum())
    want = min(k, n_allowed)
    if allowed is not None and (n_allowed <= config.exact_subset_max or index_kind(index) == "flat"):
        return exact_search(vectors, q, k, rows=np.flatnonzero(allowed).astype(np.int64))
    scores, ids = _index_search(index, q, k, config, allowed)
    if index.ntotal < n:  # un-indexed tail: exact, then merge
        tail = np.arange(index.ntotal, n, dtype=np.int64)
        if allowed is not None:
            tail = tail[allowed[tail]]
        ts, ti = exact_search(vectors, q, k, rows=tail)
        scores, ids = _merge(scores, ids, ts, ti, k)
    short = (ids >= 0).sum(axis=1) < want
    if short.any():  # the approximate index came back short: answer those queries exactly
        rows = None if allowed is None else np.flatnonzero(allowed).astype(np.int64)
        es, ei = exact_search(vectors, q[short], k, rows=rows)
        scores[short], ids[short] = es, ei
    return scores, ids


def _index_search(
    index: faiss.Index, q: np.ndarray, k: int, config: IndexConfig, allowed: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    sel = None
    if allowed is not None:
        bits = np.packbits(allowed[: index.ntotal], bitorder="little")
        sel = faiss.IDSelectorBitmap(index.ntotal, faiss.swig_ptr(bits))
    params = _search_params(index, config, sel)
    scores, ids = index.search(q, k, params=params)
    ids = ids.astype(np.int64)
    scores = scores.astype(np.float32)
    if allowed is not None:  # post-filter: nothing outside the allowed set may leave this function
        bad = (ids >= 0) & ~allowed[np.clip(ids, 0, None)]
        ids[bad] = -1
    ids[ids < 0] = -1
    scores[ids < 0] = EMPTY_SCORE
    order = np.argsort(-scores, axis=1, kind="stable")
    return np.take_along_axis(scores, order, axis=1), np.take_along_axis(ids, order, axis=1)


def _merge(
    s1: np.ndarray, i1: np.ndarray, s2: np.ndarray, i2: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    s = np.concatenate([s1, s2], axis=1)
    i = np.concatenate([i1, i2], axis=1)
    top = np.argsort(-s, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(s, top, axis=1), np.take_along_axis(i, top, axis=1)


def tune_search(
    index: faiss.Index, vectors: np.ndarray, config: IndexConfig, target: float = 0.95, sample: int = 256
) -> tuple[IndexConfig, float]:
    """Raises ``ivf_nprobe`` / ``hnsw_ef_search`` (doubling) until recall@10 against exact search reaches
    ``target`` on ``sample`` of the bank's own rows used as queries (how clustered a bank is decides what an
    approximate index needs: the same nprobe gave recall 1.0 on tight and 0.49 on loose clusters).

    Returns:
        the config to search with, and the recall@10 it measured.
    """
    kind = index_kind(index)
    n = index.ntotal
    if kind == "flat" or n == 0:
        return config, 1.0
    rows = np.random.default_rng(0).choice(n, size=min(sample, n), replace=False)
    q = np.ascontiguousarray(vectors[np.sort(rows)], dtype=np.float32)
    truth = exact_search(vectors[:n], q, 10)[1]
    field, limit = (
        ("ivf_nprobe", int(faiss.extract_index_ivf(index).nlist))
        if kind == "ivf"
        else ("hnsw_ef_search", 4096)
    )
    value = getattr(config, field)
    while True:
        cfg = replace(config, **{field: value})
        got = _index_search(index, q, 10, cfg, None)[1]
        recall = float(np.mean([len(set(a) & set(b) - {-1}) / 10 for a, b in zip(got, truth, strict=True)]))
        if recall >= target or value >= limit:
            return cfg, recall
        value = min(2 * value, limit)


def build_tuned(
    vectors: np.ndarray, config: IndexConfig, kind: str
) -> tuple[faiss.Index, IndexConfig, float]:
    """Builds a ``kind`` index and tunes its search width (:func:`tune_search`).

    With ``config.kind == "auto"``, an IVF index that needs more than 1/16 of its cells to reach the target
    recall (diffuse data, where IVF degenerates towards exhaustive search: nprobe 256
    of 316 cells, p50 14.6 ms, on loose clusters at 100k) is replaced by HNSW, which stays sub-millisecond
    there (recall 0.95 at efSearch 64, p50 0.54 ms).

    Returns:
        the index, the tuned search config and the recall@10 it measured.
    """
    index = build_index(vectors, config, kind=kind)
    tuned, recall = tune_search(index, vectors, config)
    if config.kind == "auto" and kind == "ivf":
        nlist = int(faiss.extract_index_ivf(index).nlist)
        if tuned.ivf_nprobe > max(config.ivf_nprobe, nlist // 16):
            index = build_index(vectors, config, kind="hnsw")
            tuned, recall = tune_search(index, vectors, config)
    return index, tuned, recall


def save_index(index: faiss.Index, path: Path) -> None:
    """Writes ``index`` to ``path`` atomically (temp file in the same folder, then ``os.replace``)."""
    with atomic_path(path) as tmp:
        faiss.write_index(index, str(tmp))


def load_index(path: Path, mmap: bool = False) -> faiss.Index:
    """Reads an index written by :func:`save_index` (``mmap=True`` maps it read-only)."""
    flags = faiss.IO_FLAG_MMAP | faiss.IO_FLAG_READ_ONLY if mmap else 0
    return faiss.read_index(str(path), flags)
