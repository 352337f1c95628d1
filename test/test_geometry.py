"""Known-answer tests for stfm_core.geometry."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stfm_core import geometry as G

K = np.array([[500.0, 0.0, 320.0], [0.0, 510.0, 240.0], [0.0, 0.0, 1.0]])


def _rotation(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    rvec = np.asarray(axis, np.float64) / np.linalg.norm(axis) * np.deg2rad(angle_deg)
    return cv2.Rodrigues(rvec)[0]


def _scene(n: int = 200, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points (n, 3) in camera 0 in front of both cameras, their pixels in both, and T_0to1."""
    rng = np.random.default_rng(seed)
    X0 = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(3, 8, n)], axis=1)
    T = G.make_se3(_rotation([0.2, 1.0, 0.1], 8.0), np.array([0.5, -0.1, 0.2]))
    X1 = X0 @ T[:3, :3].T + T[:3, 3]
    p0 = X0[:, :2] / X0[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
    p1 = X1[:, :2] / X1[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
    return X0, p0, p1, T


def test_essential_recovers_known_pose() -> None:
    _, p0, p1, T = _scene()
    pose = G.estimate_relative_pose(p0, p1, K, K)
    assert pose is not None
    err_R, err_t = G.relative_pose_error(pose.R, pose.t, T[:3, :3], T[:3, 3])
    assert err_R < 0.1 and err_t < 0.5
    assert np.isclose(np.linalg.norm(pose.t), 1.0)
    assert pose.inliers.shape == (len(p0),) and pose.inliers.mean() > 0.95
    # direction, not only up to sign: recoverPose's chirality check picks the right sign.
    assert np.dot(pose.t, T[:3, 3]) > 0


def test_essential_too_few_matches_is_none() -> None:
    _, p0, p1, _ = _scene()
    assert G.estimate_relative_pose(p0[:4], p1[:4], K, K) is None


def test_essential_rejects_mismatched_lengths() -> None:
    _, p0, p1, _ = _scene()
    with pytest.raises(ValueError):
        G.estimate_relative_pose(p0[:10], p1[:9], K, K)


def test_pnp_metric_translation_and_invalid_depth() -> None:
    X0, p0, p1, T = _scene()
    depth0 = np.zeros((480, 640), np.float32)
    xi, yi = np.round(p0).astype(int).T
    keep = (xi >= 0) & (xi < 640) & (yi >= 0) & (yi < 480)
    # Rounded pixels: use the rounded pixel as keypoint so depth is exact for it.
    p0r = np.stack([xi, yi], 1)[keep].astype(np.float64)
    z = X0[keep, 2]
    depth0[yi[keep], xi[keep]] = z
    X0r = np.concatenate([(p0r - K[:2, 2]) / K[[0, 1], [0, 1]], np.ones((len(p0r), 1))], 1) * z[:, None]
    X1r = X0r @ T[:3, :3].T + T[:3, 3]
    p1r = X1r[:, :2] / X1r[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
    # Poison some depths: NaN and 0 must be skipped, not used.
    depth0[int(p0r[0, 1]), int(p0r[0, 0])] = np.nan
    depth0[int(p0r[1, 1]), int(p0r[1, 0])] = 0.0
    pose = G.estimate_pose_pnp(p0r, p1r, depth0, K, K)
    assert pose is not None
    assert np.allclose(pose.t, T[:3, 3], atol=1e-3)
    assert G.rotation_angle_deg(pose.R.T @ T[:3, :3]) < 0.05
    assert not pose.inliers[0] and not pose.inliers[1]
    assert G.estimate_pose_pnp(p0r, p1r, np.zeros_like(depth0), K, K) is None


def test_relative_pose_error_known_values() -> None:
    R_gt = np.eye(3)
    t_gt = np.array([1.0, 0.0, 0.0])
    err_R, err_t = G.relative_pose_error(_rotation([0, 0, 1], 7.0), -t_gt, R_gt, t_gt)
    assert err_R == pytest.approx(7.0, abs=1e-6)
    assert err_t == pytest.approx(0.0, abs=1e-6)  # sign ambiguity folded
    _, err_t = G.relative_pose_error(R_gt, np.array([1.0, 1.0, 0.0]), R_gt, t_gt)
    assert err_t == pytest.approx(45.0)


def test_pose_auc_known_answers() -> None:
    assert G.pose_auc([0.0, 0.0]) == {5: 1.0, 10: 1.0, 20: 1.0}
    assert G.pose_auc([np.inf, np.inf]) == {5: 0.0, 10: 0.0, 20: 0.0}
    # One pair at 2.5 deg: recall jumps 0->1 over [0, 2.5], then 1 up to thr.
    auc = G.pose_auc([2.5], thresholds=(5, 3))
    assert auc[5] == pytest.approx(0.75)
    assert auc[3] == pytest.approx((1.25 + 0.5) / 3)
    # Half failures halve the area.
    assert G.pose_auc([0.0, np.inf])[10] == pytest.approx(0.5)
    assert G.pose_auc([]) == {5: 0.0, 10: 0.0, 20: 0.0}


def test_symmetric_epipolar_distance() -> None:
    _, p0, p1, T = _scene(50)
    d = G.symmetric_epipolar_distance(p0, p1, T, K, K)
    assert d.shape == (50,) and np.all(d < 1e-20)
    # Pure x-translation: epipolar lines are horizontal; a vertical offset dv (normalised) gives
    # distance dv to each line, squared symmetric sum = 2 dv^2.
    T_x = G.make_se3(np.eye(3), np.array([1.0, 0.0, 0.0]))
    q0 = np.array([[320.0, 240.0]])
    q1 = np.array([[300.0, 240.0 + 5.1]])  # 5.1 px / fy 510 = 0.01 normalised
    d = G.symmetric_epipolar_distance(q0, q1, T_x, K, K)
    assert d[0] == pytest.approx(2 * 0.01**2)


def test_homography_corner_error() -> None:
    H = np.array([[1.1, 0.05, 10.0], [-0.02, 0.95, 4.0], [1e-4, 2e-5, 1.0]])
    assert G.homography_corner_error(H, H, 640, 480) == 0.0
    shift = np.array([[1.0, 0.0, 3.0], [0.0, 1.0, 4.0], [0.0, 0.0, 1.0]])
    assert G.homography_corner_error(shift, np.eye(3), 640, 480) == pytest.approx(5.0)
    pts = np.array([[0.0, 0.0], [10.0, 20.0]])
    assert np.allclose(G.warp_points_homography(pts, shift), pts + [3, 4])
    assert G.image_corners(4, 3).tolist() == [[0, 0], [3, 0], [3, 2], [0, 2]]


def test_scale_homography_matches_resized_warp() -> None:
    H = np.array([[1.1, 0.05, 10.0], [-0.02, 0.95, 4.0], [1e-4, 2e-5, 1.0]])
    s0, s1 = (0.5, 0.5), (0.25, 0.4)
    Hs = G.scale_homography(H, s0, s1)
    p = np.array([[100.0, 50.0], [300.0, 200.0]])
    expected = G.warp_points_homography(p, H) * np.array(s1)
    assert np.allclose(G.warp_points_homography(p * np.array(s0), Hs), expected)


@pytest.mark.parametrize("axis,angle", [([1, 0, 0], 30.0), ([0, 1, 1], 179.0), ([1, 2, 3], 90.0), ([0, 0, 1], 0.0)])
def test_quaternion_round_trip(axis: list[float], angle: float) -> None:
    R = _rotation(np.array(axis, float), angle)
    q = G.rotation_to_quaternion(R)
    assert q.shape == (4,) and q[3] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
    assert np.allclose(G.quaternion_to_rotation(q), R, atol=1e-9)


def test_quaternion_known_value() -> None:
    # 90 deg about z: q = (0, 0, sin45, cos45); maps x to y.
    R = G.quaternion_to_rotation([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)])
    assert np.allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])


def test_se3_inverse_and_compose() -> None:
    T = G.make_se3(_rotation([1, 2, 3], 40.0), np.array([1.0, -2.0, 3.0]))
    assert np.allclose(G.se3_compose(T, G.se3_inverse(T)), np.eye(4))
    assert np.allclose(G.se3_inverse(T), np.linalg.inv(T))


def test_essential_survives_many_to_one_matches() -> None:
    """Coincident points (many-to-one matches) crash OpenCV 5's five-point RANSAC unless filtered.

    With these numbers the unfiltered cv2.findEssentialMat raises on every seed tried (0..9).
    """
    _, p0, p1, T = _scene(40, seed=0)
    rng = np.random.default_rng(0)
    dup = rng.choice(len(p0), 80)
    k0 = np.concatenate([p0, rng.uniform([0, 0], [640, 480], (80, 2))])
    k1 = np.concatenate([p1, p1[dup]])  # 80 wrong matches onto already-matched points of image 1
    pose = G.estimate_relative_pose(k0, k1, K, K)
    assert pose is not None
    err_R, err_t = G.relative_pose_error(pose.R, pose.t, T[:3, :3], T[:3, 3])
    assert err_R < 0.2 and err_t < 1.0
    assert pose.inliers.shape == (120,) and not pose.inliers[40:].any()


def test_first_occurrences() -> None:
    pts = np.array([[1.0, 2.0], [3.0, 4.0], [1.0, 2.0], [5.0, 6.0]])
    assert G.first_occurrences(pts).tolist() == [True, True, False, True]
    assert G.first_occurrences(np.zeros((0, 2))).shape == (0,)


def test_pnp_degenerate_points_give_none() -> None:
    depth0 = np.full((480, 640), 2.0, np.float32)
    line = np.stack([np.linspace(100, 500, 20), np.full(20, 240.0)], axis=1)  # collinear on a plane
    assert G.estimate_pose_pnp(line, line + 1.0, depth0, K, K) is None
    same = np.repeat([[320.0, 240.0]], 20, axis=0)  # 20 copies of one point
    assert G.estimate_pose_pnp(same, same, depth0, K, K) is None
