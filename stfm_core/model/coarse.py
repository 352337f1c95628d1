"""Coarse matching: dual-softmax confidence, threshold, border removal, mutual nearest neighbours."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

NEG_INF = -1e9  # logit of a pair that touches a padded cell


@dataclass
class CoarseScores:
    """sim (B, L, S): <f0, f1> / C / tau, padded pairs at NEG_INF; conf (B, L, S): dual-softmax."""

    sim: Tensor
    conf: Tensor


@dataclass
class CoarseMatches:
    """Mutual-nearest coarse matches: batch index, cell in image 0 (i = x + y w0), cell in image 1; (M,)."""

    b_ids: Tensor
    i_ids: Tensor
    j_ids: Tensor
    confidence: Tensor


def dual_softmax(feat0: Tensor, feat1: Tensor, temperature: float, mask0: Optional[Tensor] = None,
                 mask1: Optional[Tensor] = None) -> CoarseScores:
    """feat0 (B, L, C), feat1 (B, S, C), masks (B, L) / (B, S) bool -> CoarseScores."""
    c = feat0.shape[-1]
    sim = torch.einsum("blc,bsc->bls", feat0 / c**0.5, feat1 / c**0.5) / temperature
    if mask0 is not None and mask1 is not None:
        sim = sim.masked_fill(~(mask0[:, :, None] & mask1[:, None, :]), NEG_INF)
    conf = torch.softmax(sim, dim=1) * torch.softmax(sim, dim=2)
    return CoarseScores(sim, conf)


def border_keep_mask(shape_c: tuple[int, int], border_rm: int, mask_c: Optional[Tensor], batch: int,
                     device: torch.device) -> Tensor:
    """(B, h*w) bool: cells at least `border_rm` cells away from the image border.

    With a padding mask (B, h*w) the border is that of the valid (unpadded) region of each sample.
    """
    h, w = shape_c
    ys = torch.arange(h, device=device).repeat_interleave(w)
    xs = torch.arange(w, device=device).repeat(h)
    if mask_c is None:
        keep = (ys >= border_rm) & (ys < h - border_rm) & (xs >= border_rm) & (xs < w - border_rm)
        return keep[None].expand(batch, -1)
    grid = mask_c.view(-1, h, w)
    valid_h = grid.sum(1).max(-1).values[:, None]  # rows of the valid region, per sample
    valid_w = grid.sum(2).max(-1).values[:, None]
    return ((ys >= border_rm) & (ys < valid_h - border_rm) & (xs >= border_rm) & (xs < valid_w - border_rm)
            & mask_c)


def select_matches(conf: Tensor, threshold: float, border_rm: int, shape0_c: tuple[int, int],
                   shape1_c: tuple[int, int], mask0: Optional[Tensor] = None,
                   mask1: Optional[Tensor] = None) -> CoarseMatches:
    """Pairs (i, j) with conf > threshold that are each other's best match, both outside the border.

    conf (B, L, S). Equivalent to LoFTR's mask-then-argmax formulation, without building the
    (B, h0, w0, h1, w1) boolean tensor: j must be the row maximum of i and i the column maximum of j.
    """
    b = conf.shape[0]
    row_max, row_arg = conf.max(dim=2)  # (B, L)
    col_max = conf.max(dim=1).values  # (B, S)
    keep0 = border_keep_mask(shape0_c, border_rm, mask0, b, conf.device)
    keep1 = border_keep_mask(shape1_c, border_rm, mask1, b, conf.device)
    mutual = row_max == torch.gather(col_max, 1, row_arg)
    good = (row_max > threshold) & mutual & keep0 & torch.gather(keep1, 1, row_arg)
    b_ids, i_ids = torch.nonzero(good, as_tuple=True)
    j_ids = row_arg[b_ids, i_ids]
    return CoarseMatches(b_ids, i_ids, j_ids, row_max[b_ids, i_ids])


def cell_keypoints(ids: Tensor, width_c: int, scale: float) -> Tensor:
    """(M,) cell indices -> (M, 2) pixel xy of each cell's top-left corner (LoFTR's convention)."""
    return torch.stack([ids % width_c, torch.div(ids, width_c, rounding_mode="floor")], dim=1).float() * scale
