"""Ground truth for training, from depth + intrinsics + relative pose.

Conventions (shared with the model):
- the coarse grid is at 1/``scale`` (8) of the network input; cell ``(x, y)`` has the flat index
  ``x + y * w_c`` and its keypoint is the cell's TOP-LEFT pixel ``(x * scale, y * scale)`` in
  network-input pixels (LoFTR convention);
- ``scale0``/``scale1`` (B, 2) map network pixels to original pixels (``orig = net * scale``); depth,
  K and T are given in ORIGINAL pixels, so warping happens there;
- the fine level is at 1/``fine_scale`` (2); fine targets are in the window's normalised
  coordinates, i.e. pixel offsets divided by ``(window_size // 2) * fine_scale`` network pixels.

Departures from LoFTR's ``spvs_coarse``, on purpose (issue 2 asks for them):
- the depth-consistency and covisibility checks of the warp are APPLIED (LoFTR computes and
  discards them), so occluded cells get no match;
- invalid warps and padded cells are excluded by explicit validity masks instead of LoFTR's
  "send to index 0 and never match cell 0" trick, which silently loses cell 0;
- warped points whose warp is invalid are stored as NaN, so a prediction at such a cell gets a NaN
  fine target, which the fine losses treat as "not correct" instead of supervising towards a
  meaningless position (LoFTR would project a zero-depth point to wherever the translation lands).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Optional

import torch
from torch import Tensor


class WarpResult(NamedTuple):
    """Points of image 0 warped into image 1.

    valid: (B, N) bool, depth present, in front of camera 1, inside image 1 and depth-consistent.
    kpts0_in_1: (B, N, 2) warped pixel coordinates in image 1 (meaningless where not valid).
    """

    valid: Tensor
    kpts0_in_1: Tensor


def _sample_nearest(depth: Tensor, kpts: Tensor) -> tuple[Tensor, Tensor]:
    """Depth at the nearest pixel of each keypoint.

    depth: (B, H, W); kpts: (B, N, 2) pixel xy.
    Returns (values (B, N), inside (B, N) bool); values are 0 where the rounded pixel is outside.
    """
    height, width = depth.shape[-2:]
    rounded = kpts.round()
    finite = torch.isfinite(rounded).all(-1)
    x = torch.where(finite, rounded[..., 0], 0.0)
    y = torch.where(finite, rounded[..., 1], 0.0)
    inside = finite & (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)
    index = (y.clamp(0, height - 1) * width + x.clamp(0, width - 1)).long()
    values = torch.gather(depth.flatten(1), 1, index)
    return torch.where(inside, values, torch.zeros_like(values)), inside


def _has_depth(depth: Tensor) -> Tensor:
    """Valid depth: finite and strictly positive (0 and NaN both mean 'no measurement')."""
    return torch.isfinite(depth) & (depth > 0)


@torch.no_grad()
def warp_points(
    kpts0: Tensor,
    depth0: Tensor,
    depth1: Tensor,
    T_0to1: Tensor,
    K0: Tensor,
    K1: Tensor,
    depth_rel_thr: float = 0.2,
) -> WarpResult:
    """Warp pixels of image 0 into image 1 through depth0 and the relative pose.

    kpts0: (B, N, 2) pixel xy in image 0 (original pixels); depth0: (B, H0, W0) and
    depth1: (B, H1, W1) metres (0 or NaN = invalid); T_0to1: (B, 4, 4) with X1 = R X0 + t;
    K0, K1: (B, 3, 3).

    Depth is read at the nearest pixel (as LoFTR), the unrounded point is unprojected with it.
    A warp is valid when: depth0 is valid, the point lands in front of camera 1, strictly inside
    image 1 (0 < x < W1-1, 0 < y < H1-1, LoFTR's covisibility test), depth1 is valid at the
    nearest pixel of the landing point and agrees with the computed depth:
    |d1_sampled - z| / d1_sampled < depth_rel_thr (rejects occluded points).
    Division is by the exact z (LoFTR adds 1e-4); points with z <= 0 are invalid instead.
    """
    dtype = kpts0.dtype
    depth0, depth1 = depth0.to(dtype), depth1.to(dtype)
    T_0to1, K0, K1 = T_0to1.to(dtype), K0.to(dtype), K1.to(dtype)
    d0, inside0 = _sample_nearest(depth0, kpts0)
    has_d0 = inside0 & _has_depth(d0)
    d0 = torch.where(has_d0, d0, torch.zeros_like(d0))

    ones = torch.ones_like(kpts0[..., :1])
    pixels_h = torch.cat([kpts0, ones], dim=-1) * d0[..., None]  # (B, N, 3)
    points0 = pixels_h @ torch.linalg.inv(K0).transpose(1, 2)
    points1 = points0 @ T_0to1[:, :3, :3].transpose(1, 2) + T_0to1[:, None, :3, 3]
    projected = points1 @ K1.transpose(1, 2)
    z = projected[..., 2]  # equals the camera-1 depth since K's last row is (0, 0, 1)
    in_front = z > 0
    safe_z = torch.where(in_front, z, torch.ones_like(z))
    kpts0_in_1 = projected[..., :2] / safe_z[..., None]

    height1, width1 = depth1.shape[-2:]
    x, y = kpts0_in_1.unbind(-1)
    covisible = (x > 0) & (x < width1 - 1) & (y > 0) & (y < height1 - 1)
    d1, _ = _sample_nearest(depth1, torch.where(covisible[..., None], kpts0_in_1, torch.zeros_like(kpts0_in_1)))
    has_d1 = _has_depth(d1)
    rel_error = (d1 - z).abs() / torch.where(has_d1, d1, torch.ones_like(d1))
    consistent = has_d1 & (rel_error < depth_rel_thr)

    valid = has_d0 & in_front & covisible & consistent & torch.isfinite(kpts0_in_1).all(-1)
    return WarpResult(valid=valid, kpts0_in_1=kpts0_in_1)


@dataclass
class CoarseSupervision:
    """Coarse ground truth for a batch.

    conf_matrix_gt: (B, L, S) float, 1 at GT matches (mutual nearest, valid both ways), else 0.
    b_ids, i_ids, j_ids: (M,) long, the GT matches (batch, cell in image 0, cell in image 1).
    w_pt0_i: (B, L, 2) keypoints of image 0's grid warped into image 1, ORIGINAL pixels of image 1;
        NaN where the warp is invalid (no depth, occluded, outside image 1, padded cell).
    pt1_i: (B, S, 2) keypoints of image 1's grid, original pixels of image 1.
    """

    conf_matrix_gt: Tensor
    b_ids: Tensor
    i_ids: Tensor
    j_ids: Tensor
    w_pt0_i: Tensor
    pt1_i: Tensor

    @property
    def num_matches(self) -> int:
        return int(self.b_ids.numel())


def _grid_points(batch: int, shape_c: tuple[int, int], scale: float, scale_px: Tensor, device: torch.device) -> Tensor:
    """Top-left pixels of every coarse cell, original pixels.

    shape_c: (h_c, w_c). scale_px: (B, 2). Returns (B, h_c * w_c, 2), flat index x + y * w_c.
    """
    h, w = shape_c
    ys, xs = torch.meshgrid(
        torch.arange(h, device=device, dtype=torch.float32),
        torch.arange(w, device=device, dtype=torch.float32),
        indexing="ij",
    )
    grid = torch.stack([xs, ys], dim=-1).reshape(1, h * w, 2) * scale
    return grid * scale_px[:, None, :]


def _nearest_cell(warped: Tensor, valid: Tensor, shape_c: tuple[int, int], cell_px: Tensor) -> tuple[Tensor, Tensor]:
    """Coarse cell containing each warped point (rounded to the nearest top-left keypoint).

    warped: (B, N, 2) original pixels of the target image; valid: (B, N) bool;
    cell_px: (B, 1, 2) original pixels per coarse cell.
    Returns (index (B, N) long, always a legal index; ok (B, N) bool: valid and inside the grid).
    """
    h, w = shape_c
    coarse = torch.where(valid[..., None], warped / cell_px, torch.zeros_like(warped)).round()
    x, y = coarse.unbind(-1)
    ok = valid & (x >= 0) & (x < w) & (y >= 0) & (y < h)
    index = (y.clamp(0, h - 1) * w + x.clamp(0, w - 1)).long()
    return index, ok


def _px_scale(scale_px: Optional[Tensor], batch: int, device: torch.device) -> Tensor:
    """(B, 2) original-per-network pixel scale, ones when not given."""
    if scale_px is None:
        return torch.ones(batch, 2, device=device)
    return scale_px.to(device=device, dtype=torch.float32)


@torch.no_grad()
def coarse_supervision(
    depth0: Tensor,
    depth1: Tensor,
    K0: Tensor,
    K1: Tensor,
    T_0to1: Tensor,
    T_1to0: Tensor,
    shape0_c: tuple[int, int],
    shape1_c: tuple[int, int],
    scale: int = 8,
    scale0: Optional[Tensor] = None,
    scale1: Optional[Tensor] = None,
    mask0: Optional[Tensor] = None,
    mask1: Optional[Tensor] = None,
    depth_rel_thr: float = 0.2,
) -> CoarseSupervision:
    """Coarse GT matches between the two coarse grids.

    depth0: (B, H0, W0), depth1: (B, H1, W1) metres, original pixels; K0, K1: (B, 3, 3);
    T_0to1, T_1to0: (B, 4, 4); shape0_c = (h0, w0), shape1_c = (h1, w1) coarse grid sizes;
    scale0/scale1: (B, 2) original px per network px; mask0: (B, h0, w0), mask1: (B, h1, w1)
    coarse validity masks (False = padded cell).

    Cell i of image 0 matches cell j of image 1 iff i's keypoint warps validly (see
    ``warp_points``) into the non-padded cell j, j's keypoint warps validly back into i, and
    neither cell is padded.
    """
    batch, device = depth0.shape[0], depth0.device
    h0, w0 = shape0_c
    h1, w1 = shape1_c
    px0 = _px_scale(scale0, batch, device)
    px1 = _px_scale(scale1, batch, device)
    pt0_i = _grid_points(batch, shape0_c, scale, px0, device)
    pt1_i = _grid_points(batch, shape1_c, scale, px1, device)

    warp01 = warp_points(pt0_i, depth0, depth1, T_0to1, K0, K1, depth_rel_thr)
    warp10 = warp_points(pt1_i, depth1, depth0, T_1to0, K1, K0, depth_rel_thr)
    valid0 = warp01.valid if mask0 is None else warp01.valid & mask0.flatten(1).bool()
    valid1 = warp10.valid if mask1 is None else warp10.valid & mask1.flatten(1).bool()

    nearest1, ok0 = _nearest_cell(warp01.kpts0_in_1, valid0, shape1_c, (scale * px1)[:, None])
    nearest0, ok1 = _nearest_cell(warp10.kpts0_in_1, valid1, shape0_c, (scale * px0)[:, None])

    # Loop-back: i -> j -> i, with both hops valid. A padded j fails here because valid1[j] holds
    # mask1[j], so the landing cell needs no separate mask check.
    back = torch.gather(nearest0, 1, nearest1)
    back_ok = torch.gather(ok1, 1, nearest1)
    arange0 = torch.arange(h0 * w0, device=device)[None]
    mutual = ok0 & back_ok & (back == arange0)

    b_ids, i_ids = mutual.nonzero(as_tuple=True)
    j_ids = nearest1[b_ids, i_ids]
    conf_matrix_gt = torch.zeros(batch, h0 * w0, h1 * w1, device=device)
    conf_matrix_gt[b_ids, i_ids, j_ids] = 1.0

    w_pt0_i = torch.where(valid0[..., None], warp01.kpts0_in_1, torch.full_like(warp01.kpts0_in_1, float("nan")))
    return CoarseSupervision(
        conf_matrix_gt=conf_matrix_gt, b_ids=b_ids, i_ids=i_ids, j_ids=j_ids, w_pt0_i=w_pt0_i, pt1_i=pt1_i
    )


@torch.no_grad()
def fine_supervision(
    sup: CoarseSupervision,
    b_ids: Tensor,
    i_ids: Tensor,
    j_ids: Tensor,
    window_size: int,
    fine_scale: int = 2,
    scale1: Optional[Tensor] = None,
) -> Tensor:
    """Fine targets for the matches (b_ids, i_ids, j_ids), each (M,) long.

    Returns (M, 2): (w_pt0_i[b, i] - pt1_i[b, j]) / (fine_scale * scale1[b]) / (window_size // 2),
    the position of the true match inside image 1's window around cell j, in the window's
    normalised coordinates ([-1, 1] inside the window). NaN where the warp of cell i is invalid.
    """
    if window_size % 2 != 1 or window_size < 3:
        raise ValueError(f"window_size must be odd and >= 3, got {window_size}")
    radius = window_size // 2
    offset = sup.w_pt0_i[b_ids, i_ids] - sup.pt1_i[b_ids, j_ids]
    px1 = _px_scale(scale1, sup.w_pt0_i.shape[0], offset.device)[b_ids]
    return offset / (fine_scale * px1) / radius


class TrainingMatches(NamedTuple):
    """Coarse matches handed to the fine level during training.

    b_ids, i_ids, j_ids: (M,) long; is_prediction: (M,) bool, False for GT matches added as padding.
    """

    b_ids: Tensor
    i_ids: Tensor
    j_ids: Tensor
    is_prediction: Tensor


def sample_training_matches(
    pred_b_ids: Tensor,
    pred_i_ids: Tensor,
    pred_j_ids: Tensor,
    sup: CoarseSupervision,
    num_max: int,
    pad_min: int = 200,
    generator: Optional[torch.Generator] = None,
) -> TrainingMatches:
    """LoFTR's training-time choice of coarse matches for the fine level.

    pred_*_ids: (P,) long, the model's coarse matches. Keeps all predictions if
    P <= num_max - pad_min, else a random subset of num_max - pad_min of them (without
    replacement; LoFTR draws with replacement, which only duplicates work), then appends
    max(num_max - P, pad_min) GT matches drawn at random with replacement (none if there is no
    GT match). The result has num_max entries whenever GT exists, so the fine level always sees
    enough supervised windows even when the coarse level predicts nothing early in training.
    """
    if not 0 <= pad_min < num_max:
        raise ValueError(f"need 0 <= pad_min < num_max, got pad_min={pad_min}, num_max={num_max}")
    device = pred_b_ids.device
    rng_device = generator.device if generator is not None else torch.device("cpu")
    num_pred = int(pred_b_ids.numel())
    keep_max = num_max - pad_min
    if num_pred <= keep_max:
        keep = torch.arange(num_pred, device=device)
    else:
        keep = torch.randperm(num_pred, generator=generator, device=rng_device)[:keep_max].to(device)

    num_pad = max(num_max - num_pred, pad_min) if sup.num_matches > 0 else 0
    pad = torch.randint(max(sup.num_matches, 1), (num_pad,), generator=generator, device=rng_device).to(device)

    b_ids = torch.cat([pred_b_ids[keep], sup.b_ids.to(device)[pad]])
    i_ids = torch.cat([pred_i_ids[keep], sup.i_ids.to(device)[pad]])
    j_ids = torch.cat([pred_j_ids[keep], sup.j_ids.to(device)[pad]])
    is_prediction = torch.cat(
        [torch.ones(keep.numel(), dtype=torch.bool, device=device),
         torch.zeros(num_pad, dtype=torch.bool, device=device)]
    )
    return TrainingMatches(b_ids=b_ids, i_ids=i_ids, j_ids=j_ids, is_prediction=is_prediction)
