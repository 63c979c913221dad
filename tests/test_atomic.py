"""raea.atomic: temp files beside the target, fsync levels, cleanup on errors, staged publishing."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import numpy as np
import pytest

from raea import atomic
from raea.atomic import (
    atomic_path,
    publish,
    remove_temp_files,
    save_npy_atomic,
    save_npz_atomic,
    temp_path,
    write_bytes_atomic,
    write_json_atomic,
)


class Boom(RuntimeError):
    pass


@pytest.fixture
def fsyncs(monkeypatch: pytest.MonkeyPatch) -> list[tuple[int, bool]]:
    """Records ``(inode, is_folder)`` of everything ``os.fsync`` is called on (it still syncs)."""
    calls: list[tuple[int, bool]] = []
    real = os.fsync

    def spy(fd: int) -> None:
        st = os.fstat(fd)
        calls.append((st.st_ino, stat.S_ISDIR(st.st_mode)))
        real(fd)

    monkeypatch.setattr(atomic.os, "fsync", spy)
    return calls


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp") or p.name.startswith("."))


def test_atomic_path_renames_into_place_and_makes_the_folder(tmp_path: Path) -> None:
    final = tmp_path / "new" / "sub" / "a.bin"
    with atomic_path(final) as tmp:
        assert tmp.parent == final.parent and tmp.name.startswith(".a.bin.") and tmp.suffix == ".tmp"
        assert tmp.exists() and not final.exists()
        tmp.write_bytes(b"new")
    assert final.read_bytes() == b"new"
    assert _leftovers(final.parent) == []


def test_atomic_path_keeps_the_old_file_and_removes_the_temp_on_error(tmp_path: Path) -> None:
    final = tmp_path / "a.json"
    final.write_text("old")
    with pytest.raises(Boom), atomic_path(final) as tmp:
        tmp.write_text("half")
        raise Boom
    assert final.read_text() == "old"
    assert _leftovers(tmp_path) == []


def test_atomic_path_removes_the_temp_when_the_rename_fails(tmp_path: Path) -> None:
    final = tmp_path / "taken"
    final.mkdir()
    (final / "child").write_text("x")  # a non-empty folder cannot be replaced by a file
    with pytest.raises(OSError), atomic_path(final) as tmp:
        tmp.write_bytes(b"data")
    assert final.is_dir() and _leftovers(tmp_path) == []


def test_fsync_levels(tmp_path: Path, fsyncs: list[tuple[int, bool]]) -> None:
    folder_ino = tmp_path.stat().st_ino
    write_bytes_atomic(tmp_path / "default", b"1")
    assert fsyncs == [((tmp_path / "default").stat().st_ino, False)]  # the file only (rename keeps the inode)
    fsyncs.clear()
    write_bytes_atomic(tmp_path / "durable", b"2", fsync_parent=True)
    assert fsyncs == [((tmp_path / "durable").stat().st_ino, False), (folder_ino, True)]  # file, then folder
    fsyncs.clear()
    write_bytes_atomic(tmp_path / "fast", b"3", fsync=False)
    assert fsyncs == [] and (tmp_path / "fast").read_bytes() == b"3"
    assert _leftovers(tmp_path) == []


def test_no_folder_fsync_when_the_block_fails(tmp_path: Path, fsyncs: list[tuple[int, bool]]) -> None:
    with pytest.raises(Boom), atomic_path(tmp_path / "x", fsync_parent=True):
        raise Boom
    assert fsyncs == [] and _leftovers(tmp_path) == [] and not (tmp_path / "x").exists()


def test_write_json_atomic_options(tmp_path: Path) -> None:
    path = tmp_path / "a.json"
    write_json_atomic(path, {"name": "café"})
    assert path.read_text() == '{\n  "name": "caf\\u00e9"\n}\n'
    write_json_atomic(path, {"name": "café"}, indent=4, ensure_ascii=False, fsync=False)
    assert path.read_bytes() == '{\n    "name": "café"\n}\n'.encode()
    assert json.loads(path.read_text(encoding="utf-8")) == {"name": "café"}


def test_save_npz_atomic_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "a.npz"
    save_npz_atomic(path, x=np.arange(3))
    assert np.array_equal(np.load(path)["x"], np.arange(3)) and _leftovers(tmp_path) == []


def test_staged_files_publish_together_and_leftovers_are_swept(
    tmp_path: Path, fsyncs: list[tuple[int, bool]]
) -> None:
    finals = [tmp_path / "a" / "one.bin", tmp_path / "b" / "two.bin"]
    staged = [(temp_path(f), f) for f in finals]
    for k, (tmp, _) in enumerate(staged):
        tmp.write_bytes(bytes([k]))
    assert not any(f.exists() for f in finals)
    publish(staged)
    assert [f.read_bytes() for f in finals] == [b"\x00", b"\x01"]
    assert sorted(ino for ino, is_dir in fsyncs if is_dir) == sorted(f.parent.stat().st_ino for f in finals)
    orphan = temp_path(tmp_path / "a" / "three.bin")  # as if the process died before publishing
    (tmp_path / "a" / "keep.tmp").write_text("not hidden: not ours")
    assert remove_temp_files(tmp_path) == [orphan]
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["keep.tmp", "one.bin"]


def test_dataset_json_keeps_lerobot_formatting(tmp_path: Path, fsyncs: list[tuple[int, bool]]) -> None:
    from raea.datasets import format as fmt

    path = tmp_path / "meta" / "info.json"
    fmt.write_json(path, {"task": "öffne"})
    assert path.read_text(encoding="utf-8") == '{\n    "task": "öffne"\n}\n'
    assert [is_dir for _, is_dir in fsyncs] == [False, True]  # durable: file, then folder
    fsyncs.clear()
    fmt.write_json(path, {"task": 1}, sync=False)
    assert fsyncs == [] and json.loads(path.read_text()) == {"task": 1}


def test_two_writers_of_one_npy_each_rename_a_whole_file(tmp_path) -> None:
    """Two processes caching the same features write one file at once: neither trips over the other's
    temp file (a fixed temp name made the second rename fail), and the file is one writer's whole."""
    final = tmp_path / "ep-00000.pooled.npy"
    with atomic_path(final, suffix=".npy", fsync=False) as first:
        np.save(first, np.zeros(3))
        save_npy_atomic(final, np.ones(3), fsync=False)  # the other writer, while the first is mid-write
        assert np.array_equal(np.load(final), np.ones(3))
    assert np.array_equal(np.load(final), np.zeros(3))
    assert [p.name for p in tmp_path.iterdir()] == [final.name]
