"""The content checksums of a dataset's episodes: checked when a dataset is opened, and an episode's identity.

raea's writer records, in each episode's ``meta/episodes`` row, the sha256 and size of the files it wrote
for that episode (data parquet, videos, audio). Opening a dataset checks them cheaply (size and
modification time against stamps of an earlier full check, :mod:`raea.integrity`); ``raea data verify``
hashes every file. Datasets raea did not write carry no checksums: their files are hashed (once, then
stamped) when an identity is needed.

An episode's identity (:func:`episode_key`) is the hash of its files' checksums: two collections that
happen to name their episodes alike (the same task and index) are still different episodes, and the same
episode is recognised wherever its dataset folder is.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from raea.integrity import Stamps, check_file, sha256_file, sha256_strings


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
