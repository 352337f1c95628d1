"""Ground truth on planar scenes, checked against the closed-form plane-induced homography.

For a plane n . X0 = d (camera-0 coordinates, d > 0) and X1 = R X0 + t, every point of the plane
satisfies X1 = (R + t n^T / d) X0, so image 0 maps to image 1 by H = K1 (R + t n^T / d) K0^-1
(the same as K1 (R - t n^T / d') K0^-1 for the plane written n . X + d' = 0, d' = -d).
The expected GT is computed here from H alone (numpy, float64), never from the depth maps.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import pytest
import torch

from stfm_core.supervision import (
    CoarseSupervision,
    coarse_supervision,
    fine_supervision,
    sample_training_matches,
    warp_points,
)

SCALE = 8  # coarse grid at 1/8


def rot_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def intrinsics(f: float, width: int, height: int) -> np.ndarray:
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


@dataclass
class PlaneScene:
    """A textured plane n . X0 = d seen by two pinhole cameras (sizes are original pixels)."""

    K0: np.ndarray
    K1: np.ndarray
    R: np.ndarray
    t: np.ndarray
    n: np.ndarray
    d: float
    size0: tuple[int, int]  # (H, W)
    size1: tuple[int, int]

    @property
    def T_0to1(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    @property
    def T_1to0(self) -> np.ndarray:
        return np.linalg.inv(self.T_0to1)

    def homography(self) -> np.ndarray:
        """Image 0 -> image 1, original pixels."""
        return self.K1 @ (self.R + np.outer(self.t, self.n) / self.d) @ np.linalg.inv(self.K0)

    @staticmethod
    def _depth(K: np.ndarray, n: np.ndarray, d: float, size: tuple[int, int]) -> np.ndarray:
        height, width = size
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
        return d / (rays @ n)  # z of the ray's intersection with n . X = d

    def depth0(self) -> np.ndarray:
        return self._depth(self.K0, self.n, self.d, self.size0)

    def depth1(self) -> np.ndarray:
        n1 = self.R @ self.n  # the plane in camera 1: n1 . X1 = d + n1 . t
        return self._depth(self.K1, n1, self.d + n1 @ self.t, self.size1)


def fronto_scene() -> PlaneScene:
    """Plane z = 2, camera 1 moved (0.2, 0.01, 0) m: image 1 = image 0 shifted by f*t/2 = (+5, +0.25) px.

    The 0.25 px keeps row 0 off the exact image border (a float32 tie for the covisibility test).
    """
    K = intrinsics(50.0, 80, 64)
    return PlaneScene(K, K, np.eye(3), np.array([0.2, 0.01, 0.0]), np.array([0, 0, 1.0]), 2.0, (64, 80), (64, 80))


def tilted_scene(size0: tuple[int, int] = (64, 80), size1: tuple[int, int] = (64, 80)) -> PlaneScene:
    n = np.array([0.25, -0.15, 1.0])
    return PlaneScene(
        K0=intrinsics(60.0 * size0[1] / 80, size0[1], size0[0]),
        K1=intrinsics(55.0 * size1[1] / 80, size1[1], size1[0]),
        R=rot_y(4.0) @ rot_x(-3.0),
        t=np.array([0.13, -0.06, 0.08]),
        n=n / np.linalg.norm(n),
        d=2.2,
        size0=size0,
        size1=size1,
    )


def apply_h(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    ph = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ H.T
    return ph[:, :2] / ph[:, 2:]


def grid(shape_c: tuple[int, int], px: np.ndarray) -> np.ndarray:
    """Top-left keypoints of the coarse cells, flat index x + y * w, original pixels."""
    h, w = shape_c
    ys, xs = np.mgrid[0:h, 0:w]
    return np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64) * SCALE * px


def one_way(
    pts: np.ndarray, H: np.ndarray, size_dst: tuple[int, int], shape_dst_c: tuple[int, int], px_dst: np.ndarray,
    mask_dst: Optional[np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form nearest target cell of each point and whether that hop is valid."""
    warped = apply_h(H, pts)
    height, width = size_dst
    inside = (warped[:, 0] > 0) & (warped[:, 0] < width - 1) & (warped[:, 1] > 0) & (warped[:, 1] < height - 1)
    coarse = warped / (SCALE * px_dst)
    # Guard the test itself against float ties: no rounding or border decision may be ambiguous.
    frac = np.abs(coarse - np.floor(coarse) - 0.5)[inside]
    assert frac.size == 0 or frac.min() > 1e-3, "scene parameters put a point on a rounding tie; change them"
    assert np.abs(np.concatenate([warped, warped - [width - 1, height - 1]])).min() > 1e-3
    cell = np.round(coarse).astype(int)
    h, w = shape_dst_c
    ok = inside & (cell[:, 0] >= 0) & (cell[:, 0] < w) & (cell[:, 1] >= 0) & (cell[:, 1] < h)
    index = np.clip(cell[:, 1], 0, h - 1) * w + np.clip(cell[:, 0], 0, w - 1)
    if mask_dst is not None:
        ok &= mask_dst.ravel()[index]
    return index, ok


def expected_gt(
    scene: PlaneScene, shape0_c: tuple[int, int], shape1_c: tuple[int, int],
    px0: Optional[np.ndarray] = None, px1: Optional[np.ndarray] = None,
    mask0: Optional[np.ndarray] = None, mask1: Optional[np.ndarray] = None,
) -> np.ndarray:
    """(L, S) GT matrix from the homography: mutual nearest cells, both hops inside, unpadded.
    px0 / px1: (2,) original pixels per resized pixel (default 1: no resize)."""
    px0 = np.ones(2) if px0 is None else px0
    px1 = np.ones(2) if px1 is None else px1
    H = scene.homography()
    near1, ok0 = one_way(grid(shape0_c, px0), H, scene.size1, shape1_c, px1, mask1)
    near0, ok1 = one_way(grid(shape1_c, px1), np.linalg.inv(H), scene.size0, shape0_c, px0, mask0)
    if mask0 is not None:
        ok0 &= mask0.ravel()
    if mask1 is not None:
        ok1 &= mask1.ravel()
    gt = np.zeros((len(near1), len(near0)))
    for i, (j, ok) in enumerate(zip(near1, ok0)):
        if ok and ok1[j] and near0[j] == i:
            gt[i, j] = 1.0
    return gt


def batch_of(scenes: list[PlaneScene], depth0: Optional[list[np.ndarray]] = None,
             depth1: Optional[list[np.ndarray]] = None):
    """Stack scenes into the float32 tensors the trainer passes."""
    f32 = lambda arrays: torch.from_numpy(np.stack(arrays)).float()  # noqa: E731
    return dict(
        depth0=f32(depth0 or [s.depth0() for s in scenes]),
        depth1=f32(depth1 or [s.depth1() for s in scenes]),
        K0=f32([s.K0 for s in scenes]),
        K1=f32([s.K1 for s in scenes]),
        T_0to1=f32([s.T_0to1 for s in scenes]),
        T_1to0=f32([s.T_1to0 for s in scenes]),
    )


SHAPE_C = (8, 10)  # 64 x 80 network input


def test_warp_points_matches_homography() -> None:
    scene = tilted_scene()
    rng = np.random.default_rng(0)
    pts = np.stack([rng.integers(0, 80, 200), rng.integers(0, 64, 200)], 1).astype(np.float64)
    b = batch_of([scene])
    res = warp_points(torch.from_numpy(pts).float()[None], b["depth0"], b["depth1"], b["T_0to1"], b["K0"], b["K1"])
    expected = apply_h(scene.homography(), pts)
    inside = (expected[:, 0] > 0) & (expected[:, 0] < 79) & (expected[:, 1] > 0) & (expected[:, 1] < 63)
    assert 50 < inside.sum() < 200  # the check exercises both outcomes
    np.testing.assert_array_equal(res.valid[0].numpy(), inside)
    np.testing.assert_allclose(res.kpts0_in_1[0].numpy()[inside], expected[inside], atol=2e-3)


def test_warp_points_rejects_missing_depth_and_points_outside() -> None:
    scene = fronto_scene()
    depth0 = scene.depth0()
    depth0[10, 20] = 0.0
    depth0[30, 40] = np.nan
    b = batch_of([scene], depth0=[depth0])
    pts = torch.tensor([[[20.0, 10.0], [40.0, 30.0], [20.2, 29.6], [76.0, 30.0], [-3.0, 5.0], [30.0, 64.0]]])
    res = warp_points(pts, b["depth0"], b["depth1"], b["T_0to1"], b["K0"], b["K1"])
    # zero depth, NaN depth, fine, lands at x=81 outside image 1, source outside image 0 (twice)
    assert res.valid[0].tolist() == [False, False, True, False, False, False]
    np.testing.assert_allclose(res.kpts0_in_1[0, 2].numpy(), [25.2, 29.85], atol=1e-4)


def test_coarse_gt_fronto_and_tilted_match_closed_form() -> None:
    scenes = [fronto_scene(), tilted_scene()]
    sup = coarse_supervision(**batch_of(scenes), shape0_c=SHAPE_C, shape1_c=SHAPE_C)
    for b, scene in enumerate(scenes):
        np.testing.assert_array_equal(sup.conf_matrix_gt[b].numpy(), expected_gt(scene, SHAPE_C, SHAPE_C))
    # Fronto-parallel, shift (+5, +0.25) px: cell (k, y) -> (8k+5, 8y+0.25) -> cell (k+1, y), back
    # (8k+3, 8y-0.25) -> k. Row 0 comes back at y = -0.25 (outside image 0), k=9 goes to column 10
    # (off grid): 9 columns x 7 rows.
    assert int(sup.conf_matrix_gt[0].sum()) == 63
    assert 30 < int(sup.conf_matrix_gt[1].sum()) < 80
    # ids and matrix agree, each row and column has at most one match (mutual nearest).
    assert torch.equal(sup.conf_matrix_gt.nonzero(), torch.stack([sup.b_ids, sup.i_ids, sup.j_ids], 1))
    assert sup.conf_matrix_gt.sum(2).max() == 1 and sup.conf_matrix_gt.sum(1).max() == 1
    for b, i, j in zip(sup.b_ids[:63].tolist(), sup.i_ids[:63].tolist(), sup.j_ids[:63].tolist()):
        assert b == 0 and j == i + 1


def test_coarse_gt_consistent_with_closed_form_at_coarse_resolution() -> None:
    scene = tilted_scene()
    sup = coarse_supervision(**batch_of([scene]), shape0_c=SHAPE_C, shape1_c=SHAPE_C)
    H = scene.homography()
    pts0 = grid(SHAPE_C, np.ones(2))[sup.i_ids.numpy()]
    pts1 = grid(SHAPE_C, np.ones(2))[sup.j_ids.numpy()]
    # The true match of each GT cell keypoint lies within half a cell of the matched cell keypoint.
    assert np.abs(apply_h(H, pts0) - pts1).max() <= SCALE / 2
    assert np.abs(apply_h(np.linalg.inv(H), pts1) - pts0).max() <= SCALE / 2
    np.testing.assert_allclose(sup.w_pt0_i[0, sup.i_ids].numpy(), apply_h(H, pts0), atol=2e-3)
    np.testing.assert_allclose(sup.pt1_i[0, sup.j_ids].numpy(), pts1)


def test_occluder_in_one_depth_map_is_rejected() -> None:
    """A box at 1 m in depth1 (plane at 2 m): cells seeing it in one image only get no GT."""
    scene = fronto_scene()
    depth1 = scene.depth1()
    box = (slice(16, 40), slice(40, 56))  # rows, cols
    depth1[box] = 1.0
    b = batch_of([scene], depth1=[depth1])
    sup = coarse_supervision(**b, shape0_c=SHAPE_C, shape1_c=SHAPE_C)
    clean = expected_gt(scene, SHAPE_C, SHAPE_C)
    in_box = lambda p: (16 <= p[:, 1]) & (p[:, 1] < 40) & (40 <= p[:, 0]) & (p[:, 0] < 56)  # noqa: E731
    lands_in_box = in_box(np.round(apply_h(scene.homography(), grid(SHAPE_C, np.ones(2)))))
    keypoint_in_box = in_box(grid(SHAPE_C, np.ones(2)))
    expected = clean.copy()
    expected[lands_in_box, :] = 0
    expected[:, keypoint_in_box] = 0
    np.testing.assert_array_equal(sup.conf_matrix_gt[0].numpy(), expected)
    # Cells k in 4..6 of rows 2..4 lose their match: 63 - 9.
    assert int(expected.sum()) == 54
    # No depth check (LoFTR's behaviour) would have kept them.
    loose = coarse_supervision(**b, shape0_c=SHAPE_C, shape1_c=SHAPE_C, depth_rel_thr=math.inf)
    np.testing.assert_array_equal(loose.conf_matrix_gt[0].numpy(), clean)
    # The warped positions of the rejected cells are NaN, the others are not.
    valid_w = torch.isfinite(sup.w_pt0_i[0]).all(-1).numpy()
    assert not valid_w[lands_in_box].any() and valid_w[~lands_in_box & (clean.sum(1) > 0)].all()


def test_padding_masks_respected_and_cell_zero_can_match() -> None:
    scene = tilted_scene()
    mask0 = np.ones(SHAPE_C, bool)
    mask0[:, -2:] = False
    mask1 = np.ones(SHAPE_C, bool)
    mask1[-1, :] = False
    sup = coarse_supervision(
        **batch_of([scene]), shape0_c=SHAPE_C, shape1_c=SHAPE_C,
        mask0=torch.from_numpy(mask0)[None], mask1=torch.from_numpy(mask1)[None],
    )
    expected = expected_gt(scene, SHAPE_C, SHAPE_C, mask0=mask0, mask1=mask1)
    np.testing.assert_array_equal(sup.conf_matrix_gt[0].numpy(), expected)
    assert expected[~mask0.ravel()].sum() == 0 and expected[:, ~mask1.ravel()].sum() == 0
    assert 0 < expected.sum() < expected_gt(scene, SHAPE_C, SHAPE_C).sum()
    assert torch.isnan(sup.w_pt0_i[0, torch.from_numpy(~mask0.ravel())]).all()

    # Cell 0 is a real cell (LoFTR's dump bin would drop it): a (+5, +5) px shift sends cell 0's
    # keypoint to (5, 5), nearest cell (1, 1) = 11, whose keypoint (8, 8) comes back to (3, 3) -> 0.
    K = intrinsics(50.0, 80, 64)
    shifted = PlaneScene(K, K, np.eye(3), np.array([0.2, 0.2, 0.0]), np.array([0, 0, 1.0]), 2.0, (64, 80), (64, 80))
    sup0 = coarse_supervision(**batch_of([shifted]), shape0_c=SHAPE_C, shape1_c=SHAPE_C)
    assert sup0.conf_matrix_gt[0, 0, 11] == 1
    np.testing.assert_array_equal(sup0.conf_matrix_gt[0].numpy(), expected_gt(shifted, SHAPE_C, SHAPE_C))


def test_scales_map_network_grid_to_original_pixels() -> None:
    """Originals of different sizes resized to a 64 x 80 network input (MegaDepth style)."""
    scene = tilted_scene(size0=(96, 160), size1=(128, 120))
    px0, px1 = np.array([2.0, 1.5]), np.array([1.5, 2.0])  # (x, y) original px per network px
    scale0 = torch.from_numpy(px0[None]).float()
    scale1 = torch.from_numpy(px1[None]).float()
    sup = coarse_supervision(**batch_of([scene]), shape0_c=SHAPE_C, shape1_c=SHAPE_C, scale0=scale0, scale1=scale1)
    expected = expected_gt(scene, SHAPE_C, SHAPE_C, px0, px1)
    assert expected.sum() > 15
    np.testing.assert_array_equal(sup.conf_matrix_gt[0].numpy(), expected)
    np.testing.assert_allclose(sup.pt1_i[0].numpy(), grid(SHAPE_C, px1))

    fine = fine_supervision(sup, sup.b_ids, sup.i_ids, sup.j_ids, window_size=5, scale1=scale1)
    p0 = grid(SHAPE_C, px0)[sup.i_ids.numpy()]
    p1 = grid(SHAPE_C, px1)[sup.j_ids.numpy()]
    np.testing.assert_allclose(fine.numpy(), (apply_h(scene.homography(), p0) - p1) / (2 * px1) / 2, atol=1e-3)
    # A GT match is at most half a coarse cell (4 network px) from the cell keypoint: 4 / 2 / 2 = 1.
    assert fine.abs().max() <= 1.0


@pytest.mark.parametrize(
    "window_size, expected", [(3, (-1.5, 0.125)), (5, (-0.75, 0.0625)), (9, (-0.375, 0.03125))]
)
def test_fine_targets_exact(window_size: int, expected: tuple[float, float]) -> None:
    """Fronto shift (+5, +0.25) px: the match of cell (k, y) is at (8k+5, 8y+0.25), cell (k+1, y)'s
    keypoint at (8k+8, 8y): offset (-3, 0.25) px, at the fine scale 2 that is (-1.5, 0.125) fine px,
    divided by the radius window_size // 2."""
    sup = coarse_supervision(**batch_of([fronto_scene()]), shape0_c=SHAPE_C, shape1_c=SHAPE_C)
    fine = fine_supervision(sup, sup.b_ids, sup.i_ids, sup.j_ids, window_size=window_size)
    expected = torch.tensor(expected).expand_as(fine)
    torch.testing.assert_close(fine, expected, atol=1e-4, rtol=0)


def test_fine_targets_of_predictions_without_valid_warp_are_nan() -> None:
    scene = fronto_scene()
    depth0 = scene.depth0()
    depth0[0, 24] = 0.0  # keypoint of cell 3 = (3, 0) has no depth
    sup = coarse_supervision(**batch_of([scene], depth0=[depth0]), shape0_c=SHAPE_C, shape1_c=SHAPE_C)
    # Predictions (not GT): cell 12 = (2, 1) -> cell 14 = (4, 1), and cell 3 -> cell 4.
    fine = fine_supervision(sup, torch.tensor([0, 0]), torch.tensor([12, 3]), torch.tensor([14, 4]), window_size=5)
    torch.testing.assert_close(fine[0], torch.tensor([(21 - 32) / 4, 8.25 - 8]) / torch.tensor([1.0, 4.0]))
    assert torch.isnan(fine[1]).all()
    with pytest.raises(ValueError):
        fine_supervision(sup, sup.b_ids, sup.i_ids, sup.j_ids, window_size=4)


def gt_sup() -> CoarseSupervision:
    return coarse_supervision(**batch_of([fronto_scene()]), shape0_c=SHAPE_C, shape1_c=SHAPE_C)


def test_sample_training_matches_few_predictions_padded_with_gt() -> None:
    sup = gt_sup()
    pred = (torch.zeros(10, dtype=torch.long), torch.arange(10), torch.arange(10) + 20)
    out = sample_training_matches(*pred, sup, num_max=300, pad_min=200, generator=torch.Generator().manual_seed(0))
    assert len(out.b_ids) == 300  # 10 predictions + max(300 - 10, 200) GT
    assert out.is_prediction[:10].all() and not out.is_prediction[10:].any()
    assert torch.equal(out.i_ids[:10], pred[1]) and torch.equal(out.j_ids[:10], pred[2])
    gt_pairs = set(zip(sup.i_ids.tolist(), sup.j_ids.tolist()))
    assert set(zip(out.i_ids[10:].tolist(), out.j_ids[10:].tolist())) <= gt_pairs


def test_sample_training_matches_many_predictions_subsampled() -> None:
    sup = gt_sup()
    num_pred = 500
    pred = (torch.zeros(num_pred, dtype=torch.long), torch.arange(num_pred), torch.arange(num_pred))
    a = sample_training_matches(*pred, sup, num_max=300, pad_min=200, generator=torch.Generator().manual_seed(1))
    b = sample_training_matches(*pred, sup, num_max=300, pad_min=200, generator=torch.Generator().manual_seed(1))
    assert all(torch.equal(x, y) for x, y in zip(a, b))  # reproducible with a seeded generator
    kept = a.i_ids[a.is_prediction]
    assert len(kept) == 100 and len(set(kept.tolist())) == 100  # num_max - pad_min, no duplicates
    assert int((~a.is_prediction).sum()) == 200 and len(a.b_ids) == 300


def test_sample_training_matches_without_gt_and_bad_arguments() -> None:
    empty = coarse_supervision(
        **batch_of([fronto_scene()], depth0=[np.zeros((64, 80))]), shape0_c=SHAPE_C, shape1_c=SHAPE_C
    )
    assert empty.num_matches == 0 and empty.conf_matrix_gt.sum() == 0
    pred = (torch.zeros(5, dtype=torch.long), torch.arange(5), torch.arange(5))
    out = sample_training_matches(*pred, empty, num_max=300)
    assert len(out.b_ids) == 5 and out.is_prediction.all()
    with pytest.raises(ValueError):
        sample_training_matches(*pred, empty, num_max=200, pad_min=200)
