"""Known-answer tests for stfm_core.geometry."""

from __future__ import annotations

from pathlib import Path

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
    # direction, not only up to sign: the cheirality check picks the right sign.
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


def _low_parallax_pair(seed: int, noise_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """600 points 1.5-2.5 m away seen from two cameras 1 cm apart (2-3 px of parallax at f = 525),
    1.3 deg of rotation: a TUM-like small-motion pair. Returns p0, p1 (600, 2) pixels, T_0to1, K."""
    Kt = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(seed)
    X0 = np.stack([rng.uniform(-1.2, 1.2, 600), rng.uniform(-0.9, 0.9, 600), rng.uniform(1.5, 2.5, 600)], axis=1)
    T = G.make_se3(_rotation([0.3, 1.0, 0.2], 1.3), np.array([0.01, 0.002, 0.003]))
    X1 = X0 @ T[:3, :3].T + T[:3, 3]
    p0 = X0[:, :2] / X0[:, 2:] * 525.0 + [320.0, 240.0] + rng.normal(0, noise_px, (600, 2))
    p1 = X1[:, :2] / X1[:, 2:] * 525.0 + [320.0, 240.0] + rng.normal(0, noise_px, (600, 2))
    return p0, p1, T, Kt


@pytest.mark.parametrize("seed", [4, 7, 11, 17])
def test_essential_low_parallax_pose_is_not_flipped(seed: int) -> None:
    """On these seeds cv2.recoverPose (OpenCV 5.1) keeps 0 of ~600 points in front and picks a
    rotation ~180 deg off; the own cheirality check keeps the points and the right rotation."""
    p0, p1, T, Kt = _low_parallax_pair(seed, noise_px=0.3)
    pose = G.estimate_relative_pose(p0, p1, Kt, Kt, thresh_px=1.0)
    assert pose is not None
    err_R, _ = G.relative_pose_error(pose.R, pose.t, T[:3, :3], T[:3, 3])
    assert err_R < 0.5
    assert pose.num_inliers > 350
    assert np.dot(pose.t, T[:3, 3]) > 0  # in front of the cameras, not mirrored


def test_essential_low_parallax_exact_matches_give_exact_pose() -> None:
    p0, p1, T, Kt = _low_parallax_pair(0, noise_px=0.0)
    # A tight threshold: at 2-3 px of parallax a 1 px one accepts essential matrices tens of
    # degrees off in translation (RANSAC does not refine; stfm_core.pose does).
    pose = G.estimate_relative_pose(p0, p1, Kt, Kt, thresh_px=0.01)
    assert pose is not None
    err_R, err_t = G.relative_pose_error(pose.R, pose.t, T[:3, :3], T[:3, 3])
    assert err_R < 0.01 and err_t < 0.5 and np.dot(pose.t, T[:3, 3]) > 0
    assert pose.num_inliers == 600


def test_triangulated_depths_known_point() -> None:
    R = _rotation([0.0, 1.0, 0.0], 5.0)
    t = np.array([-0.2, 0.0, 0.05])
    X0 = np.array([[0.3, -0.2, 4.0], [-1.0, 0.5, 2.0]])
    X1 = X0 @ R.T + t
    d0, d1 = G.triangulated_depths(X0[:, :2] / X0[:, 2:], X1[:, :2] / X1[:, 2:], R, t)
    np.testing.assert_allclose(d0, X0[:, 2], rtol=1e-9)
    np.testing.assert_allclose(d1, X1[:, 2], rtol=1e-9)


def test_pose_covariance_matches_the_spread_of_the_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    """With independent Gaussian pixel noise of known sigma and no shared error, the published
    covariance predicts the errors: median |error| / sigma near 0.674 (a Gaussian's) per axis
    group; the translation block marks the magnitude unknown along the unit direction."""
    from stfm_core import pose as P

    monkeypatch.setattr(P, "SYSTEMATIC_SAMPSON_STD", 0.0)
    rotation_z, direction_z = [], []
    for seed in range(40):
        _, p0, p1, T = _scene(150, seed=seed)
        rng = np.random.default_rng(100 + seed)
        est = P.essential_pose(p0 + rng.normal(0, 0.7, p0.shape), p1 + rng.normal(0, 0.7, p1.shape), K, K, 2.5)
        assert est is not None and not est.metric
        T_est, T_gt = est.T_1in0, G.se3_inverse(T)
        C = est.covariance
        assert P.magnitude_unknown(C, T_est[:3, 3]) and not P.magnitude_unknown(C * 1e-6, T_est[:3, 3])
        rotation_z.append(np.abs(P.so3_log(T_gt[:3, :3] @ T_est[:3, :3].T)) / np.sqrt(np.diag(C)[3:]))
        B = P.direction_basis(T_est[:3, 3])
        direction_z.append(np.abs(B.T @ (T_gt[:3, 3] / np.linalg.norm(T_gt[:3, 3])))
                           / np.sqrt(np.diag(B.T @ C[:3, :3] @ B)))
        assert np.all(np.diag(B.T @ C[:3, :3] @ B) < 1e-2)  # the direction itself is well known
    assert 0.5 < np.median(rotation_z) < 0.9
    assert 0.5 < np.median(direction_z) < 0.9


def test_pose_covariance_grows_with_the_shared_error() -> None:
    from stfm_core import pose as P

    _, p0, p1, _ = _scene(300, seed=1)
    est = P.essential_pose(p0, p1, K, K, 1.0)
    assert est is not None
    # exact matches: the noise floor MIN_PIXEL_STD plus n x SYSTEMATIC_SAMPSON_STD^2, not zero
    assert est.residual_std_px == pytest.approx(P.MIN_PIXEL_STD)
    assert np.all(np.sqrt(np.diag(est.covariance)[3:]) > np.deg2rad(0.005))


def test_the_error_scale_multiplies_the_noise_floor_and_the_shared_error() -> None:
    """On exact matches (residuals below the floor) both parts of the covariance are errors of the
    matcher, so an error scale s multiplies every variance by s^2 (E and PnP alike); 4 image pixels
    per matcher pixel give s = 2 (`pixel_error_scale`)."""
    from stfm_core import pose as P

    X0, p0, p1, _ = _scene(300, seed=2)
    assert P.pixel_error_scale(4.0) == pytest.approx(2.0) and P.pixel_error_scale(1.0) == 1.0
    for estimate in (lambda s: P.essential_pose(p0, p1, K, K, 1.0, error_scale=s),
                     lambda s: P.pnp_pose(p0, p1, X0[:, 2], K, K, 1.0, error_scale=s)):
        calibrated, doubled = estimate(1.0), estimate(2.0)
        assert calibrated is not None and doubled is not None
        assert doubled.residual_std_px == pytest.approx(2 * P.MIN_PIXEL_STD)
        np.testing.assert_allclose(doubled.covariance[3:, 3:], 4.0 * calibrated.covariance[3:, 3:], rtol=1e-6)


TUM_FR2_DESK = Path(__file__).resolve().parents[2] / "shared" / "data" / "tum-rgbd" / "fr2_desk"


@pytest.mark.skipif(not TUM_FR2_DESK.is_dir(), reason="the shared TUM fr2_desk clip is not here")
@pytest.mark.parametrize("pair_index", [6, 9])
def test_real_small_motion_tum_pairs_keep_their_pose(pair_index: int) -> None:
    """Consecutive fr2_desk frames (0.1 s, ~1 deg, ~2 cm): with SIFT matches, cv2.recoverPose
    (OpenCV 5.1) keeps 0 points in front on these two pairs and returns a rotation 180 deg off.
    The shared data is test input only here (nothing is fitted on it)."""
    from stfm_core.evaluation.readers.tum import TumRgbdReader
    from stfm_core.matchers import SiftMatcher
    from stfm_core.pose import essential_pose

    pair = TumRgbdReader(TUM_FR2_DESK, gap=1).load(pair_index)
    result = SiftMatcher().match(pair.image0, pair.image1)
    pose = essential_pose(result.keypoints0, result.keypoints1, pair.gt.K0, pair.gt.K1, thresh_px=1.0)
    assert pose is not None and pose.num_inliers > 250
    T = pair.gt.T_0to1
    err_R, _ = G.relative_pose_error(pose.relative.R, pose.relative.t, T[:3, :3], T[:3, 3])
    assert err_R < 1.0  # ~0.1-0.4 deg; the flipped decomposition is ~180 deg off
