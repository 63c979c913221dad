"""Building a bank: payload round trip, kill-and-resume, appends, refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
from bank_synth import CAMS, EMB2, ListSource, fake_encoder, make_episode, toy_source

from raea.bank import BankError, BuildConfig, Filter, IndexConfig, MemoryBank, build_bank, verify_bank
from raea.bank.build import encode_fragments
from raea.bank.manifest import vectors_append
from raea.schema import make_fragments

CFG = BuildConfig(fragment_length=4, stride=2, batch_size=8, commit_every=20)


def rows_by_key(bank: MemoryBank) -> dict[tuple[str, str, int], np.ndarray]:
    p = bank.payload(np.arange(len(bank)))
    keys = zip(p["source"], p["episode_id"], p["start"], strict=True)
    return {(s, e, int(t)): bank.vectors[i] for i, (s, e, t) in enumerate(keys)}


def test_payload_matches_fragments(tmp_path):
    src = toy_source(per_task=2, T=9)
    enc = fake_encoder()
    m = build_bank(tmp_path / "b", [("toy", src)], enc, CFG, progress=False)
    bank = MemoryBank.open(tmp_path / "b")
    frags = [f for e in src.episodes for f in make_fragments(e, 4, 2, cameras=["corner", "topview"])]
    assert len(bank) == len(frags) == m["counts"]["fragments"] == 6 * 4  # T=9, stride 2: starts 0,2,4,6
    assert m["counts"]["episodes"] == 6 and m["counts"]["segments"] >= 2
    assert bank.tasks() == set(m["tasks"]) == {"drawer-open-v3", "button-press-topdown-v3", "hammer-v3"}
    ids = np.arange(len(bank)).reshape(4, -1)  # any shape
    p = bank.payload(ids)
    assert p["actions"].shape == (*ids.shape, 4, 9) and p["obs_vec"].shape == (*ids.shape, 1280)
    flat = {k: v.reshape(len(bank), *v.shape[2:]) for k, v in p.items()}
    instr, obs, mem = encode_fragments(frags, enc, ["corner", "topview"], 8)
    for i, f in enumerate(frags):  # build order = fragment id order
        assert (flat["episode_id"][i], flat["start"][i], flat["task"][i]) == (f.episode_id, f.start, f.task)
        np.testing.assert_array_equal(flat["actions"][i], f.actions)
        np.testing.assert_array_equal(flat["step_mask"][i], f.step_mask)
        np.testing.assert_array_equal(flat["action_mask"][i], f.action_mask)
        np.testing.assert_array_equal(flat["proprio"][i], f.proprio)
    np.testing.assert_allclose(flat["instr_vec"], instr, atol=1e-6)
    np.testing.assert_allclose(flat["obs_vec"], obs, atol=1e-6)
    np.testing.assert_allclose(bank.vectors_of(np.arange(len(bank))), mem, atol=1e-6)
    last = bank.payload(np.array([3]))  # the last window of episode 0 (start 6) is padded: 3 valid steps
    assert last["step_mask"][0].tolist() == [True, True, True, False]
    assert not last["actions"][0, 3].any()


def test_invalid_ids_give_zeros_and_bad_ids_raise(tmp_path):
    build_bank(tmp_path / "b", [("toy", toy_source(per_task=1, T=6))], fake_encoder(), CFG, progress=False)
    bank = MemoryBank.open(tmp_path / "b")
    p = bank.payload(np.array([[0, -1]]))
    assert p["valid"].tolist() == [[True, False]]
    assert not p["actions"][0, 1].any() and not p["obs_vec"][0, 1].any() and p["task"][0, 1] == ""
    assert not bank.vectors_of(np.array([-1])).any()
    with pytest.raises(IndexError, match=str(len(bank))):
        bank.payload(np.array([len(bank)]))


def test_kill_and_resume_loses_nothing(tmp_path):
    src = toy_source(per_task=4, T=12)
    ref = build_bank(tmp_path / "ref", [("toy", src)], fake_encoder(), CFG, progress=False)
    with pytest.raises(KeyboardInterrupt):  # killed mid-build, after some segments were committed
        build_bank(tmp_path / "b", [("toy", src)], fake_encoder(fail_after=9), CFG, progress=False)
    half = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert 0 < half["counts"]["fragments"] < ref["counts"]["fragments"]
    with pytest.raises(BankError, match="not complete"):  # consumers refuse a bank whose build was cut off
        MemoryBank.open(tmp_path / "b")
    assert any("not complete" in p for p in verify_bank(tmp_path / "b", progress=False))
    committed = half["counts"]["episodes"]
    src.loads = 0
    done = build_bank(tmp_path / "b", [("toy", src)], fake_encoder(), CFG, progress=False)
    assert src.loads == len(src) - committed  # committed episodes were skipped, not re-encoded
    assert done["counts"] == ref["counts"] and done["tasks"] == ref["tasks"]
    a, b = rows_by_key(MemoryBank.open(tmp_path / "ref")), rows_by_key(MemoryBank.open(tmp_path / "b"))
    assert a.keys() == b.keys() and len(a) == ref["counts"]["fragments"]  # no loss, no duplicates
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert verify_bank(tmp_path / "b", progress=False) == []
    again = build_bank(tmp_path / "b", [("toy", src)], fake_encoder(), CFG, progress=False)
    assert again["counts"] == ref["counts"]  # a rerun of a finished build adds nothing


def test_uncommitted_leftovers_are_discarded(tmp_path):
    src = toy_source(per_task=2, T=8)
    build_bank(tmp_path / "b", [("toy", src)], fake_encoder(), CFG, progress=False)
    root = tmp_path / "b"
    m = json.loads((root / "manifest.json").read_text())
    rows = m["vectors"]["rows"]  # a crash after appending vector rows but before the manifest commit:
    vectors_append(root / "vectors.npy", rows, np.ones((3, 64), np.float32))
    (root / "segments" / "seg-999999.parquet").write_bytes(b"partial")
    notes: list[str] = []
    assert verify_bank(root, progress=False, notes=notes) == []  # the committed bank is intact
    assert any("interrupted write" in n for n in notes)
    assert len(MemoryBank.open(root)) == rows  # readers see only committed rows
    out = build_bank(root, [("toy", src)], fake_encoder(), CFG, progress=False)
    assert out["counts"] == m["counts"]
    assert not (root / "segments" / "seg-999999.parquet").exists()
    assert verify_bank(root, progress=False) == []


def test_append_source_and_filters(tmp_path):
    root = tmp_path / "b"
    build_bank(
        root, [("a", toy_source(per_task=2, T=8, source="synth"))], fake_encoder(), CFG, progress=False
    )
    first = MemoryBank.open(root)
    other = ListSource([make_episode("drawer-open-v3", k, 8, source="other", emb=EMB2) for k in range(3)])
    m = build_bank(root, [("o", other)], fake_encoder(), CFG, progress=False)
    bank = MemoryBank.open(root)
    assert len(bank) == len(first) + 3 * 3  # T=8, L=4, stride 2: starts 0, 2, 4
    assert set(m["sources"]) == {"synth", "other"} and set(m["embodiments"]) == {"toy-arm", "toy-arm-2"}
    np.testing.assert_array_equal(bank.vectors[: len(first)], first.vectors)  # earlier ids unchanged
    q = bank.vectors[:5]
    _, ids = bank.search(q, 50, include=Filter(sources={"other"}))
    assert set(bank.payload(ids[ids >= 0])["source"]) == {"other"}
    _, ids = bank.search(q, 50, exclude=Filter(embodiments={"toy-arm"}))
    assert set(bank.payload(ids[ids >= 0])["embodiment"]) == {"toy-arm-2"}
    with pytest.raises(BankError, match="Did you mean 'hammer-v3'"):
        bank.search(q, 5, include=Filter(tasks={"hamer-v3"}))


def test_each_robot_is_encoded_with_its_own_cameras(tmp_path):
    """A bank of two robots whose cameras have different names: each robot's fragments are encoded from
    its own cameras (recorded per robot), so either robot's query finds the other's fragments."""
    root = tmp_path / "b"
    franka = ("front", "side")
    arm = ListSource([make_episode("hammer-v3", k, 8, source="arm") for k in range(2)])
    other = ListSource(
        [make_episode("hammer-v3", k, 8, source="franka", emb=EMB2, cams=franka) for k in range(2)]
    )
    m = build_bank(root, [("a", arm), ("f", other)], fake_encoder(), CFG, progress=False)
    assert m["cameras"] == list(CAMS)
    assert m["embodiment_cameras"] == {"toy-arm": list(CAMS), "toy-arm-2": list(franka)}
    bank = MemoryBank.open(root)
    assert len(bank) == 4 * 3 and bank.embodiments() == {"toy-arm", "toy-arm-2"}
    # the same pictures under other camera names give the same memory vectors
    p = bank.payload(np.arange(len(bank)))
    a, f = np.flatnonzero(p["source"] == "arm"), np.flatnonzero(p["source"] == "franka")
    np.testing.assert_allclose(p["obs_vec"][a], p["obs_vec"][f], atol=1e-6)
    np.testing.assert_allclose(bank.vectors[a], bank.vectors[f], atol=1e-6)
    # a robot keeps its cameras: a later source of it without them is refused, naming the camera
    wrong = ListSource([make_episode("hammer-v3", 5, 8, source="franka", emb=EMB2)])
    with pytest.raises(BankError, match="no camera 'front'.*'toy-arm-2'"):
        build_bank(root, [("w", wrong)], fake_encoder(), CFG, progress=False)
    # cameras asked for explicitly must be every source's
    with pytest.raises(BankError, match="no camera 'corner'"):
        build_bank(
            tmp_path / "c",
            [("a", arm), ("f", other)],
            fake_encoder(),
            BuildConfig(fragment_length=4, stride=2, cameras=CAMS),
            progress=False,
        )


def test_refuses_other_encoder_or_fragment_parameters(tmp_path):
    root = tmp_path / "b"
    build_bank(root, [("a", toy_source(per_task=1, T=6))], fake_encoder(), CFG, progress=False)
    more = [("b", toy_source(per_task=2, T=6, source="more"))]
    with pytest.raises(BankError, match="different encoder"):
        build_bank(root, more, fake_encoder(text_version="v2"), CFG, progress=False)
    with pytest.raises(BankError, match="stride=2"):
        build_bank(root, more, fake_encoder(), BuildConfig(fragment_length=4, stride=3), progress=False)
    with pytest.raises(BankError, match="fragment_length=4"):
        build_bank(root, more, fake_encoder(), BuildConfig(fragment_length=8, stride=2), progress=False)


def test_ann_index_chosen_above_threshold_and_updated_on_append(tmp_path):
    root = tmp_path / "b"
    cfg = BuildConfig(fragment_length=4, stride=2, commit_every=20, index=IndexConfig(flat_threshold=30))
    m = build_bank(root, [("a", toy_source(per_task=1, T=8))], fake_encoder(), cfg, progress=False)
    assert m["index"]["kind"] == "flat" and m["index"]["rows"] == 9
    m = build_bank(
        root, [("b", toy_source(per_task=3, T=8, source="b"))], fake_encoder(), cfg, progress=False
    )
    assert m["index"]["kind"] == "ivf" and m["index"]["rows"] == 36
    assert sorted(p.name for p in root.glob("index-*.faiss")) == [m["index"]["file"]]
    bank = MemoryBank.open(root)
    scores, _ = bank.search(bank.vectors[:36], 1)
    assert (scores[:, 0] > 0.999).mean() > 0.9  # each vector finds itself (or its exact duplicate)


def test_build_config_validation():
    with pytest.raises(BankError, match="stride must be >= 1, got 0"):
        BuildConfig(stride=0)
    with pytest.raises(BankError, match="cameras"):
        BuildConfig(cameras=())
