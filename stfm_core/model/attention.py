"""Linear attention and the interleaved self/cross transformer of LoFTR."""

from __future__ import annotations

from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def elu_feature_map(x: Tensor) -> Tensor:
    """elu(x) + 1 as exp(min(x, 0)) + max(x, 0): the same values to an ulp (exp instead of expm1 + 1) in
    about 70 % of F.elu's time on CPU, and a contiguous result for strided views. Any shape. (Not in place:
    exp keeps its output for the backward.)"""
    return torch.exp(x.clamp(max=0)) + x.clamp(min=0)


# Below this head width all heads go through one (C, C) product (see linear_attention).
FUSED_HEADS_MAX_DIM = 8


def linear_attention(q: Tensor, k: Tensor, v: Tensor, nhead: int, q_mask: Optional[Tensor] = None,
                     kv_mask: Optional[Tensor] = None, eps: float = 1e-6) -> Tensor:
    """Multi-head linear attention with the elu+1 feature map (Katharopoulos et al.).

    q (B, L, C), k and v (B, S, C) with heads of D = C / nhead consecutive channels, masks (B, L) /
    (B, S) bool (True = valid) -> (B, L, C). Values are divided by S before the sums and multiplied back
    after: the same numbers in exact arithmetic, but the sums stay small in half precision.
    Narrow heads (D < FUSED_HEADS_MAX_DIM, the lite fine level: thousands of 25-long windows with D = 6)
    go through one (C, C) product per sample with the cross-head blocks zeroed, because there the
    per-head (D, D) products and their transposed copies cost more than the zeros (measured: 26 vs 42 ms
    for 2000 windows, C = 24, 4 heads); wider heads (LoFTR's D = 16 / 32) the per-head way, where the
    zeros would cost more (256 vs 431 ms for C = 128, 8 heads). Both give the same numbers up to the
    order of the sums.
    """
    b, s, c = k.shape
    d = c // nhead
    q, k = elu_feature_map(q), elu_feature_map(k)
    if q_mask is not None:
        q = q * q_mask[:, :, None]
    if kv_mask is not None:
        k = k * kv_mask[:, :, None]
        v = v * kv_mask[:, :, None]
    if d >= FUSED_HEADS_MAX_DIM:
        qh, kh = q.view(b, -1, nhead, d).transpose(1, 2), k.view(b, s, nhead, d).transpose(1, 2)
        vh = (v / s).view(b, s, nhead, d).transpose(1, 2)  # (B, H, S, D) views
        kv_heads = kh.transpose(2, 3) @ vh  # (B, H, D, D)
        z_heads = 1.0 / ((qh * kh.sum(dim=2, keepdim=True)).sum(dim=3, keepdim=True) + eps)  # (B, H, L, 1)
        return ((qh @ kv_heads) * (z_heads * s)).transpose(1, 2).reshape(b, -1, c)
    head = torch.arange(c, device=q.device) // d  # head of each channel
    kv = torch.bmm(k.transpose(1, 2), v / s)  # (B, C, C); the (D, D) diagonal blocks are the heads' k^T v
    kv = kv * (head[:, None] == head[None, :]).to(kv.dtype)
    head_sums = k.sum(dim=1)[:, :, None] * (head[:, None] == torch.arange(nhead, device=q.device)).to(k.dtype)
    z = 1.0 / (torch.bmm(q, head_sums) + eps)  # (B, L, H): 1 / (q . sum_s k) per head
    out = torch.bmm(q, kv).view(b, -1, nhead, d) * (z * s)[:, :, :, None]
    return out.view(b, -1, c)


class EncoderLayer(nn.Module):
    """One attention layer: message from `source` to `x`, post-norm, MLP on [x, message], residual.

    Attribute names follow the released checkpoints (q_proj, k_proj, v_proj, merge, mlp, norm1, norm2).
    """

    def __init__(self, d_model: int, nhead: int) -> None:
        super().__init__()
        self.nhead = nhead
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)
        self.mlp = nn.Sequential(nn.Linear(2 * d_model, 2 * d_model, bias=False), nn.ReLU(inplace=True),
                                 nn.Linear(2 * d_model, d_model, bias=False))
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, x: Tensor, source: Tensor, x_mask: Optional[Tensor] = None,
                source_mask: Optional[Tensor] = None) -> Tensor:
        """x (B, L, C), source (B, S, C), masks (B, L) / (B, S) bool -> (B, L, C)."""
        if source is x:  # self-attention: one product for q, k and v
            weight = torch.cat([self.q_proj.weight, self.k_proj.weight, self.v_proj.weight])
            q, k, v = F.linear(x, weight).chunk(3, dim=2)
        else:
            q, k, v = self.q_proj(x), self.k_proj(source), self.v_proj(source)
        message = linear_attention(q, k, v, self.nhead, x_mask, source_mask)
        message = self.norm1(self.merge(message))
        message = self.norm2(self.mlp(torch.cat([x, message], dim=2)))
        return x + message


class FeatureTransformer(nn.Module):
    """Interleaved self/cross layers over two feature sets.

    A cross layer updates features 0 first and then features 1 from the updated features 0, as LoFTR
    does (the released weights expect this order).
    """

    def __init__(self, d_model: int, nhead: int, layer_names: Sequence[str]) -> None:
        super().__init__()
        if any(name not in ("self", "cross") for name in layer_names):
            raise ValueError(f"layer names must be 'self' or 'cross', got {list(layer_names)}")
        self.layer_names = tuple(layer_names)
        self.layers = nn.ModuleList(EncoderLayer(d_model, nhead) for _ in layer_names)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, feat0: Tensor, feat1: Tensor, mask0: Optional[Tensor] = None,
                mask1: Optional[Tensor] = None) -> tuple[Tensor, Tensor]:
        """feat0 (B, L, C), feat1 (B, S, C), masks (B, L) / (B, S) bool -> updated (feat0, feat1)."""
        for layer, name in zip(self.layers, self.layer_names):
            if name == "self":
                feat0 = layer(feat0, feat0, mask0, mask0)
                feat1 = layer(feat1, feat1, mask1, mask1)
            else:
                feat0 = layer(feat0, feat1, mask0, mask1)
                feat1 = layer(feat1, feat0, mask1, mask0)
        return feat0, feat1
