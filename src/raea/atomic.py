"""Atomic file writes: write a temp file beside the target, fsync it, rename it into place.

Every long job in raea (collection, bank builds, training, evaluation cells) relies on these, so that a
process killed at any moment leaves either the old file or the new one, never half of one.

Temp files are named ``.NAME.XXXXXXXX.tmp`` (hidden, in the target's folder, so :func:`os.replace` is
atomic); :func:`remove_temp_files` sweeps up the ones a killed process left. Durability has two levels:
``fsync`` (default on) flushes the file's bytes before the rename, ``fsync_parent`` also flushes the
folder after it, so that the rename itself survives a power cut. Writers that must make several files
appear together stage them with :func:`temp_path`, :func:`fsync_file` and :func:`publish`.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from raea.errors import UserError

TEMP_SUFFIX = ".tmp"
"""Suffix of :func:`temp_path`'s names; :func:`remove_temp_files` looks for it."""


def temp_path(final: str | Path, suffix: str = TEMP_SUFFIX) -> Path:
    """Creates an empty temp file beside ``final`` (making its folder) and returns its path.

    Args:
        final: the file the temp file will be renamed to.
        suffix: the temp file's suffix (e.g. ``".npz"`` for writers that insist on an extension).
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=suffix, dir=final.parent)
    os.close(fd)
    return Path(name)


def fsync_file(path: str | Path) -> None:
    """Flushes a written file's bytes to disk."""
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def fsync_dir(folder: str | Path) -> None:
    """Flushes a folder's entries (renames, new files) to disk; a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(
    final: str | Path, suffix: str = TEMP_SUFFIX, *, fsync: bool = True, fsync_parent: bool = False
) -> Iterator[Path]:
    """Yields a fresh temp path in ``final``'s folder; renames it over ``final`` if the block succeeds.

    On an exception (in the block, the fsync or the rename) the temp file is removed and ``final`` is
    left as it was.

    Args:
        final: the file to write.
        suffix: the temp file's suffix.
        fsync: flush the temp file to disk before the rename.
        fsync_parent: flush ``final``'s folder after the rename (makes the rename itself durable).
    """
    final = Path(final)
    tmp = temp_path(final, suffix)
    try:
        yield tmp
        if fsync:
            fsync_file(tmp)
        os.replace(tmp, final)
        if fsync_parent:
            fsync_dir(final.parent)
    finally:
        tmp.unlink(missing_ok=True)


def publish(staged: Sequence[tuple[Path, Path]]) -> None:
    """Renames fully written (and fsynced) temp files to their final names, then fsyncs their folders.

    For making several files appear together (e.g. an episode's data, videos and audio just before its
    metadata commit); the caller removes the temp files if this raises.

    Args:
        staged: ``(temp, final)`` pairs, renamed in order.
    """
    for tmp, final in staged:
        os.replace(tmp, final)
    for folder in {final.parent for _, final in staged}:
        fsync_dir(folder)


def remove_temp_files(root: str | Path) -> list[Path]:
    """Deletes the temp files (``.*.tmp``) an interrupted write left under ``root``; returns them."""
    removed = []
    for p in Path(root).rglob(f".*{TEMP_SUFFIX}"):
        if p.is_file():
            p.unlink()
            removed.append(p)
    return removed


def write_bytes_atomic(
    path: str | Path, data: bytes, *, fsync: bool = True, fsync_parent: bool = False
) -> None:
    """Writes ``data`` to ``path`` atomically (``fsync``, ``fsync_parent``: see :func:`atomic_path`)."""
    with atomic_path(path, fsync=fsync, fsync_parent=fsync_parent) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: str | Path, text: str, *, fsync: bool = True, fsync_parent: bool = False) -> None:
    """Writes ``text`` UTF-8 encoded to ``path`` atomically (see :func:`atomic_path`)."""
    write_bytes_atomic(path, text.encode(), fsync=fsync, fsync_parent=fsync_parent)


def write_json_atomic(
    path: str | Path,
    obj: Any,
    indent: int = 2,
    *,
    ensure_ascii: bool = True,
    fsync: bool = True,
    fsync_parent: bool = False,
) -> None:
    """Writes ``obj`` as JSON (and a final newline) to ``path`` atomically.

    Args:
        path: the file to write.
        obj: a JSON-serialisable value.
        indent: :func:`json.dumps`'s indent.
        ensure_ascii: escape non-ASCII characters (``False`` writes them as UTF-8).
        fsync: flush the file before the rename.
        fsync_parent: flush the folder after the rename.
    """
    text = json.dumps(obj, indent=indent, ensure_ascii=ensure_ascii) + "\n"
    write_text_atomic(path, text, fsync=fsync, fsync_parent=fsync_parent)


def save_npz_atomic(path: str | Path, **arrays: Any) -> None:
    """Saves ``arrays`` as an uncompressed ``.npz`` at ``path`` atomically."""
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)


def save_npy_atomic(path: str | Path, array: np.ndarray, *, fsync: bool = True) -> None:
    """Saves ``array`` as a ``.npy`` at ``path`` atomically, through a temp file of its own, so that
    processes writing the same file at once (two training runs caching one dataset's features) each
    rename a whole file into place."""
    with atomic_path(path, suffix=".npy", fsync=fsync) as tmp:
        np.save(tmp, array)


def acquire_lock(folder: str | Path, name: str, what: str, error: type[Exception] = UserError) -> int:
    """Takes an exclusive ``flock`` on ``folder/name`` (creating both); returns the lock file's descriptor.

    A writer holds it for as long as it writes (a dataset, a bank, a run folder), so two processes never
    write one folder at once; :func:`release_lock` gives it back (a killed process's lock is released by
    the kernel).

    Args:
        folder: the folder a writer owns while it runs.
        name: the lock file's name inside it.
        what: how the message names the other writer ("another bank build").
        error: the exception raised when the lock is held.

    Raises:
        error: the lock is held elsewhere; the message names the folder.
    """
    import fcntl

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / name, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError as e:
        os.close(fd)
        raise error(
            f"{folder}: {what} is writing here (lock {folder / name} is held); wait for it to end"
        ) from e
    return fd


def release_lock(fd: int) -> None:
    """Gives back a lock taken by :func:`acquire_lock`."""
    import fcntl

    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)


@contextmanager
def folder_lock(
    folder: str | Path, name: str, what: str, error: type[Exception] = UserError
) -> Iterator[None]:
    """Holds :func:`acquire_lock`'s lock for the block."""
    fd = acquire_lock(folder, name, what, error)
    try:
        yield
    finally:
        release_lock(fd)
