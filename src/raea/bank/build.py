"""Building the policy memory bank M from episode datasets (paper §3.2).

Each episode is cut into fragments (:func:`raea.schema.make_fragments`); every fragment's instruction is
text-encoded (``instr_vec``, 384-d) and its keyframe images are image-encoded per camera and averaged
(``obs_vec``, 1280-d). The memory vector is the paper's fusion of both: each projected to the common size,
averaged and L2-normalised (:class:`raea.encoders.MultiModalEncoder`).

Crash safety: fragments are committed in segments of whole episodes (Parquet file, then vector rows, then
the manifest, which is the commit point); anything not in the manifest is discarded on restart and the build
skips the episodes already committed, so a killed build resumes without losing or duplicating data.
"""

from __future__ import annotations

import fcntl
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from tqdm import tqdm

from raea.bank import index as vindex
from raea.bank.manifest import (
    MANIFEST,
    SEGMENTS_DIR,
    VECTORS,
    BankError,
    new_manifest,
    read_manifest,
    sha256_file,
    sha256_rows,
    vectors_append,
    vectors_create,
    vectors_open,
    vectors_set_rows,
    vectors_shape,
    write_manifest,
)
from raea.bank.segments import fragments_table, read_segment, write_segment
from raea.datasets import EpisodeSource
from raea.schema import EmbodimentSpec, Episode, Fragment, make_fragments

DEFAULT_FRAGMENT_LENGTH = 16
DEFAULT_STRIDE = 8
"""Chosen by ``benchmarks/bench_retrieval.py`` on 50 Meta-World tasks (2 bank + 1 held-out episode each, 2
cameras at 128², unseen paraphrases; text+image queries, no diversity rule, k=4): stride 4 -> 1854
fragments, precision@4 0.876, top-1 0.905; stride 8 -> 1000 fragments, 0.870 / 0.915; stride 16 -> 576,
0.815 / 0.890. Stride 8 keeps stride 4's quality at half the bank size; stride 16 loses. The memory vector
depends only on the keyframe and the instruction, so the length does not change retrieval; L = 2 * stride
makes consecutive fragments overlap by half, so every step is in two fragments' action chunks."""


class EpisodeInfo(NamedTuple):
    """What a commit records about an episode (its frames are not kept)."""

    source: str
    episode_id: str
    embodiment: EmbodimentSpec


@dataclass(frozen=True)
class BuildConfig:
    """How fragments are cut, encoded and committed.

    Attributes:
        fragment_length: steps per fragment (``L``).
        stride: steps between fragment starts.
        cameras: cameras whose keyframes are encoded (mean of per-camera vectors); ``None`` = every camera of
            the first episode (then fixed for the bank).
        batch_size: fragments encoded per batch.
        commit_every: fragments per committed segment (commits happen at episode boundaries).
        index: FAISS index parameters.
    """

    fragment_length: int = DEFAULT_FRAGMENT_LENGTH
    stride: int = DEFAULT_STRIDE
    cameras: tuple[str, ...] | None = None
    batch_size: int = 64
    commit_every: int = 512
    index: vindex.IndexConfig = field(default_factory=vindex.IndexConfig)

    def __post_init__(self) -> None:
        for name in ("fragment_length", "stride", "batch_size", "commit_every"):
            if getattr(self, name) < 1:
                raise BankError(f"BuildConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.cameras is not None and len(self.cameras) == 0:
            raise BankError("BuildConfig.cameras must name at least one camera, or be None for all")


def _json_normal(x: Any) -> Any:
    return json.loads(json.dumps(x, sort_keys=True))


def modality_encoder(encoder: Any, modality: str) -> Any:
    """The per-modality encoder inside a :class:`MultiModalEncoder` (raises naming what it holds)."""
    encoders = getattr(encoder, "encoders", None)
    if not encoders or modality not in encoders:
        have = sorted(encoders) if encoders else []
        raise BankError(f"the bank needs a {modality!r} encoder; the MultiModalEncoder holds {have}")
    return encoders[modality]


def encode_fragments(
    fragments: Sequence[Fragment], encoder: Any, cameras: Sequence[str], batch_size: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Returns ``(instr_vec (F, 384), obs_vec (F, 1280), memory (F, dim))`` for ``fragments``.

    ``obs_vec`` is the mean of the per-camera pooled image vectors of each keyframe; ``memory`` is the fused
    text+image vector. Identical instructions are encoded once.
    """
    text, image = modality_encoder(encoder, "text"), modality_encoder(encoder, "image")
    uniq, inverse = np.unique(
        np.asarray([f.instruction for f in fragments], dtype=object), return_inverse=True
    )
    instr_u = np.concatenate(
        [text.encode(list(uniq[i : i + batch_size])) for i in range(0, len(uniq), batch_size)]
    )
    instr = np.asarray(instr_u, np.float32)[inverse]
    obs = np.zeros((len(fragments), image.dim), np.float32)
    for cam in cameras:
        for lo in range(0, len(fragments), batch_size):
            frames = np.stack([f.keyframe[cam] for f in fragments[lo : lo + batch_size]])
            obs[lo : lo + batch_size] += np.asarray(image.encode(frames), np.float32)
    obs /= len(cameras)
    memory = encoder.fuse({"text": encoder.project("text", instr), "image": encoder.project("image", obs)})
    return instr, obs, np.asarray(memory, np.float32)


class BankWriter:
    """Appends fragments to a bank directory, crash-safely; one writer at a time (file lock).

    Opening an existing bank checks that the encoder identity and fragment parameters match, discards
    uncommitted leftovers of an interrupted build, and learns which episodes are already committed.
    """

    def __init__(self, root: str | Path, encoder: Any, config: BuildConfig, cameras: Sequence[str]) -> None:
        self.root = Path(root)
        self.encoder = encoder
        self.config = config
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = open(self.root / ".lock", "w")  # noqa: SIM115 - held for the writer's lifetime
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as e:
            raise BankError(
                f"another build is writing to {self.root} (lock {self.root / '.lock'} is held)"
            ) from e
        identity = _json_normal(encoder.identity())
        if (self.root / MANIFEST).exists():
            self.manifest = read_manifest(self.root)
            self._check_compatible(identity, cameras)
        else:
            self.manifest = new_manifest(
                encoder=identity,
                dim=int(encoder.dim),
                instr_dim=int(modality_encoder(encoder, "text").dim),
                obs_dim=int(modality_encoder(encoder, "image").dim),
                fragment_length=config.fragment_length,
                stride=config.stride,
                cameras=list(cameras),
                modalities=["text", "image"],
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

    def _committed_episodes(self) -> set[tuple[str, str]]:
        out: set[tuple[str, str]] = set()
        for seg in self.manifest["segments"]:
            t = read_segment(
                self.root / seg["file"], columns=["source", "episode_id"], expect_rows=seg["rows"]
            )
            out.update(zip(t.column("source").to_pylist(), t.column("episode_id").to_pylist(), strict=True))
        return out

    def commit(
        self,
        fragments: Sequence[Fragment],
        instr: np.ndarray,
        obs: np.ndarray,
        memory: np.ndarray,
        episodes: Sequence[EpisodeInfo],
        origin: dict[str, dict],
    ) -> None:
        """Commits whole episodes' fragments as one segment: Parquet file, vector rows, then the manifest."""
        if not fragments:
            return
        m = self.manifest
        first = int(m["vectors"]["rows"])
        name = f"{SEGMENTS_DIR}/seg-{len(m['segments']):06d}.parquet"
        write_segment(self.root / name, fragments_table(fragments, first, instr, obs))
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
        write_manifest(self.root, m)
        self.committed.update((e.source, e.episode_id) for e in episodes)

    def finalize_index(self) -> dict:
        """Brings the FAISS index up to date with every committed row (incremental add where possible)."""
        m = self.manifest
        n = int(m["vectors"]["rows"])
        old = m.get("index")
        if old and old["rows"] == n:
            return old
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
        kind = vindex.index_kind(index)
        name = f"index-{n:09d}.faiss"
        vindex.save_index(index, self.root / name)
        m["index"] = {
            "file": name,
            "kind": kind,
            "rows": n,
            "sha256": sha256_file(self.root / name),
            "config": tuned.to_dict(),
            "measured_recall@10": round(recall, 4),
        }
        write_manifest(self.root, m)
        if old and old["file"] != name:
            (self.root / old["file"]).unlink(missing_ok=True)
        return m["index"]

    def close(self) -> None:
        if not self._lock.closed:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()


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


def _pending_episodes(
    sources: Sequence[tuple[str, EpisodeSource]], committed: set[tuple[str, str]]
) -> Iterator[tuple[str, int]]:
    for name, ds in sources:
        for i in range(len(ds)):
            meta = ds.episode_meta(i)
            if (str(meta["source"]), str(meta["episode_id"])) not in committed:
                yield name, i


class _Pending:
    """Fragments of whole episodes waiting to be committed; encoded every ``batch_size`` fragments so that
    the episodes' frames can be freed early."""

    def __init__(self, writer: BankWriter, cameras: list[str], fingerprints: dict) -> None:
        self.writer, self.cameras, self.fingerprints = writer, cameras, fingerprints
        self.raw: list[Fragment] = []
        self.done: list[Fragment] = []
        self.arrays: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.episodes: list[EpisodeInfo] = []

    def add(self, ep: Episode) -> None:
        cfg = self.writer.config
        self.raw += make_fragments(ep, cfg.fragment_length, cfg.stride, cameras=self.cameras)
        self.episodes.append(EpisodeInfo(ep.source, ep.episode_id, ep.embodiment))
        shapes = self.writer.manifest.setdefault("image_shapes", {})
        for cam in self.cameras:
            shapes.setdefault(cam, list(ep.images[cam].shape[1:3]))
        if len(self.raw) >= cfg.batch_size:
            self.encode()
        if len(self.done) + len(self.raw) >= cfg.commit_every:
            self.commit()

    def encode(self) -> None:
        if self.raw:
            self.arrays.append(
                encode_fragments(self.raw, self.writer.encoder, self.cameras, self.writer.config.batch_size)
            )
            self.done += [replace(f, keyframe={}) for f in self.raw]  # drop the frames
            self.raw = []

    def commit(self) -> None:
        self.encode()
        if self.done:
            instr, obs, memory = (np.concatenate(a) for a in zip(*self.arrays, strict=True))
            self.writer.commit(self.done, instr, obs, memory, self.episodes, self.fingerprints)
        self.done, self.arrays, self.episodes = [], [], []


def build_bank(
    out: str | Path,
    sources: Sequence[tuple[str, EpisodeSource]],
    encoder: Any,
    config: BuildConfig = BuildConfig(),
    fingerprints: dict[str, dict] | None = None,
    progress: bool = True,
) -> dict:
    """Builds (or resumes, or appends to) the bank at ``out`` from ``sources``.

    Args:
        out: bank directory.
        sources: ``(name, dataset)`` pairs; ``name`` (e.g. the dataset path) labels progress and fingerprints.
        encoder: a ``MultiModalEncoder`` with ``"text"`` and ``"image"`` encoders.
        config: fragment and commit parameters.
        fingerprints: ``{episode source name: {dataset name: fingerprint}}`` recorded in the manifest.
        progress: show a tqdm bar.

    Returns:
        the final manifest.
    """
    cameras = _cameras(Path(out), sources, config)
    writer = BankWriter(out, encoder, config, cameras)
    try:
        todo = list(_pending_episodes(sources, writer.committed))
        by_name = dict(sources)
        pending = _Pending(writer, cameras, fingerprints or {})
        for name, i in tqdm(todo, desc=f"bank build -> {out}", unit="episode", disable=not progress):
            pending.add(by_name[name].load_episode(i, cameras=cameras))
        pending.commit()
        writer.finalize_index()
        return writer.manifest
    finally:
        writer.close()


def _cameras(out: Path, sources: Sequence[tuple[str, EpisodeSource]], config: BuildConfig) -> list[str]:
    if config.cameras:
        return list(config.cameras)
    if (out / MANIFEST).exists():
        return list(read_manifest(out)["cameras"])
    for _, ds in sources:
        cams = getattr(ds, "cameras", None)
        if cams:
            return list(cams)
        if len(ds):
            return list(ds.load_episode(0).cameras)
    raise BankError("no episodes in any source; nothing to build")
