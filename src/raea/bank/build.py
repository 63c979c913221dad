"""Building the policy memory bank M from episode datasets (paper §3.2).

Each episode is cut into fragments (:func:`raea.schema.make_fragments`); every fragment's instruction is
text-encoded (``instr_vec``, 384-d) and its keyframe images are image-encoded per camera and averaged
(``obs_vec``, 1280-d). The memory vector is the paper's fusion of both: each projected to the common size,
averaged and L2-normalised (:class:`raea.encoders.MultiModalEncoder`).

Crash safety (:mod:`raea.bank.writer`): a build commits segments of whole episodes and resumes after a
kill without losing or duplicating data; an add commits all its episodes at once. Episodes are known by
their content identity, so none is skipped for having another's name, and the build says how many it
skipped as already in the bank.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from raea.bank import index as vindex
from raea.bank.manifest import MANIFEST, BankError, read_manifest
from raea.bank.writer import BankWriter, EpisodeInfo, modality_encoder
from raea.datasets import EpisodeSource, dataset_views
from raea.encoders.fusion import observation_modality
from raea.schema import STATE_VIEW, Episode, Fragment, make_fragments

DEFAULT_FRAGMENT_LENGTH = 16
DEFAULT_STRIDE = 8
"""Stride 8 keeps stride 4's retrieval precision at half the bank size (BENCHMARKS.md, "Retrieval
quality"). The memory vector depends only on the keyframe and the instruction, so the length does not
change retrieval; L = 2 * stride makes consecutive fragments overlap by half, so every step is in two
fragments' action chunks."""


@dataclass(frozen=True)
class BuildConfig:
    """How fragments are cut, encoded and committed.

    Attributes:
        fragment_length: steps per fragment (``L``).
        stride: steps between fragment starts.
        cameras: cameras whose keyframes are encoded (mean of per-camera vectors); ``None`` = every camera of
            the first dataset (then fixed for the bank; another robot's dataset without them is encoded with
            its own cameras, :func:`source_cameras`).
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


def encode_fragments(
    fragments: Sequence[Fragment], encoder: Any, cameras: Sequence[str], batch_size: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Returns ``(instr_vec (F, 384), obs_vec (F, 1280), memory (F, dim))`` for ``fragments``.

    ``obs_vec`` is the mean of the per-camera pooled image vectors of each keyframe; ``memory`` is the fused
    text+image vector. Identical instructions are encoded once.
    """
    observation = observation_modality(encoder)
    text, image = modality_encoder(encoder, "text"), modality_encoder(encoder, observation)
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
            frames = np.stack([f.keyframe[cam] for f in fragments[lo : lo + batch_size]])  # or states
            obs[lo : lo + batch_size] += np.asarray(image.encode(frames), np.float32)
    obs /= len(cameras)
    memory = encoder.fuse(
        {"text": encoder.project("text", instr), observation: encoder.project(observation, obs)}
    )
    return instr, obs, np.asarray(memory, np.float32)


class _Pending:
    """Fragments of whole episodes waiting to be committed; encoded every ``batch_size`` fragments so that
    the episodes' frames can be freed early."""

    def __init__(self, writer: BankWriter, fingerprints: dict) -> None:
        self.writer, self.fingerprints = writer, fingerprints
        self.cameras: list[str] = []
        self.raw: list[Fragment] = []
        self.done: list[Fragment] = []
        self.keys: list[str] = []
        self.arrays: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.episodes: list[EpisodeInfo] = []

    def add(self, ep: Episode, key: str, cameras: list[str]) -> None:
        """Queues ``ep``'s fragments, their keyframes taken from ``cameras`` (its robot's)."""
        cfg = self.writer.config
        if cameras != self.cameras:
            self.encode()  # a batch is encoded with one set of cameras
            self.cameras = cameras
        fragments = make_fragments(ep, cfg.fragment_length, cfg.stride, cameras=self.cameras)
        self.raw += fragments
        self.keys += [key] * len(fragments)
        self.episodes.append(EpisodeInfo(ep.source, ep.episode_id, key, ep.embodiment))
        shapes = self.writer.manifest.setdefault("image_shapes", {})
        for cam in self.cameras:
            shapes.setdefault(cam, list(ep.view(cam).shape[1:3]))  # the state view: []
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
            arrays = tuple(np.concatenate(a) for a in zip(*self.arrays, strict=True))
            self.writer.commit(self.done, self.keys, arrays, self.episodes, self.fingerprints)  # type: ignore[arg-type]
        self.done, self.keys, self.arrays, self.episodes = [], [], [], []


def _write(
    writer: BankWriter,
    sources: Sequence[tuple[str, EpisodeSource]],
    todo: list[tuple[str, int, str]],
    fingerprints: dict | None,
    progress: bool,
    explicit: bool = False,
) -> None:
    by_name = dict(sources)
    cams = {name: source_cameras(writer.manifest, name, ds, explicit) for name, ds in sources}
    pending = _Pending(writer, fingerprints or {})
    for name, i, key in tqdm(todo, desc=f"bank -> {writer.root}", unit="episode", disable=not progress):
        pending.add(by_name[name].load_episode(i, cameras=cams[name]), key, cams[name])
    pending.commit()


def source_cameras(manifest: dict, name: str, ds: EpisodeSource, explicit: bool = False) -> list[str]:
    """The cameras whose keyframes encode ``ds``'s episodes in the bank of ``manifest`` (recorded there
    under ``embodiment_cameras``, by robot).

    A bank may hold several robots (paper §3.3), each seen by its own cameras; the memory vector is the
    mean over a fragment's cameras, so fragments of different robots stay comparable. A robot keeps the
    cameras it was first encoded with; a new robot takes the bank's cameras (``manifest["cameras"]``)
    where it has them, else, unless those were asked for explicitly, all of its own.

    Raises:
        BankError: the source lacks the cameras its robot (or the ``explicit`` request) needs.
    """
    own = list(ds.cameras) or (list(ds.load_episode(0).cameras) if len(ds) else [])
    robot = ds.embodiment.name
    recorded = manifest.setdefault("embodiment_cameras", {})
    want = recorded.get(robot) or list(manifest["cameras"])
    if want == [STATE_VIEW]:  # a bank of the state view: every source must store the environment state
        own = [v for v in dataset_views(ds) if v == STATE_VIEW]
    missing = [c for c in want if c not in own]
    if missing and (robot in recorded or explicit or not own):
        whose = f"the bank's robot {robot!r}" if robot in recorded else "the bank"
        raise BankError(f"{name}: has no camera {missing[0]!r}, which {whose} encodes; its cameras are {own}")
    cameras = own if missing else want
    recorded[robot] = cameras
    return cameras


def _episodes(sources: Sequence[tuple[str, EpisodeSource]]) -> list[tuple[str, int, str]]:
    """``(source name, episode index, episode key)`` of every episode of the sources, in order; an episode
    that appears twice (the same content in two sources) is listed once."""
    out, seen = [], set()
    for name, ds in sources:
        for i in range(len(ds)):
            key = ds.episode_key(i)
            if key not in seen:
                seen.add(key)
                out.append((name, i, key))
    return out


def build_bank(
    out: str | Path,
    sources: Sequence[tuple[str, EpisodeSource]],
    encoder: Any,
    config: BuildConfig = BuildConfig(),
    fingerprints: dict[str, dict] | None = None,
    progress: bool = True,
) -> dict:
    """Builds (or resumes, or appends to) the bank at ``out`` from ``sources``.

    Episodes already in the bank (by content identity) are skipped, and the manifest's
    ``skipped_episodes`` says how many. A build that fails before it commits anything to a new bank leaves
    no bank behind.

    Args:
        out: bank directory.
        sources: ``(name, dataset)`` pairs; ``name`` (e.g. the dataset path) labels progress and fingerprints.
        encoder: a ``MultiModalEncoder`` with ``"text"`` and ``"image"`` encoders.
        config: fragment and commit parameters.
        fingerprints: ``{episode source name: {dataset name: fingerprint}}`` recorded in the manifest.
        progress: show a tqdm bar.

    Returns:
        the final manifest, with ``skipped_episodes``: episodes of the sources that were already in the bank.
    """
    cameras = _cameras(Path(out), sources, config)
    writer = BankWriter(out, encoder, config, cameras)
    try:
        every = _episodes(sources)
        todo = [e for e in every if e[2] not in writer.committed]
        _write(writer, sources, todo, fingerprints, progress, explicit=bool(config.cameras))
        manifest = writer.finish()
    except BaseException:
        if writer.created and not writer.manifest["segments"]:
            writer.remove_if_new()
        writer.close()
        raise
    writer.close()
    return {**manifest, "skipped_episodes": len(every) - len(todo)}


def add_episodes(
    bank: str | Path,
    sources: Sequence[tuple[str, EpisodeSource]],
    encoder: Any,
    fingerprints: dict[str, dict] | None = None,
    progress: bool = True,
) -> dict:
    """Appends the episodes of ``sources`` to an existing, complete bank, all at once (``raea bank add``).

    The new fragments are retrievable as soon as it returns: the index is brought up to date only when the
    rows outside it grow past :data:`~raea.bank.writer.INDEX_LAG`; until then they are searched exactly.
    The manifest is written once, at the end, so a killed add leaves the bank as it was.

    Raises:
        BankError: the bank is missing or incomplete, the encoder or fragment parameters differ, a source
            holds no episode, or an episode is already in the bank (nothing is added then).
    """
    manifest = read_manifest(Path(bank))
    config = BuildConfig(
        fragment_length=int(manifest["fragment_length"]),
        stride=int(manifest["stride"]),
        index=vindex.IndexConfig(
            **{k: v for k, v in (manifest.get("index") or {}).get("config", {}).items()}
        ),
    )
    writer = BankWriter(bank, encoder, config, list(manifest["cameras"]), atomic=True)
    try:
        todo = _episodes(sources)
        if not todo:
            raise BankError("the sources hold no episode to add")
        dupes = [(name, i) for name, i, key in todo if key in writer.committed]
        if dupes:
            name, i = dupes[0]
            raise BankError(
                f"{len(dupes)} episode(s) are already in the bank {bank} (e.g. episode {i} of {name}); nothing was added"
            )
        _write(writer, sources, todo, fingerprints, progress)
        return writer.finish(reindex=False)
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
