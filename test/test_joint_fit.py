"""The front end's pose fit on all matches (`stfm_core.frontend.joint_fit`): known answers on a
forward drive whose far depths are poor, as a scale-free segment's triangulated ones are."""

from __future__ import annotations

import numpy as np

from stfm_core.frontend import FrontEndConfig
from stfm_core.frontend.joint_fit import epipolar_distance_px, fit_on_all_matches
from stfm_core.frontend.motion import backproject, estimate_motion, project
from stfm_core.frontend.uncertainty import DepthErrors
from stfm_core.geometry import estimate_pose_pnp, make_se3

K = np.array([[718.0, 0.0, 620.0], [0.0, 718.0, 188.0], [0.0, 0.0, 1.0]])  # KITTI-like, 1241x376
# One metre forward, a little to the side, a slight turn: X1 = R X0 + t
R_TRUE = np.array([[np.cos(0.01), 0.0, np.sin(0.01)], [0.0, 1.0, 0.0], [-np.sin(0.01), 0.0, np.cos(0.01)]])
T_TRUE = make_se3(R_TRUE, np.array([0.05, 0.0, -1.0]))


def _scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Keyframe pixels (N, 2) and true depths (N,): a near band (road, 5-15 m) and a far one (trees, 30-80 m)."""
    near = np.column_stack([rng.uniform(50, 1190, 300), rng.uniform(230, 370, 300)]), rng.uniform(5, 15, 300)
    far = np.column_stack([rng.uniform(50, 1190, 600), rng.uniform(20, 180, 600)]), rng.uniform(30, 80, 600)
    return np.concatenate([near[0], far[0]]), np.concatenate([near[1], far[1]])


def _draw(rng: np.random.Generator, relative_depth_std: np.ndarray, kpts0: np.ndarray,
          depth: np.ndarray) -> tuple[np.ndarray, np.ndarray, DepthErrors]:
    """Noisy frame pixels (N, 2) and keyframe depths (N,) drawn with their known errors."""
    points1 = backproject(kpts0, depth, K) @ T_TRUE[:3, :3].T + T_TRUE[:3, 3]
    kpts1 = project(points1, K) + rng.normal(0.0, 0.3, kpts0.shape)
    std = relative_depth_std * depth
    noisy = depth + rng.normal(0.0, 1.0, len(depth)) * std
    return kpts1, noisy, DepthErrors(std**2, np.zeros((len(depth), 0)))


def _direction_error_deg(T: np.ndarray) -> float:
    t, t_true = T[:3, 3], T_TRUE[:3, 3]
    return float(np.degrees(np.arccos(np.clip(t @ t_true / np.linalg.norm(t) / np.linalg.norm(t_true), -1, 1))))


def test_poor_far_depths_no_longer_pull_the_translation() -> None:
    """Near depths known to 8 % (a short baseline's triangulation), far ones to 1 %: plain PnP takes
    the depths as exact, its RANSAC drops most near matches (their reprojections are pixels off)
    and its translation rests on the far ones, which hardly move; the fit weighted by the depths'
    variance keeps the epipolar geometry the near matches still pin, several times closer, and
    its length right."""
    rng = np.random.default_rng(0)
    kpts0, depth = _scene(rng)
    relative_std = np.where(depth < 20, 0.08, 0.01)
    plain, joint, length = [], [], []
    for _ in range(12):
        kpts1, noisy, errors = _draw(rng, relative_std, kpts0, depth)
        pnp = estimate_pose_pnp(kpts0, kpts1, None, K, K, depth_at_kpts0=noisy)
        motion = estimate_motion(kpts0, kpts1, noisy, K, K, (376, 1241), True, FrontEndConfig(), errors)
        assert pnp is not None and motion is not None
        plain.append(_direction_error_deg(pnp.T_0to1))
        joint.append(_direction_error_deg(motion.T_0to1))
        length.append(np.linalg.norm(motion.T_0to1[:3, 3]))
        assert motion.num_inliers > 0.9 * len(kpts0), "matches with poor depths are still verified"
    assert np.median(joint) < 0.3 * np.median(plain), (np.median(joint), np.median(plain))
    assert np.median(joint) < 0.5, np.median(joint)
    assert abs(np.median(length) - 1.0) < 0.02, np.median(length)


def test_matches_without_depth_fix_the_direction_that_few_depths_leave_open() -> None:
    """Only 20 near matches have a depth, 880 have none: the fit takes the direction from the
    epipolar distances of all, and keeps those without depth apart (on_line, not with_depth)."""
    rng = np.random.default_rng(1)
    kpts0, depth = _scene(rng)
    kpts1, noisy, _ = _draw(rng, np.full(len(depth), 0.01), kpts0, depth)
    sparse = np.full(len(depth), np.nan)
    sparse[:20] = noisy[:20]
    pnp = estimate_pose_pnp(kpts0, kpts1, None, K, K, depth_at_kpts0=sparse)
    assert pnp is not None
    fit = fit_on_all_matches(pnp.T_0to1, kpts0, kpts1, sparse, pnp.inliers, K, K, None, 2.0, 1.0)
    assert fit.with_depth.sum() >= 18 and not fit.with_depth[20:].any()
    assert fit.on_line[20:].mean() > 0.95
    assert _direction_error_deg(fit.T_0to1) < 0.5 * _direction_error_deg(pnp.T_0to1)
    assert np.median(np.abs(epipolar_distance_px(kpts0, kpts1, fit.T_0to1, K, K))) < 0.3
    assert 0.2 < fit.pixel_std < 0.45, "the pixel noise (0.3) estimated from the epipolar distances"


def test_exact_depths_give_the_exact_pose() -> None:
    """No noise at all: the fit stays at the true pose, with every match verified with its depth."""
    rng = np.random.default_rng(2)
    kpts0, depth = _scene(rng)
    kpts1 = project(backproject(kpts0, depth, K) @ R_TRUE.T + T_TRUE[:3, 3], K)
    start = np.ones(len(depth), bool)
    fit = fit_on_all_matches(T_TRUE, kpts0, kpts1, depth, start, K, K, None, 2.0, 1.0)
    np.testing.assert_allclose(fit.T_0to1, T_TRUE, atol=1e-6)
    assert fit.with_depth.all() and not fit.on_line.any()
    assert fit.sensitivity is None
