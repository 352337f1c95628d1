"""Sub-pixel refinement of image 1's matches by patch correlation at full image resolution.

The fine level places image 1's point by the expectation of a heatmap over a window of the 1/2-resolution
map; on held-out synthetic pairs its median end-point error is 1.5-1.9 px where SIFT's is 0.7-0.8 px
(MODEL_CARD.md, stage 21). This step takes each match from there: a
(2r+1)^2 patch of image 0 around keypoint 0 is compared, by zero-mean normalised cross-correlation
(ZNCC: blind to gain and offset of brightness, as between exposures), with image 1 sampled under the
local affine map of the neighbouring matches (rotation, scale and shear of the pair) at integer shifts
within +-search px of keypoint 1; the quadratic through the peak's 3x3 neighbourhood gives the sub-pixel
shift (along the directions in which the peak curves down: along an edge the fine level's position is
kept), and a second look around that estimate takes out most of the quadratic's pull towards whole
pixels. A match moves only where that is trustworthy: the peak lies inside the search square
(not on its rim), its ZNCC is at least `min_zncc`, and patch 0 has texture (grey-level spread at least
`min_std`); every other match keeps the fine level's point. Keypoint 0 never moves.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class RefineConfig:
    """radius: patch half-size r (px of the images as given); search: integer shifts tried, +-search px;
    min_zncc: correlation a moved match must reach; min_std: grey-level spread (0-255) patch 0 must
    have; blur_sigma: Gaussian smoothing of both images first (px; a smoother correlation surface makes
    the quadratic's peak less biased towards whole pixels); neighbours: matches the local affine map is
    fitted to (the match itself included)."""

    radius: int = 5
    search: int = 3
    min_zncc: float = 0.7
    min_std: float = 2.0
    blur_sigma: float = 1.0
    neighbours: int = 12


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


def _zncc(template: torch.Tensor, windows: torch.Tensor) -> torch.Tensor:
    """template (N, P), windows (N, D, P) -> (N, D) zero-mean normalised cross-correlation."""
    t = template - template.mean(-1, keepdim=True)
    t = t / (t.norm(dim=-1, keepdim=True) + 1e-6)
    s = windows - windows.mean(-1, keepdim=True)
    s = s / (s.norm(dim=-1, keepdim=True) + 1e-6)
    return torch.einsum("np,ndp->nd", t, s)


def _windows(image1: torch.Tensor, centres: torch.Tensor, affines: torch.Tensor, offsets: torch.Tensor,
             shifts: torch.Tensor) -> torch.Tensor:
    """(N, D, P) samples of image1 at centres (N, 2) + shifts (D, 2) + affines (N, 2, 2) @ offsets (P, 2)."""
    # in grid_sample's normalised coordinates from the start: one pass over the (N, D, P, 2) grid
    scale = _grid_scale(image1)
    patch = (centres[:, None] + torch.einsum("nij,pj->npi", affines, offsets)) * scale - 1  # (N, P, 2)
    n, d, p = patch.shape[0], shifts.shape[0], patch.shape[1]
    grid = patch.new_empty(1, n, d * p, 2)  # written in place: a broadcast sum's own layout would need a copy
    torch.add(patch[:, None], (shifts * scale)[None, :, None], out=grid.view(n, d, p, 2))
    out = F.grid_sample(image1[None, None], grid, mode="bilinear", align_corners=True)
    return out.reshape(n, d, p)


def _correlation_peak(template: torch.Tensor, image1: torch.Tensor, centres: torch.Tensor, affines: torch.Tensor,
                      offsets: torch.Tensor, search: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """ZNCC of each template (N, P) at whole-pixel shifts within +-search px of centres (N, 2): the
    sub-pixel shift (N, 2) of the peak by the quadratic through its 3x3 neighbourhood, whether the peak
    lies inside the square (N,) bool (on its rim the true peak may lie beyond), and its ZNCC (N,)."""
    n, side = template.shape[0], 2 * search + 1
    steps = torch.arange(-search, search + 1, dtype=torch.float32)
    shifts = torch.stack(torch.meshgrid(steps, steps, indexing="xy"), -1).reshape(-1, 2)  # row-major in y
    score = _zncc(template, _windows(image1, centres, affines, offsets, shifts)).reshape(n, side, side)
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
    shift = torch.einsum("nij,nj->ni", directions, along)
    return shift, inside & determined[:, 1], centre


@torch.no_grad()
def refine_matches(image0: np.ndarray, image1: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray,
                   config: RefineConfig = RefineConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Refine image 1's matches (see the module docstring).

    image0, image1: HxW or HxWx3 uint8, the images the keypoints are in; kpts0, kpts1: (N, 2) float
    pixels (x, y). Returns (kpts1 (N, 2) float32 refined, moved (N,) bool: which matches moved).
    Fewer than 3 matches (no local affine map) come back unchanged.
    """
    n = kpts0.shape[0]
    if n < 3:
        return kpts1.astype(np.float32), np.zeros(n, dtype=bool)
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
    shift, inside, peak = _correlation_peak(template[textured], g1, k1[textured],
                                            local_affines(k0, k1, idx[textured]), offsets, config.search)
    moved[textured] = inside & (peak >= config.min_zncc)
    refined = k1.clone()
    refined[textured] = torch.where(moved[textured, None], k1[textured] + shift, k1[textured])
    # The quadratic's vertex is biased towards the sampling grid's whole pixels (by up to ~0.25 px when the
    # peak falls half-way): a second look sampled around the first estimate, where the peak now sits near
    # the centre sample, removes most of that; the neighbours' refined points give a better affine map too.
    again = moved.nonzero().squeeze(1)
    shift, centred, _ = _correlation_peak(template[again], g1, refined[again], local_affines(k0, refined, idx[again]),
                                          offsets, 1)
    refined[again] = torch.where(centred[:, None], refined[again] + shift, refined[again])
    return refined.numpy(), moved.numpy()


__all__ = ["RefineConfig", "refine_matches"]
