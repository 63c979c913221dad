"""The policy generator's layers (paper §3.3): attention blocks, the masked vector encoders, and the fusion
of Eq. 1-4 (per-head token aggregation SC(., r_i), depth-wise convolution P on V, shunted cross-attention).

:mod:`raea.policy.modeling_raea` assembles them into :class:`~raea.policy.modeling_raea.RAEAGenerator`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from raea.policy.configuration_raea import RAEAConfig
from raea.schema import MAX_DIM

# ----------------------------------------------------------------------------------------------------
# building blocks


class MLP(nn.Module):
    """Two-layer GELU MLP."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.fc1 = nn.Linear(d_in, d_hidden)
        self.fc2 = nn.Linear(d_hidden, d_out)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.drop(self.fc2(F.gelu(self.fc1(x))))


class MaskedVectorEncoder(nn.Module):
    """Action / proprio encoder: MLP over ``[x * mask, mask]`` so padded dims can never leak in."""

    def __init__(self, d_model: int) -> None:
        super().__init__()
        self.mlp = MLP(2 * MAX_DIM, d_model, d_model)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        # x (..., 9), mask broadcastable to (..., 9) bool
        mask = mask.expand_as(x)
        x = torch.where(mask, x, torch.zeros_like(x))
        return self.mlp(torch.cat([x, mask.to(x.dtype)], dim=-1))  # (..., d)


class FeatureProjection(nn.Module):
    """LayerNorm + linear from a frozen encoder's feature size to ``d_model``."""

    def __init__(self, d_in: int, d_model: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d_in)
        self.proj = nn.Linear(d_in, d_model)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(self.norm(x))


class SelfAttention(nn.Module):
    """Multi-head self-attention with a key padding mask (True = valid key)."""

    def __init__(self, d_model: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.n_heads, self.dropout = n_heads, dropout
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.out = nn.Linear(d_model, d_model)

    def forward(self, x: Tensor, key_mask: Tensor | None = None) -> Tensor:
        B, T, C = x.shape
        q, k, v = self.qkv(x).split(C, dim=2)
        q, k, v = (
            t.view(B, T, self.n_heads, C // self.n_heads).transpose(1, 2) for t in (q, k, v)
        )  # (B, h, T, dh)
        mask = None if key_mask is None else key_mask[:, None, None, :]  # (B, 1, 1, T)
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.out(y.transpose(1, 2).reshape(B, T, C))  # (B, T, C)


class CrossAttention(nn.Module):
    """Plain multi-head cross-attention, queries ``x`` attend to ``kv`` (key mask True = valid)."""

    def __init__(self, d_model: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.n_heads, self.dropout = n_heads, dropout
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)
        self.out = nn.Linear(d_model, d_model)

    def forward(self, x: Tensor, kv: Tensor, key_mask: Tensor) -> Tensor:
        B, Tq, C = x.shape
        Tk, h = kv.shape[1], self.n_heads
        q = self.q(x).view(B, Tq, h, C // h).transpose(1, 2)  # (B, h, Tq, dh)
        k, v = (
            t.view(B, Tk, h, C // h).transpose(1, 2) for t in self.kv(kv).split(C, dim=2)
        )  # (B, h, Tk, dh)
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=key_mask[:, None, None, :], dropout_p=self.dropout if self.training else 0.0
        )
        return self.out(y.transpose(1, 2).reshape(B, Tq, C))


class Block(nn.Module):
    """Pre-norm Transformer block: self-attention then MLP."""

    def __init__(self, d_model: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.attn = SelfAttention(d_model, n_heads, dropout)
        self.mlp = MLP(d_model, 4 * d_model, d_model, dropout)

    def forward(self, x: Tensor, key_mask: Tensor | None = None) -> Tensor:
        x = x + self.attn(self.ln1(x), key_mask)
        return x + self.mlp(self.ln2(x))


# ----------------------------------------------------------------------------------------------------
# fusion: SC(., r_i), P, and the shunted cross-attention of Eq. 1-4


class TokenAggregation(nn.Module):
    """SC(F, r): merges windows of ``r`` consecutive tokens with a linear layer (token axis / r).

    Invalid tokens are zeroed before merging; a merged token is valid iff any token of its window is.
    """

    def __init__(self, d_model: int, rate: int) -> None:
        super().__init__()
        self.rate = rate
        self.merge = nn.Linear(rate * d_model, d_model) if rate > 1 else nn.Identity()
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        B, T, C = x.shape
        r = self.rate
        x = torch.where(mask[..., None], x, torch.zeros_like(x))
        pad = (-T) % r
        if pad:
            x = F.pad(x, (0, 0, 0, pad))
            mask = F.pad(mask, (0, pad), value=False)
        x = self.merge(x.reshape(B, (T + pad) // r, r * C))  # (B, ceil(T/r), C)
        mask = mask.view(B, (T + pad) // r, r).any(dim=2)  # (B, ceil(T/r))
        return self.norm(x), mask


class ShuntedCrossAttention(nn.Module):
    """Eq. 1-4: Q_i = F_q W_i^Q; K_i, V_i = SC(F_kv, r_i) W_i^{K,V}; V_i += P(V_i); softmax(Q K^T/sqrt(d_h)) V."""

    def __init__(self, d_model: int, n_heads: int, rates: tuple[int, ...], dropout: float) -> None:
        super().__init__()
        assert len(rates) == n_heads, "config validation guarantees one rate per head"
        self.n_heads, self.d_head, self.dropout = n_heads, d_model // n_heads, dropout
        self.q = nn.Linear(d_model, d_model)
        self.sc = nn.ModuleList(TokenAggregation(d_model, r) for r in rates)
        self.k = nn.ModuleList(nn.Linear(d_model, self.d_head) for _ in rates)
        self.v = nn.ModuleList(nn.Linear(d_model, self.d_head) for _ in rates)
        self.p = nn.ModuleList(
            nn.Conv1d(self.d_head, self.d_head, kernel_size=3, padding=1, groups=self.d_head) for _ in rates
        )
        self.out = nn.Linear(d_model, d_model)

    def forward(self, x_q: Tensor, x_kv: Tensor, kv_mask: Tensor) -> Tensor:
        B, Tq, C = x_q.shape
        q = self.q(x_q).view(B, Tq, self.n_heads, self.d_head).transpose(1, 2)  # (B, h, Tq, dh)
        heads = []
        for i in range(self.n_heads):
            agg, m = self.sc[i](x_kv, kv_mask)  # (B, Ti, C), (B, Ti)
            k_i = self.k[i](agg)  # (B, Ti, dh)
            v_i = torch.where(m[..., None], self.v[i](agg), torch.zeros_like(k_i))
            v_i = v_i + self.p[i](v_i.transpose(1, 2)).transpose(1, 2)  # Eq. 3: V = V + P(V)
            y = F.scaled_dot_product_attention(
                q[:, i : i + 1],
                k_i[:, None],
                v_i[:, None],
                attn_mask=m[:, None, None, :],
                dropout_p=self.dropout if self.training else 0.0,
            )  # (B, 1, Tq, dh)
            heads.append(y)
        return self.out(torch.cat(heads, dim=1).transpose(1, 2).reshape(B, Tq, C))


class Fusion(nn.Module):
    """Brings the processed retrieved tokens into the main branch ("standard" or "literal" reading)."""

    def __init__(self, config: RAEAConfig) -> None:
        super().__init__()
        d, h, p = config.d_model, config.n_heads, config.dropout
        self.reading = config.cross_attention
        self.ln_q, self.ln_kv, self.ln_mlp = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = ShuntedCrossAttention(d, h, config.sc_rates, p)
        self.mlp = MLP(d, 4 * d, d, p)
        # tanh-gates on what enters the main branch (config.fusion_gate); None = the paper's ungated sum
        self.gate = nn.Parameter(torch.zeros(2)) if config.fusion_gate else None
        if self.reading == "literal":  # the way back: main tokens attend to the attended retrieved tokens
            self.ln_back_q, self.ln_back_kv, self.ln_back_mlp = (
                nn.LayerNorm(d),
                nn.LayerNorm(d),
                nn.LayerNorm(d),
            )
            self.back = CrossAttention(d, h, p)
            self.back_mlp = MLP(d, 4 * d, d, p)

    def forward(self, x: Tensor, r: Tensor, r_mask: Tensor) -> Tensor:
        # x (B, Tm, d) main tokens; r (B, Tr, d) retrieved tokens; r_mask (B, Tr) valid
        g = (torch.ones(2) if self.gate is None else torch.tanh(self.gate)).to(x.dtype)
        if self.reading == "standard":
            x = x + g[0] * self.attn(self.ln_q(x), self.ln_kv(r), r_mask)
            return x + g[1] * self.mlp(self.ln_mlp(x))
        main_mask = torch.ones(x.shape[:2], dtype=torch.bool, device=x.device)
        h = r + self.attn(self.ln_q(r), self.ln_kv(x), main_mask)  # Eq. 1-2: Q from retrieved, K/V from main
        h = h + self.mlp(self.ln_mlp(h))
        x = x + g[0] * self.back(self.ln_back_q(x), self.ln_back_kv(h), r_mask)
        return x + g[1] * self.back_mlp(self.ln_back_mlp(x))
