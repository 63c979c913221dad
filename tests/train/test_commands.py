"""`raea train` end to end on a tiny LeRobot dataset and bank (stand-in encoders), and the data pipeline."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from train_synth import CAMS, EMB, build_toy_bank, fake_encoder, make_episode, train_cmd, write_demos

from raea.bank import MemoryBank, Retriever, RetrieverConfig
from raea.datasets import LeRobotDataset
from raea.errors import UserError
from raea.policy.batch import gather_retrieved
from raea.policy.configuration_raea import RAEAConfig
from raea.policy.policy import RAEAPolicy
from raea.train.batches import DemoBatchSource
from raea.train.commands import TrainCmd, run_training
from raea.train.features import cache_features, demo_normalizer


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    enc = fake_encoder()
    demos = write_demos(root / "demos")
    bank = build_toy_bank(root / "bank", enc)
    return root, enc, demos, bank


def _observation(t: int = 0) -> dict:
    ep = make_episode("drawer-open-v3", 7)
    return {
        "images": {c: ep.images[c][t] for c in CAMS},
        "proprio": ep.proprio[t],
        "instruction": "do drawer-open-v3",
    }


@pytest.mark.parametrize("with_bank", [True, False])
def test_train_leaves_a_loadable_run(world, with_bank: bool) -> None:
    root, enc, demos, bank = world
    cmd = train_cmd(
        root,
        demos,
        bank if with_bank else None,
        f"run-{with_bank}",
        k=2 if with_bank else 0,
        steps=3,
        batch_size=4,
    )
    out = cmd.out
    summary = run_training(cmd, encoder=enc)
    assert summary["step"] == 3 and summary["samples"] == 30
    for name in ("model.safetensors", "config.json", "stats.json", "train_summary.json"):
        assert (out / name).is_file(), name
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["policy_type"] == "raea" and cfg["cameras"] == list(CAMS) and cfg["image_size"] == 32
    assert cfg["train_tasks"] == ["drawer-open-v3"] and cfg["retrieval"] is with_bank
    assert (cfg["bank_path"] is not None) is with_bank
    assert (out / "checkpoints" / "step-00000003" / "config.json").is_file()
    policy = RAEAPolicy.from_pretrained(out, encoder=enc)
    assert policy.config.k == (2 if with_bank else 0)
    acts = [policy.select_action(_observation(t)) for t in range(3)]
    assert all(a.shape == (4,) and a.dtype == np.float32 and np.all(np.isfinite(a)) for a in acts)
    # save -> load -> identical outputs
    policy.save_pretrained(root / f"copy-{with_bank}")
    again = RAEAPolicy.from_pretrained(root / f"copy-{with_bank}", encoder=enc)
    a = policy.predict_chunk(_observation(1), "do drawer-open-v3", first_frame=True)
    b = again.predict_chunk(_observation(1), "do drawer-open-v3", first_frame=True)
    np.testing.assert_array_equal(a, b)
    if with_bank:
        assert policy.last_retrieved is not None and (policy.last_retrieved >= 0).any()


def test_features_are_cached_once(world) -> None:
    root, enc, demos, _ = world
    ds = LeRobotDataset(demos)
    cams = list(CAMS)
    first = cache_features(ds, enc, cams, root / "cache2", progress=False)
    calls = enc.encoders["image"].calls
    second = cache_features(ds, enc, cams, root / "cache2", progress=False)
    assert enc.encoders["image"].calls == calls  # nothing re-encoded
    np.testing.assert_array_equal(np.asarray(first[0].tokens), np.asarray(second[0].tokens))
    assert first[0].tokens.shape == (10, 2, 16, 1280) and first[0].instr.shape == (2, 384)


def test_retrieval_excludes_own_episode_and_batches_fit_the_contract(world) -> None:
    root, enc, demos, _ = world
    # a bank that also holds the target demos: the sample's own episode must never come back
    bank = MemoryBank.open(build_toy_bank(root / "bank-leaky", enc, datasets=[demos]))
    ds = LeRobotDataset(demos)
    feats = cache_features(ds, enc, list(CAMS), root / "cache", progress=False)
    cfg = RAEAConfig(d_model=32, k=3, fragment_length=4, chunk=2, image_tokens=16)
    norm = demo_normalizer(feats, bank)
    assert set(norm.embodiments) == {"toy-sawyer", "toy-other"}
    retriever = Retriever(bank, enc, RetrieverConfig(k=3))
    src = DemoBatchSource(feats, cfg, norm, retriever, seed=0)
    _, ids = src._epoch_state(0)
    own = np.asarray([feats[e].episode_id for e, _ in src.index])
    pay = bank.payload(ids)
    assert pay["valid"].any()
    assert not np.any((pay["episode_id"] == own[:, None]) & pay["valid"])
    batch = src.batch(0, 5)
    from raea.policy.modeling_raea import RAEAGenerator

    loss, _ = RAEAGenerator(cfg)(batch)
    assert torch.isfinite(loss)
    assert torch.equal(
        src.batch(3, 5)["action"], DemoBatchSource(feats, cfg, norm, retriever, seed=0).batch(3, 5)["action"]
    )


def test_fragment_dropout_empties_whole_fragments_in_training_only(world) -> None:
    root, enc, demos, bank_dir = world
    bank = MemoryBank.open(bank_dir)
    feats = cache_features(LeRobotDataset(demos), enc, list(CAMS), root / "cache", progress=False)
    cfg = RAEAConfig(d_model=32, k=3, fragment_length=4, chunk=2, image_tokens=16)
    norm = demo_normalizer(feats, bank)
    retriever = Retriever(bank, enc, RetrieverConfig(k=3))

    def source(p: float, training: bool = True) -> DemoBatchSource:
        return DemoBatchSource(feats, cfg, norm, retriever, seed=0, training=training, fragment_dropout=p)

    full, half, none = source(0.0).batch(2, 200), source(0.5).batch(2, 200), source(1.0).batch(2, 200)
    assert full["ret_valid"].all()
    assert not none["ret_valid"].any() and not none["ret_step_mask"].any()
    # the same samples and the same retrieval, fragments emptied independently with p = 0.5
    assert torch.equal(half["action"], full["action"])
    kept = half["ret_valid"]
    assert 0.4 < kept.float().mean() < 0.6 and torch.equal(
        half["ret_actions"][kept], full["ret_actions"][kept]
    )
    assert float(half["ret_actions"][~kept].abs().sum()) == 0.0
    assert next(source(1.0, training=False).batches_in_order(8))["ret_valid"].all()  # validation: no dropout
    with pytest.raises(UserError, match="fragment_dropout"):
        source(1.5)


def test_missing_stats_for_a_bank_embodiment_is_an_error(world) -> None:
    root, enc, demos, bank_dir = world
    bank = MemoryBank.open(bank_dir)
    feats = cache_features(LeRobotDataset(demos), enc, list(CAMS), root / "cache", progress=False)
    only_demos = demo_normalizer(feats, None)
    ids = np.arange(len(bank))[None, :]
    with pytest.raises(UserError, match="toy-other"):
        gather_retrieved(bank, ids, only_demos, EMB.name)


def test_bad_arguments_are_named(tmp_path) -> None:
    with pytest.raises(UserError, match="nowhere"):
        TrainCmd(demos=tmp_path / "nowhere", out=tmp_path / "run")
    with pytest.raises(UserError, match="'literal'"):
        TrainCmd(demos=tmp_path, out=tmp_path / "run", cross_attention="literl")
    with pytest.raises(UserError, match="'paper'"):
        TrainCmd(demos=tmp_path, out=tmp_path / "run", preset="papr")
    with pytest.raises(UserError, match="--fragment-dropout.*1.5"):
        TrainCmd(demos=tmp_path, out=tmp_path / "run", fragment_dropout=1.5)


def test_policy_queries_instruction_first_then_observation_and_queues_chunks(world) -> None:
    root, enc, demos, bank = world
    cmd = train_cmd(root, demos, bank, "run-query", chunk=3)
    out = cmd.out
    run_training(cmd, encoder=enc)
    policy = RAEAPolicy.from_pretrained(out, encoder=enc, n_action_steps=2)
    seen = []
    original = policy.retriever.query_vectors

    def spy(**kw):
        seen.append(kw.get("instr_vec") is not None)
        return original(**kw)

    policy.retriever.query_vectors = spy
    for t in range(5):
        policy.select_action(_observation(t))
    assert seen == [True, False, False]  # new chunk every 2 steps; instruction only at the first frame
    policy.reset()
    policy.select_action(_observation(0))
    assert seen[-1] is True
