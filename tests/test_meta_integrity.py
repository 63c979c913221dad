"""Metadata integrity beyond the corruption suite: dataset metadata digests (and datasets written before
them), ``raea bank verify``'s notes on what an interrupted write left, and checkpoint pointers and
checksums that are not what the trainer wrote."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from crash_synth import dataset_content, fake_encoder, make_episode, write_dataset
from raea.datasets import LeRobotWriter, open_dataset
from raea.datasets.checksums import DIGEST_COLUMNS
from raea.datasets.format import DatasetError, tasks_table
from raea.datasets.verify import verify_dataset

DS_PARQUET = {"compression": "snappy", "write_page_checksum": True}


@pytest.fixture
def ds(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("RAEA_CACHE", str(tmp_path / "raea-cache"))
    return write_dataset(tmp_path / "ds", ["drawer-open-v3", "reach-v3"], 2, 6)


def _episodes_file(root: Path) -> Path:
    (path,) = sorted(root.glob("meta/episodes/*/*.parquet"))
    return path


def _set(root: Path, column: str, row: int, value: object) -> None:
    path = _episodes_file(root)
    table = pq.read_table(path)
    values = table.column(column).to_pylist()
    values[row] = value
    i = table.column_names.index(column)
    pq.write_table(
        table.set_column(i, table.field(i), pa.array(values, table.field(i).type)), path, **DS_PARQUET
    )


def _drop_digests(root: Path) -> None:
    """Makes ``root`` look written before the digests existed (no digest columns)."""
    path = _episodes_file(root)
    pq.write_table(pq.read_table(path).drop_columns(list(DIGEST_COLUMNS)), path, **DS_PARQUET)


def _edit_json(path: Path, change) -> None:  # noqa: ANN001
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data, indent=4))


def _writer(root: Path) -> LeRobotWriter:
    from crash_synth import CAMERA, SIZE, embodiment

    return LeRobotWriter(
        root, embodiment=embodiment(), fps=10.0, robot_type="sawyer", source="synth",
        cameras={CAMERA: (SIZE, SIZE)}, fingerprint={"generator": "crash_synth", "version": 1},
    )  # fmt: skip


def test_a_clean_dataset_records_digests_and_verifies(ds: Path) -> None:
    table = pq.read_table(_episodes_file(ds))
    assert all(table.column(c).null_count == 0 for c in DIGEST_COLUMNS)
    notes: list[str] = []
    assert verify_dataset(ds, progress=False, notes=notes) == [] and notes == []


@pytest.mark.parametrize(
    ("column", "value"),
    [("raea/task", "reach-v3"), ("raea/episode_id", "x/000009"), ("raea/seed", 7), ("raea/success", [True] * 6),
     ("tasks", ["do reach-v3"]), ("length", 5)],
)  # fmt: skip
def test_an_edited_episode_row_is_refused(ds: Path, column: str, value: object) -> None:
    _set(ds, column, 0, value)
    with pytest.raises(DatasetError, match=r"file-000\.parquet: the metadata row of episode 0"):
        open_dataset(ds)
    assert any("episode 0 does not match its digest" in p for p in verify_dataset(ds, progress=False))
    with pytest.raises(DatasetError, match="refusing to append"):
        _writer(ds)


@pytest.mark.parametrize(
    ("file", "change"),
    [("info.json", lambda d: d.update(robot_type="franka")),
     ("info.json", lambda d: d["features"]["action"].update(names=["a", "b", "c", "d"])),
     ("raea.json", lambda d: d.update(source="other")),
     ("raea.json", lambda d: d["embodiment"].update(name="toy-franka"))],
)  # fmt: skip
def test_edited_metadata_readers_use_is_refused(ds: Path, file: str, change) -> None:  # noqa: ANN001
    _edit_json(ds / "meta" / file, change)
    with pytest.raises(
        DatasetError,
        match=f"meta/{file}: what readers take from it .* is not what the episodes were written with",
    ):
        open_dataset(ds)
    assert any(f"meta/{file}" in p for p in verify_dataset(ds, progress=False))


def test_fields_readers_ignore_may_change(ds: Path) -> None:
    clean = dataset_content(ds)
    _edit_json(ds / "meta/info.json", lambda d: d.update(total_frames=1, data_files_size_in_mb=5))
    _edit_json(ds / "meta/raea.json", lambda d: d["fingerprint"].update(version=2))
    assert len(dataset_content(ds)) == len(clean)


def test_the_task_list_must_match_the_episodes(ds: Path) -> None:
    tasks = open_dataset(ds).tasks
    pq.write_table(tasks_table([*tasks, "an unused trailing task"]), ds / "meta/tasks.parquet", **DS_PARQUET)
    assert open_dataset(ds).tasks[-1] == "an unused trailing task"  # what a killed add_episode leaves
    pq.write_table(tasks_table(tasks[::-1]), ds / "meta/tasks.parquet", **DS_PARQUET)
    with pytest.raises(DatasetError, match=r"meta/tasks\.parquet: lists 'do reach-v3' as task 0"):
        open_dataset(ds)
    assert any("meta/tasks.parquet" in p for p in verify_dataset(ds, progress=False))


def test_stats_json_must_parse_for_verify_only(ds: Path) -> None:
    (ds / "meta/stats.json").write_text("[1, 2]")
    assert any("stats.json: not a JSON object" in p for p in verify_dataset(ds, progress=False))
    (ds / "meta/stats.json").write_text('{"action": ')
    assert any("stats.json: not valid JSON" in p for p in verify_dataset(ds, progress=False))
    assert len(dataset_content(ds)) == 4  # raea's readers never read it
    (ds / "meta/stats.json").unlink()
    assert any("stats.json: missing" in p for p in verify_dataset(ds, progress=False))


def test_a_dataset_without_digests_opens_verifies_with_a_note_and_resumes(
    ds: Path, capsys: pytest.CaptureFixture
) -> None:
    from raea.cli import main

    clean = dataset_content(ds)
    _drop_digests(ds)
    _edit_json(ds / "meta/info.json", lambda d: d.update(fps=20))  # not recorded: not found (as before)
    assert len(dataset_content(ds)) == 4
    _edit_json(ds / "meta/info.json", lambda d: d.update(fps=10))
    notes: list[str] = []
    assert verify_dataset(ds, progress=False, notes=notes) == []
    assert len(notes) == 1 and "4 of 4 episode rows record no metadata digests" in notes[0]
    assert main(["data", "verify", str(ds), "--no-progress"]) == 0
    assert "note: " in capsys.readouterr().out
    with _writer(
        ds
    ) as w:  # resuming it: the new episode's row records digests, the old ones stay as they are
        w.add_episode(make_episode("hammer-v3", 0, 6))
    table = pq.read_table(_episodes_file(ds))
    assert table.column("raea/row_sha256").null_count == 4 and table.num_rows == 5
    now = dataset_content(ds)
    assert [e["episode_id"] for e in now[:4]] == [e["episode_id"] for e in clean]
    assert all(np.array_equal(a["actions"], b["actions"]) for a, b in zip(now, clean, strict=False))
    notes = []
    assert verify_dataset(ds, progress=False, notes=notes) == []
    assert "4 of 5 episode rows" in notes[0]
    _set(ds, "raea/task", 4, "edited")  # the new row is protected
    with pytest.raises(DatasetError, match="episode 4 does not match its digest"):
        open_dataset(ds)


# ------------------------------------------------------------------------------------------------ bank


def test_bank_verify_notes_what_an_interrupted_write_left(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from raea.bank import BuildConfig, build_bank, verify_bank
    from raea.bank.manifest import vectors_append

    monkeypatch.setenv("RAEA_CACHE", str(tmp_path / "cache"))
    source = write_dataset(tmp_path / "a", ["hammer-v3"], 2, 20)
    bank = tmp_path / "bank"
    m = build_bank(
        bank, [("a", open_dataset(source))], fake_encoder(), BuildConfig(fragment_length=4, stride=2)
    )
    rows = m["vectors"]["rows"]
    vectors_append(bank / "vectors.npy", rows, np.ones((3, m["dim"]), np.float32))
    (bank / "segments" / "seg-999999.parquet").write_bytes(b"partial")
    notes: list[str] = []
    assert verify_bank(bank, progress=False, notes=notes) == []
    assert any("3 row(s) past the" in n for n in notes)
    assert any("seg-999999.parquet: not committed" in n for n in notes)
    assert len(notes) == 2


# ----------------------------------------------------------------------------------------- checkpoints


def test_a_pointer_naming_no_checkpoint_folder_is_ignored(tmp_path: Path) -> None:
    from raea.train.trainer import CHECKSUMS, latest_checkpoint

    root = tmp_path / "checkpoints"
    for step in (2, 4):
        (root / f"step-{step:08d}").mkdir(parents=True)
        (root / f"step-{step:08d}" / CHECKSUMS).write_text("{}")
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / CHECKSUMS).write_text("{}")
    for pointer in (b"../elsewhere", b"\xff\xfe", b"step-00000002\n", b""):
        (root / "latest").write_bytes(pointer)
        want = "step-00000002" if pointer.startswith(b"step-") else "step-00000004"
        assert latest_checkpoint(tmp_path) == root / want


@pytest.mark.parametrize("sums", [b"[1, 2]", b'{"../model.safetensors": "00"}', b"\xff{}", b'{"a": 1}'])
def test_malformed_checkpoint_checksums_are_a_run_error(tmp_path: Path, sums: bytes) -> None:
    from raea.run import RunError
    from raea.train.trainer import CHECKSUMS, _check_checkpoint

    (tmp_path / CHECKSUMS).write_bytes(sums)
    with pytest.raises(RunError, match=CHECKSUMS):
        _check_checkpoint(tmp_path)
