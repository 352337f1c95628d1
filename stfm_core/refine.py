"""Sub-pixel refinement of the matches by patch correlation at full image resolution.

The fine level places image 1's point by the expectation of a heatmap over a window of the 1/2-resolution
map; on held-out synthetic pairs its median end-point error is 1.5-1.9 px where SIFT's is 0.7-0.8 px
(MODEL_CARD.md, stage 21). This step takes each match from there: a
(2r+1)^2 patch of image 0 around keypoint 0 is compared, by zero-mean normalised cross-correlation
(ZNCC: blind to gain and offset of brightness, as between exposures), with image 1 sampled under the
local affine map A of the neighbouring matches (rotation, scale and shear of the pair) at whole steps
u within +-search of keypoint 1 (image 1 shifted by A u; one region of image 1 is sampled per match
and cut into the windows); the quadratic through the peak's 3x3 neighbourhood gives the sub-pixel
shift (along the directions in which the peak curves down: along an edge the fine level's position is
kept), and a second look around that estimate takes out most of the quadratic's pull towards the
whole steps. A match moves only where that is trustworthy: the peak lies inside the search square
(not on its rim), its ZNCC is at least `min_zncc`, and patch 0 has texture (grey-level spread at least
`min_std`); every other match keeps the fine level's point.

Keypoint 0 is the centre of its coarse cell, which is often on an edge or in a gentle gradient, where
the correlation peak is a ridge. With `half_cell` (the `refine` setting "corners") each textured
keypoint 0 first moves to the strongest corner of image 0 within its cell (chosen from image 0 alone,
so that the frames matched against one keyframe see the same points) and keypoint 1 with it by the
local affine map; there the fine level's point is only a prediction, so a match whose correlation then
fails is dropped, unless that would drop most of the pair (`RefineConfig.min_kept`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .model.network import COARSE_SCALE


@dataclass(frozen=True)
class RefineConfig:
    """radius: patch half-size r (px of the images as given); search: whole steps tried, +-search (px of
    image 0, mapped into image 1 by the local affine map);
    min_zncc: correlation a moved match must reach; min_std: grey-level spread (0-255) patch 0 must
    have; blur_sigma: Gaussian smoothing of both images first (px; a smoother correlation surface makes
    the quadratic's peak less biased towards whole pixels); neighbours: matches the local affine map is
    fitted to (the match itself included); min_kept: with corners, the textured matches that did not
    correlate are dropped if at least this fraction of all matches remains (else, in a pair that
    correlates poorly throughout, e.g. a strong change of appearance, they are all kept)."""

    radius: int = 5
    search: int = 3
    min_zncc: float = 0.7
    min_std: float = 2.0
    blur_sigma: float = 1.0
    neighbours: int = 12
    min_kept: float = 0.5


class RefinedMatches(NamedTuple):
    """keypoints0, keypoints1: (N, 2) float32 refined; moved: (N,) bool, which keypoints 1 the
    correlation moved; kept: (N,) bool, the matches to keep (all, unless corners dropped some)."""

    keypoints0: np.ndarray
    keypoints1: np.ndarray
    moved: np.ndarray
    kept: np.ndarray


def grey(image: np.ndarray, blur_sigma: float) -> torch.Tensor:
    """(H, W) float32 tensor, 0-255, of an HxW or HxWx3 uint8 image, smoothed by blur_sigma px."""
    g = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    g = g.astype(np.float32)
    if blur_sigma > 0:
        g = cv2.GaussianBlur(g, (0, 0), blur_sigma)
    return torch.from_numpy(g)


def _grid_scale(image: torch.Tensor) -> torch.Tensor:
    """(2,) factor from pixels (x, y; pixel centres at integers) to grid_sample's [-1, 1] (then minus 1)."""
    h, w = image.shape
    return torch.tensor([2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)])


def sample(image: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of image (H, W) at points (..., 2) in pixels (x, y; pixel centres at integers);
    outside the image reads 0 (such a patch then rarely correlates). Returns points.shape[:-1]."""
    grid = (points * _grid_scale(image) - 1).reshape(1, 1, -1, 2)
    return F.grid_sample(image[None, None], grid, mode="bilinear", align_corners=True).reshape(points.shape[:-1])


def nearest_neighbours(kpts0: torch.Tensor, neighbours: int) -> torch.Tensor:
    """(N, k) indices of each point's k = min(neighbours, N) nearest points of kpts0 (N, 2), itself included."""
    k = min(neighbours, kpts0.shape[0])
    return torch.cdist(kpts0, kpts0).topk(k, dim=1, largest=False).indices


def local_affines(kpts0: torch.Tensor, kpts1: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(M, 2, 2) linear part A of the affine map q = A p + b least-squares fitted to the neighbours
    idx (M, k) of M of the matches (rows of `nearest_neighbours`). kpts0, kpts1: (N, 2)."""
    p = kpts0[idx] - kpts0[idx].mean(1, keepdim=True)
    q = kpts1[idx] - kpts1[idx].mean(1, keepdim=True)
    # A^T = (P^T P)^-1 P^T Q, a little ridge so that neighbours on a line (an edge) still give an answer
    ptp = p.transpose(1, 2) @ p + 1e-3 * torch.eye(2, dtype=p.dtype)
    return torch.linalg.solve(ptp, p.transpose(1, 2) @ q).transpose(1, 2)


def _region(image1: torch.Tensor, centres: torch.Tensor, affines: torch.Tensor, reach: int) -> torch.Tensor:
    """(N, S, S) samples of image1 at centres (N, 2) + A u under affines (N, 2, 2), u the whole steps
    within +-reach (S = 2 reach + 1), rows along y."""
    steps = torch.arange(-reach, reach + 1, dtype=torch.float32)
    grid = torch.stack(torch.meshgrid(steps, steps, indexing="xy"), -1).reshape(-1, 2)
    side = 2 * reach + 1
    return sample(image1, centres[:, None] + torch.einsum("nij,pj->npi", affines, grid)).reshape(-1, side, side)


def _zncc(template: torch.Tensor, region: torch.Tensor, radius: int) -> torch.Tensor:
    """(N, D, D) zero-mean normalised cross-correlation of each template (N, (2r+1)^2, row-major) with
    every (2r+1)^2 window of its region (N, S, S): D = S - 2r."""
    size = 2 * radius + 1
    n, count, d = template.shape[0], size * size, region.shape[-1] - 2 * radius
    if n == 0:  # a grouped convolution needs at least one group
        return region.new_zeros(0, d, d)
    t = template - template.mean(-1, keepdim=True)
    t = t / (t.norm(dim=-1, keepdim=True) + 1e-6)
    # t sums to zero, so sum(t (w - mean w)) = sum(t w): one grouped convolution (a template per match);
    # the windows' spreads from box sums of w and w^2
    products = F.conv2d(region[None], t.reshape(n, 1, size, size), groups=n)[0]
    mean = F.avg_pool2d(region[None], size, stride=1)[0]
    spread = (F.avg_pool2d(region[None] ** 2, size, stride=1)[0] - mean ** 2).clamp_min(0) * count
    return products / (spread.sqrt() + 1e-6)


def _correlation_peak(template: torch.Tensor, image1: torch.Tensor, centres: torch.Tensor, affines: torch.Tensor,
                      radius: int, search: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """ZNCC of each template (N, P) at whole steps within +-search of centres (N, 2), steps of patch 0's
    frame mapped by affines (N, 2, 2): the sub-pixel shift (N, 2, image 1 px) of the peak by the quadratic
    through its 3x3 neighbourhood, whether the peak lies inside the square (N,) bool (on its rim the true
    peak may lie beyond), and its ZNCC (N,)."""
    n, side = template.shape[0], 2 * search + 1
    score = _zncc(template, _region(image1, centres, affines, radius + search), radius)
    best = score.reshape(n, side * side).argmax(1)
    by, bx = best // side, best % side
    inside = (by > 0) & (by < side - 1) & (bx > 0) & (bx < side - 1)
    by, bx = by.clamp(1, side - 2), bx.clamp(1, side - 2)
    rows = torch.arange(n)

    def at(dy: int, dx: int) -> torch.Tensor:
        return score[rows, by + dy, bx + dx]

    # the quadratic through the 3x3 samples around the peak: gradient g, Hessian H (negative definite at a
    # clear peak); its vertex -H^-1 g, in H's eigen-basis, along each direction that curves down. Along
    # one that does not (a ridge or saddle: an edge, where the correlation does not say where along it the
    # point is) the shift keeps the centres' position.
    centre = at(0, 0)
    g = torch.stack([(at(0, 1) - at(0, -1)) / 2, (at(1, 0) - at(-1, 0)) / 2], -1)
    hxy = (at(1, 1) - at(1, -1) - at(-1, 1) + at(-1, -1)) / 4
    hess = torch.stack([torch.stack([at(0, 1) - 2 * centre + at(0, -1), hxy], -1),
                        torch.stack([hxy, at(1, 0) - 2 * centre + at(-1, 0)], -1)], -2)  # (N, 2, 2)
    curvature, directions = torch.linalg.eigh(-hess)  # ascending curvatures, directions as columns
    determined = curvature > 0  # (N, 2)
    integer = torch.stack([bx - search, by - search], -1).float()
    # in the eigen-basis: whole-pixel shift plus the vertex -g_i / h_i where determined, else nothing
    along = torch.einsum("nji,nj->ni", directions, integer)
    step = torch.einsum("nji,nj->ni", directions, g) / curvature.clamp_min(1e-6)
    along = torch.where(determined, along + step.clamp(-0.75, 0.75), torch.zeros_like(along))
    shift = torch.einsum("nij,nj->ni", affines, torch.einsum("nij,nj->ni", directions, along))
    return shift, inside & determined[:, 1], centre


def corner_keypoints(grey0: torch.Tensor, kpts0: torch.Tensor, half_cell: int) -> torch.Tensor:
    """(N, 2) the pixel of strongest corner response (the smaller eigenvalue of the structure tensor,
    Shi-Tomasi) within +-half_cell px of each keypoint (N, 2) of grey image 0 (H, W), whole pixels.
    Depends on image 0 alone, so that one keyframe's grid point moves to the same pixel in every pair."""
    h, w = grey0.shape
    response = torch.from_numpy(cv2.cornerMinEigenVal(grey0.numpy(), blockSize=5, ksize=3))
    side = 2 * half_cell + 1
    # pad with -1 (below any response) so that a window reaching out of the image never picks outside
    padded = F.pad(response[None, None], (half_cell,) * 4, value=-1.0)[0, 0]
    windows = padded.unfold(0, side, 1).unfold(1, side, 1)  # (H, W, side, side) view
    centre = kpts0.round().long()
    cx, cy = centre[:, 0].clamp(0, w - 1), centre[:, 1].clamp(0, h - 1)
    best = windows[cy, cx].reshape(-1, side * side).argmax(1)
    return torch.stack([cx + best % side - half_cell, cy + best // side - half_cell], -1).float()


@torch.no_grad()
def refine_matches(image0: np.ndarray, image1: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray,
                   config: RefineConfig = RefineConfig(), half_cell: int = 0) -> RefinedMatches:
    """Refine the matches (see the module docstring).

    image0, image1: HxW or HxWx3 uint8, the images the keypoints are in; kpts0, kpts1: (N, 2) float
    pixels (x, y); half_cell: with > 0, each textured keypoint 0 first moves to the strongest corner
    within +-half_cell px (`corner_keypoints`; half the coarse cell keeps it in its own cell) and
    keypoint 1 by the local affine map with it; then the textured matches that do not correlate
    are dropped (see `RefineConfig.min_kept`): at a corner the fine level's point, found for the
    grid point, is no longer a measurement. Fewer than 3 matches (no local affine map) come back
    unchanged.
    """
    n = kpts0.shape[0]
    if n < 3:
        return RefinedMatches(kpts0.astype(np.float32), kpts1.astype(np.float32), np.zeros(n, dtype=bool),
                              np.ones(n, dtype=bool))
    g0, g1 = grey(image0, config.blur_sigma), grey(image1, config.blur_sigma)
    k0 = torch.from_numpy(np.ascontiguousarray(kpts0, dtype=np.float32))
    k1 = torch.from_numpy(np.ascontiguousarray(kpts1, dtype=np.float32))
    steps = torch.arange(-config.radius, config.radius + 1, dtype=torch.float32)
    offsets = torch.stack(torch.meshgrid(steps, steps, indexing="xy"), -1).reshape(-1, 2)  # (P, 2)
    template = sample(g0, k0[:, None] + offsets)  # (N, P)
    idx = nearest_neighbours(k0, config.neighbours)
    moved = template.std(1) >= config.min_std
    # only textured patches are correlated (each match's result depends on its own rows alone)
    textured = moved.nonzero().squeeze(1)
    if half_cell > 0:
        # a corner pins the correlation peak down in both directions, a grid point often lies on an edge
        # or in a gentle gradient; whether a keypoint moves depends on image 0 alone (track identity)
        corners = corner_keypoints(g0, k0[textured], half_cell)
        affines = local_affines(k0, k1, idx[textured])
        k1 = k1.clone()
        k1[textured] += torch.einsum("nij,nj->ni", affines, corners - k0[textured])
        k0 = k0.clone()
        k0[textured] = corners
        template[textured] = sample(g0, corners[:, None] + offsets)
    shift, inside, peak = _correlation_peak(template[textured], g1, k1[textured],
                                            local_affines(k0, k1, idx[textured]), config.radius, config.search)
    moved[textured] = inside & (peak >= config.min_zncc)
    refined = k1.clone()
    refined[textured] = torch.where(moved[textured, None], k1[textured] + shift, k1[textured])
    # The quadratic's vertex is biased towards the sampling lattice's whole steps (by up to ~0.25 px when the
    # peak falls half-way): a second look sampled around the first estimate, where the peak now sits near
    # the centre sample, removes most of that; the neighbours' refined points give a better affine map too.
    again = moved.nonzero().squeeze(1)
    shift, centred, _ = _correlation_peak(template[again], g1, refined[again], local_affines(k0, refined, idx[again]),
                                          config.radius, 1)
    refined[again] = torch.where(centred[:, None], refined[again] + shift, refined[again])
    kept = torch.ones(n, dtype=torch.bool)
    if half_cell > 0:
        kept[textured] = moved[textured]
        if kept.sum() < config.min_kept * n:
            kept[:] = True
    return RefinedMatches(k0.numpy(), refined.numpy(), moved.numpy(), kept.numpy())



def apply_refine(refine: str, image0: np.ndarray, image1: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray,
                 pixels_per_network_px: float = 1.0) -> RefinedMatches:
    """The `refine` match setting ("ncc", "corners" or "off") on matches in the images as given:
    the one place that says what each value does, for `Matcher` and the validation alike.
    pixels_per_network_px: image 0's pixels per pixel of the network's input (its coarse cell is
    COARSE_SCALE of those); "off" returns the matches as they are."""
    if refine == "off":
        n = kpts0.shape[0]
        return RefinedMatches(kpts0.astype(np.float32), kpts1.astype(np.float32), np.zeros(n, dtype=bool),
                              np.ones(n, dtype=bool))
    half_cell = round(COARSE_SCALE / 2 * pixels_per_network_px) if refine == "corners" else 0
    return refine_matches(image0, image1, kpts0, kpts1, half_cell=half_cell)


__all__ = ["RefineConfig", "RefinedMatches", "apply_refine", "corner_keypoints", "refine_matches"]
