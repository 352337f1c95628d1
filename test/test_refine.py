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
    refined, moved = refine_matches(image0, image1, kpts0, noisy)
    before = np.linalg.norm(noisy - truth, axis=1)
    after = np.linalg.norm(refined - truth, axis=1)
    assert moved.mean() > 0.5, "most of a textured image correlates clearly"
    assert np.median(before[moved]) > 0.9
    assert np.median(after[moved]) < 0.3
    assert np.array_equal(refined[~moved], noisy[~moved]), "matches that did not move keep their points"


def test_blind_to_gain_and_offset(rendered_pair) -> None:
    image0 = rendered_pair.image0
    warped, A = _warp(image0, angle_deg=0.0, scale=1.0, shift=(0.5, 0.25))
    image1 = np.clip(0.6 * warped.astype(np.float32) + 40, 0, 255).astype(np.uint8)  # another exposure
    kpts0 = _interior_grid(image0.shape[1], image0.shape[0])
    truth = kpts0 + np.float32([0.5, 0.25])
    refined, moved = refine_matches(image0, image1, kpts0, np.round(truth))
    assert moved.mean() > 0.5
    assert np.median(np.linalg.norm(refined[moved] - truth[moved], axis=1)) < 0.25


def test_nothing_to_correlate_moves_nothing() -> None:
    flat = np.full((120, 160, 3), 128, np.uint8)
    kpts = _interior_grid(160, 120, margin=20)
    refined, moved = refine_matches(flat, flat, kpts, kpts + 1.0)
    assert not moved.any()
    np.testing.assert_array_equal(refined, kpts + 1.0)
    two = kpts[:2]  # too few for a local affine map: unchanged
    refined, moved = refine_matches(flat, flat, two, two + 0.5)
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
