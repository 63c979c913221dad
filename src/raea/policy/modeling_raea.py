"""The RAEA policy generator G (paper §3.3, Eq. 1-4), readable top to bottom.

Batch contract between the data pipeline and the generator (the keys are the constants of
:mod:`raea.policy.batch`, which builds every batch; torch tensors; B batch, k retrieved
fragments (k may be 0), L fragment length, H action-chunk length, V cameras, N image tokens per camera,
9 = MAX_DIM)::

    main branch
      "obs_tokens"        (B, V, N, 1280) float32   image-encoder spatial token maps of the current frame per camera
      "instr_vec"         (B, 384)        float32   text-encoder vector of the current instruction
      "proprio"           (B, 9)          float32   normalised, padded current proprio
      "proprio_mask"      (B, 9)          bool
      "pc_tokens"         (B, P, 1280)    float32   point-cloud depth-view vectors (only with use_pointcloud)
      "video_vec"         (B, F, V, 1280) float32   pooled image vectors of the F past frames, newest first
                                                    (only with video_frames = F > 0)
    retrieved policies (relevance order)
      "ret_instr_vec"     (B, k, 384)     "ret_obs_vec" (B, k, 1280)
      "ret_actions"       (B, k, L, 9)    "ret_action_mask" (B, k, 9)
      "ret_proprio"       (B, k, L, 9)    "ret_proprio_mask" (B, k, 9)
      "ret_step_mask"     (B, k, L)       "ret_valid" (B, k) bool (slot filled or empty)
    target
      "action"            (B, H, 9)       normalised, padded future actions a_t..a_{t+H-1}
      "action_mask"       (B, 9) bool     valid action dims
      "action_step_mask"  (B, H) bool     valid steps (episode end)

With ``config.k == 0`` the ``ret_*`` keys are ignored (they may be absent); the network is then exactly the
plain behaviour-cloning generator: no retrieved-policy processor, no fusion.

Architecture:

* **Main branch**: instruction token (LayerNorm + linear of the text vector), V*N image tokens (LayerNorm +
  linear of each spatial token, plus a camera embedding), a proprio token (MLP over the masked 9-dim
  proprio and its mask), optionally P point-cloud tokens (one per depth view, plus a view embedding) and
  F*V video tokens (pooled past frames, plus a frame-age and a camera embedding), ``n_readouts``
  learnable readout tokens, absolute position embeddings, and ``main_layers`` pre-norm Transformer blocks.
* **Retrieved-policy processor**: per fragment ``[instr, obs, a_1..a_L, state, p_1..p_L, policy]`` (action
  and proprio tokens from MLPs over masked 9-dim vectors and their masks; ``state`` and ``policy`` are
  learnable tokens), fragments concatenated in relevance order, absolute position embeddings, a key
  padding mask for invalid steps and empty slots (policy tokens always count as valid so that no query
  row is ever fully masked), ``retrieved_layers`` Transformer blocks.
* **Fusion** (Eq. 1-4): :class:`ShuntedCrossAttention`: per head i, the key/value tokens are aggregated
  by ``SC(., r_i)`` (windows of r_i consecutive tokens merged by a linear layer, i.e. linear
  down-sampling of the token axis by rate r_i, different per head), ``V_i = V_i + P(V_i)`` with P a
  depth-wise 1-D convolution along the tokens, and ``h_i = softmax(Q_i K_i^T / sqrt(d_h)) V_i``
  (Eq. 4's bracket read as usual).
  ``"standard"``: Q from the main branch, K/V from the retrieved tokens.
  ``"literal"``: Q from the retrieved tokens, K/V from the main input (Eq. 1-2 as written); the attended
  retrieved tokens then flow back into the main branch through a plain multi-head cross-attention in
  which every main token (readouts included) attends to them.
  With ``fusion_gate`` (not in the paper), the attention and MLP outputs that enter the main branch are
  scaled by ``tanh(g)``, ``g`` learnable and 0 at initialisation: the network starts as retrieval-off BC.
* **Action head**: an MLP over the concatenated readout tokens (after ``post_layers`` more blocks)
  predicting H x 9 normalised actions. Loss: MSE over valid dims and valid steps only.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from raea.policy import batch as K
from raea.policy.configuration_raea import RAEAConfig
from raea.policy.layers import MLP, Block, FeatureProjection, Fusion, MaskedVectorEncoder
from raea.schema import MAX_DIM

# ----------------------------------------------------------------------------------------------------
# the generator


class RAEAGenerator(nn.Module):
    """Policy generator G: ``forward(batch) -> (loss, info)``, ``predict(batch) -> (B, H, 9)``."""

    def __init__(self, config: RAEAConfig) -> None:
        super().__init__()
        self.config = c = config
        d = c.d_model
        # main branch
        self.instr_proj = FeatureProjection(c.instr_dim, d)
        self.obs_proj = FeatureProjection(c.obs_dim, d)
        self.camera_emb = nn.Parameter(torch.zeros(c.n_cameras, 1, d))
        self.proprio_enc = MaskedVectorEncoder(d)
        if c.use_pointcloud:
            self.pc_proj = FeatureProjection(c.obs_dim, d)
            self.pc_view_emb = nn.Parameter(torch.zeros(c.pointcloud_views, d))
        if c.video_frames:
            self.video_proj = FeatureProjection(c.obs_dim, d)
            self.video_age_emb = nn.Parameter(torch.randn(c.video_frames, 1, d) * 0.02)
        self.readouts = nn.Parameter(torch.randn(c.n_readouts, d) * 0.02)
        self.main_pos = nn.Parameter(torch.randn(self.main_tokens(), d) * 0.02)
        self.main_blocks = nn.ModuleList(Block(d, c.n_heads, c.dropout) for _ in range(c.main_layers))
        # retrieved-policy processor and fusion (absent when k == 0: plain behaviour cloning)
        if c.retrieval:
            if c.fragment_tokens == "all":
                self.ret_instr_proj = FeatureProjection(c.instr_dim, d)
                self.ret_obs_proj = FeatureProjection(c.obs_dim, d)
            elif c.fragment_tokens == "relative":  # a difference: no LayerNorm, which would erase its size
                self.ret_rel_proj = nn.Linear(c.obs_dim, d)
            self.action_enc = MaskedVectorEncoder(d)
            self.ret_proprio_enc = MaskedVectorEncoder(d)
            self.state_token = nn.Parameter(torch.randn(d) * 0.02)
            self.policy_token = nn.Parameter(torch.randn(d) * 0.02)
            self.ret_pos = nn.Parameter(torch.randn(c.k * c.tokens_per_fragment(), d) * 0.02)
            self.ret_blocks = nn.ModuleList(Block(d, c.n_heads, c.dropout) for _ in range(c.retrieved_layers))
            self.fusion = Fusion(c)
        self.post_blocks = nn.ModuleList(Block(d, c.n_heads, c.dropout) for _ in range(c.post_layers))
        # action head
        self.head_norm = nn.LayerNorm(c.n_readouts * d)
        self.head = MLP(c.n_readouts * d, 2 * d, c.chunk * MAX_DIM)

    def main_tokens(self) -> int:
        """Number of main-branch tokens for this configuration."""
        c = self.config
        return (
            c.use_instruction
            + c.use_observation * c.n_cameras * c.image_tokens
            + c.use_proprio
            + c.use_pointcloud * c.pointcloud_views
            + c.video_frames * c.n_cameras
            + c.n_readouts
        )

    def encode_main(self, batch: dict[str, Tensor]) -> Tensor:
        """Main-branch tokens ``(B, Tm, d)`` with position embeddings, readouts last."""
        c = self.config
        B = batch[K.PROPRIO].shape[0]
        parts = []
        if c.use_instruction:
            parts.append(self.instr_proj(batch[K.INSTR_VEC])[:, None])  # (B, 1, d)
        if c.use_observation:
            obs = self.obs_proj(batch[K.OBS_TOKENS]) + self.camera_emb  # (B, V, N, d)
            parts.append(obs.flatten(1, 2))  # (B, V*N, d)
        if c.use_pointcloud:
            parts.append(self.pc_proj(batch[K.PC_TOKENS]) + self.pc_view_emb)  # (B, P, d)
        if c.video_frames:
            video = (
                self.video_proj(batch[K.VIDEO_VEC]) + self.video_age_emb + self.camera_emb[:, 0]
            )  # (B, F, V, d)
            parts.append(video.flatten(1, 2))  # (B, F*V, d)
        if c.use_proprio:
            parts.append(self.proprio_enc(batch[K.PROPRIO], batch[K.PROPRIO_MASK])[:, None])  # (B, 1, d)
        parts.append(self.readouts.expand(B, -1, -1))  # (B, R, d)
        return torch.cat(parts, dim=1) + self.main_pos  # (B, Tm, d)

    def encode_retrieved(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Retrieved-policy tokens ``(B, k*Tf, d)`` and their validity mask ``(B, k*Tf)``."""
        c = self.config
        valid = batch[K.RET_VALID].bool()  # (B, k)
        B, k = valid.shape
        L, d = c.fragment_length, c.d_model
        step = batch[K.RET_STEP_MASK].bool() & valid[..., None]  # (B, k, L)
        zero = torch.zeros((), dtype=batch[K.RET_OBS_VEC].dtype)
        toks: list[Tensor] = []
        if c.fragment_tokens == "all":
            toks.append(self.ret_instr_proj(torch.where(valid[..., None], batch[K.RET_INSTR_VEC], zero)))
            toks.append(self.ret_obs_proj(torch.where(valid[..., None], batch[K.RET_OBS_VEC], zero)))
        elif c.fragment_tokens == "relative":
            rel = (batch[K.RET_OBS_VEC] - batch[K.QUERY_OBS_VEC][:, None]) * c.obs_dim**0.5  # (B, k, D)
            toks.append(self.ret_rel_proj(torch.where(valid[..., None], rel, zero)))
        toks = [t[:, :, None] for t in toks]  # (B, k, 1, d) each
        masks = [valid[..., None]] * len(toks)
        if c.status in ("all", "no_proprio"):
            amask = batch[K.RET_ACTION_MASK].bool()[:, :, None, :] & step[..., None]  # (B, k, L, 9)
            toks.append(self.action_enc(batch[K.RET_ACTIONS], amask))  # (B, k, L, d)
            masks.append(step)
        if c.status == "all":
            toks.append(self.state_token.expand(B, k, 1, d))
            masks.append(valid[..., None])
            pmask = batch[K.RET_PROPRIO_MASK].bool()[:, :, None, :] & step[..., None]
            toks.append(self.ret_proprio_enc(batch[K.RET_PROPRIO], pmask))  # (B, k, L, d)
            masks.append(step)
        toks.append(self.policy_token.expand(B, k, 1, d))
        masks.append(torch.ones(B, k, 1, dtype=torch.bool))  # policy tokens: always valid keys
        r = torch.cat(toks, dim=2).reshape(B, k * c.tokens_per_fragment(), d) + self.ret_pos  # (B, k*Tf, d)
        mask = torch.cat(masks, dim=2).reshape(B, -1)  # (B, k*Tf)
        assert L >= 1 and mask.shape[1] == r.shape[1]
        return r, mask

    def predict(self, batch: dict[str, Tensor]) -> Tensor:
        """Normalised padded action chunk ``(B, H, 9)``."""
        c = self.config
        check_batch(batch, c, with_target=False)
        x = self.encode_main(batch)
        for blk in self.main_blocks:
            x = blk(x)
        if c.retrieval:
            r, r_mask = self.encode_retrieved(batch)
            for blk in self.ret_blocks:
                r = blk(r, r_mask)
            x = self.fusion(x, r, r_mask)
        for blk in self.post_blocks:
            x = blk(x)
        readouts = x[:, -c.n_readouts :].flatten(1)  # (B, R*d)
        pred = self.head(self.head_norm(readouts)).view(-1, c.chunk, MAX_DIM)  # (B, H, 9)
        return self.anchor(pred, batch) if c.anchored else pred

    def anchor(self, pred: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """``pred`` ``(B, H, 9)`` interpolated with the first retrieved fragment's actions in the output's
        units (``anchor_actions``; REGENT's rule, :attr:`RAEAConfig.anchor_lambda`); an empty slot or an
        invalid step leaves it."""
        c = self.config
        q = batch[K.QUERY_OBS_VEC]  # (B, D)
        nn_obs = batch[K.RET_OBS_VEC][:, 0]  # (B, D)
        cos = torch.nn.functional.cosine_similarity(q, nn_obs, dim=-1, eps=1e-12)
        w = torch.exp(-c.anchor_lambda * (1.0 - cos).clamp(min=0.0) / c.anchor_scale)
        w = torch.where(batch[K.RET_VALID][:, 0].bool(), w, torch.zeros_like(w))  # (B,)
        h = min(c.chunk, c.fragment_length)
        use = (
            batch[K.RET_STEP_MASK][:, 0, :h].bool()[..., None]
            & batch[K.RET_ACTION_MASK][:, 0].bool()[:, None]
        )
        w = torch.where(use, w[:, None, None], torch.zeros_like(w)[:, None, None])  # (B, h, 9)
        mixed = w * batch[K.ANCHOR_ACTIONS][:, :h] + (1.0 - w) * pred[:, :h]
        return torch.cat([mixed, pred[:, h:]], dim=1)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Behaviour-cloning loss (masked MSE) and an info dict."""
        check_batch(batch, self.config, with_target=True)
        pred = self.predict(batch)
        loss, n = masked_mse(pred, batch[K.ACTION], batch[K.ACTION_MASK], batch[K.ACTION_STEP_MASK])
        return loss, {"loss": float(loss.detach()), "valid_elements": float(n)}


def masked_mse(pred: Tensor, target: Tensor, dim_mask: Tensor, step_mask: Tensor) -> tuple[Tensor, Tensor]:
    """MSE over valid dims and steps only; padded entries (even NaN/inf ones) cannot change it.

    Args:
        pred: ``(B, H, 9)``. target: ``(B, H, 9)``. dim_mask: ``(B, 9)`` bool. step_mask: ``(B, H)`` bool.

    Returns:
        (loss, number of valid elements).
    """
    mask = dim_mask.bool()[:, None, :] & step_mask.bool()[:, :, None]  # (B, H, 9)
    err = torch.where(mask, pred - torch.where(mask, target, pred.detach()), torch.zeros_like(pred))
    n = mask.sum()
    return err.pow(2).sum() / n.clamp(min=1), n


def check_batch(batch: dict[str, Tensor], config: RAEAConfig, *, with_target: bool) -> None:
    """Raises ``ValueError`` naming the key and shape when a batch breaks the contract."""
    keys = (
        list(K.MAIN_KEYS)
        + (list(K.RETRIEVED_KEYS) if config.retrieval else [])
        + (list(K.TARGET_KEYS) if with_target else [])
    )
    keys += [K.PC_TOKENS] * config.use_pointcloud + [K.VIDEO_VEC] * (config.video_frames > 0)
    keys += [K.QUERY_OBS_VEC] * config.needs_query_obs + [K.ANCHOR_ACTIONS] * config.anchored
    unused = {K.INSTR_VEC: not config.use_instruction, K.OBS_TOKENS: not config.use_observation}
    keys = [key for key in keys if not unused.get(key, False)]
    missing = [key for key in keys if key not in batch]
    if missing:
        raise ValueError(f"batch is missing key(s) {missing}; it has {sorted(batch)}")
    B = batch[K.PROPRIO].shape[0]
    V, N, L, k, H = config.n_cameras, config.image_tokens, config.fragment_length, config.k, config.chunk
    expected = {
        K.OBS_TOKENS: (B, V, N, config.obs_dim),
        K.INSTR_VEC: (B, config.instr_dim),
        K.PROPRIO: (B, MAX_DIM),
        K.PROPRIO_MASK: (B, MAX_DIM),
        K.PC_TOKENS: (B, config.pointcloud_views, config.obs_dim),
        K.VIDEO_VEC: (B, config.video_frames, V, config.obs_dim),
        K.QUERY_OBS_VEC: (B, config.obs_dim),
        K.ANCHOR_ACTIONS: (B, L, MAX_DIM),
        K.RET_INSTR_VEC: (B, k, config.instr_dim),
        K.RET_OBS_VEC: (B, k, config.obs_dim),
        K.RET_ACTIONS: (B, k, L, MAX_DIM),
        K.RET_ACTION_MASK: (B, k, MAX_DIM),
        K.RET_PROPRIO: (B, k, L, MAX_DIM),
        K.RET_PROPRIO_MASK: (B, k, MAX_DIM),
        K.RET_STEP_MASK: (B, k, L),
        K.RET_VALID: (B, k),
        K.ACTION: (B, H, MAX_DIM),
        K.ACTION_MASK: (B, MAX_DIM),
        K.ACTION_STEP_MASK: (B, H),
    }
    for key in keys:
        if tuple(batch[key].shape) != expected[key]:
            raise ValueError(
                f"batch[{key!r}] has shape {tuple(batch[key].shape)}, expected {expected[key]} "
                f"(B={B}, V={V}, N={N}, k={k}, L={L}, H={H} from the config)"
            )


def param_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
