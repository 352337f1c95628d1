"""The faster linear attention gives what the per-head formulation of LoFTR gives (issue 11)."""

from __future__ import annotations

from typing import Optional

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor

from stfm_core.model.attention import EncoderLayer, elu_feature_map, linear_attention


def per_head_attention(q: Tensor, k: Tensor, v: Tensor, nhead: int, q_mask: Optional[Tensor] = None,
                       kv_mask: Optional[Tensor] = None, eps: float = 1e-6) -> Tensor:
    """LoFTR's linear attention as released: heads split out, F.elu + 1, one (D, D) product per head.

    q (B, L, C), k and v (B, S, C), masks (B, L) / (B, S) bool -> (B, L, C).
    """
    b, length, c = q.shape
    q, k, v = (t.reshape(b, t.shape[1], nhead, c // nhead) for t in (q, k, v))
    q, k = F.elu(q) + 1, F.elu(k) + 1
    if q_mask is not None:
        q = q * q_mask[:, :, None, None]
    if kv_mask is not None:
        k = k * kv_mask[:, :, None, None]
        v = v * kv_mask[:, :, None, None]
    s = v.shape[1]
    kv = torch.einsum("nshd,nshv->nhdv", k, v / s)
    z = 1 / (torch.einsum("nlhd,nhd->nlh", q, k.sum(dim=1)) + eps)
    return (torch.einsum("nlhd,nhdv,nlh->nlhv", q, kv, z) * s).reshape(b, length, c)


def test_elu_feature_map_is_elu_plus_one() -> None:
    x = torch.linspace(-30, 30, 100_001)
    torch.testing.assert_close(elu_feature_map(x), F.elu(x) + 1, rtol=2e-7, atol=1e-7)
    strided = torch.randn(7, 25, 3, 24).unbind(2)[1]  # a chunk of a fused projection, as the layer has
    assert elu_feature_map(strided).is_contiguous()


# head widths 6 (all heads in one product), 12 and 32 (per head)
@pytest.mark.parametrize("shape", [(300, 25, 25, 4, 6), (1, 600, 500, 8, 12), (2, 50, 70, 8, 32)])
@pytest.mark.parametrize("masked", [False, True])
def test_linear_attention_equals_per_head(shape, masked) -> None:
    """Fine-level windows (M, 25, 25), coarse-level maps of different lengths, with and without masks."""
    b, length, s, nhead, d = shape
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(b, n, nhead * d, generator=g) for n in (length, s, s))
    masks = (torch.rand(b, length, generator=g) > 0.2, torch.rand(b, s, generator=g) > 0.2) if masked else (None, None)
    got = linear_attention(q, k, v, nhead, *masks)
    want = per_head_attention(q, k, v, nhead, *masks)
    assert got.shape == (b, length, nhead * d)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("nhead", [8, 2])  # head width 4 (all heads in one product) and 16 (per head)
def test_linear_attention_gradients_equal_per_head(nhead: int) -> None:
    """Training goes through the same function: its gradients are the per-head ones too."""
    g = torch.Generator().manual_seed(1)
    leaves = [torch.randn(3, 40, 32, generator=g, requires_grad=True) for _ in range(3)]
    weights = torch.randn(3, 40, 32, generator=g)
    q, k, v = leaves
    got = torch.autograd.grad((linear_attention(q, k, v, nhead) * weights).sum(), leaves)
    want = torch.autograd.grad((per_head_attention(q, k, v, nhead) * weights).sum(), leaves)
    for g_got, g_want in zip(got, want):
        torch.testing.assert_close(g_got, g_want, rtol=1e-4, atol=1e-6)


def test_fused_self_projection_equals_separate_projections() -> None:
    """The self-attention path (one product for q, k, v) gives what the cross path gives for source = x."""
    torch.manual_seed(0)
    layer = EncoderLayer(24, 4).eval()
    x = torch.randn(50, 25, 24)
    with torch.no_grad():
        torch.testing.assert_close(layer(x, x), layer(x, x.clone()), rtol=1e-5, atol=1e-6)
