"""Training data for the generator (paper §3.2-§3.3): a synthetic known-answer task and real demos.

**Synthetic task** (:class:`SyntheticCopyTask`): retrieval must matter.

The correct action chunk equals the actions of the most relevant retrieved fragment (slot 0) at positions
``0..H-1``; the main input (image tokens, instruction, proprio, and point-cloud / video tokens when the
config has them) is independent noise. A generator with
retrieval can drive the loss to ~0; with ``k = 0`` the best it can do is predict the mean, loss ~1.

**Real demonstrations** (:func:`cache_features`, :class:`DemoBatchSource`): the frozen encoders' features
of the target demos are computed once and cached on disk, keyed by dataset fingerprint + encoder identity
+ cameras; samples are ``(episode, t)`` with the action chunk ``a_t..a_{t+H-1}``; each sample's retrieved
fragments come from the bank (own episode excluded, query dropout) and are gathered into the generator's
batch contract (:mod:`raea.policy.modeling_raea`).

Batches are a pure function of ``(seed, step)``, as the trainer's :class:`BatchSource` requires.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from raea.atomic import save_npz_atomic
from raea.policy.configuration_raea import RAEAConfig, _choice
from raea.policy.normalize import Normalizer, compute_normalizer
from raea.schema import MAX_DIM


@dataclass(frozen=True)
class SyntheticCopyTask:
    """Batches in the generator's contract for a :class:`RAEAConfig`.

    Attributes:
        config: the generator config the batches must fit (its ``k`` may be 0; the batch then still
            holds ``retrieval_k`` slots, which the k = 0 network ignores).
        retrieval_k: slots in the batch when ``config.k == 0``.
        seed: data seed.
        action_dims: valid action / proprio dims (the rest is padding).
        empty_slot_prob: probability that a slot other than slot 0 is empty.
    """

    config: RAEAConfig
    retrieval_k: int = 2
    seed: int = 0
    action_dims: int = 4
    empty_slot_prob: float = 0.3

    def __post_init__(self) -> None:
        if self.config.chunk > self.config.fragment_length:
            raise ValueError(
                f"the copy task needs chunk <= fragment_length, got {self.config.chunk} and "
                f"{self.config.fragment_length}"
            )
        if not 1 <= self.action_dims <= MAX_DIM:
            raise ValueError(f"action_dims must be in 1..{MAX_DIM}, got {self.action_dims}")

    def batch(self, step: int, batch_size: int) -> dict[str, Tensor]:
        """The batch of ``step`` (deterministic)."""
        c = self.config
        rng = np.random.default_rng([self.seed, step])
        B, k, L, H = batch_size, c.k or self.retrieval_k, c.fragment_length, c.chunk
        dim_mask = np.zeros((B, MAX_DIM), bool)
        dim_mask[:, : self.action_dims] = True

        def f32(*shape: int) -> np.ndarray:
            return rng.standard_normal(shape).astype(np.float32)

        ret_actions = f32(B, k, L, MAX_DIM) * dim_mask[:, None, None, :]
        valid = rng.random((B, k)) > self.empty_slot_prob
        valid[:, 0] = True
        out = {
            "obs_tokens": f32(B, c.n_cameras, c.image_tokens, c.obs_dim),
            "instr_vec": f32(B, c.instr_dim),
            "proprio": f32(B, MAX_DIM) * dim_mask,
            "proprio_mask": dim_mask,
            "ret_instr_vec": f32(B, k, c.instr_dim),
            "ret_obs_vec": f32(B, k, c.obs_dim),
            "ret_actions": ret_actions,
            "ret_action_mask": np.repeat(dim_mask[:, None], k, axis=1),
            "ret_proprio": f32(B, k, L, MAX_DIM) * dim_mask[:, None, None, :],
            "ret_proprio_mask": np.repeat(dim_mask[:, None], k, axis=1),
            "ret_step_mask": np.ones((B, k, L), bool),
            "ret_valid": valid,
            "action": ret_actions[:, 0, :H].copy(),
            "action_mask": dim_mask,
            "action_step_mask": np.ones((B, H), bool),
        }
        if c.use_pointcloud:
            out["pc_tokens"] = f32(B, c.pointcloud_views, c.obs_dim)
        if c.video_frames:
            out["video_vec"] = f32(B, c.video_frames, c.n_cameras, c.obs_dim)
        return {key: torch.from_numpy(value) for key, value in out.items()}


def tiny_config(**overrides: object) -> RAEAConfig:
    """A small generator config for the synthetic task (fast on 2 CPU cores)."""
    base: dict[str, object] = dict(
        d_model=64,
        n_heads=4,
        main_layers=1,
        retrieved_layers=1,
        post_layers=1,
        k=2,
        fragment_length=4,
        chunk=2,
        n_cameras=1,
        image_tokens=4,
        obs_dim=32,
        instr_dim=16,
        n_readouts=2,
        sc_rates=(1, 1, 2, 2),
        dropout=0.0,
    )
    base.update(overrides)
    return RAEAConfig(**base)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------------
# real demonstrations: cached features, samples, retrieval, batches (paper §3.2-§3.3)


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

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


def dataset_fingerprint(dataset: Any) -> str:
    """sha256[:16] of the dataset's info.json and every episode's cheap metadata."""
    h = hashlib.sha256()
    info = Path(dataset.root) / "meta" / "info.json"
    if info.is_file():
        h.update(info.read_bytes())
    for i in range(len(dataset)):
        meta = dataset.episode_meta(i)
        meta = {k: v for k, v in meta.items() if k != "embodiment"}
        h.update(json.dumps(meta, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def _encode_episode(dataset: Any, i: int, encoder: Any, cameras: list[str]) -> dict[str, np.ndarray]:
    ep = dataset.load_episode(i, cameras=cameras)
    image, text = encoder.encoders["image"], encoder.encoders["text"]
    pooled, tokens = [], []
    for cam in cameras:
        p, t = image.encode_tokens(ep.images[cam])  # (T, 1280), (T, N, 1280)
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


def cache_features(
    dataset: Any, encoder: Any, cameras: list[str], cache_root: Path, *, progress: bool = True
) -> list[EpisodeFeatures]:
    """Encodes every episode of ``dataset`` once; cached under ``cache_root/<fingerprint>-<encoder>``.

    Each episode is written atomically (token map first, then the ``.npz`` that marks it complete), so an
    interrupted run resumes where it stopped.
    """
    from raea.encoders import identity_digest

    key = f"{dataset_fingerprint(dataset)}-{identity_digest(encoder.identity())}-{'+'.join(cameras)}"
    folder = Path(cache_root) / key
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in tqdm(range(len(dataset)), desc="features", disable=not progress):
        npz, tok = folder / f"ep-{i:05d}.npz", folder / f"ep-{i:05d}.tokens.npy"
        if not npz.is_file():
            arrays = _encode_episode(dataset, i, encoder, cameras)
            tmp = folder / f".ep-{i:05d}.tokens.tmp.npy"
            np.save(tmp, arrays.pop("tokens"))
            os.replace(tmp, tok)
            save_npz_atomic(npz, **arrays)
        with np.load(npz) as z:
            arrays = {name: z[name] for name in z.files}
        episode_id, task, embodiment = json.loads(str(arrays.pop("meta")))
        out.append(EpisodeFeatures(episode_id, task, embodiment, np.load(tok, mmap_mode="r"), **arrays))
    return out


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
            raise ValueError(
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
    progress: bool = True,
) -> list[EpisodeFeatures]:
    """``features`` with what observation ``observation`` needs beyond the cameras (paper Table 2).

    ``"pointcloud"``: each step's cloud (the dataset's ``observation.pointcloud``) through
    :class:`raea.encoders.PointCloudEncoder` into one vector per depth view, cached per episode under
    ``cache_root/<fingerprint>-<encoder>`` like :func:`cache_features`. ``"video"`` needs nothing more
    (it reads the cached pooled vectors of past frames). ``features[i]`` must come from episode ``i``.

    Raises:
        ValueError: ``"pointcloud"`` is asked for but the dataset holds no point clouds.
    """
    if "pointcloud" not in observation:
        return features
    from dataclasses import replace

    from raea.datasets.format import POINTCLOUD
    from raea.encoders import identity_digest
    from raea.encoders.pointcloud import PointCloudEncoder

    if POINTCLOUD not in getattr(dataset, "features", {}):
        raise ValueError(
            f"--observation {'+'.join(observation)} needs point clouds, but the dataset {str(dataset.root)!r} has "
            "none; collect the demos with `raea collect metaworld ... --pointcloud`"
        )
    encoder = PointCloudEncoder(image_encoder)
    digest = identity_digest({"pointcloud": encoder.identity})
    folder = Path(cache_root) / f"{dataset_fingerprint(dataset)}-{digest}-pointcloud"
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i, f in enumerate(tqdm(features, desc="point clouds", disable=not progress)):
        path = folder / f"ep-{i:05d}.npy"
        if not path.is_file():
            ep = dataset.load_episode(i, images=False)
            assert ep.pointcloud is not None
            vecs = np.concatenate(
                [encoder.encode_views(list(ep.pointcloud[lo : lo + 32])) for lo in range(0, ep.length, 32)]
            )
            tmp = folder / f".ep-{i:05d}.tmp.npy"
            np.save(tmp, vecs.astype(np.float32))
            os.replace(tmp, path)
        vecs = np.load(path)
        if len(vecs) != f.length:
            raise ValueError(f"episode {f.episode_id}: {len(vecs)} cached point clouds for {f.length} steps")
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
    progress: bool = True,
) -> list[EpisodeFeatures]:
    """Every frozen-encoder feature a run needs of ``dataset``: :func:`cache_features`, then the
    instruction modality (:func:`with_instruction_modality`) and the observation modalities
    (:func:`with_observation_modality`)."""
    features = cache_features(dataset, encoder, cameras, cache_root, progress=progress)
    features = with_instruction_modality(features, dataset, instruction, encoder.encoders["text"])
    return with_observation_modality(
        features, dataset, observation, encoder.encoders["image"], cache_root, progress=progress
    )


def video_indices(t: int, frames: int, stride: int) -> np.ndarray:
    """Steps of the ``frames`` past frames of step ``t``, newest first: ``t - stride * j`` clipped at 0."""
    return np.maximum(t - stride * np.arange(1, frames + 1), 0)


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


def gather_retrieved(
    bank: Any, ids: np.ndarray, normalizer: Normalizer, fallback_embodiment: str
) -> dict[str, np.ndarray]:
    """Bank payload of ``ids (B, k)`` in the batch contract's ``ret_*`` keys, actions/proprio normalised."""
    pay = bank.payload(ids)
    valid = pay["valid"]
    emb = np.where(valid, pay["embodiment"], fallback_embodiment)  # empty slots: any known stats
    out = {
        "ret_instr_vec": pay["instr_vec"].astype(np.float32),
        "ret_obs_vec": pay["obs_vec"].astype(np.float32),
        "ret_actions": normalizer.normalize("action", pay["actions"], emb),
        "ret_action_mask": pay["action_mask"],
        "ret_proprio": normalizer.normalize("proprio", pay["proprio"], emb),
        "ret_proprio_mask": pay["proprio_mask"],
        "ret_step_mask": pay["step_mask"] & valid[..., None],
        "ret_valid": valid,
    }
    for key in ("ret_actions", "ret_proprio"):
        out[key] = np.where(valid[..., None, None], out[key], 0.0).astype(np.float32)
    return out


QUERY_MODES: tuple[str, ...] = ("both", "text", "image")
"""Retrieval-query modalities (``raea train --query``): ``both`` = instruction + observation at an
episode's first frame, observation only afterwards (paper §3.2); ``text`` = the instruction at every step;
``image`` = the observation at every step."""


def query_inputs(
    mode: str, instr: np.ndarray, obs: np.ndarray, first_frame: np.ndarray
) -> dict[str, np.ndarray]:
    """The retriever's raw query features for a batch of steps (training and inference share it).

    Args:
        mode: one of :data:`QUERY_MODES`.
        instr: ``(B, 384)`` instruction vectors.
        obs: ``(B, 1280)`` pooled observation vectors (mean over cameras).
        first_frame: ``(B,)`` bool, the step is an episode's (or an instruction's) first frame.

    Returns:
        ``{"instr_vec": ..., "obs_vec": ...}`` for :meth:`raea.bank.Retriever.retrieve` /
        ``query_vectors``; a modality absent from every row is left out, absent rows are all-zero.

    Raises:
        ValueError: ``mode`` is not one of :data:`QUERY_MODES`.
    """
    _choice("query", mode, QUERY_MODES)
    if mode == "text":
        return {"instr_vec": np.asarray(instr, np.float32)}
    if mode == "image":
        return {"obs_vec": np.asarray(obs, np.float32)}
    first = np.asarray(first_frame, bool).reshape(-1)
    out: dict[str, np.ndarray] = {}
    if first.any():
        out["instr_vec"] = np.where(first[:, None], instr, 0.0).astype(np.float32)
    out["obs_vec"] = np.asarray(obs, np.float32)
    return out


class DemoBatchSource:
    """Training batches from cached demo features, with per-epoch retrieval (a pure function of step).

    Samples are every ``(episode, t)``; the target is the chunk ``a_t..a_{t+H-1}`` (steps past the episode
    end masked). Retrieval query (paper §3.2, ``query="both"``): instruction + observation at an episode's
    first frame, observation only afterwards; ``"text"`` / ``"image"``: the instruction / the observation
    at every step (:func:`query_inputs`); query dropout in training; the sample's own episode is excluded.
    The retrieval of all samples is recomputed once per epoch (one batched call per episode). With
    ``fragment_dropout`` p > 0, each retrieved fragment of a training batch is emptied with probability p
    (whole-fragment dropout; not in the paper), so the generator also learns from fewer fragments.

    Raises:
        ValueError: ``config.k > 0`` without a retriever, ``query`` not in :data:`QUERY_MODES`, or
            ``fragment_dropout`` outside [0, 1].
    """

    def __init__(
        self,
        features: list[EpisodeFeatures],
        config: RAEAConfig,
        normalizer: Normalizer,
        retriever: Any | None = None,
        seed: int = 0,
        query: str = "both",
        training: bool = True,
        fragment_dropout: float = 0.0,
    ) -> None:
        if config.retrieval and retriever is None:
            raise ValueError(f"config.k={config.k} needs a retriever (a bank); pass k=0 for plain BC")
        _choice("query", query, QUERY_MODES)
        if not 0.0 <= fragment_dropout <= 1.0:
            raise ValueError(f"fragment_dropout must be in [0, 1], got {fragment_dropout!r}")
        self.features, self.config, self.normalizer = features, config, normalizer
        self.retriever, self.seed, self.query, self.training = retriever, seed, query, training
        self.fragment_dropout = fragment_dropout
        self.index = np.asarray([(e, t) for e, f in enumerate(features) for t in range(f.length)], np.int64)
        self._epoch: tuple[int, np.ndarray, np.ndarray] | None = None  # (epoch, paraphrase, ids)

    def __len__(self) -> int:
        return len(self.index)

    def _epoch_state(self, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        if self._epoch is not None and self._epoch[0] == epoch:
            return self._epoch[1], self._epoch[2]
        rng = np.random.default_rng([self.seed, 7, epoch])
        para = np.asarray([rng.integers(len(self.features[e].instr)) for e, _ in self.index], np.int64)
        ids = np.full((len(self.index), max(self.config.k, 1)), -1, np.int64)
        if self.config.retrieval:
            from raea.bank import Filter

            assert self.retriever is not None
            for e, f in enumerate(self.features):
                rows = np.flatnonzero(self.index[:, 0] == e)
                t = self.index[rows, 1]
                obs = f.pooled[t].mean(axis=1)  # (n, 1280)
                _, ids[rows] = self.retriever.retrieve(
                    query_inputs(self.query, f.instr[para[rows]], obs, t == 0),
                    exclude=Filter(episodes=frozenset({f.episode_id})),
                    training=self.training,
                    rng=rng,
                )
        self._epoch = (epoch, para, ids)
        return para, ids

    def batch(self, step: int, batch_size: int) -> dict[str, Tensor]:
        """The batch of ``step``: samples drawn with a ``(seed, step)`` generator."""
        per_epoch = max(1, len(self.index) // batch_size)
        para, ids = self._epoch_state(step // per_epoch)
        rng = np.random.default_rng([self.seed, step])
        pick = rng.integers(0, len(self.index), batch_size)
        ret = ids[pick]
        if self.training and self.fragment_dropout > 0:
            ret = np.where(rng.random(ret.shape) < self.fragment_dropout, -1, ret)  # -1 = empty slot
        return self._gather(pick, para[pick], ret)

    def batches_in_order(self, batch_size: int) -> Iterator[dict[str, Tensor]]:
        """Every sample once, in order, with epoch 0's paraphrases and retrieval (validation)."""
        para, ids = self._epoch_state(0)
        for lo in range(0, len(self.index), batch_size):
            pick = np.arange(lo, min(lo + batch_size, len(self.index)))
            yield self._gather(pick, para[pick], ids[pick])

    def _gather(self, pick: np.ndarray, para: np.ndarray, ret_ids: np.ndarray) -> dict[str, Tensor]:
        """The samples ``pick`` with their paraphrase indices and retrieved ids ``(len(pick), k)``."""
        c, H = self.config, self.config.chunk
        cols: dict[str, list[np.ndarray]] = {
            k: [] for k in ("obs_tokens", "instr_vec", "proprio", "action", "steps", "pc_tokens", "video_vec")
        }
        for s, p in zip(pick, para, strict=True):
            e, t = self.index[s]
            f = self.features[e]
            cols["obs_tokens"].append(np.asarray(f.tokens[t], np.float32))
            cols["instr_vec"].append(f.instr[p])
            cols["proprio"].append(self.normalizer.normalize("proprio", f.proprio[t], f.embodiment))
            span = np.clip(np.arange(t, t + H), 0, f.length - 1)
            cols["action"].append(self.normalizer.normalize("action", f.actions[span], f.embodiment))
            cols["steps"].append(np.arange(t, t + H) < f.length)
            if c.use_pointcloud:
                if f.pointcloud is None:
                    raise ValueError(f"episode {f.episode_id} has no point-cloud features (use_pointcloud)")
                cols["pc_tokens"].append(f.pointcloud[t])
            if c.video_frames:
                cols["video_vec"].append(f.pooled[video_indices(int(t), c.video_frames, c.video_stride)])
        fs = [self.features[e] for e in self.index[pick, 0]]
        out = {
            "obs_tokens": np.stack(cols["obs_tokens"]),
            "instr_vec": np.stack(cols["instr_vec"]),
            "proprio": np.stack(cols["proprio"]),
            "proprio_mask": np.stack([f.proprio_mask for f in fs]),
            "action": np.stack(cols["action"]),
            "action_mask": np.stack([f.action_mask for f in fs]),
            "action_step_mask": np.stack(cols["steps"]),
        }
        for key in ("pc_tokens", "video_vec"):
            if cols[key]:
                out[key] = np.stack(cols[key]).astype(np.float32)
        if c.retrieval:
            assert self.retriever is not None
            out.update(
                gather_retrieved(self.retriever.bank, ret_ids, self.normalizer.retrieved(), fs[0].embodiment)
            )
        return {key: torch.from_numpy(np.ascontiguousarray(v)) for key, v in out.items()}


@torch.no_grad()
def validation_mse(generator: Any, source: DemoBatchSource, batch_size: int = 64) -> dict[str, float]:
    """Masked MSE of the action chunk over every sample of ``source`` (one pass, in order).

    ``source`` should be built with ``training=False`` (no query dropout) on held-out demonstrations; the
    generator is put in eval mode for the pass and restored after.

    Returns:
        ``val_mse``: in normalised units (those of the training loss); ``val_mse_raw``: in raw action
        units (the error times each dim's std squared), which does not blow up a dimension that is
        constant in the demos (std floored, e.g. a gripper command that is always -1), so it is the one
        to compare methods by; ``val_samples``.
    """
    was_training = generator.training
    generator.eval()
    total, raw, count = 0.0, 0.0, 0.0
    try:
        for lo, batch in zip(
            range(0, len(source), batch_size), source.batches_in_order(batch_size), strict=True
        ):
            pred = generator.predict(batch)
            mask = batch["action_mask"][:, None, :] & batch["action_step_mask"][:, :, None]
            sq = (pred - batch["action"]) ** 2 * mask
            embs = [source.features[e].embodiment for e in source.index[lo : lo + len(pred), 0]]
            var = torch.from_numpy(np.stack([source.normalizer.get("action", e).std for e in embs]) ** 2)
            total += float(sq.sum())
            raw += float((sq * var[:, None, :]).sum())
            count += float(mask.sum())
    finally:
        generator.train(was_training)
    n = max(count, 1.0)
    return {"val_mse": total / n, "val_mse_raw": raw / n, "val_samples": float(len(source))}
