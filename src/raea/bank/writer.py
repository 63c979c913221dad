"""Writing a memory bank crash-safely: segments, vector rows, the index, and the manifest that commits them.

A bank's manifest is its single commit point. A **build** commits a segment of whole episodes at a time
(manifest ``complete: false`` until the index covers the build, so a killed build resumes and no consumer
uses it meanwhile); an **add** (:func:`raea.bank.build.add_episodes`) stages all its segments and commits them
with one manifest write, so a killed add leaves the bank as it was. Anything the manifest does not reference
is discarded when a writer opens the bank. Episodes are known by their content identity
(``EpisodeSource.episode_key``), so two datasets whose episodes share a name are both kept.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from raea.atomic import acquire_lock, release_lock
from raea.bank import index as vindex
from raea.bank.manifest import (
    MANIFEST,
    SEGMENTS_DIR,
    VECTORS,
    BankError,
    new_manifest,
    read_manifest,
    sha256_rows,
    vectors_append,
    vectors_create,
    vectors_digest,
    vectors_open,
    vectors_set_rows,
    vectors_shape,
    write_manifest,
)
from raea.bank.segments import fragments_table, read_segment, write_segment
from raea.encoders.fusion import observation_modality
from raea.integrity import Stamps, sha256_file
from raea.schema import EmbodimentSpec, Fragment

LOCK_NAME = ".lock"
"""The file in the bank folder a writer holds an exclusive ``flock`` on while it writes."""

INDEX_LAG = 2048
"""An add leaves up to this many rows (or 5% of the bank, if more) outside the index; they are searched
exactly, so they are retrievable at once, and the index is brought up to date when the tail grows past it."""


class EpisodeInfo(NamedTuple):
    """What a commit records about an episode (its frames are not kept)."""

    source: str
    episode_id: str
    key: str
    embodiment: EmbodimentSpec


def _json_normal(x: Any) -> Any:
    return json.loads(json.dumps(x, sort_keys=True))


def modality_encoder(encoder: Any, modality: str) -> Any:
    """The per-modality encoder inside a :class:`MultiModalEncoder` (raises naming what it holds)."""
    encoders = getattr(encoder, "encoders", None)
    if not encoders or modality not in encoders:
        have = sorted(encoders) if encoders else []
        raise BankError(f"the bank needs a {modality!r} encoder; the MultiModalEncoder holds {have}")
    return encoders[modality]


class BankWriter:
    """Appends fragments to a bank directory, crash-safely; one writer at a time (file lock).

    Opening an existing bank checks that the encoder identity and fragment parameters match, discards
    uncommitted leftovers of an interrupted write, and learns which episodes are already committed.

    Args:
        root: the bank directory.
        encoder: the ``MultiModalEncoder`` (its identity must be the bank's).
        config: fragment parameters and the index config (a :class:`raea.bank.build.BuildConfig`).
        cameras: cameras whose keyframes are encoded.
        atomic: stage every commit and write the manifest once, in :meth:`finish` (an add); otherwise each
            commit is written at once and the bank is incomplete until :meth:`finish` (a build).
    """

    def __init__(
        self, root: str | Path, encoder: Any, config: Any, cameras: Sequence[str], atomic: bool = False
    ) -> None:
        self.root = Path(root)
        self.encoder, self.config, self.atomic = encoder, config, atomic
        self.created = not (self.root / MANIFEST).exists()
        self._lock: int | None = acquire_lock(self.root, LOCK_NAME, "another bank build", BankError)
        try:
            self._open(list(cameras))
        except BaseException:
            self.close()
            raise

    def _open(self, cameras: list[str]) -> None:
        encoder, config = self.encoder, self.config
        identity = _json_normal(encoder.identity())
        if not self.created:
            self.manifest = read_manifest(self.root)
            self._check_compatible(identity, cameras)
            if self.atomic and not self.manifest.get("complete"):
                raise BankError(
                    f"bank {self.root} is not complete (a build was interrupted); rerun its build first"
                )
        else:
            self.manifest = new_manifest(
                encoder=identity,
                dim=int(encoder.dim),
                instr_dim=int(modality_encoder(encoder, "text").dim),
                obs_dim=int(modality_encoder(encoder, observation_modality(encoder)).dim),
                fragment_length=config.fragment_length,
                stride=config.stride,
                cameras=cameras,
                modalities=["text", observation_modality(encoder)],
            )
            vectors_create(self.root / VECTORS, int(encoder.dim))
            write_manifest(self.root, self.manifest)
        self._discard_uncommitted()
        self.committed = self._committed_episodes()

    def _check_compatible(self, identity: dict, cameras: Sequence[str]) -> None:
        m = self.manifest
        if m["encoder"] != identity:
            raise BankError(
                f"bank {self.root} was built with encoder identity {m['encoder']}; refusing to append vectors "
                f"from a different encoder {identity}"
            )
        want = {
            "fragment_length": self.config.fragment_length,
            "stride": self.config.stride,
            "cameras": list(cameras),
        }
        for key, value in want.items():
            if m[key] != value:
                raise BankError(
                    f"bank {self.root} has {key}={m[key]!r}; refusing to append with {key}={value!r}"
                )

    def _discard_uncommitted(self) -> None:
        m = self.manifest
        keep = {seg["file"] for seg in m["segments"]}
        for p in (self.root / SEGMENTS_DIR).glob("*.parquet") if (self.root / SEGMENTS_DIR).is_dir() else []:
            if f"{SEGMENTS_DIR}/{p.name}" not in keep:
                p.unlink()
        index_file = (m.get("index") or {}).get("file")
        for p in self.root.glob("index-*.faiss"):
            if p.name != index_file:
                p.unlink()
        for p in [*self.root.glob(".*.tmp"), *self.root.glob(f"{SEGMENTS_DIR}/.*.tmp")]:
            p.unlink()
        rows = int(m["vectors"]["rows"])
        (n, _), _ = vectors_shape(self.root / VECTORS)
        if n != rows:
            vectors_open(self.root / VECTORS, rows)  # raises if committed rows are missing
            vectors_set_rows(self.root / VECTORS, rows)

    def _committed_episodes(self) -> set[str]:
        out: set[str] = set()
        for seg in self.manifest["segments"]:
            t = read_segment(self.root / seg["file"], columns=["episode_key"], expect_rows=seg["rows"])
            out.update(t.column("episode_key").to_pylist())
        return out

    def commit(
        self,
        fragments: Sequence[Fragment],
        keys: Sequence[str],
        arrays: tuple[np.ndarray, np.ndarray, np.ndarray],
        episodes: Sequence[EpisodeInfo],
        origin: dict[str, dict],
    ) -> None:
        """Commits whole episodes' fragments as one segment: Parquet file, vector rows, then (unless
        ``atomic``) the manifest. ``keys`` holds each fragment's episode key; ``arrays`` the raw instruction
        and observation features and the memory vectors."""
        if not fragments:
            return
        instr, obs, memory = arrays
        m = self.manifest
        first = int(m["vectors"]["rows"])
        name = f"{SEGMENTS_DIR}/seg-{len(m['segments']):06d}.parquet"
        write_segment(self.root / name, fragments_table(fragments, first, instr, obs, keys))
        vectors_append(self.root / VECTORS, first, memory)
        vecs = vectors_open(self.root / VECTORS, first + len(fragments))
        m["segments"].append(
            {
                "file": name,
                "rows": len(fragments),
                "first_id": first,
                "sha256": sha256_file(self.root / name),
                "vectors_sha256": sha256_rows(vecs, first, first + len(fragments)),
            }
        )
        m["vectors"]["rows"] = first + len(fragments)
        _count_into(m, fragments, episodes, origin)
        self.committed.update(e.key for e in episodes)
        if not self.atomic:
            m["complete"] = False
            write_manifest(self.root, m)

    def finish(self, *, reindex: bool = True) -> dict:
        """Brings the index up to date (all rows, or within :data:`INDEX_LAG` with ``reindex=False``),
        records the vectors' digest, and commits the manifest as complete; returns it.

        Raises:
            BankError: the bank would hold no fragment at all.
        """
        m = self.manifest
        rows = int(m["vectors"]["rows"])
        if rows == 0:
            raise BankError(f"bank {self.root}: the sources hold no episode to put in it; nothing was built")
        lag = rows - int((m.get("index") or {}).get("rows", 0))
        old = (m.get("index") or {}).get("file")
        if reindex or lag > max(INDEX_LAG, rows // 20):
            self._update_index()
        m["vectors"]["digest"] = vectors_digest(m)
        m["complete"] = True
        write_manifest(self.root, m)
        if old and old != m["index"]["file"]:  # only now: the committed manifest no longer names it
            (self.root / old).unlink(missing_ok=True)
        stamps = Stamps(self.root)
        for seg in m["segments"]:
            stamps.record(self.root / seg["file"], seg["sha256"])
        stamps.record(self.root / VECTORS, m["vectors"]["digest"])
        if m.get("index"):
            stamps.record(self.root / m["index"]["file"], m["index"]["sha256"])
        stamps.save()
        return m

    def _update_index(self) -> None:
        """Brings the FAISS index up to date with every row (incremental add where possible)."""
        m = self.manifest
        n = int(m["vectors"]["rows"])
        old = m.get("index")
        if old and old["rows"] == n:
            return
        vecs = vectors_open(self.root / VECTORS, n)
        cfg = self.config.index
        kind = cfg.resolve_kind(n)
        if old and cfg.kind == "auto" and "flat" not in (kind, old["kind"]):
            kind = old["kind"]  # keep the approximate kind the bank's data chose (see build_tuned)
        if old and old["kind"] == kind and (kind != "ivf" or n <= 2 * old["rows"]):
            index = vindex.load_index(self.root / old["file"])
            vindex.add_rows(index, vecs, index.ntotal)
            tuned, recall = vindex.tune_search(index, vecs, cfg)
        else:
            index, tuned, recall = vindex.build_tuned(vecs, cfg, kind)
        name = f"index-{n:09d}.faiss"
        vindex.save_index(index, self.root / name)
        m["index"] = {
            "file": name,
            "kind": vindex.index_kind(index),
            "rows": n,
            "sha256": sha256_file(self.root / name),
            "config": tuned.to_dict(),
            "measured_recall@10": round(recall, 4),
        }

    def remove_if_new(self) -> None:
        """After a failed first build: removes what it made, so nothing that looks like a bank is left."""
        if not self.created:
            return
        for name in (MANIFEST, VECTORS):
            (self.root / name).unlink(missing_ok=True)
        shutil.rmtree(self.root / SEGMENTS_DIR, ignore_errors=True)
        for p in self.root.glob("index-*.faiss"):
            p.unlink()

    def close(self) -> None:
        if self._lock is not None:
            release_lock(self._lock)
            self._lock = None


def _count_into(
    m: dict, fragments: Sequence[Fragment], episodes: Sequence[EpisodeInfo], origin: dict
) -> None:
    for e in episodes:
        src = m["sources"].setdefault(e.source, {"episodes": 0, "fragments": 0, "datasets": {}})
        src["episodes"] += 1
        src["datasets"].update(origin.get(e.source, {}))
        emb = m["embodiments"].setdefault(e.embodiment.name, {"fragments": 0, "spec": e.embodiment.to_dict()})
        emb["spec"] = e.embodiment.to_dict()
    for f in fragments:
        m["sources"][f.source]["fragments"] += 1
        m["tasks"][f.task] = m["tasks"].get(f.task, 0) + 1
        m["embodiments"][f.embodiment]["fragments"] += 1
    m["counts"] = {
        "fragments": int(m["vectors"]["rows"]),
        "episodes": int(m["counts"]["episodes"]) + len(episodes),
        "segments": len(m["segments"]),
    }
