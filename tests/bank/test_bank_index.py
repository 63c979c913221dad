"""The FAISS index against exact ground truth; filtered search never leaks."""

from __future__ import annotations

import numpy as np
import pytest

from raea.bank.index import (
    IndexConfig,
    build_index,
    build_tuned,
    exact_search,
    index_kind,
    load_index,
    save_index,
    search,
    tune_search,
)


def clustered(n: int, d: int = 32, centres: int = 50, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    c = rng.standard_normal((centres, d))
    x = c[rng.integers(0, centres, n)] + 0.5 * rng.standard_normal((n, d))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def brute(x: np.ndarray, q: np.ndarray, k: int, allowed: np.ndarray | None = None) -> np.ndarray:
    s = q @ x.T
    if allowed is not None:
        s[:, ~allowed] = -np.inf
    return np.argsort(-s, axis=1, kind="stable")[:, :k]


def test_exact_search_matches_brute_force_and_pads():
    x = clustered(1000)
    q = clustered(20, seed=1)
    s, i = exact_search(x, q, 10, chunk=128)  # several chunks
    np.testing.assert_array_equal(np.sort(i, axis=1), np.sort(brute(x, q, 10), axis=1))
    np.testing.assert_allclose(s, np.take_along_axis(q @ x.T, i, axis=1), rtol=1e-5)
    assert (np.diff(s, axis=1) <= 1e-6).all()
    s, i = exact_search(x[:3], q, 5)
    assert (i[:, 3:] == -1).all() and np.isneginf(s[:, 3:]).all() and (i[:, :3] >= 0).all()


@pytest.mark.parametrize("keep", [0.3, 0.999])
def test_exact_search_over_row_subset(keep):
    x, q = clustered(1000), clustered(20, seed=1)
    allowed = np.random.default_rng(3).random(1000) < keep
    allowed[:4] = False  # the first chunk's best rows may be excluded
    s, i = exact_search(x, q, 10, rows=np.flatnonzero(allowed).astype(np.int64), chunk=128)
    np.testing.assert_array_equal(i, brute(x, q, 10, allowed))
    np.testing.assert_allclose(s, np.take_along_axis(q @ x.T, i, axis=1), rtol=1e-5)


@pytest.mark.parametrize("kind", ["hnsw", "ivf"])
def test_approximate_recall_at_10_against_exact(kind):
    data = clustered(10_200, d=64, centres=100)  # queries: held-out points of the same mixture
    x, q = data[:10_000], data[10_000:]
    cfg = IndexConfig(kind=kind, hnsw_ef_search=64, ivf_nprobe=8)
    index = build_index(x, cfg)
    _, got = search(index, x, q, 10, cfg)
    truth = exact_search(x, q, 10)[1]
    recall = np.mean([len(set(a) & set(b)) / 10 for a, b in zip(got, truth, strict=True)])
    assert recall >= 0.95, f"{kind} recall@10 = {recall:.3f}"


def test_flat_index_is_exact():
    x, q = clustered(3000), clustered(50, seed=2)
    cfg = IndexConfig(kind="flat")
    _, got = search(build_index(x, cfg), x, q, 10, cfg)
    np.testing.assert_array_equal(np.sort(got, axis=1), np.sort(brute(x, q, 10), axis=1))


@pytest.mark.parametrize("kind", ["flat", "hnsw", "ivf"])
def test_filtered_search_never_leaks(kind):
    """Every mask shape (tiny, sparse, dense, empty), exact fallback and approximate path alike."""
    rng = np.random.default_rng(3)
    x, q = clustered(4000), clustered(30, seed=4)
    index = build_index(x, IndexConfig(kind=kind))
    for exact_max in (0, 10**9):  # force the approximate path, then the exact-subset path
        cfg = IndexConfig(kind=kind, exact_subset_max=exact_max, hnsw_ef_search=64, ivf_nprobe=8)
        for frac in (0.0, 0.001, 0.01, 0.2, 0.9, 1.0):
            allowed = rng.random(len(x)) < frac
            s, i = search(index, x, q, 10, cfg, allowed=allowed)
            got = i[i >= 0]
            assert allowed[got].all(), f"{kind} frac={frac}: leaked ids {got[~allowed[got]][:5]}"
            want = min(10, int(allowed.sum()))
            assert ((i >= 0).sum(axis=1) == want).all(), f"{kind} frac={frac}: short results"
            if exact_max:  # exact path: the exact answer
                np.testing.assert_array_equal(
                    np.sort(i[:, :want], 1), np.sort(brute(x, q, 10, allowed)[:, :want], 1)
                )


def test_unindexed_tail_is_searched_and_filtered():
    x, q = clustered(2000), clustered(10, seed=6)
    cfg = IndexConfig(kind="hnsw", exact_subset_max=0)
    index = build_index(x[:1500], cfg)  # rows 1500.. were appended after the index was built
    q = np.concatenate([q, x[1700:1703]])  # these queries' best match lives in the tail
    _, i = search(index, x, q, 5, cfg)
    assert list(i[-3:, 0]) == [1700, 1701, 1702]
    allowed = np.ones(len(x), bool)
    allowed[1700:1703] = False
    _, i = search(index, x, q, 5, cfg, allowed=allowed)
    assert not np.isin(i, [1700, 1701, 1702]).any()


@pytest.mark.parametrize("kind", ["flat", "hnsw", "ivf"])
def test_save_load_identical_results(tmp_path, kind):
    x, q = clustered(3000), clustered(20, seed=8)
    cfg = IndexConfig(kind=kind)
    index = build_index(x, cfg)
    save_index(index, tmp_path / "i.faiss")
    again = load_index(tmp_path / "i.faiss")
    a, b = search(index, x, q, 10, cfg), search(again, x, q, 10, cfg)
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[0], b[0])
    assert not list(tmp_path.glob("*.tmp"))


def test_config_validation_and_auto_kind():
    assert IndexConfig(flat_threshold=100).resolve_kind(99) == "flat"
    assert IndexConfig(flat_threshold=100).resolve_kind(100) == "ivf"
    assert IndexConfig(flat_threshold=100, ann_kind="hnsw").resolve_kind(100) == "hnsw"
    with pytest.raises(ValueError, match="'hsnw'"):
        IndexConfig(kind="hsnw")
    with pytest.raises(ValueError, match="ivf_nprobe"):
        IndexConfig(ivf_nprobe=0)
    x = clustered(10)
    with pytest.raises(ValueError, match=r"\(B, 32\)"):
        search(build_index(x, IndexConfig(kind="flat")), x, np.zeros((2, 5), np.float32), 3, IndexConfig())


@pytest.mark.parametrize("kind", ["ivf", "hnsw"])
def test_tune_search_reaches_target_recall_on_loose_clusters(kind):
    rng = np.random.default_rng(9)
    c = rng.standard_normal((40, 32))
    x = c[rng.integers(0, 40, 8000)] + 1.5 * rng.standard_normal((8000, 32))  # loose clusters: hard for IVF
    x = (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)
    cfg = IndexConfig(kind=kind, ivf_nprobe=1, hnsw_ef_search=4)
    index = build_index(x, cfg)
    tuned, recall = tune_search(index, x, cfg, target=0.95)
    assert recall >= 0.95
    if kind == "ivf":  # one cell of loose clusters misses neighbours: it had to search wider
        assert tuned.ivf_nprobe > cfg.ivf_nprobe
    q = x[rng.choice(8000, 100, replace=False)] + 0.01
    truth = exact_search(x, q, 10)[1]
    _, got = search(index, x, q, 10, tuned)
    assert np.mean([len(set(a) & set(b)) / 10 for a, b in zip(got, truth, strict=True)]) >= 0.9


def test_auto_falls_back_to_hnsw_when_ivf_degenerates():
    rng = np.random.default_rng(10)
    tight = clustered(8000, d=32, centres=40)
    c = rng.standard_normal((40, 32))
    loose = c[rng.integers(0, 40, 8000)] + 3.0 * rng.standard_normal((8000, 32))
    loose = (loose / np.linalg.norm(loose, axis=1, keepdims=True)).astype(np.float32)
    cfg = IndexConfig(flat_threshold=100)
    index, tuned, recall = build_tuned(tight, cfg, "ivf")
    assert index_kind(index) == "ivf" and recall >= 0.95
    index, tuned, recall = build_tuned(loose, cfg, "ivf")
    assert index_kind(index) == "hnsw" and recall >= 0.95
