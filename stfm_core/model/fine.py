"""Fine level: w x w windows at the coarse matches, fine transformer input, sub-pixel expectation."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def gather_windows(feat: Tensor, b_ids: Tensor, cell_ids: Tensor, width_c: int, stride: int,
                   window_size: int) -> Tensor:
    """w x w windows of a fine map centred on coarse cells.

    feat (B, C, Hf, Wf); the window of cell (x, y) is centred on fine pixel (x * stride, y * stride) and
    zero-padded outside the map, as `F.unfold(kernel w, stride, padding w // 2)` gives. Only the M
    windows asked for are read, instead of unfolding the whole map. -> (M, w*w, C), row-major in the window.
    """
    r = window_size // 2
    c = feat.shape[1]
    padded = F.pad(feat, (r, r, r, r)).permute(0, 2, 3, 1)  # (B, Hf + 2r, Wf + 2r, C)
    offsets = torch.arange(window_size, device=feat.device)
    cx = (cell_ids % width_c) * stride
    cy = torch.div(cell_ids, width_c, rounding_mode="floor") * stride
    ys = (cy[:, None] + offsets[None])[:, :, None]  # (M, w, 1), in padded coordinates
    xs = (cx[:, None] + offsets[None])[:, None, :]  # (M, 1, w)
    return padded[b_ids[:, None, None], ys, xs].reshape(-1, window_size * window_size, c)


class FineWindows(nn.Module):
    """Windows of both fine maps at the matches, each fused with its coarse feature.

    Attribute names follow the released checkpoints (down_proj, merge_feat).
    """

    def __init__(self, d_coarse: int, d_fine: int, concat_coarse_feat: bool = True) -> None:
        super().__init__()
        self.concat_coarse_feat = concat_coarse_feat
        if concat_coarse_feat:
            self.down_proj = nn.Linear(d_coarse, d_fine, bias=True)
            self.merge_feat = nn.Linear(2 * d_fine, d_fine, bias=True)
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.kaiming_normal_(p, mode="fan_out", nonlinearity="relu")

    def forward(self, feat_f0: Tensor, feat_f1: Tensor, feat_c0: Tensor, feat_c1: Tensor, b_ids: Tensor,
                i_ids: Tensor, j_ids: Tensor, width0_c: int, width1_c: int, stride: int,
                window_size: int) -> tuple[Tensor, Tensor]:
        """feat_f* (B, Cf, Hf, Wf), feat_c* (B, L|S, Cc), ids (M,) -> windows (M, w*w, Cf) for each image."""
        win0 = gather_windows(feat_f0, b_ids, i_ids, width0_c, stride, window_size)
        win1 = gather_windows(feat_f1, b_ids, j_ids, width1_c, stride, window_size)
        if not self.concat_coarse_feat:
            return win0, win1
        m, ww, _ = win0.shape
        coarse = self.down_proj(torch.cat([feat_c0[b_ids, i_ids], feat_c1[b_ids, j_ids]], dim=0))  # (2M, Cf)
        fused = self.merge_feat(torch.cat([torch.cat([win0, win1], dim=0),
                                           coarse[:, None, :].expand(-1, ww, -1)], dim=-1))
        return fused[:m], fused[m:]


def window_grid(window_size: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """(w*w, 2) normalised xy in [-1, 1] of the window positions, row-major."""
    lin = torch.linspace(-1.0, 1.0, window_size, device=device, dtype=dtype)
    ys, xs = torch.meshgrid(lin, lin, indexing="ij")
    return torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1)


def expectation(win0: Tensor, win1: Tensor) -> Tensor:
    """Heatmap of the centre of window 0 over window 1 and its moments.

    win0, win1 (M, w*w, C) -> (M, 3): expected xy offset in the window's normalised coordinates
    ([-1, 1] spans +-radius fine pixels) and std = sum over x and y of sqrt(Var) (LoFTR's definition;
    the loss weights by its inverse).
    """
    m, ww, c = win1.shape
    if m == 0:
        return win1.new_zeros((0, 3))
    w = int(round(ww**0.5))
    centre = win0[:, ww // 2, :]
    heatmap = torch.softmax(torch.einsum("mc,mrc->mr", centre, win1) / c**0.5, dim=1)  # (M, w*w)
    grid = window_grid(w, win1.device, heatmap.dtype)
    mean = heatmap @ grid  # (M, 2)
    var = heatmap @ grid**2 - mean**2
    std = torch.sqrt(torch.clamp(var, min=1e-10)).sum(dim=1, keepdim=True)
    return torch.cat([mean, std], dim=1)
