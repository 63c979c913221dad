"""The content checksums of a dataset's episodes: checked when a dataset is opened, and an episode's identity.

raea's writer records, in each episode's ``meta/episodes`` row, the sha256 and size of the files it wrote
for that episode (data parquet, videos, audio). Opening a dataset checks them cheaply (size and
modification time against stamps of an earlier full check, :mod:`raea.integrity`); ``raea data verify``
hashes every file. Datasets raea did not write carry no checksums: their files are hashed (once, then
stamped) when an identity is needed.

The metadata is protected by content digests the writer records in each episode's row (checked on opening,
cheaply, and by ``raea data verify``; see :func:`check_meta`): ``raea/row_sha256`` of the row's other
fields (its ``stats/...`` columns aside, which readers do not load), ``raea/info_sha256`` of what readers
take from ``meta/info.json`` (:data:`INFO_KEYS`; its totals are re-derived from the rows) and
``raea/raea_sha256`` of what they take from ``meta/raea.json`` (:data:`RAEA_KEYS`). ``meta/tasks.parquet``
must list the rows' task strings in the order the episodes first used them (the order the writer appends
them in; a trailing unused task, left by an interrupted write, is allowed). Datasets written before the
digests existed carry none: those checks are skipped (verify notes it).

An episode's identity (:func:`episode_key`) is the hash of its files' checksums: two collections that
happen to name their episodes alike (the same task and index) are still different episodes, and the same
episode is recognised wherever its dataset folder is.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from raea.datasets import format as fmt
from raea.integrity import Stamps, check_file, sha256_file, sha256_strings

ROW_SHA256 = "raea/row_sha256"
INFO_SHA256 = "raea/info_sha256"
RAEA_SHA256 = "raea/raea_sha256"
DIGEST_COLUMNS = (ROW_SHA256, INFO_SHA256, RAEA_SHA256)
"""The ``meta/episodes`` columns holding an episode row's metadata digests (strings; null when not recorded)."""
INFO_KEYS = ("codebase_version", "robot_type", "fps", "features", "chunks_size", "data_path", "video_path")
"""What readers take from ``meta/info.json`` (covered by ``raea/info_sha256``)."""
RAEA_KEYS = ("source", "embodiment")
"""What readers take from ``meta/raea.json`` (covered by ``raea/raea_sha256``; the fingerprint is only
matched by a resuming writer)."""


def _digest(value: Any) -> str:
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def info_digest(info: Mapping[str, Any]) -> str:
    """The digest of what readers take from ``meta/info.json`` (:data:`INFO_KEYS`)."""
    return _digest({k: info.get(k) for k in INFO_KEYS})


def raea_digest(raea: Mapping[str, Any] | None) -> str:
    """The digest of what readers take from ``meta/raea.json`` (:data:`RAEA_KEYS`)."""
    return _digest({k: (raea or {}).get(k) for k in RAEA_KEYS})


def row_digest(row: Mapping[str, Any]) -> str:
    """The digest of an episode row's fields (as pyarrow's ``to_pylist`` gives them), its ``stats/...``
    columns and ``raea/row_sha256`` aside."""
    return _digest({k: v for k, v in row.items() if k != ROW_SHA256 and not k.startswith("stats/")})


def row_problem(row: Mapping[str, Any], where: Path, i: int) -> str | None:
    """A problem if episode row ``i`` (read from ``where``) records a digest its fields do not match."""
    digest = row.get(ROW_SHA256)
    if digest is None or row_digest(row) == digest:
        return None
    return (
        f"{where}: the metadata row of episode {i} does not match its digest ({ROW_SHA256}): the row was "
        "edited after it was written, or is corrupt"
    )


def tasks_problem(tasks: Sequence[str], rows: Sequence[Mapping[str, Any]], path: Path) -> str | None:
    """A problem unless ``tasks`` starts with the rows' task strings in the order they were first used."""
    used: list[str] = []
    seen: set[str] = set()
    for row in rows:
        for t in row.get("tasks") or []:
            if t not in seen:
                seen.add(t)
                used.append(t)
    if list(tasks[: len(used)]) == used:
        return None
    k = next(
        (n for n, (a, b) in enumerate(zip(tasks, used, strict=False)) if a != b), min(len(tasks), len(used))
    )
    got = repr(tasks[k]) if k < len(tasks) else "nothing"
    return (
        f"{path}: lists {got} as task {k}, where the episodes' metadata (meta/episodes) has {used[k]!r}: the "
        "file was edited or is corrupt"
    )


def check_meta(ds: Any) -> tuple[list[str], int]:
    """(problems, rows recording no digest) of the metadata digests of a dataset (see the module doc).

    Args:
        ds: a :class:`~raea.datasets.reader.LeRobotDataset` (its rows, ``info``, ``raea``, ``tasks``).
    """
    rows: list[dict[str, Any]] = ds._episodes
    files: list[Path] = getattr(ds, "_row_files", None) or [ds.root / fmt.EPISODES_DIR] * len(rows)
    problems: list[str] = []
    unrecorded = 0
    want = {INFO_SHA256: info_digest(ds.info), RAEA_SHA256: raea_digest(ds.raea)}
    bad: dict[str, int] = {}
    for i, (row, where) in enumerate(zip(rows, files, strict=True)):
        if row.get(ROW_SHA256) is None:
            unrecorded += 1
            continue
        problem = row_problem(row, where, i)
        if problem is not None:
            problems.append(problem)
            continue
        for column, digest in want.items():
            if row.get(column) is not None and row[column] != digest:
                bad.setdefault(column, i)
    for column, path, keys in (
        (INFO_SHA256, fmt.INFO_PATH, INFO_KEYS),
        (RAEA_SHA256, fmt.RAEA_PATH, RAEA_KEYS),
    ):
        if column in bad:
            problems.append(
                f"{ds.root / path}: what readers take from it ({', '.join(keys)}) is not what the episodes "
                f"were written with (digest {column} of episode {bad[column]} in meta/episodes): the file "
                "was edited or is corrupt"
            )
    if unrecorded < len(rows) and ds.version == fmt.V30:
        problem = tasks_problem(ds.tasks, rows, ds.root / fmt.TASKS_PATH)
        problems += [problem] if problem else []
    return problems, unrecorded


def stored_checksums(ds: Any, i: int) -> list[tuple[Path, str, int]] | None:
    """``(path, sha256, size)`` of each file raea's writer committed for episode ``i`` (``None``: none stored)."""
    row = ds._row(i)
    files, shas, sizes = row.get("raea/files"), row.get("raea/sha256"), row.get("raea/sizes")
    if not files or shas is None or sizes is None:
        return None
    return [(ds.root / f, str(h), int(n)) for f, h, n in zip(files, shas, sizes, strict=True)]


def check_files(ds: Any, *, full: bool = False, progress: bool = False) -> list[str]:
    """Problems with the stored checksums of every episode's files (empty: all match).

    Args:
        ds: a :class:`~raea.datasets.reader.LeRobotDataset`.
        full: hash every file (else a file unchanged since its last full check is trusted).
        progress: show a progress bar.
    """
    from tqdm import tqdm

    stamps = Stamps(ds.root)
    problems: list[str] = []
    for i in tqdm(range(len(ds)), desc="checksums", unit="episode", disable=not progress):
        for path, sha, size in stored_checksums(ds, i) or []:
            problem = check_file(path, sha, size=size, stamps=None if full else stamps)
            if problem is not None:
                problems.append(f"episode {i}: {problem}")
            elif full:
                stamps.record(path, sha)
    stamps.save()
    return problems


def episode_key(ds: Any, i: int, stamps: Stamps | None = None) -> str:
    """Episode ``i``'s identity: the sha256 of its files' content (computed once for foreign datasets)."""
    stored = stored_checksums(ds, i)
    if stored is not None:
        return sha256_strings(sha for _, sha, _ in stored)
    stamps = stamps if stamps is not None else Stamps(ds.root)
    paths = [ds.data_path(i), *(ds.video_path(i, c) for c in ds.cameras if _is_video(ds, c))]
    return sha256_strings([str(i), *(_hashed(p, stamps) for p in paths)])


def _is_video(ds: Any, camera: str) -> bool:
    return ds.features[ds._camera_keys[camera]]["dtype"] == "video"


def _hashed(path: Path, stamps: Stamps) -> str:
    """The sha256 of a file of a dataset without stored checksums (stamped, so hashed once)."""
    known = stamps.lookup(path)
    if known is not None:
        return known
    sha = sha256_file(path)
    stamps.record(path, sha)
    return sha
