"""The sub-pixel refinement (stfm_core.refine): exact on a known affine warp, blind to gain and offset,
still where there is nothing to correlate, and closer to the true epipolar lines than the fine level on a
rendered pair."""

from __future__ import annotations

import cv2
import numpy as np

from stfm_core.geometry import symmetric_epipolar_distance
from stfm_core.refine import refine_matches


def _warp(image: np.ndarray, angle_deg: float, scale: float,
          shift: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """image warped by a rotation-scale about its centre plus a sub-pixel shift: (warped, 2x3 map)."""
    h, w = image.shape[:2]
    A = cv2.getRotationMatrix2D((w / 2, h / 2), angle_deg, scale)
    A[:, 2] += shift
    return cv2.warpAffine(image, A, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT), A


def _interior_grid(w: int, h: int, margin: int = 40, step: int = 8) -> np.ndarray:
    xs, ys = np.meshgrid(np.arange(margin, w - margin, step), np.arange(margin, h - margin, step))
    return np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)


def test_recovers_a_known_affine_warp_from_a_pixel_off(rendered_pair) -> None:
    image0 = rendered_pair.image0
    image1, A = _warp(image0, angle_deg=12.0, scale=1.1, shift=(0.37, -0.61))
    kpts0 = _interior_grid(image0.shape[1], image0.shape[0])
    truth = kpts0 @ A[:, :2].T + A[:, 2]
    rng = np.random.default_rng(0)
    noisy = (truth + rng.uniform(-1.5, 1.5, truth.shape)).astype(np.float32)  # what the fine level leaves
    _, refined, moved, _ = refine_matches(image0, image1, kpts0, noisy)
    before = np.linalg.norm(noisy - truth, axis=1)
    after = np.linalg.norm(refined - truth, axis=1)
    assert moved.mean() > 0.5, "most of a textured image correlates clearly"
    assert np.median(before[moved]) > 0.9
    assert np.median(after[moved]) < 0.3
    assert np.array_equal(refined[~moved], noisy[~moved]), "matches that did not move keep their points"


def test_corners_move_keypoint_0_by_image_0_alone_and_keep_the_warp(rendered_pair) -> None:
    image0 = rendered_pair.image0
    image1, A = _warp(image0, angle_deg=-8.0, scale=0.95, shift=(-0.42, 0.18))
    kpts0 = _interior_grid(image0.shape[1], image0.shape[0])
    truth = kpts0 @ A[:, :2].T + A[:, 2]
    noisy = (truth + np.random.default_rng(1).uniform(-1.5, 1.5, truth.shape)).astype(np.float32)
    corners0, refined, moved, kept = refine_matches(image0, image1, kpts0, noisy, half_cell=4)
    shifted = np.abs(corners0 - kpts0).max(1)
    assert shifted.max() <= 4 and (shifted > 0).mean() > 0.5, "textured grid points move within their cell"
    assert np.array_equal(corners0, np.round(corners0)), "to whole pixels"
    after = np.linalg.norm(refined - (corners0 @ A[:, :2].T + A[:, 2]), axis=1)
    assert moved.mean() > 0.5 and np.median(after[moved]) < 0.3, "keypoint 1 follows keypoint 0 onto the corner"
    # another image 1 (another frame against the same keyframe): keypoint 0 lands on the same pixels
    other, B = _warp(image0, angle_deg=3.0, scale=1.05, shift=(1.3, -0.7))
    again, _, _, _ = refine_matches(image0, other, kpts0, (kpts0 @ B[:, :2].T + B[:, 2]).astype(np.float32),
                                 half_cell=4)
    np.testing.assert_array_equal(again, corners0)


def test_blind_to_gain_and_offset(rendered_pair) -> None:
    image0 = rendered_pair.image0
    warped, A = _warp(image0, angle_deg=0.0, scale=1.0, shift=(0.5, 0.25))
    image1 = np.clip(0.6 * warped.astype(np.float32) + 40, 0, 255).astype(np.uint8)  # another exposure
    kpts0 = _interior_grid(image0.shape[1], image0.shape[0])
    truth = kpts0 + np.float32([0.5, 0.25])
    _, refined, moved, _ = refine_matches(image0, image1, kpts0, np.round(truth))
    assert moved.mean() > 0.5
    assert np.median(np.linalg.norm(refined[moved] - truth[moved], axis=1)) < 0.25


def test_nothing_to_correlate_moves_nothing() -> None:
    flat = np.full((120, 160, 3), 128, np.uint8)
    kpts = _interior_grid(160, 120, margin=20)
    _, refined, moved, _ = refine_matches(flat, flat, kpts, kpts + 1.0)
    assert not moved.any()
    np.testing.assert_array_equal(refined, kpts + 1.0)
    two = kpts[:2]  # too few for a local affine map: unchanged
    _, refined, moved, _ = refine_matches(flat, flat, two, two + 0.5)
    assert not moved.any() and np.array_equal(refined, two + 0.5)


def test_closer_to_the_true_epipolar_lines_on_a_rendered_pair(rendered_pair, embedded_student) -> None:
    pair = rendered_pair
    assert embedded_student.refine == "ncc"  # the default
    refined = embedded_student.match(pair.image0, pair.image1)
    try:
        embedded_student.refine = "off"
        fine = embedded_student.match(pair.image0, pair.image1)
    finally:  # the fixture is shared by the session
        embedded_student.refine = "ncc"
    np.testing.assert_array_equal(refined.keypoints0, fine.keypoints0)  # image 0's points never move
    assert len(refined) > 100

    def epipolar(result) -> np.ndarray:
        return symmetric_epipolar_distance(result.keypoints0.astype(np.float64), result.keypoints1.astype(np.float64),
                                           pair.T_0to1, pair.K0, pair.K1)

    # measured 0.0071 -> 0.0054 (normalised units) with the embedded student
    assert np.median(epipolar(refined)) < 0.85 * np.median(epipolar(fine))
    # MatchResult.refined says which points the correlation placed: those are the precise ones
    assert fine.refined is None and refined.refined is not None and refined.refined.shape == (len(refined),)
    moved = np.abs(refined.keypoints1 - fine.keypoints1).max(axis=1) > 0
    np.testing.assert_array_equal(refined.refined, moved)
    assert 0.2 < refined.refined.mean() < 1.0
    assert np.median(epipolar(refined)[refined.refined]) < np.median(epipolar(refined)[~refined.refined])


def test_corners_sharper_and_cleaner_on_a_rendered_pair(rendered_pair, embedded_student) -> None:
    pair = rendered_pair
    try:
        embedded_student.refine = "ncc"
        grid = embedded_student.match(pair.image0, pair.image1)
        embedded_student.refine = "corners"
        corners = embedded_student.match(pair.image0, pair.image1)
    finally:  # the fixture is shared by the session
        embedded_student.refine = "ncc"
    assert 0.5 * len(grid) <= len(corners) < len(grid), "the matches that do not correlate are dropped"
    # every keypoint 0 stays within half a coarse cell (4 px here) of its grid point
    offset = np.abs(corners.keypoints0[:, None] - grid.keypoints0[None]).max(-1).min(1)
    assert offset.max() <= 4.0

    def epipolar(result) -> np.ndarray:
        return symmetric_epipolar_distance(result.keypoints0.astype(np.float64), result.keypoints1.astype(np.float64),
                                           pair.T_0to1, pair.K0, pair.K1)

    # measured: median 1.7e-5 -> 4.6e-6, share under 5e-4 87 % -> 99 % with the embedded student
    assert np.median(epipolar(corners)) < 0.5 * np.median(epipolar(grid))
    assert np.mean(epipolar(corners) < 5e-4) > np.mean(epipolar(grid) < 5e-4) + 0.05
