"""Frozen-encoder features of demonstrations, computed once and cached on disk (paper §3.3: the generator
re-uses the retriever's features, >95% of the compute; training touches only the generator).

:func:`demo_features` encodes every episode of a dataset (image tokens and pooled vectors per camera,
instruction vectors per paraphrase, padded actions and proprio) into ``cache_root/<key>/``, one episode
per atomic write, so an interrupted run resumes; the instruction modality (paper Table 2: text, audio,
text+audio) and the observation modalities (point cloud) are added on top. :func:`demo_normalizer` gives
the run's normalisation statistics.

Each cache entry ends with a small sums sidecar (``ep-NNNNN.sums.json``: size and sha256 of its files,
written last, atomically): an entry whose files do not match it, or that does not load with the episode's
shapes, is re-encoded, never used. Unchanged files are not hashed again (:class:`raea.integrity.Stamps`).
An entry written before sidecars existed is checked by loading it and then gets its sidecar.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from raea.atomic import save_npy_atomic, save_npz_atomic, write_json_atomic
from raea.errors import UserError
from raea.integrity import Stamps, check_file, sha256_file
from raea.policy.normalize import Normalizer, compute_normalizer
from raea.schema import MAX_DIM, EmbodimentSpec, SchemaError


@dataclass
class EpisodeFeatures:
    """Frozen-encoder features and padded targets of one demonstration.

    Attributes:
        episode_id, task, embodiment: identity of the episode.
        tokens: ``(T, V, N, 1280)`` float16 image token maps (memory-mapped from the cache).
        pooled: ``(T, V, 1280)`` float32 pooled image vectors.
        instr: ``(P, 384)`` float32 text vectors, one per paraphrase.
        actions, proprio: ``(T, 9)`` float32 padded raw values; action_mask, proprio_mask: ``(9,)`` bool.
        pointcloud: ``(T, P, 1280)`` float32 point-cloud depth-view vectors, or ``None`` (only attached by
            :func:`with_observation_modality` for ``use_pointcloud`` runs).
        key: the episode's content identity (its dataset's ``episode_key``): retrieval in training never
            returns fragments of the sample's own episode.
    """

    episode_id: str
    task: str
    embodiment: str
    tokens: np.ndarray
    pooled: np.ndarray
    instr: np.ndarray
    actions: np.ndarray
    action_mask: np.ndarray
    proprio: np.ndarray
    proprio_mask: np.ndarray
    pointcloud: np.ndarray | None = None
    key: str = ""

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


def dataset_fingerprint(dataset: Any) -> str:
    """sha256[:16] of the dataset's content: ``info.json``, every episode's metadata and its files' content
    (:meth:`~raea.datasets.EpisodeSource.episode_key`), so a changed data or video file gives a new key."""
    h = hashlib.sha256()
    info = Path(dataset.root) / "meta" / "info.json"
    if info.is_file():
        h.update(info.read_bytes())
    for i in range(len(dataset)):
        meta = {k: v for k, v in dataset.episode_meta(i).items() if k != "embodiment"}
        h.update(json.dumps(meta, sort_keys=True, default=str).encode())
        h.update(dataset.episode_key(i).encode())
    return h.hexdigest()[:16]


def _encode_episode(dataset: Any, i: int, encoder: Any, cameras: list[str]) -> dict[str, np.ndarray]:
    from raea.encoders import observation_modality

    ep = dataset.load_episode(i, cameras=cameras)
    image, text = encoder.encoders[observation_modality(encoder)], encoder.encoders["text"]
    pooled, tokens = [], []
    for cam in cameras:
        p, t = image.encode_tokens(ep.view(cam))  # (T, 1280), (T, N, 1280); or the state's (T, 512)
        pooled.append(p)
        tokens.append(t)
    actions, amask = ep.embodiment.pad_action(ep.actions)
    proprio, pmask = ep.embodiment.pad_proprio(ep.proprio)
    return {
        "tokens": np.stack(tokens, axis=1).astype(np.float16),  # (T, V, N, 1280)
        "pooled": np.stack(pooled, axis=1).astype(np.float32),  # (T, V, 1280)
        "instr": np.asarray(text.encode(list(ep.instructions)), np.float32),  # (P, 384)
        "actions": actions,
        "action_mask": amask,
        "proprio": proprio,
        "proprio_mask": pmask,
        "meta": np.asarray(json.dumps([ep.episode_id, ep.task, ep.embodiment.name])),
    }


TOKEN_MODES = ("spatial", "pooled")
"""Image tokens per camera the generator sees: the encoder's spatial map (16 at 128²), or its pooled
vector alone (1; 16x less to cache, for many-task training)."""


def cache_features(
    dataset: Any,
    encoder: Any,
    cameras: list[str],
    cache_root: Path,
    *,
    tokens: str = "spatial",
    progress: bool = True,
) -> list[EpisodeFeatures]:
    """Encodes every episode of ``dataset`` once; cached under ``cache_root/<fingerprint>-<encoder>``.

    Each episode is written atomically (token map first, then the ``.npz``, then the sums sidecar that
    commits the entry), so an interrupted run resumes where it stopped; a damaged entry is re-encoded (see
    the module docstring). With ``tokens="pooled"`` no token map is stored and each camera's one token is
    its pooled vector; the pooled vectors are then memory-mapped from a ``.npy`` beside each ``.npz`` (10 kB
    a frame for two cameras), so many tasks' features need not fit in memory.
    """
    if tokens not in TOKEN_MODES:
        raise UserError(f"tokens must be one of {list(TOKEN_MODES)}, got {tokens!r}")
    from raea.encoders import identity_digest

    key = f"{dataset_fingerprint(dataset)}-{identity_digest(encoder.identity())}-{'+'.join(cameras)}"
    folder = Path(cache_root) / key
    folder.mkdir(parents=True, exist_ok=True)
    stamps, saved = Stamps(folder), time.monotonic()
    out = []
    for i in tqdm(range(len(dataset)), desc="features", disable=not progress):
        entry = _Entry.at(folder, i)
        arrays = _load_entry(entry, tokens, _expected(dataset, i, cameras), stamps)
        if arrays is None:  # missing, interrupted or damaged: (re-)encode it
            _write_entry(entry, _encode_episode(dataset, i, encoder, cameras), tokens, stamps)
            with np.load(entry.npz, allow_pickle=False) as z:
                arrays = {name: z[name] for name in z.files}
        episode_id, task, embodiment = json.loads(str(arrays.pop("meta")))
        if tokens == "spatial":
            maps = np.load(entry.tokens, mmap_mode="r")
        else:  # the pooled vectors, memory-mapped from a plain .npy beside the .npz
            arrays["pooled"] = _pooled_map(entry, arrays["pooled"], stamps)
            maps = arrays["pooled"][:, :, None, :]
        entry.save_sums()
        out.append(EpisodeFeatures(episode_id, task, embodiment, maps, **arrays, key=dataset.episode_key(i)))
        if time.monotonic() - saved > 30:  # a long first pass keeps what it has hashed if it is killed
            stamps.save()
            saved = time.monotonic()
    stamps.save()
    return out


SUMS_SUFFIX = ".sums.json"
"""A feature cache entry's sidecar: ``{"files": {name: [size, sha256]}}`` of its files, written last."""

_NPZ_KEYS = frozenset({"pooled", "instr", "actions", "action_mask", "proprio", "proprio_mask", "meta"})


@dataclass
class _Entry:
    """Episode ``i``'s files in a feature cache folder, and its sums (file name -> ``[size, sha256]``)."""

    npz: Path
    tokens: Path
    pooled: Path
    sums_path: Path
    sums: dict[str, list] = field(default_factory=dict)
    changed: bool = False

    @classmethod
    def at(cls, folder: Path, i: int) -> _Entry:
        stem = f"ep-{i:05d}"
        return cls(
            folder / f"{stem}.npz",
            folder / f"{stem}.tokens.npy",
            folder / f"{stem}.pooled.npy",
            folder / f"{stem}{SUMS_SUFFIX}",
        )

    def record(self, path: Path, stamps: Stamps, sha: str | None = None) -> None:
        """Notes ``path``'s size and sha256 (hashing it unless ``sha`` is given) in the sums."""
        sha = sha if sha is not None else sha256_file(path)
        self.sums[path.name] = [path.stat().st_size, sha]
        stamps.record(path, sha)
        self.changed = True

    def save_sums(self) -> None:
        """Writes the sidecar if the sums changed (best effort: an unwritable cache is still read)."""
        if not self.changed:
            return
        try:
            write_json_atomic(self.sums_path, {"files": self.sums}, indent=1, fsync=False)
            self.changed = False
        except OSError:
            pass


def _read_sums(path: Path) -> dict[str, list] | None:
    """A sidecar's records: ``{}`` when there is none (an entry written before sidecars), ``None`` when it
    is damaged."""
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        return {}
    except (OSError, ValueError):
        return None
    files = data.get("files") if isinstance(data, dict) else None
    if not isinstance(files, dict) or not all(
        isinstance(v, list) and len(v) == 2 and isinstance(v[0], int) and isinstance(v[1], str)
        for v in files.values()
    ):
        return None
    return dict(files)


@dataclass(frozen=True)
class _Expected:
    """What episode ``i``'s cached arrays must look like (``None``: not known from the dataset)."""

    length: int | None
    cameras: int
    instructions: int | None
    ids: tuple[str, str, str] | None
    masks: tuple[np.ndarray, np.ndarray] | None

    def fits(self, a: dict[str, np.ndarray], token_map: tuple[tuple[int, ...], np.dtype] | None) -> bool:
        """Whether the ``.npz`` arrays ``a`` (and the token map's shape and dtype) are the episode's."""
        if set(a) != _NPZ_KEYS or a["meta"].ndim != 0 or a["meta"].dtype.kind != "U":
            return False
        ids = json.loads(str(a["meta"]))
        if not (isinstance(ids, list) and len(ids) == 3 and all(isinstance(x, str) for x in ids)):
            return False
        if self.ids is not None and tuple(ids) != self.ids:
            return False
        T = self.length if self.length is not None else len(a["actions"])
        pooled, instr = a["pooled"], a["instr"]
        if pooled.dtype != np.float32 or pooled.ndim != 3 or pooled.shape[:2] != (T, self.cameras):
            return False
        if instr.dtype != np.float32 or instr.ndim != 2:
            return False
        if self.instructions is not None and len(instr) != self.instructions:
            return False
        for name in ("actions", "proprio"):
            if a[name].dtype != np.float32 or a[name].shape != (T, MAX_DIM):
                return False
        for name, want in zip(("action_mask", "proprio_mask"), self.masks or (None, None), strict=True):
            if a[name].dtype != np.bool_ or a[name].shape != (MAX_DIM,):
                return False
            if want is not None and not np.array_equal(a[name], want):
                return False
        if token_map is not None:
            shape, dtype = token_map
            if dtype != np.float16 or len(shape) != 4 or shape[:2] != (T, self.cameras):
                return False
            if shape[3] != pooled.shape[2]:
                return False
        return True


def _expected(dataset: Any, i: int, cameras: list[str]) -> _Expected:
    """Episode ``i``'s expected cache shapes, from its metadata alone (as :func:`_encode_episode` and the
    reader's ``load_episode`` use it)."""
    try:
        meta = dataset.episode_meta(i)
    except Exception:  # noqa: BLE001 - a source without metadata: check the shapes only
        return _Expected(None, len(cameras), None, None, None)
    emb = meta.get("embodiment")
    masks = ids = None
    if isinstance(emb, EmbodimentSpec):
        try:
            masks = (
                emb.pad_action(np.zeros((1, emb.action_dim), np.float32))[1],
                emb.pad_proprio(np.zeros((1, emb.proprio_dim), np.float32))[1],
            )
        except SchemaError:
            masks = None
        if isinstance(meta.get("episode_id"), str) and isinstance(meta.get("task"), str):
            ids = (meta["episode_id"], meta["task"], emb.name)
    length = meta.get("length")
    texts = meta.get("instructions")
    return _Expected(
        int(length) if isinstance(length, int | np.integer) else None,
        len(cameras),
        (len(texts) or 1) if isinstance(texts, list) else None,
        ids,
        masks,
    )


def _load_entry(
    entry: _Entry, tokens: str, expect: _Expected, stamps: Stamps
) -> dict[str, np.ndarray] | None:
    """The ``.npz`` arrays of a sound cache entry, or ``None`` when it is missing or damaged.

    Sound: every file the mode needs that the sidecar records matches its size and sha256, and the arrays
    have the episode's shapes. A needed file the sidecar does not record (an entry written before
    sidecars) is accepted if it loads with the right shapes, and then recorded.
    """
    sums = _read_sums(entry.sums_path)
    if sums is None:
        return None
    entry.sums = sums
    files = [entry.npz] + ([entry.tokens] if tokens == "spatial" else [])
    try:
        for path in files:
            record = sums.get(path.name)
            if record is None and not path.is_file():
                return None
            if record is not None and check_file(path, record[1], size=record[0], stamps=stamps):
                return None
        with np.load(entry.npz, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
        token_map = None
        if tokens == "spatial":
            mapped = np.load(entry.tokens, mmap_mode="r")
            token_map = (tuple(mapped.shape), mapped.dtype)
            del mapped
        if not expect.fits(arrays, token_map):
            return None
        for path in files:
            if path.name not in sums:
                entry.record(path, stamps)
    except Exception:  # noqa: BLE001 - whatever an unreadable entry raises, it is re-encoded
        return None
    return arrays


def _write_entry(entry: _Entry, arrays: dict[str, np.ndarray], tokens: str, stamps: Stamps) -> None:
    """Writes a freshly encoded entry: token map, ``.npz``; the caller then writes the sums, last.

    Until then the old sidecar (if any) still describes the old files, so an entry cut off here is
    re-encoded, not trusted. An existing token map is rewritten too in ``"pooled"`` mode, never left stale.
    """
    token_map = arrays.pop("tokens")
    entry.sums, entry.changed = {}, True
    if tokens == "spatial" or entry.tokens.exists():
        save_npy_atomic(entry.tokens, token_map, fsync=False)
        entry.record(entry.tokens, stamps)
    save_npz_atomic(entry.npz, **arrays)
    entry.record(entry.npz, stamps)


def _pooled_map(entry: _Entry, values: np.ndarray, stamps: Stamps) -> np.ndarray:
    """The entry's pooled vectors memory-mapped from its ``.pooled.npy``: trusted if the sidecar records it
    and it matches, else checked against (or rewritten from) the verified ``.npz``'s ``values``."""
    record = entry.sums.get(entry.pooled.name)
    if record is not None and not check_file(entry.pooled, record[1], size=record[0], stamps=stamps):
        try:
            mapped = np.load(entry.pooled, mmap_mode="r")
            if mapped.shape == values.shape and mapped.dtype == values.dtype:
                return mapped
        except (OSError, ValueError):
            pass
    mapped = _mapped(entry.pooled, values)
    entry.record(entry.pooled, stamps)
    return mapped


def _mapped(path: Path, values: np.ndarray) -> np.ndarray:
    """``values`` memory-mapped from ``path`` (written atomically first unless it holds exactly them)."""
    try:
        mapped = np.load(path, mmap_mode="r")
        if (
            mapped.shape == values.shape
            and mapped.dtype == values.dtype
            and np.array_equal(mapped, values, equal_nan=True)
        ):
            return mapped
        del mapped
    except (OSError, ValueError):  # missing, or not a readable .npy
        pass
    save_npy_atomic(path, values, fsync=False)
    return np.load(path, mmap_mode="r")


def with_instruction_modality(
    features: list[EpisodeFeatures], dataset: Any, mode: str, text_encoder: Any
) -> list[EpisodeFeatures]:
    """``features`` with each paraphrase's vector in instruction modality ``mode`` (paper Table 2).

    ``mode`` is one of :data:`raea.encoders.spoken.INSTRUCTION_MODES`; ``"text"`` returns ``features``
    unchanged. ``features[i]`` must come from ``dataset`` episode ``i`` (as :func:`cache_features` returns
    them); the paraphrase strings are read from its metadata.
    """
    if mode == "text":
        return features
    from dataclasses import replace

    from raea.encoders.spoken import InstructionEncoder

    enc = InstructionEncoder(mode, text_encoder)
    out = []
    for i, f in enumerate(features):
        texts = list(dataset.episode_meta(i)["instructions"])
        if len(texts) != len(f.instr):
            raise UserError(
                f"episode {f.episode_id}: {len(texts)} instructions but {len(f.instr)} cached vectors"
            )
        out.append(replace(f, instr=enc.encode(texts)))
    return out


def with_observation_modality(
    features: list[EpisodeFeatures],
    dataset: Any,
    observation: tuple[str, ...],
    image_encoder: Any,
    cache_root: Path,
    *,
    pointcloud_bounds: Any = None,
    progress: bool = True,
) -> list[EpisodeFeatures]:
    """``features`` with what observation ``observation`` needs beyond the cameras (paper Table 2).

    ``"pointcloud"``: each step's cloud (the dataset's ``observation.pointcloud``) through
    :class:`raea.encoders.PointCloudEncoder` into one vector per depth view, cached per episode under
    ``cache_root/<fingerprint>-<encoder>`` like :func:`cache_features`. ``"video"`` needs nothing more
    (it reads the cached pooled vectors of past frames). ``features[i]`` must come from episode ``i``.

    Raises:
        UserError: ``"pointcloud"`` is asked for but the dataset holds no point clouds.
    """
    if "pointcloud" not in observation:
        return features
    from dataclasses import replace

    from raea.datasets.format import POINTCLOUD
    from raea.encoders import identity_digest
    from raea.encoders.pointcloud import PointCloudConfig, PointCloudEncoder

    if POINTCLOUD not in getattr(dataset, "features", {}):
        raise UserError(
            f"--observation {'+'.join(observation)} needs point clouds, but the dataset {str(dataset.root)!r} has "
            "none; collect the demos with `raea collect metaworld ... --pointcloud`"
        )
    if pointcloud_bounds is None:
        raise UserError("point-cloud features need the workspace box (pointcloud_bounds) the encoder renders")
    encoder = PointCloudEncoder(image_encoder, PointCloudConfig(pointcloud_bounds))
    digest = identity_digest({"pointcloud": encoder.identity})
    folder = Path(cache_root) / f"{dataset_fingerprint(dataset)}-{digest}-pointcloud"
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i, f in enumerate(tqdm(features, desc="point clouds", disable=not progress)):
        path = folder / f"ep-{i:05d}.npy"
        if not path.is_file():
            ep = dataset.load_episode(i, images=False)
            assert ep.pointcloud is not None
            save_npy_atomic(path, encoder.encode_episode(ep.pointcloud), fsync=False)
        vecs = np.load(path)
        if len(vecs) != f.length:
            raise UserError(f"episode {f.episode_id}: {len(vecs)} cached point clouds for {f.length} steps")
        out.append(replace(f, pointcloud=vecs))
    return out


def demo_features(
    dataset: Any,
    encoder: Any,
    cameras: list[str],
    cache_root: Path,
    *,
    instruction: str = "text",
    observation: tuple[str, ...] = ("image",),
    pointcloud_bounds: Any = None,
    tokens: str = "spatial",
    progress: bool = True,
) -> list[EpisodeFeatures]:
    """Every frozen-encoder feature a run needs of ``dataset``: :func:`cache_features`, then the
    instruction modality (:func:`with_instruction_modality`) and the observation modalities
    (:func:`with_observation_modality`, with ``pointcloud_bounds`` for a point cloud)."""
    features = cache_features(dataset, encoder, cameras, cache_root, tokens=tokens, progress=progress)
    features = with_instruction_modality(features, dataset, instruction, encoder.encoders["text"])
    if "pointcloud" not in observation:
        return features
    return with_observation_modality(
        features,
        dataset,
        observation,
        encoder.encoders["image"],
        cache_root,
        pointcloud_bounds=pointcloud_bounds,
        progress=progress,
    )


def _bank_groups(bank: Any) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    pay = bank.payload(np.arange(len(bank)))
    groups = {}
    for emb in sorted(set(pay["embodiment"].tolist())):
        rows = pay["embodiment"] == emb
        steps = pay["step_mask"][rows]  # (n, L)
        groups[emb] = {
            "action": (pay["actions"][rows][steps], pay["action_mask"][rows][0]),
            "proprio": (pay["proprio"][rows][steps], pay["proprio_mask"][rows][0]),
        }
    return groups


def demo_normalizer(features: list[EpisodeFeatures], bank: Any | None = None) -> Normalizer:
    """Per-embodiment stats of the demos; with a bank, the bank's own stats for retrieved fragments.

    The demos' stats normalise the policy's targets and its own proprioception (embodiments only the bank
    holds take the bank's stats); retrieved fragments are normalised with the bank's stats
    (:meth:`Normalizer.retrieved`), so a dimension that is constant in a few demos cannot blow up the
    retrieved actions of other tasks.
    """
    groups: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    for emb in sorted({f.embodiment for f in features}):
        eps = [f for f in features if f.embodiment == emb]
        groups[emb] = {
            "action": (np.concatenate([f.actions for f in eps]), eps[0].action_mask),
            "proprio": (np.concatenate([f.proprio for f in eps]), eps[0].proprio_mask),
        }
    if bank is None or not len(bank):
        return compute_normalizer(groups)
    in_bank = _bank_groups(bank)
    main = compute_normalizer({**in_bank, **groups})
    return Normalizer(main.stats, compute_normalizer({**groups, **in_bank}).stats)
