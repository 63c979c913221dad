"""The generalist's parts: own-task retrieval in training, hidden instructions, pooled tokens, starting
from another run (--init, zero steps or a fine-tune), retrieval scope and anchoring at inference, and
retrieve-and-play (stand-in encoders, tiny datasets)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from train_synth import CAMS, EMB, fake_encoder, make_episode, train_cmd

from raea.bank import BuildConfig, MemoryBank, Retriever, RetrieverConfig, build_bank
from raea.datasets import LeRobotDataset, LeRobotWriter
from raea.errors import UserError
from raea.policy import batch as K
from raea.policy.policy import RAEAPolicy
from raea.policy.scope import TaskScope, anchor_chunk, anchor_weight, check_anchor, distance_scale
from raea.train.batches import DemoBatchSource, parse_memory_demos
from raea.train.commands import run_training
from raea.train.features import cache_features, demo_normalizer

TASKS = ("drawer-open-v3", "hammer-v3", "reach-v3")


def _write(root, episodes):
    with LeRobotWriter(root, embodiment=EMB, fps=10.0, robot_type="sawyer", source="toy", cameras=CAMS) as w:
        for ep in episodes:
            w.add_episode(ep)
    return root


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("gen")
    enc = fake_encoder()
    episodes = [make_episode(t, k, 10) for t in TASKS for k in range(3)]
    demos = _write(root / "demos", episodes)
    bank = root / "bank"
    cfg = BuildConfig(fragment_length=4, stride=2)
    build_bank(bank, [("toy", LeRobotDataset(demos))], enc, cfg, progress=False)
    new = _write(root / "new", [make_episode("door-lock-v3", k, 10) for k in range(2)])
    return root, enc, demos, bank, new


def _source(world, **kw):
    root, enc, demos, bank, _ = world
    ds = LeRobotDataset(demos)
    feats = cache_features(ds, enc, list(CAMS), root / "cache", progress=False)
    mb = MemoryBank.open(bank)
    from raea.policy.configuration_raea import RAEAConfig

    cfg = RAEAConfig(d_model=32, k=2, fragment_length=4, chunk=2, n_cameras=2)
    retriever = Retriever(mb, enc, RetrieverConfig(k=2, diversity_threshold=None))
    return feats, mb, DemoBatchSource(feats, cfg, demo_normalizer(feats, mb), retriever, **kw)


def test_task_scope_retrieves_only_the_own_tasks_other_episodes(world) -> None:
    feats, mb, src = _source(world, scope="task")
    _, ids = src._epoch_state(0)
    pay = mb.payload(ids)
    for row, (e, _) in enumerate(src.index):
        got = ids[row] >= 0
        assert got.all(), "every sample has two other episodes of its task to retrieve from"
        assert set(pay["task"][row][got]) == {feats[e].task}
        assert feats[e].episode_id not in set(pay["episode_id"][row][got])
    _, _, everywhere = _source(world, scope="all")
    _, ids_all = everywhere._epoch_state(0)
    assert (mb.payload(ids_all)["task"] != mb.payload(ids)["task"]).any()  # the scope changed something


def test_memory_demos_limits_each_episode_to_a_few_other_demos_of_its_task(world) -> None:
    feats, mb, one = _source(world, scope="task", memory_demos=(1, 1))
    drawn: dict[int, set[str]] = {}
    for epoch in range(6):
        _, ids = one._epoch_state(epoch)
        pay = mb.payload(ids)
        for e, f in enumerate(feats):
            rows = np.flatnonzero(one.index[:, 0] == e)
            got = ids[rows] >= 0
            assert got.any(axis=1).all()
            episodes = set(pay["episode_id"][rows][got])
            assert len(episodes) == 1 and f.episode_id not in episodes  # one other demo, never its own
            assert set(pay["task"][rows][got]) == {f.task}
            drawn.setdefault(e, set()).update(episodes)
    assert any(len(v) == 2 for v in drawn.values())  # the memory is redrawn each epoch
    # a memory as large as the task's other demos is the task scope itself
    _, _, both = _source(world, scope="task", memory_demos=(2, 5), training=False)
    _, _, task = _source(world, scope="task", training=False)
    assert np.array_equal(both._epoch_state(0)[1], task._epoch_state(0)[1])
    with pytest.raises(UserError, match="retrieval-scope task"):
        _source(world, scope="all", memory_demos=(1, 2))


@pytest.mark.parametrize(("spec", "want"), [(None, None), ("3", (3, 3)), ("1-5", (1, 5)), (" 2-2 ", (2, 2))])
def test_parse_memory_demos(spec, want) -> None:
    assert parse_memory_demos(spec) == want


@pytest.mark.parametrize("spec", ["0", "5-1", "1-2-3", "a-b", "", "1-20000", "-1"])
def test_parse_memory_demos_refuses_bad_ranges(spec) -> None:
    with pytest.raises(UserError, match="--memory-demos"):
        parse_memory_demos(spec)


def test_instruction_dropout_hides_the_instruction_of_some_training_samples(world) -> None:
    _, _, src = _source(world, instruction_dropout=0.5)
    hidden = [float((src.batch(s, 64)[K.INSTR_VEC].abs().sum(dim=1) == 0).float().mean()) for s in range(4)]
    assert 0.3 < np.mean(hidden) < 0.7
    _, _, plain = _source(world)
    assert (plain.batch(0, 64)[K.INSTR_VEC].abs().sum(dim=1) > 0).all()
    with pytest.raises(UserError, match="instruction_dropout"):
        _source(world, instruction_dropout=1.5)


def test_pooled_tokens_give_one_token_per_camera_and_run_at_inference(world) -> None:
    root, enc, demos, bank, _ = world
    cmd = train_cmd(root, demos, bank, "pooled", tokens="pooled", retrieval_scope="task", steps=2)
    run_training(cmd, encoder=enc)
    cfg = json.loads((cmd.out / "config.json").read_text())
    assert cfg["generator"]["image_tokens"] == 1 and cfg["tokens"] == "pooled"
    assert cfg["retrieval_scope"] == "task"
    policy = RAEAPolicy.from_pretrained(cmd.out, encoder=enc)
    ep = make_episode("hammer-v3", 9)
    obs = {"images": {c: ep.images[c][0] for c in CAMS}, "proprio": ep.proprio[0]}
    action = policy.select_action({**obs, "instruction": "do hammer-v3", "task": "hammer-v3"})
    assert action.shape == (4,) and np.isfinite(action).all()
    assert set(policy.retrieved_tasks) == {"hammer-v3"}
    with pytest.raises(UserError, match="observation\\['task'\\]"):
        policy.new_session().select_action({**obs, "instruction": "do hammer-v3"})
    # anchoring with lambda 0 gives the nearest fragment's actions full weight: its actions are played
    played = RAEAPolicy.from_pretrained(cmd.out, encoder=enc, anchor=0.0)
    chunk = played.predict_chunk({**obs, "task": "hammer-v3"}, "do hammer-v3", first_frame=True)
    assert played.last_retrieved is not None
    nearest = MemoryBank.open(bank).payload(played.last_retrieved[:1])
    np.testing.assert_allclose(chunk, nearest["actions"][0, : len(chunk), :4], rtol=1e-5, atol=1e-6)


def test_no_instruction_input_at_dropout_one(world) -> None:
    root, enc, demos, bank, _ = world
    cmd = train_cmd(root, demos, bank, "blind", instruction_dropout=1.0, steps=1)
    run_training(cmd, encoder=enc)
    assert json.loads((cmd.out / "config.json").read_text())["generator"]["use_instruction"] is False


def test_init_with_zero_steps_keeps_the_weights_and_takes_new_memory(world, tmp_path) -> None:
    root, enc, demos, bank, new = world
    base = train_cmd(root, demos, bank, "base", retrieval_scope="task", steps=2, d_model=48, layers=2)
    run_training(base, encoder=enc)
    grown = tmp_path / "bank"
    import shutil

    shutil.copytree(bank, grown)
    from raea.bank import add_episodes

    add_episodes(grown, [("new", LeRobotDataset(new))], enc, progress=False)
    zero = train_cmd(tmp_path, new, grown, "zero", init=base.out, steps=0, d_model=32, method="gen-zero")
    summary = run_training(zero, encoder=enc)
    assert summary["step"] == 0
    assert (zero.out / "model.safetensors").read_bytes() == (base.out / "model.safetensors").read_bytes()
    cfg = json.loads((zero.out / "config.json").read_text())
    assert cfg["generator"]["d_model"] == 48 and cfg["generator"]["main_layers"] == 2  # from --init
    assert cfg["method"] == "gen-zero" and cfg["train_tasks"] == ["door-lock-v3"] and cfg["num_demos"] == 2
    assert cfg["init"]["path"] == str(base.out.resolve())
    assert json.loads((zero.out / "stats.json").read_text()) == json.loads(
        (base.out / "stats.json").read_text()
    )
    policy = RAEAPolicy.from_pretrained(zero.out, encoder=enc)
    ep = make_episode("door-lock-v3", 5)
    policy.select_action(
        {
            "images": {c: ep.images[c][0] for c in CAMS},
            "proprio": ep.proprio[0],
            "instruction": "do door-lock-v3",
            "task": "door-lock-v3",
        }
    )
    assert set(policy.retrieved_tasks) == {"door-lock-v3"}  # the new demos, retrievable at once
    tuned = train_cmd(tmp_path, new, grown, "tuned", init=base.out, steps=2)
    run_training(tuned, encoder=enc)
    assert (tuned.out / "model.safetensors").read_bytes() != (base.out / "model.safetensors").read_bytes()


def test_init_refusals(world, tmp_path) -> None:
    root, enc, demos, bank, new = world
    with pytest.raises(UserError, match="--init"):
        train_cmd(tmp_path, new, bank, "x", init=tmp_path / "missing")
    with pytest.raises(UserError, match="--steps must be in 1"):
        train_cmd(tmp_path, new, bank, "x", steps=0)
    with pytest.raises(UserError, match="--method"):
        train_cmd(tmp_path, new, bank, "x", method="a/b")
    with pytest.raises(UserError, match="--retrieval-scope"):
        train_cmd(tmp_path, new, bank, "x", retrieval_scope="everywhere")
    base = train_cmd(root, demos, bank, "base-refuse", steps=1)
    run_training(base, encoder=enc)
    with pytest.raises(UserError, match="give --bank"):
        run_training(train_cmd(tmp_path, new, None, "nobank", init=base.out, steps=0), encoder=enc)


def test_anchor_training_is_trained_in_and_kept_at_inference(world, tmp_path) -> None:
    root, enc, demos, bank, _ = world
    # lambda ~ 0: the nearest fragment gets (almost) all the weight, in training and at inference
    cmd = train_cmd(root, demos, bank, "interp", anchor_training=1e-6, retrieval_scope="task", steps=2)
    run_training(cmd, encoder=enc)
    gen = json.loads((cmd.out / "config.json").read_text())["generator"]
    assert gen["anchor_lambda"] == 1e-6
    assert gen["anchor_scale"] == pytest.approx(distance_scale(MemoryBank.open(bank)))
    policy = RAEAPolicy.from_pretrained(cmd.out, encoder=enc)
    ep = make_episode("reach-v3", 9)
    obs = {"images": {c: ep.images[c][3] for c in CAMS}, "proprio": ep.proprio[3], "task": "reach-v3"}
    chunk = policy.predict_chunk(obs, "do reach-v3", first_frame=False)
    assert policy.last_retrieved is not None
    nearest = MemoryBank.open(bank).payload(policy.last_retrieved[:1])
    np.testing.assert_allclose(chunk, nearest["actions"][0, : len(chunk), :4], rtol=1e-4, atol=1e-4)
    with pytest.raises(UserError, match="do not anchor it again"):
        RAEAPolicy.from_pretrained(cmd.out, encoder=enc, anchor=1.0)
    for bad, match in (
        ({"anchor_training": 0.0}, "--anchor-training must be in"),
        ({"anchor_training": float("nan")}, "--anchor-training must be in"),
        ({"anchor_training": 1.0, "anchor": 1.0}, "give one"),
        ({"anchor_training": 1.0, "k": 0}, "needs --bank"),
    ):
        with pytest.raises(UserError, match=match):
            train_cmd(tmp_path, demos, bank, "x", **bad)
    with pytest.raises(UserError, match="needs --bank"):
        train_cmd(tmp_path, demos, None, "x", anchor_training=1.0)


def test_a_retrieval_off_network_can_be_anchored_to_a_memory(world, tmp_path) -> None:
    root, enc, demos, bank, _ = world
    # k 0: the network retrieves nothing; --bank and --anchor give it a memory for the anchoring alone
    cmd = train_cmd(tmp_path, demos, bank, "bc-anchor", k=0, anchor=1e-6, retrieval_scope="task", steps=2)
    run_training(cmd, encoder=enc)
    run = json.loads((cmd.out / "config.json").read_text())
    assert run["generator"]["k"] == 0 and run["retrieval"] is False
    assert run["bank_path"] == str(bank.resolve()) and run["bank_identity"]["root"] == str(bank.resolve())
    policy = RAEAPolicy.from_pretrained(cmd.out, encoder=enc)
    ep = make_episode("hammer-v3", 9)
    obs = {"images": {c: ep.images[c][3] for c in CAMS}, "proprio": ep.proprio[3], "task": "hammer-v3"}
    chunk = policy.predict_chunk(obs, "do hammer-v3", first_frame=False)
    assert policy.last_retrieved is not None and policy.retrieved_tasks == ["hammer-v3"]  # task scope, k 1
    nearest = MemoryBank.open(bank).payload(policy.last_retrieved[:1])
    # lambda ~ 0: the output is the nearest fragment's actions
    np.testing.assert_allclose(chunk, nearest["actions"][0, : len(chunk), :4], rtol=1e-4, atol=1e-4)
    plain = RAEAPolicy(policy.generator, policy.normalizer, policy.embodiment, list(CAMS), enc)  # no memory
    assert not np.allclose(plain.predict_chunk(obs, "do hammer-v3", False), chunk, atol=1e-3)
    assert plain.last_retrieved is None
    with pytest.raises(UserError, match="it needs --bank"):
        train_cmd(tmp_path, demos, None, "x", k=0, anchor=1.0)
    with pytest.raises(UserError, match="no retriever"):
        RAEAPolicy(policy.generator, policy.normalizer, policy.embodiment, list(CAMS), enc, anchor=1.0)


def test_instruction_scope_infers_the_task_from_language(world) -> None:
    _, enc, _, bank, _ = world
    mb = MemoryBank.open(bank)
    scope = TaskScope("instruction", mb, enc.encoders["text"])
    assert scope.infer("please hammer v3") == "hammer-v3"  # a stored paraphrase
    assert scope.include({}, "do reach-v3").tasks == frozenset({"reach-v3"})
    from raea.bank import Filter

    guarded = TaskScope("instruction", mb, enc.encoders["text"], base=Filter(tasks=frozenset({"reach-v3"})))
    assert guarded.include({}, "do hammer-v3").tasks == frozenset()  # the guard still holds
    assert TaskScope("all", mb).include({}, "x") is None
    with pytest.raises(UserError, match="scope"):
        TaskScope("everything", mb)


def test_anchoring_follows_the_nearest_fragment_as_the_query_nears_it(world) -> None:
    assert anchor_weight(0.0, 5.0, 0.1) == 1.0  # the observation is the fragment's: play it
    assert anchor_weight(0.1, 5.0, 0.1) == pytest.approx(np.exp(-5.0))
    assert anchor_weight(float("-inf"), 5.0, 0.1) == 0.0  # nothing retrieved
    pred, nearest = np.zeros((3, 2), np.float32), np.ones((2, 2), np.float32)
    out = anchor_chunk(pred, nearest, np.array([True, False]), 0.25)
    np.testing.assert_allclose(out, [[0.25, 0.25], [0, 0], [0, 0]])
    assert check_anchor(None) is None
    with pytest.raises(UserError, match="--anchor"):
        check_anchor(-1.0)
    scale = distance_scale(MemoryBank.open(world[3]))
    assert 0 < scale < 2


def test_retrieve_and_play_plays_the_nearest_fragments_actions(world, tmp_path) -> None:
    from raea.baselines.play import RetrievePlayPolicy, build_play
    from raea.run import load_policy

    root, enc, demos, bank, _ = world
    out = build_play(bank, demos, tmp_path / "play", n_action_steps=2)
    policy = load_policy(out, encoder=enc)
    assert isinstance(policy, RetrievePlayPolicy)
    ep = make_episode("hammer-v3", 1, 10)  # an episode in the bank: its own keyframe is the nearest
    obs = {"images": {c: ep.images[c][2] for c in CAMS}, "proprio": ep.proprio[2], "task": "hammer-v3"}
    a0, a1 = policy.select_action(obs), policy.select_action(obs)
    np.testing.assert_allclose(np.stack([a0, a1]), ep.actions[2:4], rtol=1e-6)
    assert policy.retrieved_tasks == ["hammer-v3"] and policy.needs_observation()
    with pytest.raises(UserError, match="no fragment of the demos' task"):
        build_play(bank, world[4], tmp_path / "play2")


def test_rehearsal_fills_its_share_of_each_batch_with_the_pretrainings_tasks(world) -> None:
    root, enc, demos, _, new = world
    feats = cache_features(LeRobotDataset(demos), enc, list(CAMS), root / "cache", progress=False)
    target = cache_features(LeRobotDataset(new), enc, list(CAMS), root / "cache", progress=False)
    from raea.policy.configuration_raea import RAEAConfig

    cfg = RAEAConfig(d_model=32, k=0, fragment_length=4, chunk=2, n_cameras=2)
    src = DemoBatchSource(target, cfg, demo_normalizer(feats), rehearsal=feats, rehearsal_fraction=0.25)
    assert len(src) == sum(f.length for f in target)  # the target's samples only
    for step in range(5):
        rng = np.random.default_rng([0, step])
        pick = rng.integers(0, src.own, 8)
        pick[:2] = rng.integers(src.own, len(src.index), 2)
        tasks = [src.features[src.index[s, 0]].task for s in pick]
        assert tasks[2:] == ["door-lock-v3"] * 6 and "door-lock-v3" not in tasks[:2]
        batch = src.batch(step, 8)
        assert K.ACTION in batch and batch[K.ACTION].shape[0] == 8
    assert sum(len(b[K.ACTION]) for b in src.batches_in_order(4)) == len(src)  # validation: the target's
    with pytest.raises(UserError, match="fraction"):
        DemoBatchSource(target, cfg, demo_normalizer(feats), rehearsal=feats, rehearsal_fraction=1.0)
    retrieving = RAEAConfig(d_model=32, k=2, fragment_length=4, chunk=2, n_cameras=2)
    with pytest.raises(UserError, match="retrieves k=2"):
        DemoBatchSource(target, retrieving, demo_normalizer(feats), object(), rehearsal=feats)


def test_rehearse_fine_tune_keeps_the_inits_tasks_less_the_targets(world, tmp_path) -> None:
    root, enc, demos, _, new = world
    with pytest.raises(UserError, match="needs --init"):
        train_cmd(tmp_path, new, None, "x", k=0, rehearse=demos)
    with pytest.raises(UserError, match="--rehearse-fraction"):
        train_cmd(tmp_path, new, None, "x", k=0, rehearse=demos, init=demos, rehearse_fraction=0.0)
    base = train_cmd(root, demos, None, "mtbc", k=0, tasks="drawer-open-v3,hammer-v3", steps=2)
    run_training(base, encoder=enc)
    tuned = train_cmd(tmp_path, new, None, "tuned", init=base.out, rehearse=demos, steps=3)
    summary = run_training(tuned, encoder=enc)
    cfg = json.loads((tuned.out / "config.json").read_text())
    assert cfg["rehearse"]["tasks"] == ["drawer-open-v3", "hammer-v3"]  # reach-v3: not the init's
    assert cfg["rehearse"]["episodes"] == 6 and cfg["train_tasks"] == ["door-lock-v3"]
    assert summary["samples"] == 20  # the target's 2 episodes of 10 steps
    with pytest.raises(UserError, match="none of the tasks"):
        run_training(train_cmd(tmp_path, new, None, "none", init=base.out, rehearse=new), encoder=enc)
