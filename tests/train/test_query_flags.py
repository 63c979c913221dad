"""`raea train --query both|text|image` and `--diversity`: training retrieval, run meta, policy round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest
from train_synth import CAMS, build_toy_bank, fake_encoder, make_episode, train_cmd, write_demos

from raea.bank import Filter, MemoryBank, Retriever, RetrieverConfig
from raea.datasets import LeRobotDataset
from raea.errors import UserError
from raea.policy.batch import query_inputs
from raea.policy.configuration_raea import RAEAConfig
from raea.policy.policy import RAEAPolicy
from raea.train.batches import DemoBatchSource
from raea.train.commands import TrainCmd, run_training
from raea.train.features import cache_features, demo_normalizer

INSTRUCTION = "do drawer-open-v3"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("query-world")
    enc = fake_encoder()
    demos = write_demos(root / "demos")
    bank = build_toy_bank(root / "bank", enc)
    return root, enc, demos, bank


def _observation(t: int) -> dict:
    ep = make_episode("drawer-open-v3", 7)
    return {
        "images": {c: ep.images[c][t] for c in CAMS},
        "proprio": ep.proprio[t],
        "instruction": INSTRUCTION,
    }


def _cmd(world, name: str, **kw) -> TrainCmd:
    root, _, demos, bank = world
    return train_cmd(root, demos, bank, name, **kw)


def _train_spying(world, monkeypatch, name: str, **kw) -> tuple[TrainCmd, list[dict]]:
    """Trains a run, recording the raw query features of every training retrieve() call."""
    seen: list[dict] = []
    original = Retriever.retrieve

    def spy(self, queries, **kwargs):
        assert isinstance(queries, dict), "training must pass raw features (dropout acts before fusion)"
        seen.append({key: np.array(v) for key, v in queries.items()})
        return original(self, queries, **kwargs)

    monkeypatch.setattr(Retriever, "retrieve", spy)
    cmd = _cmd(world, name, **kw)
    run_training(cmd, encoder=world[1])
    monkeypatch.setattr(Retriever, "retrieve", original)
    assert seen, "training never retrieved"
    return cmd, seen


def _paraphrases(world) -> np.ndarray:
    root, enc, demos, _ = world
    feats = cache_features(LeRobotDataset(demos), enc, list(CAMS), root / "cache", progress=False)
    return np.concatenate([f.instr for f in feats])  # (n_eps * P, 384)


def _is_paraphrase(rows: np.ndarray, paraphrases: np.ndarray) -> np.ndarray:
    return np.isclose(rows @ paraphrases.T, 1.0, atol=1e-5).any(axis=1)


def test_query_text_trains_on_the_instruction_at_every_step(world, monkeypatch) -> None:
    _, seen = _train_spying(world, monkeypatch, "run-text", query="text")
    paraphrases = _paraphrases(world)
    for q in seen:  # one call per episode, every t of it
        assert set(q) == {"instr_vec"}, f"--query text passed {sorted(q)}"
        assert len(q["instr_vec"]) == 10
        assert _is_paraphrase(q["instr_vec"], paraphrases).all()  # every row (every t) holds the instruction


def test_query_image_never_passes_an_instruction(world, monkeypatch) -> None:
    _, seen = _train_spying(world, monkeypatch, "run-image", query="image")
    for q in seen:
        assert set(q) == {"obs_vec"}, f"--query image passed {sorted(q)}"
        assert np.abs(q["obs_vec"]).sum(axis=1).min() > 0


def test_query_both_is_the_paper_rule(world, monkeypatch) -> None:
    cmd, seen = _train_spying(world, monkeypatch, "run-both")
    assert cmd.query == "both"
    paraphrases = _paraphrases(world)
    for q in seen:
        assert list(q) == ["instr_vec", "obs_vec"]
        present = np.abs(q["instr_vec"]).sum(axis=1) > 0
        assert present.tolist() == [True] + [False] * 9  # instruction at t = 0 only
        assert _is_paraphrase(q["instr_vec"][:1], paraphrases).all()
        assert np.abs(q["obs_vec"]).sum(axis=1).min() > 0


def test_both_retrieval_is_unchanged_bit_for_bit(world) -> None:
    """The default reproduces the inline query of the code before --query existed (same ids, same rng)."""
    root, enc, demos, bank_dir = world
    feats = cache_features(LeRobotDataset(demos), enc, list(CAMS), root / "cache", progress=False)
    bank = MemoryBank.open(bank_dir)
    cfg = RAEAConfig(d_model=32, k=3, fragment_length=4, chunk=2, image_tokens=16)
    retriever = Retriever(bank, enc, RetrieverConfig(k=3))
    src = DemoBatchSource(feats, cfg, demo_normalizer(feats, bank), retriever, seed=5)
    para, ids = src._epoch_state(2)
    rng = np.random.default_rng([5, 7, 2])
    [rng.integers(len(feats[e].instr)) for e, _ in src.index]  # the paraphrase draws come first
    for e, f in enumerate(feats):
        rows = np.flatnonzero(src.index[:, 0] == e)
        t = src.index[rows, 1]
        obs = f.pooled[t].mean(axis=1)
        instr = np.where((t == 0)[:, None], f.instr[para[rows]], 0.0).astype(np.float32)
        _, ref = retriever.retrieve(
            {"instr_vec": instr, "obs_vec": obs},
            exclude=Filter(episodes=frozenset({f.episode_id})),
            training=True,
            rng=rng,
        )
        np.testing.assert_array_equal(ids[rows], ref)


def test_policy_round_trip_text_and_no_diversity(world, monkeypatch) -> None:
    root, enc, _, _ = world
    cmd = _cmd(world, "run-text-nodiv", query="text", diversity=1.0)
    assert cmd.diversity_threshold is None
    run_training(cmd, encoder=enc)
    cfg = json.loads((cmd.out / "config.json").read_text())
    assert cfg["query"] == "text" and cfg["retriever"]["diversity_threshold"] is None
    for folder in (cmd.out, cmd.out / "checkpoints" / "step-00000001"):
        assert json.loads((folder / "config.json").read_text())["query"] == "text"

    policy = RAEAPolicy.from_pretrained(cmd.out, encoder=enc, n_action_steps=1)
    assert policy.query_mode == "text" and policy.retriever.config.diversity_threshold is None
    seen: list[set] = []
    original = policy.retriever.query_vectors

    def spy(**kw):
        seen.append({key for key, v in kw.items() if v is not None})
        return original(**kw)

    policy.retriever.query_vectors = spy
    for t in range(3):
        policy.select_action(_observation(t))
    assert seen == [{"instr_vec"}] * 3  # the instruction at every predicted chunk, never the observation

    policy.save_pretrained(root / "copy-text-nodiv")
    again = RAEAPolicy.from_pretrained(root / "copy-text-nodiv", encoder=enc)
    assert again.query_mode == "text" and again.retriever.config.diversity_threshold is None

    # the eval harness's loader (raea eval --policy RUN) reads the same fields
    import raea.encoders
    from raea.run import load_policy

    monkeypatch.setattr(raea.encoders, "encoders_for", lambda identity, state_dim=None: enc)
    loaded = load_policy(cmd.out)
    assert isinstance(loaded, RAEAPolicy)
    assert loaded.query_mode == "text" and loaded.retriever.config.diversity_threshold is None


def test_image_policy_never_queries_the_instruction_and_old_runs_mean_both(world) -> None:
    root, enc, _, _ = world
    cmd = _cmd(world, "run-image-div", query="image", diversity=0.95)
    run_training(cmd, encoder=enc)
    cfg = json.loads((cmd.out / "config.json").read_text())
    assert cfg["query"] == "image" and cfg["retriever"]["diversity_threshold"] == 0.95
    policy = RAEAPolicy.from_pretrained(cmd.out, encoder=enc, n_action_steps=1)
    assert policy.retriever.config.diversity_threshold == 0.95
    seen: list[set] = []
    original = policy.retriever.query_vectors

    def spy(**kw):
        seen.append({key for key, v in kw.items() if v is not None})
        return original(**kw)

    policy.retriever.query_vectors = spy
    for t in range(3):
        policy.select_action(_observation(t))
    assert seen == [{"obs_vec"}] * 3

    # a run written before --query existed: no "query" key -> the paper's rule (a hand edit: no checksum)
    del cfg["query"], cfg["config_sha256"]
    (cmd.out / "config.json").write_text(json.dumps(cfg))
    old = RAEAPolicy.from_pretrained(cmd.out, encoder=enc, n_action_steps=1)
    assert old.query_mode == "both"
    seen.clear()
    old.retriever.query_vectors = spy
    for t in range(3):
        old.select_action(_observation(t))
    assert seen == [{"instr_vec", "obs_vec"}, {"obs_vec"}, {"obs_vec"}]

    cfg["query"] = "txt"
    (cmd.out / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(UserError, match=r"query must be one of .*'txt'.*Did you mean 'text'"):
        RAEAPolicy.from_pretrained(cmd.out, encoder=enc)


def test_bad_query_and_diversity_values_are_named(tmp_path) -> None:
    with pytest.raises(UserError, match=r"--query must be one of \['both', 'text', 'image'\], got 'txt'"):
        TrainCmd(demos=tmp_path, out=tmp_path / "run", query="txt")
    with pytest.raises(UserError, match="--diversity must be >= -1.*-1.5"):
        TrainCmd(demos=tmp_path, out=tmp_path / "run", diversity=-1.5)
    with pytest.raises(UserError, match="--diversity.*nan"):
        TrainCmd(demos=tmp_path, out=tmp_path / "run", diversity=float("nan"))
    with pytest.raises(UserError, match="query must be one of.*'obs'"):
        query_inputs("obs", np.ones((1, 384)), np.ones((1, 1280)), np.ones(1, bool))
    assert TrainCmd(demos=tmp_path, out=tmp_path / "run").diversity_threshold == 0.9
    assert TrainCmd(demos=tmp_path, out=tmp_path / "run", diversity=3.0).diversity_threshold is None


def test_cli_parses_the_flags(tmp_path) -> None:
    import tyro

    argv = ["--demos", str(tmp_path), "--out", str(tmp_path / "r"), "--query", "image", "--diversity", "1"]
    cmd = tyro.cli(TrainCmd, args=argv)
    assert cmd.query == "image" and cmd.diversity_threshold is None


def test_instruction_modality_reaches_training_and_the_policy(world, monkeypatch) -> None:
    """--instruction text+audio: the paraphrase vectors of training and inference are the fused ones."""
    from raea.encoders.spoken import InstructionEncoder

    root, enc, _, _ = world
    heard = np.zeros(enc.encoders["text"].dim, np.float32)
    heard[0] = 1.0  # every spoken instruction "sounds like" the first axis

    monkeypatch.setattr(InstructionEncoder, "_spoken", lambda self, texts: np.tile(heard, (len(texts), 1)))
    captured: list[np.ndarray] = []
    original = DemoBatchSource.__init__

    def spy(self, features, *a, **kw):
        captured.extend(f.instr for f in features)
        original(self, features, *a, **kw)

    monkeypatch.setattr(DemoBatchSource, "__init__", spy)
    cmd = _cmd(world, "run-text-audio", instruction="text+audio")
    run_training(cmd, encoder=enc)
    assert json.loads((cmd.out / "config.json").read_text())["instruction"] == "text+audio"
    texts = enc.encoders["text"].encode([INSTRUCTION])[0]
    fused = (texts + heard) / np.linalg.norm(texts + heard)
    assert any(np.allclose(v, fused, atol=1e-5) for instr in captured for v in instr)
    assert not any(np.allclose(v, texts, atol=1e-5) for instr in captured for v in instr)

    policy = RAEAPolicy.from_pretrained(cmd.out, encoder=enc)
    assert policy.instruction_mode == "text+audio"
    np.testing.assert_allclose(policy._instruction_vector(INSTRUCTION), fused, atol=1e-5)
    with pytest.raises(UserError, match="--instruction"):
        _cmd(world, "bad", instruction="speech")
