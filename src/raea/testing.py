"""Known-answer fixtures for tests and benchmarks: a task where retrieval must matter, and a tiny config.

:class:`SyntheticCopyTask`: the correct action chunk equals the actions of the most relevant retrieved
fragment (slot 0) at positions ``0..H-1``; the main input (image tokens, instruction, proprio, and
point-cloud / video tokens when the config has them) is independent noise. A generator with retrieval can
drive the loss to ~0; with ``k = 0`` the best it can do is predict the mean, loss ~1. Batches are a pure
function of ``(seed, step)``, as the trainer's :class:`~raea.train.trainer.BatchSource` requires.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from raea.policy import batch as K
from raea.policy.configuration_raea import RAEAConfig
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
            K.OBS_TOKENS: f32(B, c.n_cameras, c.image_tokens, c.obs_dim),
            K.INSTR_VEC: f32(B, c.instr_dim),
            K.PROPRIO: f32(B, MAX_DIM) * dim_mask,
            K.PROPRIO_MASK: dim_mask,
            K.RET_INSTR_VEC: f32(B, k, c.instr_dim),
            K.RET_OBS_VEC: f32(B, k, c.obs_dim),
            K.RET_ACTIONS: ret_actions,
            K.RET_ACTION_MASK: np.repeat(dim_mask[:, None], k, axis=1),
            K.RET_PROPRIO: f32(B, k, L, MAX_DIM) * dim_mask[:, None, None, :],
            K.RET_PROPRIO_MASK: np.repeat(dim_mask[:, None], k, axis=1),
            K.RET_STEP_MASK: np.ones((B, k, L), bool),
            K.RET_VALID: valid,
            K.ACTION: ret_actions[:, 0, :H].copy(),
            K.ACTION_MASK: dim_mask,
            K.ACTION_STEP_MASK: np.ones((B, H), bool),
        }
        if c.use_pointcloud:
            out[K.PC_TOKENS] = f32(B, c.pointcloud_views, c.obs_dim)
        if c.video_frames:
            out[K.VIDEO_VEC] = f32(B, c.video_frames, c.n_cameras, c.obs_dim)
        if c.needs_query_obs:
            out[K.QUERY_OBS_VEC] = f32(B, c.obs_dim)
        if c.anchored:
            out[K.ANCHOR_ACTIONS] = ret_actions[:, 0].copy()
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
