"""A run folder is never mixed from two runs, never written by two trainings, never unpickled.

- Resuming needs the same settings; other settings are refused by name, and the folder is left as it was.
- A second training into a locked run folder is refused.
- A pickle planted in a checkpoint is never loaded (checkpoints are safetensors and JSON), and a corrupt
  checkpoint is refused.
- A corrupt demos file stops training (the feature cache is keyed on content, and re-checked).
"""

from __future__ import annotations

import pickle

import pytest
from train_synth import build_toy_bank, fake_encoder, train_cmd, write_demos

from raea.atomic import acquire_lock, release_lock
from raea.datasets import DatasetError
from raea.run import LOCK_NAME, RunError
from raea.train.commands import run_training
from raea.train.features import dataset_fingerprint
from raea.train.trainer import latest_checkpoint


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume")
    enc = fake_encoder()
    return root, enc, write_demos(root / "demos"), build_toy_bank(root / "bank", enc)


class _Payload:
    """Unpickling this writes a file: the proof that a pickle was loaded."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_run_resumes_only_with_the_same_settings(world) -> None:
    root, enc, demos, bank = world
    same = {"steps": 2, "checkpoint_every": 1, "lr": 1e-3}
    first = train_cmd(root, demos, bank, "run", **same)
    run_training(first, encoder=enc)
    before = latest_checkpoint(first.out)
    for changed in ({"lr": 5e-4}, {"seed": 1}, {"d_model": 64}, {"k": 1}, {"query": "text"}, {"steps": 3}):
        with pytest.raises(RunError, match="other settings") as err:
            run_training(train_cmd(root, demos, bank, "run", **{**same, **changed}), encoder=enc)
        assert next(iter(changed)) in str(err.value) or "generator" in str(err.value)
    assert latest_checkpoint(first.out) == before  # refused: nothing written
    with pytest.raises(RunError, match="other settings"):  # other demos: refused too
        run_training(train_cmd(root, write_demos(root / "demos-b", n=2), bank, "run", **same), encoder=enc)
    summary = run_training(train_cmd(root, demos, bank, "run", **same, threads=1), encoder=enc)
    assert summary["step"] == 2.0  # the same settings (threads may differ): resumed, nothing left to train


def test_a_locked_run_folder_is_refused(world) -> None:
    root, enc, demos, bank = world
    cmd = train_cmd(root, demos, bank, "locked")
    fd = acquire_lock(cmd.out, LOCK_NAME, "a test")
    try:
        with pytest.raises(RunError, match="another raea train"):
            run_training(cmd, encoder=enc)
    finally:
        release_lock(fd)
    run_training(cmd, encoder=enc)


def test_a_planted_pickle_is_never_loaded_and_a_corrupt_checkpoint_is_refused(world, tmp_path) -> None:
    root, enc, demos, bank = world
    cmd = train_cmd(root, demos, bank, "pickled", steps=2, checkpoint_every=1)
    run_training(cmd, encoder=enc)
    folder = latest_checkpoint(cmd.out)
    assert folder is not None and not list(folder.glob("*.pt"))
    marker = tmp_path / "pwned"
    for name in ("training_state.pt", "optimizer.pt", "model.pt"):
        (folder / name).write_bytes(pickle.dumps(_Payload(str(marker))))
    run_training(train_cmd(root, demos, bank, "pickled", steps=2, checkpoint_every=1), encoder=enc)  # resumes
    assert not marker.exists(), "a pickle in the checkpoint was loaded"
    folder = latest_checkpoint(cmd.out)
    assert folder is not None
    state = folder / "training_state.safetensors"
    raw = bytearray(state.read_bytes())
    raw[-1] ^= 0xFF
    state.write_bytes(bytes(raw))
    with pytest.raises(RunError, match="training_state.safetensors is missing or corrupt"):
        run_training(train_cmd(root, demos, bank, "pickled", steps=2, checkpoint_every=1), encoder=enc)


def test_a_changed_demos_file_changes_the_feature_key_and_a_corrupt_one_stops_training(
    world, tmp_path
) -> None:
    root, enc, _, bank = world
    demos = write_demos(tmp_path / "demos")
    from raea.datasets import open_dataset

    key = dataset_fingerprint(open_dataset(demos))
    assert dataset_fingerprint(open_dataset(write_demos(tmp_path / "other", n=2))) != key
    data = next((demos / "data").rglob("*.parquet"))
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    data.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="checksum mismatch"):
        run_training(train_cmd(root, demos, bank, "corrupt-demos"), encoder=enc)
    assert not (root / "corrupt-demos" / "model.safetensors").exists()
