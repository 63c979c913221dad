"""The policy's one observation -> batch transform, shared by training and inference (paper §3.2-3.3).

The generator's inputs (the batch contract documented in :mod:`raea.policy.modeling_raea`) are built
here and only here:

- :class:`Sample` holds one step's inputs in raw form (frozen-encoder features, padded raw proprio and
  actions); :func:`collate` normalises and stacks samples into the batch, with the retrieved fragments.
- The query contract: :data:`QUERY_MODES` and :func:`query_inputs` (which features query the memory at a
  step), :func:`gather_retrieved` (a bank's fragments in the batch's ``ret_*`` keys), and
  :func:`video_indices` (which past frames a video observation sees).

Batch keys are the constants below; training (:mod:`raea.train.batches`) and inference
(:class:`raea.policy.policy.RAEAPolicy`) both go through :func:`collate`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from raea.errors import UserError, suggest
from raea.policy.configuration_raea import RAEAConfig
from raea.policy.normalize import Normalizer

# batch keys: the main branch
OBS_TOKENS = "obs_tokens"
INSTR_VEC = "instr_vec"
PROPRIO = "proprio"
PROPRIO_MASK = "proprio_mask"
PC_TOKENS = "pc_tokens"
VIDEO_VEC = "video_vec"
QUERY_OBS_VEC = "query_obs_vec"
ANCHOR_ACTIONS = "anchor_actions"
# the retrieved policies, in relevance order
RET_INSTR_VEC = "ret_instr_vec"
RET_OBS_VEC = "ret_obs_vec"
RET_ACTIONS = "ret_actions"
RET_ACTION_MASK = "ret_action_mask"
RET_PROPRIO = "ret_proprio"
RET_PROPRIO_MASK = "ret_proprio_mask"
RET_STEP_MASK = "ret_step_mask"
RET_VALID = "ret_valid"
# the target
ACTION = "action"
ACTION_MASK = "action_mask"
ACTION_STEP_MASK = "action_step_mask"

MAIN_KEYS = (OBS_TOKENS, INSTR_VEC, PROPRIO, PROPRIO_MASK)
RETRIEVED_KEYS = (
    RET_INSTR_VEC,
    RET_OBS_VEC,
    RET_ACTIONS,
    RET_ACTION_MASK,
    RET_PROPRIO,
    RET_PROPRIO_MASK,
    RET_STEP_MASK,
    RET_VALID,
)
TARGET_KEYS = (ACTION, ACTION_MASK, ACTION_STEP_MASK)

QUERY_MODES: tuple[str, ...] = ("both", "text", "image")
"""Retrieval-query modalities (``raea train --query``): ``both`` = instruction + observation at an
episode's first frame, observation only afterwards (paper §3.2); ``text`` = the instruction at every step;
``image`` = the observation at every step."""


def check_query_mode(mode: str, name: str = "query") -> str:
    """``mode`` if it is one of :data:`QUERY_MODES`, else a :class:`~raea.errors.UserError` naming ``name``."""
    if mode not in QUERY_MODES:
        raise UserError(
            f"{name} must be one of {list(QUERY_MODES)}, got {mode!r}.{suggest(mode, QUERY_MODES)}"
        )
    return mode


@dataclass(frozen=True)
class Sample:
    """One step's generator inputs in raw form (before normalisation).

    Attributes:
        embodiment: the robot's embodiment name (picks the normalisation stats).
        tokens: ``(V, N, obs_dim)`` image-encoder spatial tokens per camera (any float dtype).
        instr: ``(instr_dim,)`` instruction vector.
        proprio: ``(9,)`` padded raw proprio; proprio_mask: ``(9,)`` bool.
        pointcloud: ``(P, obs_dim)`` point-cloud depth-view vectors (``use_pointcloud`` configs).
        video: ``(F, V, obs_dim)`` pooled vectors of past frames, newest first (``video_frames`` configs).
        query_obs: ``(obs_dim,)`` the step's pooled observation vector, camera mean (the retrieval query's;
            ``anchored`` configs measure the distance to the nearest fragment with it, ``relative`` fragment
            tokens are taken from it).
        actions: ``(H, 9)`` padded raw target actions (training only); action_mask: ``(9,)`` bool;
            step_mask: ``(H,)`` bool, valid target steps.
    """

    embodiment: str
    tokens: np.ndarray
    instr: np.ndarray
    proprio: np.ndarray
    proprio_mask: np.ndarray
    pointcloud: np.ndarray | None = None
    video: np.ndarray | None = None
    query_obs: np.ndarray | None = None
    actions: np.ndarray | None = None
    action_mask: np.ndarray | None = None
    step_mask: np.ndarray | None = None


def collate(
    samples: Sequence[Sample],
    config: RAEAConfig,
    normalizer: Normalizer,
    retrieved: dict[str, np.ndarray] | None = None,
) -> dict[str, Tensor]:
    """The generator's batch of ``samples``: proprio and target actions normalised per embodiment.

    Args:
        samples: the steps, all with or all without targets.
        config: the generator's config (which optional inputs it reads).
        normalizer: the run's statistics.
        retrieved: the ``ret_*`` arrays of the samples' retrieved fragments (:func:`gather_retrieved`);
            required when ``config.retrieval``.

    Raises:
        UserError: an input the config needs is missing from a sample.
    """
    if config.retrieval and retrieved is None:
        raise UserError(
            f"the generator retrieves k={config.k} fragments but no retrieved fragments were given"
        )
    out: dict[str, np.ndarray] = {
        OBS_TOKENS: np.stack([np.asarray(s.tokens, np.float32) for s in samples]),
        INSTR_VEC: np.stack([s.instr for s in samples]),
        PROPRIO: np.stack([normalizer.normalize("proprio", s.proprio, s.embodiment) for s in samples]),
        PROPRIO_MASK: np.stack([s.proprio_mask for s in samples]),
    }
    if samples[0].actions is not None:
        actions, masks, steps = [], [], []
        for s in samples:
            if s.actions is None or s.action_mask is None or s.step_mask is None:
                raise UserError("every sample of a training batch needs actions, action_mask and step_mask")
            actions.append(normalizer.normalize("action", s.actions, s.embodiment))
            masks.append(s.action_mask)
            steps.append(s.step_mask)
        out[ACTION], out[ACTION_MASK], out[ACTION_STEP_MASK] = (
            np.stack(actions),
            np.stack(masks),
            np.stack(steps),
        )
    if config.use_pointcloud:
        out[PC_TOKENS] = np.stack([_required(s.pointcloud, "pointcloud", config) for s in samples]).astype(
            np.float32
        )
    if config.video_frames:
        out[VIDEO_VEC] = np.stack([_required(s.video, "video", config) for s in samples]).astype(np.float32)
    if config.needs_query_obs:
        out[QUERY_OBS_VEC] = np.stack([_required(s.query_obs, "query_obs", config) for s in samples]).astype(
            np.float32
        )
    if config.retrieval:
        assert retrieved is not None
        out.update(retrieved)
    return {key: torch.from_numpy(np.ascontiguousarray(v)) for key, v in out.items()}


def _required(value: np.ndarray | None, name: str, config: RAEAConfig) -> np.ndarray:
    if value is None:
        raise UserError(
            f"the generator's observation is {config.observation!r} but a sample has no {name} input"
        )
    return value


def video_indices(t: int, frames: int, stride: int) -> np.ndarray:
    """Steps of the ``frames`` past frames of step ``t``, newest first: ``t - stride * j`` clipped at 0."""
    return np.maximum(t - stride * np.arange(1, frames + 1), 0)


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
        UserError: ``mode`` is not one of :data:`QUERY_MODES`.
    """
    check_query_mode(mode)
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


def gather_retrieved(
    bank: Any,
    ids: np.ndarray,
    normalizer: Normalizer,
    fallback_embodiment: str,
    anchor: Normalizer | None = None,
) -> dict[str, np.ndarray]:
    """Bank payload of ``ids (B, k)`` in the batch contract's ``ret_*`` keys, actions/proprio normalised.

    ``anchor``: the target actions' normaliser of an ``anchored`` generator: the first fragment's actions
    are added under ``anchor_actions`` ``(B, L, 9)`` in the units of the generator's output (the ``ret_*``
    actions are in the bank's)."""
    pay = bank.payload(ids)
    valid = pay["valid"]
    emb = np.where(valid, pay["embodiment"], fallback_embodiment)  # empty slots: any known stats
    out = {
        RET_INSTR_VEC: pay["instr_vec"].astype(np.float32),
        RET_OBS_VEC: pay["obs_vec"].astype(np.float32),
        RET_ACTIONS: normalizer.normalize("action", pay["actions"], emb),
        RET_ACTION_MASK: pay["action_mask"],
        RET_PROPRIO: normalizer.normalize("proprio", pay["proprio"], emb),
        RET_PROPRIO_MASK: pay["proprio_mask"],
        RET_STEP_MASK: pay["step_mask"] & valid[..., None],
        RET_VALID: valid,
    }
    if anchor is not None:
        out[ANCHOR_ACTIONS] = anchor.normalize("action", pay["actions"][:, 0], emb[:, 0])
    for key in (RET_ACTIONS, RET_PROPRIO):
        out[key] = np.where(valid[..., None, None], out[key], 0.0).astype(np.float32)
    if anchor is not None:
        out[ANCHOR_ACTIONS] = np.where(valid[:, :1, None], out[ANCHOR_ACTIONS], 0.0).astype(np.float32)
    return out


def encode_observation(
    encoder: Any, cameras: Sequence[str], observation: Any, image_hw: tuple[int, int] | None
) -> tuple[np.ndarray, np.ndarray]:
    """An environment observation's pooled vectors ``(V, d)`` and tokens ``(V, N, d)``, float32, as training
    cached them (:func:`raea.train.features.cache_features`).

    ``cameras`` are the run's: its cameras' images (``observation["images"]``, resized to ``image_hw``
    when given) through the image encoder, or, for the state view (:data:`raea.schema.STATE_VIEW`),
    ``observation["state"]`` through the state encoder.

    Raises:
        UserError: the observation lacks a camera or the state the run sees.
    """
    from raea.schema import STATE_VIEW

    if list(cameras) == [STATE_VIEW]:
        state = observation.get("state")
        if state is None:
            raise UserError(
                f"the policy sees the environment state (the {STATE_VIEW!r} view) but the observation has no "
                f"'state'; it has {sorted(observation)}"
            )
        pooled, tokens = encoder.encoders["state"].encode_tokens(np.asarray(state, np.float32).reshape(1, -1))
        return np.asarray(pooled, np.float32), np.asarray(tokens, np.float32)
    images = observation.get("images") or {}
    missing = [c for c in cameras if c not in images]
    if missing:
        raise UserError(f"observation lacks camera(s) {missing}; it has {sorted(images)}")
    frames = [np.asarray(images[c], np.uint8) for c in cameras]
    if image_hw is not None:
        frames = [resize_image(f, image_hw) for f in frames]
    image = encoder.encoders["image"]
    if len({f.shape for f in frames}) == 1:
        pooled, tokens = image.encode_tokens(np.stack(frames))  # (V, 1280), (V, N, 1280)
    else:
        parts = [image.encode_tokens(f[None]) for f in frames]
        pooled = np.concatenate([p for p, _ in parts])
        tokens = np.concatenate([t for _, t in parts])
    return np.asarray(pooled, np.float32), np.asarray(tokens, np.float32)


def resize_image(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Resizes a uint8 ``(H, W, 3)`` image to ``hw`` with PIL bilinear, as training's images were
    rendered at that size (a no-op at the same size)."""
    if image.shape[:2] == hw:
        return image
    from PIL import Image

    return np.asarray(Image.fromarray(image).resize((hw[1], hw[0]), Image.Resampling.BILINEAR), np.uint8)
