"""The retriever: diversity rule on hand-made vectors, query dropout, filters, identity refusal."""

from __future__ import annotations

import numpy as np
import pytest
from bank_synth import fake_encoder, toy_source

from raea.bank import BankError, BuildConfig, Filter, MemoryBank, Retriever, RetrieverConfig, build_bank
from raea.bank.retriever import drop_elements, select_diverse


def unit(*rows: list[float]) -> np.ndarray:
    x = np.asarray(rows, np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_diversity_rule_on_hand_made_vectors():
    # candidates, best first; a is a near-copy of the query, c duplicates b, d is distinct
    q = unit([1, 0, 0])[0]
    vecs = unit([1, 0.01, 0], [0.8, 0.6, 0], [0.8, 0.6, 0.001], [0.6, -0.8, 0], [0.5, 0, 0.866])
    scores = vecs @ q
    ids = np.array([10, 11, 12, 13, 14])
    pos, kept = select_diverse(scores, ids, vecs, k=3, threshold=0.9)
    assert kept.tolist() == [11, 13, 14]  # 10: > 0.9 to the query; 12: > 0.9 to kept 11
    _, kept = select_diverse(scores, ids, vecs, k=3, threshold=None)
    assert kept.tolist() == [10, 11, 12]  # plain top-k
    _, kept = select_diverse(scores, np.array([10, 11, -1, -1, -1]), vecs, k=3, threshold=0.9)
    assert kept.tolist() == [11]


def test_dropout_changes_query_not_shape_at_rate():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((8, 1280)).astype(np.float32)
    y = drop_elements(x, 0.7, rng)
    assert y.shape == x.shape and not np.array_equal(x, y)
    zeroed = (y == 0) & (x != 0)
    assert np.allclose(zeroed.mean(axis=1), 0.7, atol=1e-3)
    keep = y != 0
    np.testing.assert_array_equal(y[keep], x[keep])  # the rest is untouched
    assert not np.array_equal(drop_elements(x, 0.7, rng) == 0, y == 0)  # a fresh mask each call


@pytest.fixture(scope="module")
def bank(tmp_path_factory):
    root = tmp_path_factory.mktemp("bank") / "b"
    cfg = BuildConfig(fragment_length=4, stride=1, commit_every=64)
    build_bank(root, [("toy", toy_source(per_task=4, T=16))], fake_encoder(), cfg, progress=False)
    return MemoryBank.open(root)


def test_identity_mismatch_refused(bank):
    with pytest.raises(BankError, match="encoder identity mismatch") as e:
        Retriever(bank, fake_encoder(text_version="v2"))
    assert "text:fake-hash:v2" in str(e.value) and "text:fake-hash:v1" in str(e.value)
    with pytest.raises(BankError, match="mismatch"):
        Retriever(bank, fake_encoder(seed=1))  # other projection


def test_text_query_finds_its_task_and_k_survive_diversity(bank):
    r = Retriever(bank, fake_encoder(), RetrieverConfig(k=6, diversity_threshold=0.9, overfetch=1))
    enc = fake_encoder()
    instr = enc.encoders["text"].encode(["do the hammer-v3 task", "please drawer open v3"])
    scores, ids = r.retrieve({"instr_vec": instr})
    assert (ids >= 0).all()  # overfetch=1 forces re-searches; k still survive
    p = bank.payload(ids)
    assert p["task"][0, 0] == "hammer-v3" and p["task"][1, 0] == "drawer-open-v3"
    vecs = bank.vectors_of(ids)
    for b in range(2):
        sims = vecs[b] @ vecs[b].T
        assert (sims[~np.eye(6, dtype=bool)] <= 0.9 + 1e-6).all()  # kept ones are mutually diverse
        assert (scores[b] <= 0.9 + 1e-6).all() and (np.diff(scores[b]) <= 1e-6).all()
    plain = Retriever(bank, fake_encoder(), RetrieverConfig(k=6, diversity_threshold=None))
    _, pids = plain.retrieve({"instr_vec": instr})
    pv = bank.vectors_of(pids)
    pp = bank.payload(pids)
    assert (pp["task"][0] == "hammer-v3").all() and (pp["task"][1] == "drawer-open-v3").all()
    assert (pv[0] @ pv[0].T)[~np.eye(6, dtype=bool)].max() > 0.9  # without the rule: near-duplicates


def test_query_modalities_and_fused_input_agree(bank):
    r = Retriever(bank, fake_encoder(), RetrieverConfig(k=3))
    p = bank.payload(np.array([5, 40]))
    both = r.query_vectors(instr_vec=p["instr_vec"], obs_vec=p["obs_vec"])
    np.testing.assert_allclose(both, bank.vectors_of(np.array([5, 40])), atol=1e-5)  # same projection
    a = r.retrieve(both)
    b = r.retrieve({"instr_vec": p["instr_vec"], "obs_vec": p["obs_vec"]})
    np.testing.assert_array_equal(a[1], b[1])
    obs_only = r.query_vectors(obs_vec=p["obs_vec"])
    _, ids = r.retrieve(obs_only)
    assert (bank.payload(ids[:, 0])["task"] == p["task"]).all()  # the colour gives the task away
    with pytest.raises(ValueError, match="neither"):
        r.query_vectors()


def test_training_dropout_and_own_episode_exclusion(bank):
    r = Retriever(bank, fake_encoder(), RetrieverConfig(k=4))
    p = bank.payload(np.array([0, 60, 120]))  # three queries from three episodes
    feats = {"instr_vec": p["instr_vec"], "obs_vec": p["obs_vec"]}
    own = Filter(episodes=frozenset(p["episode_id"].tolist()))
    s1, i1 = r.retrieve(feats, exclude=own, training=True, rng=np.random.default_rng(1))
    s2, i2 = r.retrieve(feats, exclude=own, training=True, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(i1, i2)  # reproducible with the same rng
    s3, _ = r.retrieve(feats, exclude=own, training=True, rng=np.random.default_rng(2))
    s0, _ = r.retrieve(feats, exclude=own)
    assert not np.allclose(s1, s3) and not np.allclose(s0, s1)  # dropout changes the query
    assert i1.shape == (3, 4) and (i1 >= 0).all()
    assert not np.isin(bank.payload(i1[i1 >= 0])["episode_id"], list(own.episodes)).any()
    fused = r.query_vectors(**feats)
    _, i4 = r.retrieve(fused, training=True, rng=np.random.default_rng(3))  # dropout on fused elements
    assert i4.shape == i1.shape


def test_filters_never_leak_exhaustive(bank):
    """Every include/exclude combination over tasks and episodes: results obey the rule, and are the
    exact top-k of the allowed set when the diversity rule is off."""
    r = Retriever(bank, fake_encoder(), RetrieverConfig(k=5, diversity_threshold=None))
    task, episode = bank.column("task"), bank.column("episode_id")
    q = bank.vectors[::9]
    tasks, episodes = sorted(bank.tasks()), sorted(bank.episodes())
    for inc_t in [None, *[{t} for t in tasks], set(tasks[:2])]:
        for exc_t in [None, {tasks[0]}]:
            for exc_e in [None, set(episodes[::3])]:
                inc = Filter(tasks=inc_t) if inc_t else None
                exc = Filter(tasks=exc_t, episodes=exc_e) if (exc_t or exc_e) else None
                allowed = np.ones(len(bank), bool)
                if inc_t:
                    allowed &= np.isin(task, list(inc_t))
                if exc_t:
                    allowed &= ~np.isin(task, list(exc_t))
                if exc_e:
                    allowed &= ~np.isin(episode, list(exc_e))
                s, ids = r.retrieve(q, include=inc, exclude=exc)
                got = ids[ids >= 0]
                assert allowed[got].all(), (inc_t, exc_t, exc_e)
                assert ((ids >= 0).sum(axis=1) == min(5, allowed.sum())).all()
                truth = np.where(allowed, q @ bank.vectors[:].T, -np.inf)
                best = -np.sort(-truth, axis=1)[:, : min(5, allowed.sum())]
                np.testing.assert_allclose(s[:, : best.shape[1]], best, atol=1e-5)


def test_config_validation():
    with pytest.raises(BankError, match="query_dropout must be in \\[0, 1\\), got 1.5"):
        RetrieverConfig(query_dropout=1.5)
    with pytest.raises(BankError, match="k must be in 1..1024, got 0"):
        RetrieverConfig(k=0)
    with pytest.raises(TypeError, match="single string"):
        Filter(tasks="hammer-v3")  # type: ignore[arg-type]


@pytest.mark.parametrize("threshold", [0.9, 0.5, None])
def test_a_small_filtered_set_gives_the_general_paths_results(bank, monkeypatch, threshold):
    """The task filter's one-pass path (every allowed fragment scored at once) returns what the general
    re-fetching path returns."""
    import raea.bank.retriever as retriever_mod

    mb, enc = bank, fake_encoder()
    r = Retriever(mb, enc, RetrieverConfig(k=3, diversity_threshold=threshold, overfetch=1))
    q = np.random.default_rng(1).standard_normal((12, mb.dim)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    task = sorted(mb.tasks())[0]
    include, exclude = (
        Filter(tasks=frozenset({task})),
        Filter(episodes=frozenset({mb.column("episode_id")[0]})),
    )
    fast = r.retrieve(q, include=include, exclude=exclude)
    monkeypatch.setattr(retriever_mod, "SMALL_SUBSET", -1)
    slow = r.retrieve(q, include=include, exclude=exclude)
    np.testing.assert_allclose(fast[0], slow[0], rtol=1e-5)  # the same ranking (tied ids may differ)
    assert (fast[1] == slow[1]).mean() > 0.9
    got = fast[1] >= 0
    np.testing.assert_allclose(
        np.sum(mb.vectors_of(fast[1]) * q[:, None], axis=2)[got], fast[0][got], rtol=1e-5
    )
    assert (fast[1] >= 0).any() and set(mb.payload(fast[1][fast[1] >= 0])["task"]) == {task}


@pytest.mark.parametrize("overfetch", [1, 8])
def test_a_single_query_gets_what_it_gets_in_a_batch(bank, overfetch):
    """A few queries start with a longer candidate list than a batch does (one scan, not two): the
    diversity rule keeps the same fragments either way."""
    r = Retriever(bank, fake_encoder(), RetrieverConfig(k=6, diversity_threshold=0.9, overfetch=overfetch))
    q = np.random.default_rng(2).standard_normal((12, bank.dim)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    batch_s, batch_i = r.retrieve(q)
    for b in range(len(q)):
        one_s, one_i = r.retrieve(q[b : b + 1])
        np.testing.assert_array_equal(one_i[0], batch_i[b])
        np.testing.assert_allclose(one_s[0], batch_s[b], rtol=1e-6)
