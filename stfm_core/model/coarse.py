"""Coarse matching: dual-softmax confidence, threshold, border removal, mutual nearest neighbours."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

NEG_INF = -1e9  # logit of a pair that touches a padded cell
# Rows of the similarity per tile of `streamed_matches`: (tile x S) fp32 is ~1.2 MB at 640x480, about
# what one core's L2 holds, so the passes over a tile run from cache.
STREAM_TILE = 64
# Relative rounding allowed between the confidences of different pairs (they are good to ~1e-6); a
# confidence above SURELY_MUTUAL (1/2 plus that) is the best of its row.
CONF_MARGIN = 1e-3
SURELY_MUTUAL = 0.5 + 1e-4
# A row whose max is this far below the largest similarity M gets its log-sum-exp directly: its terms
# exp(s - M) would come close to fp32's smallest normal number (exp(-87)).
LOW_ROW = 50.0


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


def streamed_matches(feat0: Tensor, feat1: Tensor, temperature: float, threshold: float, border_rm: int,
                     shape0_c: tuple[int, int], shape1_c: tuple[int, int], mask0: Optional[Tensor] = None,
                     mask1: Optional[Tensor] = None, tile: int = STREAM_TILE) -> CoarseMatches:
    """`select_matches(dual_softmax(...).conf, ...)` without the (B, L, S) matrix: memory O(S x tile).

    feat0 (B, L, C), feat1 (B, S, C), masks (B, L) / (B, S) bool (True = valid) -> CoarseMatches, in the
    order `select_matches` gives (by sample, then cell of image 0). With s = sim (padded pairs at NEG_INF),
    log conf(i, j) = 2 s_ij - lse_row(i) - lse_col(j), so the column argmax of conf is that of
    2 s - lse_row and the row argmax that of 2 s - lse_col:
      pass 1 (`_stream_tiles`), over tiles of rows: lse_row of the tile, lse_col online, the column argmax
        of 2 s - lse_row and s there;
      pass 2: a pair with conf > 1/2 is the best of its row too (a row's confidences sum to <= 1); for the
        others the row argmax is taken over the columns whose best confidence could beat them.
    Always fp32 (also under bf16 autocast), so the matches do not depend on the precision. Inference only:
    the losses need the dense scores (`dual_softmax`).
    """
    with torch.autocast(feat0.device.type, enabled=False):
        c = feat0.shape[2]
        # the dense path's scaling, same operations in the same order (so the same similarities)
        f0 = feat0.float() / c**0.5
        f1 = feat1.float() / c**0.5
        masks = (mask0, mask1) if mask0 is not None and mask1 is not None else None
        stats = _stream_tiles(f0, f1, temperature, masks, tile)
        lse_col = stats.col_max + stats.col_logsum  # (B, S)
        b_all = torch.arange(f0.shape[0], device=f0.device)[:, None]
        # conf of each column's best pair: exp(s - lse_row) exp(s - lse_col), each difference taken from
        # its max so that it is exact where the dense softmax is
        best_row = (b_all, stats.col_arg)
        col_conf = (torch.exp((stats.col_sim - stats.row_max[best_row]) - stats.row_logsum[best_row])
                    * torch.exp((stats.col_sim - stats.col_max) - stats.col_logsum))  # (B, S)
        keep0 = border_keep_mask(shape0_c, border_rm, mask0, f0.shape[0], f0.device)
        keep1 = border_keep_mask(shape1_c, border_rm, mask1, f0.shape[0], f0.device)
        good = (col_conf > threshold) & keep1 & keep0[best_row]
        cb, cj = torch.nonzero(good, as_tuple=True)
        ci, conf = stats.col_arg[cb, cj], col_conf[cb, cj]
        unsure = conf <= SURELY_MUTUAL
        mutual = torch.ones_like(unsure)
        mutual[unsure] = _row_argmax(f0, f1, cb[unsure], ci[unsure], conf[unsure], col_conf, lse_col,
                                     temperature, masks, tile) == cj[unsure]
        cb, ci, cj, conf = cb[mutual], ci[mutual], cj[mutual], conf[mutual]
        order = torch.argsort(cb * f0.shape[1] + ci)
        return CoarseMatches(cb[order], ci[order], cj[order], conf[order])


@dataclass
class _TileStats:
    """What pass 1 keeps of sim (B, L, S), each log-sum-exp as max + log(sum of exp(s - max)), so that
    s - max is exact: lse_row = row_max + row_logsum (B, L); lse_col = col_max + col_logsum (B, S);
    col_arg (B, S): argmax over i of 2 s_ij - lse_row(i); col_sim (B, S): s there."""

    row_max: Tensor
    row_logsum: Tensor
    col_max: Tensor
    col_logsum: Tensor
    col_arg: Tensor
    col_sim: Tensor


def _stream_tiles(f0: Tensor, f1: Tensor, temperature: float, masks: Optional[tuple[Tensor, Tensor]],
                  tile: int) -> _TileStats:
    """Pass 1 over tiles of `tile` rows of sim = f0 f1^T / temperature; f0 (B, L, C), f1 (B, S, C) already
    divided by sqrt(C). One exp per entry: exp(s - col_max) gives the column sums, and its product with
    exp(col_max - M) (M: the largest similarity so far) the row sums of exp(s - M), as one matrix-vector
    product; exp(M - row_max) scales those to the row's own max."""
    b, n0, _ = f0.shape
    n1 = f1.shape[1]
    f1t = f1.transpose(1, 2)
    row_max, row_logsum = f0.new_empty((b, n0)), f0.new_empty((b, n0))
    col_max = f0.new_full((b, n1), float("-inf"))
    col_sum = f0.new_zeros((b, n1))  # sum over the rows so far of exp(s - col_max)
    col_best = f0.new_full((b, n1), float("-inf"))  # max over the rows so far of 2 s - lse_row
    col_arg = torch.zeros((b, n1), dtype=torch.long, device=f0.device)
    col_sim = f0.new_zeros((b, n1))
    for start in range(0, n0, tile):
        rows = slice(start, start + tile)
        sim = _tile_sim(f0, f1t, start, tile, temperature, masks)  # (B, T, S)
        new_max = torch.maximum(col_max, sim.amax(dim=1))
        exp_col = torch.exp(sim - new_max[:, None, :])
        col_sum = col_sum * torch.exp(col_max - new_max) + exp_col.sum(dim=1)
        col_max = new_max
        top = new_max.amax(dim=1, keepdim=True)  # M (B, 1)
        t_max = sim.amax(dim=2)  # (B, T)
        row_sum = torch.bmm(exp_col, torch.exp(new_max - top)[:, :, None])[:, :, 0]  # sum_j exp(s - M)
        logsum = (row_sum * torch.exp(top - t_max)).log_()
        # Exact while a row's dominant terms exp(s - M) are normal floats; rows far below M (padded
        # rows: all NEG_INF) get the direct log-sum-exp instead.
        low = (top - t_max) > LOW_ROW
        if low.any():
            logsum[low] = torch.logsumexp(sim[low] - t_max[low][:, None], dim=1)
        row_max[:, rows], row_logsum[:, rows] = t_max, logsum
        score = sim - 0.5 * (t_max + logsum)[:, :, None]  # (2 s - lse_row) / 2, (B, T, S)
        best = 2 * score.amax(dim=1)  # (B, S)
        # strict: ties keep the first row, as argmax does. A column's best improves in few tiles (~ln of
        # their number), so the argmax is taken only there.
        bb, jj = torch.nonzero(best > col_best, as_tuple=True)
        if bb.numel():
            arg = score[bb, :, jj].argmax(dim=1)  # (K,)
            col_best[bb, jj] = best[bb, jj]
            col_arg[bb, jj] = arg + start
            col_sim[bb, jj] = sim[bb, arg, jj]
    return _TileStats(row_max, row_logsum, col_max, col_sum.log(), col_arg, col_sim)


def _row_argmax(f0: Tensor, f1: Tensor, b_ids: Tensor, i_ids: Tensor, conf: Tensor, col_conf: Tensor,
                lse_col: Tensor, temperature: float, masks: Optional[tuple[Tensor, Tensor]], tile: int) -> Tensor:
    """Row argmax over j of conf(i, j) for the rows (b_ids, i_ids) (R,) whose pair has confidence conf (R,).

    A column j' can only beat conf(i, j) when its own best, col_conf (B, S), does (less the rounding
    margin); the argmax of 2 s - lse_col is taken over those columns only, in column order (ties keep the
    first, as argmax does). -> (R,) column indices.
    """
    out = torch.zeros_like(i_ids)
    for k in torch.unique(b_ids).tolist():
        sel = torch.nonzero(b_ids == k)[:, 0]
        cols = torch.nonzero(col_conf[k] >= conf[sel].min() * (1 - CONF_MARGIN))[:, 0]
        f1t, lse = f1[k, cols].T, lse_col[k, cols]
        for chunk in torch.split(sel, tile):
            rows = i_ids[chunk]
            sim = (f0[k, rows] @ f1t) / temperature  # (R, J)
            if masks is not None:
                sim = sim.masked_fill(~(masks[0][k, rows][:, None] & masks[1][k, cols][None]), NEG_INF)
            out[chunk] = cols[(2 * sim - lse[None]).argmax(dim=1)]
    return out


def _tile_sim(f0: Tensor, f1t: Tensor, start: int, tile: int, temperature: float,
              masks: Optional[tuple[Tensor, Tensor]]) -> Tensor:
    """sim of rows start:start+tile, (B, T, S); f0 (B, L, C), f1t (B, C, S) already divided by sqrt(C)."""
    sim = torch.bmm(f0[:, start:start + tile], f1t) / temperature
    if masks is not None:
        sim = sim.masked_fill(~(masks[0][:, start:start + tile, None] & masks[1][:, None, :]), NEG_INF)
    return sim


def cell_keypoints(ids: Tensor, width_c: int, scale: float) -> Tensor:
    """(M,) cell indices -> (M, 2) pixel xy of each cell's top-left corner (LoFTR's convention)."""
    return torch.stack([ids % width_c, torch.div(ids, width_c, rounding_mode="floor")], dim=1).float() * scale
