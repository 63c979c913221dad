"""Episodes are known by content, so none is silently dropped; only complete banks are used; bank add.

- Two collections whose episodes share names (same task, same index) are both kept, whether built
  together, one after the other, or resumed after a build was cut off; the build says what it skipped.
- A first build that fails leaves nothing that looks like a bank; a build cut off leaves an incomplete
  bank that consumers refuse until it is finished.
- ``bank add`` appends a dataset in one commit: retrievable at once, duplicates refused, a failed add
  leaves the bank as it was; a flipped byte in the vectors is refused on opening.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from bank_synth import CAMS, EMB, SIZE, fake_encoder, make_episode

from raea.bank import (
    BankError,
    BuildConfig,
    Filter,
    MemoryBank,
    Retriever,
    RetrieverConfig,
    add_episodes,
    build_bank,
    verify_bank,
)
from raea.datasets import LeRobotWriter, open_dataset

CFG = BuildConfig(fragment_length=4, stride=2, batch_size=4, commit_every=6)


def _dataset(root: Path, task: str, n: int, shift: float = 0.0) -> Path:
    """``n`` episodes named ``task/00000k`` (the same names for every ``shift``; other content)."""
    with LeRobotWriter(
        root,
        embodiment=EMB,
        fps=10.0,
        robot_type="toy",
        source="synth",
        cameras={c: (SIZE, SIZE) for c in CAMS},
    ) as w:
        for k in range(n):
            ep = make_episode(task, k, T=8)
            ep.actions = ep.actions + np.float32(shift)
            ep.fps = 10.0
            w.add_episode(ep)
    return root


def _sources(*roots: Path) -> list:
    return [(str(r), open_dataset(r)) for r in roots]


@pytest.fixture
def two(tmp_path) -> tuple[Path, Path]:
    return _dataset(tmp_path / "a", "hammer-v3", 2), _dataset(tmp_path / "b", "hammer-v3", 2, shift=0.5)


def test_two_collections_with_the_same_episode_names_are_both_kept(two, tmp_path) -> None:
    a, b = two
    assert open_dataset(a).episode_meta(0)["episode_id"] == open_dataset(b).episode_meta(0)["episode_id"]
    together = build_bank(tmp_path / "both", _sources(a, b), fake_encoder(), CFG, progress=False)
    one_after = build_bank(tmp_path / "seq", _sources(a), fake_encoder(), CFG, progress=False)
    assert one_after["counts"]["episodes"] == 2
    one_after = build_bank(tmp_path / "seq", _sources(a, b), fake_encoder(), CFG, progress=False)
    assert one_after["skipped_episodes"] == 2  # said, not silent: a's two episodes were already in
    assert together["counts"] == one_after["counts"] and together["counts"]["episodes"] == 4
    assert together["counts"]["fragments"] == 12  # 3 fragments of each of the 4 episodes
    assert verify_bank(tmp_path / "seq", progress=False) == []


def test_a_build_cut_off_is_refused_until_finished_and_resumes_with_every_episode(two, tmp_path) -> None:
    a, b = two
    with pytest.raises(KeyboardInterrupt):
        build_bank(tmp_path / "cut", _sources(a, b), fake_encoder(fail_after=5), CFG, progress=False)
    cut = json.loads((tmp_path / "cut" / "manifest.json").read_text())
    assert cut["complete"] is False and cut["counts"]["episodes"] == 2  # one segment committed
    with pytest.raises(BankError, match="not complete"):
        MemoryBank.open(tmp_path / "cut")
    assert any("not complete" in p for p in verify_bank(tmp_path / "cut", progress=False))
    done = build_bank(tmp_path / "cut", _sources(a, b), fake_encoder(), CFG, progress=False)
    assert done["counts"]["episodes"] == 4 and len(MemoryBank.open(tmp_path / "cut")) == 12


def test_a_failed_first_build_leaves_no_bank(two, tmp_path) -> None:
    a, _ = two
    with pytest.raises(Exception, match="nope"):
        build_bank(
            tmp_path / "failed", _sources(a), fake_encoder(), BuildConfig(cameras=("nope",)), progress=False
        )
    assert (
        not (tmp_path / "failed" / "manifest.json").exists()
        and not (tmp_path / "failed" / "vectors.npy").exists()
    )
    with pytest.raises(BankError, match="not a memory bank"):
        MemoryBank.open(tmp_path / "failed")


def test_bank_add_appends_at_once_refuses_duplicates_and_fails_atomically(two, tmp_path) -> None:
    a, b = two
    bank = tmp_path / "bank"
    build_bank(bank, _sources(a), fake_encoder(), CFG, progress=False)
    before = json.loads((bank / "manifest.json").read_text())
    with pytest.raises(KeyboardInterrupt):  # an add cut off part-way: the bank is as it was
        add_episodes(bank, _sources(b), fake_encoder(fail_after=1), progress=False)
    assert json.loads((bank / "manifest.json").read_text()) == before
    assert len(MemoryBank.open(bank)) == before["counts"]["fragments"]
    m = add_episodes(bank, _sources(b), fake_encoder(), progress=False)
    assert m["counts"]["episodes"] == 4 and m["complete"]
    opened = MemoryBank.open(bank)
    keys = {open_dataset(b).episode_key(i) for i in range(2)}
    assert keys <= opened.episode_keys()
    retriever = Retriever(opened, fake_encoder(), RetrieverConfig(k=4, diversity_threshold=None))
    _, ids = retriever.retrieve(
        {"instr_vec": fake_encoder().encoders["text"].encode(["do the hammer-v3 task"])},
        include=Filter(episode_keys=frozenset(keys)),
    )
    assert (ids >= 0).all()  # the new fragments are retrievable at once
    with pytest.raises(BankError, match="already in the bank"):
        add_episodes(bank, _sources(b), fake_encoder(), progress=False)
    assert verify_bank(bank, progress=False) == []


def test_a_flipped_byte_in_the_vectors_is_refused(two, tmp_path) -> None:
    a, _ = two
    bank = tmp_path / "bank"
    build_bank(bank, _sources(a), fake_encoder(), CFG, progress=False)
    MemoryBank.open(bank)  # intact: opens
    copy = tmp_path / "copy"
    shutil.copytree(bank, copy)
    raw = bytearray((copy / "vectors.npy").read_bytes())
    raw[-7] ^= 0x04
    (copy / "vectors.npy").write_bytes(bytes(raw))
    with pytest.raises(BankError, match="fail their checksum"):
        MemoryBank.open(copy)
    assert any("fail their checksum" in p for p in verify_bank(copy, progress=False))
