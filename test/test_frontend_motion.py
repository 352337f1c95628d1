"""SLAM front end, one motion at a time: the covariances of PnP on triangulated depths against Monte Carlo
(`stfm_core.frontend.uncertainty`), and what `estimate_motion` does with few depths or little parallax."""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np
import pytest

import stfm_core.frontend
import stfm_core.pose
from stfm_core.frontend import FrontEndConfig, TrackingStatus
from stfm_core.frontend.motion import MotionEstimate, backproject, estimate_motion, project, triangulate
from stfm_core.frontend.uncertainty import (
    DepthErrors,
    chain_covariance,
    keyframe_depth_errors,
    transferred_depths,
    triangulated_depths,
)
from stfm_core.geometry import rotation_angle_deg, se3_inverse


@pytest.fixture(autouse=True)
def _one_thread() -> None:  # OpenCV's RANSAC and PnP; nothing here runs torch
    cv2.setNumThreads(1)


# Covariances of PnP on triangulated depths (stfm_core.frontend.uncertainty)

FOCAL_PX = 500.0
K_VGA = np.array([[FOCAL_PX, 0.0, 320.0], [0.0, FOCAL_PX, 240.0], [0.0, 0.0, 1.0]])
# The pair's (keyframe in previous keyframe) error: 2 mm, 1 mrad per axis, some correlation.
PAIR_COVARIANCE = np.diag([2e-3, 2e-3, 2e-3, 1e-3, 1e-3, 1e-3]) ** 2
PAIR_COVARIANCE[0, 4] = PAIR_COVARIANCE[4, 0] = 0.5 * 2e-3 * 1e-3


def _pose(rotation: Sequence[float] | np.ndarray, translation: Sequence[float] | np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rotation, np.float64))[0]
    T[:3, 3] = translation
    return T


def _exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) exp of (translation, rotation), to first order in the translation (errors are small)."""
    return _pose(xi[3:], xi[:3])


def _scene(rng: np.random.Generator, n: int = 300) -> np.ndarray:
    """(n, 3) points in front of the first camera, 2-5 m deep, filling a 640x480 view."""
    z = rng.uniform(2.0, 5.0, n)
    uv = rng.uniform([20, 20], [620, 460], (n, 2))
    return backproject(uv, z, K_VGA)


def _draw(points_w: np.ndarray, cameras: Sequence[np.ndarray], pixel_std: float,
          rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One noisy draw of scale-free tracking, as `FrontEnd` does it, along camera poses
    (T_world_camera, the world = camera 0 at the identity): the pair (0, cameras[0]) with a pose
    error drawn from PAIR_COVARIANCE; depths triangulated in cameras[0] from noisy pixels with
    that pose; every further camera tracked by PnP on the current keyframe's depths, all but the
    last becoming the next keyframe (their depths carried over). Returns the errors of the last
    camera's relative and world poses with their predicted covariances, the world covariance had
    the chain taken its links as independent, and the relative covariance of depths taken as exact."""
    def pixels(T_w_cam: np.ndarray) -> np.ndarray:
        T = se3_inverse(T_w_cam)
        return project(points_w @ T[:3, :3].T + T[:3, 3], K_VGA) + rng.normal(0.0, pixel_std, (len(points_w), 2))

    u0, u_key = pixels(np.eye(4)), pixels(cameras[0])
    T_wk_hat = cameras[0] @ _exp(-rng.multivariate_normal(np.zeros(6), PAIR_COVARIANCE))  # truth = estimate exp(delta)
    T_0k_hat = se3_inverse(T_wk_hat)
    X0 = triangulate(u0, u_key, T_0k_hat, K_VGA, K_VGA, 0.5)
    depth = X0 @ T_0k_hat[2, :3] + T_0k_hat[2, 3]
    var_z, G = triangulated_depths(u0, u_key, T_0k_hat, K_VGA, K_VGA, pixel_std**2)
    none = DepthErrors(np.zeros(len(u0)), np.zeros((len(u0), 0)))
    errors, cross = keyframe_depth_errors(np.zeros(len(u0)), none, G, np.zeros((6, 0)), PAIR_COVARIANCE,
                                          np.zeros((6, 0)), var_z)
    world_k, independent_k = PAIR_COVARIANCE, PAIR_COVARIANCE
    out: dict[str, np.ndarray] = {}
    for n, T_w_cam in enumerate(cameras[1:], start=2):
        u = pixels(T_w_cam)
        motion = estimate_motion(u_key, u, depth, K_VGA, K_VGA, (480, 640), True, FrontEndConfig(), errors)
        exact = estimate_motion(u_key, u, depth, K_VGA, K_VGA, (480, 640), True, FrontEndConfig())
        assert motion is not None and exact is not None and motion.sensitivity is not None
        T_kc = se3_inverse(motion.T_0to1)
        world, frame_cross = chain_covariance(T_kc, world_k, cross, motion.covariance, motion.sensitivity)
        independent, _ = chain_covariance(T_kc, independent_k, np.zeros_like(cross), motion.covariance,
                                          motion.sensitivity)
        out = {"relative error": right_error(T_kc, se3_inverse(cameras[n - 2]) @ T_w_cam),
               "relative covariance": motion.covariance, "exact-depth covariance": exact.covariance,
               "world error": right_error(T_wk_hat @ T_kc, T_w_cam), "world covariance": world,
               "independent world covariance": independent,
               "inlier fraction": np.array(motion.num_inliers / len(u0))}
        if n < len(cameras):  # the frame becomes the keyframe: FrontEnd._promote
            depth, along_ray, G = transferred_depths(backproject(u_key, depth, K_VGA), motion.T_0to1)
            errors, cross = keyframe_depth_errors(along_ray, errors, G, motion.sensitivity, motion.covariance,
                                                  frame_cross, np.zeros(len(depth)))
            u_key, T_wk_hat, world_k, independent_k = u, T_wk_hat @ T_kc, world, independent
    return out


def right_error(T_est: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """(6,) xi with T_gt = T_est exp(xi) to first order (translation, rotation), the covariances' convention."""
    R = T_est[:3, :3]
    return np.concatenate([R.T @ (T_gt[:3, 3] - T_est[:3, 3]), cv2.Rodrigues(R.T @ T_gt[:3, :3])[0].ravel()])


KEYFRAME_1 = _pose([0.0, -0.02, 0.0], [0.1, 0.0, 0.0])
BEYOND = _pose([0.01, -0.04, 0.0], [0.2, 0.02, 0.05])  # two baselines on
BACK = _pose([0.0, 0.01, 0.0], [-0.02, 0.01, 0.0])  # back past the first camera
FURTHER = _pose([0.01, -0.07, 0.0], [0.3, 0.03, 0.08])


@pytest.mark.parametrize("path", ["beyond", "back", "two keyframes on"])
def test_pnp_on_triangulated_depths_covariance_matches_monte_carlo(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Known answer: pixel noise of known std on all matches and a pair pose error drawn from its
    covariance; the spread of the PnP pose of a frame tracked on the triangulated depths (and of
    its world pose, the keyframes' errors included) matches the predicted covariance per axis
    within a factor 1.5 -- for a frame beyond the keyframe, one that went back past the first
    camera (where the errors of keyframe and frame cancel), and one tracked on depths carried on
    to a second keyframe. The matcher's shared error is switched off (SYSTEMATIC_PIXEL_STD 0):
    this noise has none."""
    monkeypatch.setattr(stfm_core.pose, "SYSTEMATIC_PIXEL_STD", 0.0)
    rng = np.random.default_rng(0)
    points_w = _scene(rng)
    cameras = {"beyond": [KEYFRAME_1, BEYOND], "back": [KEYFRAME_1, BACK],
               "two keyframes on": [KEYFRAME_1, BEYOND, FURTHER]}[path]
    draws = [_draw(points_w, cameras, 0.3, rng) for _ in range(200)]
    assert min(d["inlier fraction"] for d in draws) > 0.8, "RANSAC outliers would trim the error distribution"

    def ratio(error: str, covariance: str) -> np.ndarray:
        """Empirical / predicted sigma per axis."""
        empirical = np.array([d[error] for d in draws]).std(axis=0)
        return empirical / np.sqrt(np.mean([np.diag(d[covariance]) for d in draws], axis=0))

    for kind in ("relative", "world"):
        r = ratio(f"{kind} error", f"{kind} covariance")
        assert np.all((r > 1 / 1.5) & (r < 1.5)), f"{kind}: empirical / predicted sigma {r.round(2)}"
    # The test has teeth: depths taken as exact (the old model) are too confident.
    too_confident = ratio("relative error", "exact-depth covariance")
    assert np.sum(too_confident > 1.5) >= 2 and np.max(too_confident) > 2.5, too_confident.round(2)
    if path == "back":  # and the chain's links are not independent
        assert np.min(ratio("world error", "independent world covariance")) < 0.5


def test_narrow_baseline_gives_a_larger_covariance_than_a_wide_one() -> None:
    """The same frame tracked on depths triangulated over a 3 cm and over a 15 cm baseline (same
    pair error, same pixel noise): the narrow baseline's depths are worse, so is the pose -- in
    every axis, and most along the motion (x), whose length the depths alone fix (its direction
    and the rotation also come from the epipolar geometry, which a poor depth does not spoil)."""
    rng = np.random.default_rng(1)
    points_w = _scene(rng)
    sigma = {}
    for baseline in (0.03, 0.15):
        draw = _draw(points_w, [_pose([0.0, -0.01, 0.0], [baseline, 0.0, 0.0]), BEYOND], 0.3, np.random.default_rng(2))
        sigma[baseline] = np.sqrt(np.diag(draw["relative covariance"]))
    ratio = sigma[0.03] / sigma[0.15]
    assert np.all(ratio > 1.0) and ratio[0] > 4.0 and ratio[0] == ratio.max(), ratio.round(2)


def test_pnp_inlier_without_its_own_depth_gives_a_finite_covariance() -> None:
    """Two matches rounding to one keyframe pixel, one of them without depth: PnP samples the other's
    depth for both and may keep both as inliers; the covariance must come from the one with depth
    only (a NaN here once crashed the keyframe switch of a KITTI clip)."""
    rng = np.random.default_rng(3)
    K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    kpts0 = np.stack([rng.uniform(40, 600, 80), rng.uniform(40, 440, 80)], axis=1).round()
    depth0 = rng.uniform(3.0, 8.0, 80)
    kpts0 = np.concatenate([kpts0, kpts0[:10] + 0.2])  # same rounded pixels as the first ten
    depth0 = np.concatenate([depth0, np.full(10, np.nan)])
    T = _pose([0.0, 0.02, 0.0], [0.3, 0.0, 0.05])
    points1 = backproject(kpts0, np.concatenate([depth0[:80], depth0[:10]]), K) @ T[:3, :3].T + T[:3, 3]
    kpts1 = project(points1, K)
    errors = DepthErrors(np.full(90, 0.01), np.zeros((90, 6)))
    motion = estimate_motion(kpts0, kpts1, depth0, K, K, (480, 640), True, FrontEndConfig(), depth_errors=errors)
    assert motion is not None and motion.translation_observed
    assert np.all(np.isfinite(motion.covariance)) and np.all(np.isfinite(motion.sensitivity))
    np.testing.assert_allclose(motion.T_0to1, T, atol=1e-3)


def test_too_few_depths_for_pnp_still_give_a_scaled_pose_and_a_new_keyframe() -> None:
    """A keyframe with depth on only 8 of its 200 matched points (fewer than min_pnp_points, as when its
    tracks run out): the two-view pose is scaled by those 8 depths instead of falling back to rotation
    only, asks for a keyframe switch, and the spread of its baseline length over 100 draws (pixel noise
    0.3 px, 3 % depth noise) matches the predicted standard deviation within a factor 1.5."""
    rng = np.random.default_rng(5)
    points0 = _scene(rng, 200)
    T = _pose([0.0, 0.03, 0.0], [0.25, 0.0, 0.1])
    config = FrontEndConfig()
    lengths, predicted = [], []
    for _ in range(100):
        kpts0 = project(points0, K_VGA) + rng.normal(0, 0.3, (200, 2))
        kpts1 = project(points0 @ T[:3, :3].T + T[:3, 3], K_VGA) + rng.normal(0, 0.3, (200, 2))
        depth0 = np.full(200, np.nan)
        depth0[:8] = points0[:8, 2] * (1 + rng.normal(0, 0.03, 8))
        assert 8 < config.min_pnp_points
        motion = estimate_motion(kpts0, kpts1, depth0, K_VGA, K_VGA, (480, 640), True, config)
        assert motion is not None and motion.status is TrackingStatus.VALID
        assert motion.translation_observed and motion.needs_keyframe
        assert rotation_angle_deg(motion.T_0to1[:3, :3].T @ T[:3, :3]) < 0.5
        t_kc = se3_inverse(motion.T_0to1)[:3, 3]
        direction = t_kc / np.linalg.norm(t_kc)
        lengths.append(np.linalg.norm(t_kc))
        predicted.append(np.sqrt(direction @ motion.covariance[:3, :3] @ direction))
    truth = np.linalg.norm(se3_inverse(T)[:3, 3])
    assert abs(np.median(lengths) / truth - 1) < 0.03
    ratio = np.std(lengths) / np.sqrt(np.mean(np.square(predicted)))
    assert 1 / 1.5 < ratio < 1.5, f"empirical / predicted sigma {ratio:.2f} (measured 1.29)"


def test_pnp_on_few_depths_asks_for_a_keyframe_before_they_run_out() -> None:
    """PnP on a keyframe whose tracks carry depths (a scale-free segment): with 40 of its 300 verified
    matches backed by a depth (more than min_pnp_points, fewer than keyframe_min_inliers) the pose is
    VALID and asks for a keyframe switch, so the tracks get new depths while PnP still works; with 200
    it does not."""
    rng = np.random.default_rng(11)
    points0 = _scene(rng, 300)
    T = _pose([0.0, 0.02, 0.0], [0.1, 0.0, -0.2])
    kpts0 = project(points0, K_VGA) + rng.normal(0, 0.3, (300, 2))
    kpts1 = project(points0 @ T[:3, :3].T + T[:3, 3], K_VGA) + rng.normal(0, 0.3, (300, 2))
    config = FrontEndConfig()
    for num_depths, switch in ((40, True), (200, False)):
        assert config.min_pnp_points < num_depths
        depth0 = np.full(300, np.nan)
        depth0[:num_depths] = points0[:num_depths, 2]
        errors = DepthErrors(np.where(np.isfinite(depth0), 1e-4, 0.0), np.zeros((300, 0)))
        motion = estimate_motion(kpts0, kpts1, depth0, K_VGA, K_VGA, (480, 640), True, config, errors)
        assert motion is not None and motion.status is TrackingStatus.VALID and motion.num_inliers > 250
        assert motion.needs_keyframe is switch, num_depths


def test_forward_motion_below_the_parallax_gate_initialises_when_its_direction_is_known() -> None:
    """A keyframe without depth and 1000 matches (0.3 px noise): 30 cm forward gives a median parallax
    of 20 px, below a 40 px gate, but an expansion no rotation mimics (direction std 0.8 deg): with
    max_direction_std_deg 1 the unit translation is taken (VALID, within 3 deg of the truth); with 0 the
    gate alone decides (LOW_PARALLAX). A 2 cm sideways step (1-3 px), which a rotation nearly mimics
    (direction std 6-12 deg), stays LOW_PARALLAX."""
    rng = np.random.default_rng(3)
    points0 = _scene(rng, 1000)
    no_depth = np.full(1000, np.nan)

    def motion(T: np.ndarray, max_direction_std_deg: float) -> MotionEstimate:
        kpts0 = project(points0, K_VGA) + rng.normal(0, 0.3, (1000, 2))
        kpts1 = project(points0 @ T[:3, :3].T + T[:3, 3], K_VGA) + rng.normal(0, 0.3, (1000, 2))
        config = FrontEndConfig(min_parallax_px=40.0, max_direction_std_deg=max_direction_std_deg)
        estimate = estimate_motion(kpts0, kpts1, no_depth, K_VGA, K_VGA, (480, 640), False, config)
        assert estimate is not None
        return estimate

    forward, sideways = _pose([0, 0, 0], [0, 0, -0.3]), _pose([0, 0, 0], [-0.02, 0, 0])
    taken = motion(forward, 1.0)
    assert taken.status is TrackingStatus.VALID and taken.translation_observed and taken.parallax_px < 40.0
    t = se3_inverse(taken.T_0to1)[:3, 3]
    assert np.degrees(np.arccos(t @ [0, 0, 1.0] / np.linalg.norm(t))) < 3.0
    assert motion(forward, 0.0).status is TrackingStatus.LOW_PARALLAX
    for max_direction_std_deg in (0.0, 1.0, 2.0):
        assert motion(sideways, max_direction_std_deg).status is TrackingStatus.LOW_PARALLAX
