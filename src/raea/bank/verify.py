"""Integrity checks of a memory bank directory (``raea bank verify``; paper §3.2's memory bank M).

Every committed file is checked against the checksums the manifest recorded when it was written: the
manifest's own checksum, each segment file, each segment's vector rows, and the index file; row counts and
fragment ids must agree across manifest, segments, vectors and index; vectors must be finite unit rows.

What an interrupted write leaves beyond the committed state (vector rows past the committed count, segment
and index files the manifest does not name, temp files) is no problem: readers never see it and the next
writer removes it (:class:`raea.bank.writer.BankWriter`). :func:`verify_bank` reports it as a note.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from raea.bank import index as vindex
from raea.bank.manifest import (
    SEGMENTS_DIR,
    BankError,
    read_manifest,
    sha256_rows,
    vectors_open,
    vectors_shape,
)
from raea.bank.segments import read_segment
from raea.integrity import Stamps, check_file, sha256_file


def _check_segments(root: Path, m: dict, progress: bool) -> list[str]:
    problems, expected = [], 0
    for seg in tqdm(m["segments"], desc="segments", unit="seg", disable=not progress):
        path = root / seg["file"]
        if seg["first_id"] != expected:
            problems.append(
                f"manifest: segment {seg['file']} starts at id {seg['first_id']}, expected {expected}"
            )
        expected = seg["first_id"] + seg["rows"]
        if not path.is_file():
            problems.append(f"{path}: missing")
            continue
        if sha256_file(path) != seg["sha256"]:
            problems.append(f"{path}: checksum mismatch (file changed or corrupt)")
            continue
        try:
            t = read_segment(path, columns=["fragment_id"], expect_rows=seg["rows"])
        except BankError as e:
            problems.append(str(e))
            continue
        ids = t.column("fragment_id").to_numpy()
        if not np.array_equal(ids, np.arange(seg["first_id"], seg["first_id"] + seg["rows"])):
            problems.append(
                f"{path}: fragment ids are not {seg['first_id']}..{seg['first_id'] + seg['rows'] - 1}"
            )
    if expected != m["counts"]["fragments"] or expected != m["vectors"]["rows"]:
        problems.append(
            f"manifest: segments hold {expected} rows, counts.fragments={m['counts']['fragments']}, "
            f"vectors.rows={m['vectors']['rows']}"
        )
    if sum(m["tasks"].values()) != expected:
        problems.append(f"manifest: task counts sum to {sum(m['tasks'].values())}, not {expected}")
    return problems


def _check_vectors(root: Path, m: dict, notes: list[str] | None = None) -> list[str]:
    """Problems of the vectors file's committed rows. Rows past the committed ones (a killed build or add
    leaves them; readers never see them, the next writer trims them) are noted in ``notes`` if given."""
    path = root / m["vectors"]["file"]
    rows = int(m["vectors"]["rows"])
    try:
        (n, dim), _ = vectors_shape(path)
        vecs = vectors_open(path, rows)
    except (BankError, OSError) as e:
        return [f"{path}: {e}"]
    problems = []
    if n > rows and notes is not None:
        notes.append(
            f"{path}: holds {n - rows} row(s) past the {rows} the manifest commits, left by an interrupted "
            "write (not part of the bank; the next build or add removes them)"
        )
    if dim != m["dim"]:
        problems.append(f"{path}: dim {dim}, the manifest says {m['dim']}")
    for seg in m["segments"]:
        lo, hi = seg["first_id"], seg["first_id"] + seg["rows"]
        if hi <= rows and sha256_rows(vecs, lo, hi) != seg["vectors_sha256"]:
            problems.append(f"{path}: rows {lo}..{hi - 1} (segment {seg['file']}) fail their checksum")
    for lo in range(0, rows, 65_536):
        block = np.asarray(vecs[lo : lo + 65_536])
        norms = np.linalg.norm(block, axis=1)
        if not np.isfinite(block).all() or np.abs(norms - 1).max(initial=0) > 1e-3:
            problems.append(f"{path}: rows {lo}..{lo + len(block) - 1} hold non-finite or non-unit vectors")
    return problems


def _check_index(root: Path, m: dict) -> list[str]:
    info = m.get("index")
    if not info:
        return [] if m["counts"]["fragments"] == 0 else ["manifest: no index recorded (rerun the build)"]
    path = root / info["file"]
    if not path.is_file():
        return [f"{path}: missing"]
    if sha256_file(path) != info["sha256"]:
        return [f"{path}: checksum mismatch (file changed or corrupt)"]
    try:
        index = vindex.load_index(path)
    except RuntimeError as e:
        return [f"{path}: unreadable ({e})"]
    problems = []
    if index.ntotal != info["rows"] or index.d != m["dim"]:
        problems.append(
            f"{path}: {index.ntotal} rows of dim {index.d}; manifest says {info['rows']} of {m['dim']}"
        )
    if vindex.index_kind(index) != info["kind"]:
        problems.append(f"{path}: is a {vindex.index_kind(index)} index, manifest says {info['kind']}")
    return problems


def check_files(root: Path, m: dict, full: bool = False) -> list[str]:
    """The consumers' check of a bank's committed files against the manifest's checksums (empty: all
    match): segments and the index by their sha256, the vectors by their segments' row checksums. With
    ``full=False`` a file unchanged since its last full check is trusted (:class:`raea.integrity.Stamps`)."""
    stamps = Stamps(root)
    problems = []
    for seg in m["segments"]:
        problem = check_file(root / seg["file"], seg["sha256"], stamps=None if full else stamps)
        problems += [problem] if problem else []
        if not problem and full:
            stamps.record(root / seg["file"], seg["sha256"])
    vectors, digest = root / m["vectors"]["file"], m["vectors"].get("digest")
    if not digest or full or not stamps.trusted(vectors, digest):
        bad = _check_vectors(root, m)
        problems += bad
        if not bad and digest:
            stamps.record(vectors, digest)
    index = m.get("index")
    if index:
        problem = check_file(root / index["file"], index["sha256"], stamps=None if full else stamps)
        problems += [problem] if problem else []
    stamps.save()
    return problems


def _leftovers(root: Path, m: dict) -> list[str]:
    """Notes on files an interrupted write left that the manifest does not commit (see the module doc)."""
    keep = {seg["file"] for seg in m["segments"]} | {(m.get("index") or {}).get("file")}
    files = [*sorted(root.glob(f"{SEGMENTS_DIR}/*.parquet")), *sorted(root.glob("index-*.faiss"))]
    files += [*sorted(root.glob(".*.tmp")), *sorted(root.glob(f"{SEGMENTS_DIR}/.*.tmp"))]
    return [
        f"{p}: not committed by the manifest, left by an interrupted write (the next build or add removes it)"
        for p in files
        if str(p.relative_to(root)) not in keep
    ]


def verify_bank(root: str | Path, progress: bool = True, notes: list[str] | None = None) -> list[str]:
    """All problems found in the bank at ``root`` (empty list = healthy); each names the file.

    What an interrupted write left beyond the committed state is not a problem: it is appended to
    ``notes`` when a list is given.

    Raises:
        BankError: ``root`` holds no bank at all (no manifest; nothing to verify).
    """
    root = Path(root)
    if not (root / "manifest.json").is_file():
        raise BankError(f"{root} is not a memory bank: it has no manifest.json; nothing to verify")
    try:
        m = read_manifest(root)
    except BankError as e:
        return [str(e)]
    incomplete = (
        []
        if m.get("complete")
        else [f"{root}: the bank is not complete (its build was interrupted or failed; rerun it)"]
    )
    found: list[str] = []
    try:
        problems = (
            incomplete
            + _check_segments(root, m, progress)
            + _check_vectors(root, m, found)
            + _check_index(root, m)
        )
        found += _leftovers(root, m)
    except (KeyError, TypeError, AttributeError) as e:
        return [f"{root / 'manifest.json'}: malformed field ({e!r})"]
    if notes is not None:
        notes += found
    return problems
