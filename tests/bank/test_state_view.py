"""The state view (``--cameras state``): the environment state in place of images, the same vector in the
bank, in the cached training features and at inference, and retrieval by the state's distance."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from bank_synth import CAMS, EMB, SIZE, FakeText, make_episode

from raea.bank import BankError, BuildConfig, MemoryBank, Retriever, RetrieverConfig, build_bank
from raea.bank.commands import BuildCmd
from raea.datasets import LeRobotDataset, LeRobotWriter, dataset_views
from raea.encoders import MultiModalEncoder, StateEncoder
from raea.policy.batch import encode_observation
from raea.schema import STATE_VIEW, SchemaError, make_fragments
from raea.train.features import cache_features

T, STATE_DIM = 20, 3


def _state(k: int) -> np.ndarray:
    """Episode ``k``'s states: a straight path from (0.3 k, 0, 0), 1 cm a step along y."""
    t = np.arange(T, dtype=np.float32)
    return np.stack([np.full(T, 0.3 * k), 0.01 * t, np.zeros(T)], axis=1).astype(np.float32)


def _write(root: Path, with_state: bool = True) -> LeRobotDataset:
    kw = {"environment_state_dim": STATE_DIM} if with_state else {}
    with LeRobotWriter(
        root,
        embodiment=EMB,
        fps=80.0,
        robot_type="toy",
        source="synth",
        cameras={c: (SIZE, SIZE) for c in CAMS},
        **kw,
    ) as w:
        for k in range(3):
            ep = make_episode("drawer-open-v3", k, T=T)
            w.add_episode(replace(ep, extra={"environment_state": _state(k)}) if with_state else ep)
    return LeRobotDataset(root)


def _encoder() -> MultiModalEncoder:
    return MultiModalEncoder({"text": FakeText(), "state": StateEncoder(STATE_DIM)}, dim=64)


@pytest.fixture(scope="module")
def state_bank(tmp_path_factory: pytest.TempPathFactory) -> tuple[LeRobotDataset, MemoryBank]:
    root = tmp_path_factory.mktemp("state")
    ds = _write(root / "demos")
    cfg = BuildConfig(fragment_length=8, stride=4, cameras=(STATE_VIEW,))
    build_bank(root / "bank", [("demos", ds)], _encoder(), cfg, progress=False)
    return ds, MemoryBank.open(root / "bank")


def test_a_dataset_with_the_state_offers_the_state_view(state_bank, tmp_path: Path) -> None:
    ds, _ = state_bank
    assert dataset_views(ds) == [*CAMS, STATE_VIEW]
    ep = ds.load_episode(1, cameras=[STATE_VIEW])
    assert ep.images == {} and np.array_equal(ep.view(STATE_VIEW), _state(1))
    frags = make_fragments(ep, 8, 4, cameras=[STATE_VIEW])
    assert [f.start for f in frags] == [0, 4, 8, 12]
    assert np.array_equal(frags[2].keyframe[STATE_VIEW], _state(1)[8])
    plain = _write(tmp_path / "plain", with_state=False)
    assert dataset_views(plain) == list(CAMS)
    with pytest.raises(Exception, match="observation.environment_state"):
        plain.load_episode(0, cameras=[STATE_VIEW])


def test_the_bank_encodes_the_keyframe_state(state_bank) -> None:
    ds, bank = state_bank
    m = bank.manifest
    assert m["cameras"] == [STATE_VIEW] and m["obs_dim"] == 512 and m["modalities"] == ["text", "state"]
    pay = bank.payload(np.arange(len(bank)))
    enc = StateEncoder(STATE_DIM)
    for row in range(len(bank)):
        k = int(str(pay["episode_id"][row]).rsplit("/", 1)[1])
        want = enc.encode(_state(k)[int(pay["start"][row])][None])[0]
        assert np.allclose(pay["obs_vec"][row], want, atol=1e-6)


def test_retrieval_by_state_finds_the_nearest_keyframe(state_bank) -> None:
    """A state 1 mm from episode 2's keyframe at step 8 retrieves that fragment first; its neighbours in
    the same episode (4 cm away) come next, the other episodes (0.3 m and more away) last."""
    _, bank = state_bank
    retriever = Retriever(bank, _encoder(), RetrieverConfig(k=3, diversity_threshold=None))
    q = _state(2)[8] + np.asarray([0.001, 0.0, 0.0], np.float32)
    obs = StateEncoder(STATE_DIM).encode(q[None])
    _, ids = retriever.retrieve({"obs_vec": obs})
    pay = bank.payload(ids[0])
    assert list(pay["episode_id"]) == ["drawer-open-v3/000002"] * 3
    assert int(pay["start"][0]) == 8 and sorted(int(s) for s in pay["start"][1:]) == [4, 12]


def test_training_features_and_inference_see_the_banks_vector(state_bank, tmp_path: Path) -> None:
    ds, bank = state_bank
    feats = cache_features(ds, _encoder(), [STATE_VIEW], tmp_path / "cache", tokens="pooled", progress=False)
    assert feats[1].pooled.shape == (T, 1, 512) and feats[1].tokens.shape == (T, 1, 1, 512)
    pooled, tokens = encode_observation(_encoder(), [STATE_VIEW], {"state": _state(1)[8]}, None)
    assert np.allclose(feats[1].pooled[8], pooled, atol=1e-6) and tokens.shape == (1, 1, 512)
    pay = bank.payload(np.arange(len(bank)))
    row = np.flatnonzero((pay["episode_id"] == "drawer-open-v3/000001") & (pay["start"] == 8))
    assert len(row) == 1 and np.allclose(pay["obs_vec"][row[0]], pooled[0], atol=1e-6)
    with pytest.raises(Exception, match="has no 'state'"):
        encode_observation(_encoder(), [STATE_VIEW], {"images": {}}, None)


def test_the_state_view_is_refused_beside_cameras_or_without_the_state(tmp_path: Path) -> None:
    with pytest.raises(SchemaError, match="cannot be combined"):
        BuildCmd(source=(tmp_path,), out=tmp_path / "bank", cameras=f"{CAMS[0]},{STATE_VIEW}")
    plain = _write(tmp_path / "plain", with_state=False)
    cfg = BuildConfig(fragment_length=8, stride=4, cameras=(STATE_VIEW,))
    with pytest.raises(BankError, match="has no camera 'state'"):
        build_bank(tmp_path / "bank", [("plain", plain)], _encoder(), cfg, progress=False)
    assert not (tmp_path / "bank" / "manifest.json").exists()  # nothing that looks like a bank is left


def test_a_state_policy_needs_a_bank_of_the_state_view(state_bank, tmp_path: Path) -> None:
    from bank_synth import fake_encoder

    from raea.errors import UserError
    from raea.train.commands import TrainCmd, run_training

    ds, _ = state_bank
    images = tmp_path / "image-bank"
    build_bank(
        images, [("demos", ds)], fake_encoder(), BuildConfig(fragment_length=8, stride=4), progress=False
    )
    cmd = TrainCmd(
        demos=ds.root, out=tmp_path / "run", bank=images, cameras=STATE_VIEW, steps=1, progress=False
    )
    with pytest.raises(UserError, match="needs a bank of it"):
        run_training(cmd, encoder=_encoder())
    cmd = TrainCmd(demos=ds.root, out=tmp_path / "run", k=0, cameras=STATE_VIEW, observation="image+video")
    with pytest.raises(UserError, match="sees the state alone"):
        run_training(cmd, encoder=_encoder())
