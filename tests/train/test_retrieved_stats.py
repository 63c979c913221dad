"""Retrieved fragments are normalised with the bank's stats, not the few target demos' stats.

With a constant dimension in the demos (drawer-open's gripper command is always -1), the demos' std is
floored at STD_FLOOR; normalising other tasks' fragments with it would give values of ±200.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from train_synth import CAMS, EMB, build_toy_bank, fake_encoder, make_episode

from raea.bank import MemoryBank, Retriever, RetrieverConfig
from raea.datasets import LeRobotDataset, LeRobotWriter
from raea.policy.normalize import STD_FLOOR, Normalizer
from raea.testing import tiny_config
from raea.train.batches import DemoBatchSource
from raea.train.features import cache_features, demo_normalizer


def _constant_gripper_demos(root):
    with LeRobotWriter(root, embodiment=EMB, fps=10.0, robot_type="sawyer", source="toy", cameras=CAMS) as w:
        for k in range(3):
            ep = make_episode("drawer-open-v3", k)
            actions = ep.actions.copy()
            actions[:, -1] = -1.0
            w.add_episode(replace(ep, actions=actions))
    return root


def _features(tmp_path, enc):
    ds = LeRobotDataset(_constant_gripper_demos(tmp_path / "demos"))
    return cache_features(ds, enc, list(CAMS), tmp_path / "c", progress=False)


def test_bank_fragments_use_the_banks_stats(tmp_path):
    enc = fake_encoder()
    feats = _features(tmp_path, enc)
    bank = MemoryBank.open(build_toy_bank(tmp_path / "bank", enc))
    norm = demo_normalizer(feats, bank)
    g = EMB.action_dim - 1  # the gripper dim in padded space
    assert norm.get("action", EMB.name).std[g] == np.float32(STD_FLOOR)
    assert 0.5 < norm.retrieved().get("action", EMB.name).std[g] < 2.0  # the bank's N(0, 1) actions

    config = tiny_config(k=2, chunk=2, fragment_length=bank.fragment_length)
    retriever = Retriever(bank, enc, RetrieverConfig(k=2))
    batch = DemoBatchSource(feats, config, norm, retriever).batch(0, 8)
    ret = batch["ret_actions"][batch["ret_step_mask"]]
    assert float(ret.abs().max()) < 10.0  # with the demos' stats it would reach ~100
    pay = bank.payload(np.arange(len(bank)))
    main = norm.normalize("action", pay["actions"], EMB.name)[pay["step_mask"]]
    assert np.abs(main[:, g]).max() > 50.0

    norm.save(tmp_path / "stats.json")
    back = Normalizer.load(tmp_path / "stats.json")
    x = pay["actions"][:4]
    np.testing.assert_array_equal(
        back.retrieved().normalize("action", x, EMB.name), norm.retrieved().normalize("action", x, EMB.name)
    )
    np.testing.assert_array_equal(
        back.normalize("action", x, EMB.name), norm.normalize("action", x, EMB.name)
    )


def test_without_a_bank_retrieved_is_the_same_normaliser(tmp_path):
    enc = fake_encoder()
    feats = _features(tmp_path, enc)
    norm = demo_normalizer(feats)
    assert norm.retrieved() is norm and "@retrieved" not in norm.to_dict()
