"""Linear attention and the interleaved self/cross transformer of LoFTR."""

from __future__ import annotations

from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def linear_attention(q: Tensor, k: Tensor, v: Tensor, q_mask: Optional[Tensor] = None,
                     kv_mask: Optional[Tensor] = None, eps: float = 1e-6) -> Tensor:
    """Multi-head linear attention with the elu+1 feature map (Katharopoulos et al.).

    q (B, L, H, D), k and v (B, S, H, D), masks (B, L) / (B, S) bool (True = valid) -> (B, L, H, D).
    Values are divided by S before the sums and multiplied back after: the same numbers in exact
    arithmetic, but the sums stay small in half precision.
    """
    q = F.elu(q) + 1
    k = F.elu(k) + 1
    if q_mask is not None:
        q = q * q_mask[:, :, None, None]
    if kv_mask is not None:
        k = k * kv_mask[:, :, None, None]
        v = v * kv_mask[:, :, None, None]
    length = v.shape[1]
    q, k, v = q.transpose(1, 2), k.transpose(1, 2), (v / length).transpose(1, 2)  # (B, H, L|S, D) views
    kv = k.transpose(2, 3) @ v  # (B, H, D, D)
    z = 1.0 / ((q * k.sum(dim=2, keepdim=True)).sum(dim=3, keepdim=True) + eps)  # (B, H, L, 1)
    return ((q @ kv) * (z * length)).transpose(1, 2)


class EncoderLayer(nn.Module):
    """One attention layer: message from `source` to `x`, post-norm, MLP on [x, message], residual.

    Attribute names follow the released checkpoints (q_proj, k_proj, v_proj, merge, mlp, norm1, norm2).
    """

    def __init__(self, d_model: int, nhead: int) -> None:
        super().__init__()
        self.nhead = nhead
        self.dim = d_model // nhead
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
        b = x.shape[0]
        if source is x:  # self-attention: one product for q, k and v
            weight = torch.cat([self.q_proj.weight, self.k_proj.weight, self.v_proj.weight])
            q, k, v = F.linear(x, weight).view(b, -1, 3, self.nhead, self.dim).unbind(2)
        else:
            q = self.q_proj(x).view(b, -1, self.nhead, self.dim)
            k = self.k_proj(source).view(b, -1, self.nhead, self.dim)
            v = self.v_proj(source).view(b, -1, self.nhead, self.dim)
        message = linear_attention(q, k, v, x_mask, source_mask)
        message = self.norm1(self.merge(message.reshape(b, -1, self.nhead * self.dim)))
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
