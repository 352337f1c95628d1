"""Two-view geometry shared by evaluation, training and ROS nodes (numpy only, no torch).

Conventions (the project's, see the team brief):
    * Pinhole K (3, 3); pixel centres at integer coordinates, x right, y down.
    * Camera frame x right, y down, z forward (OpenCV).
    * A relative pose ``T_0to1`` (4, 4) maps camera-0 coordinates to camera-1 coordinates:
      ``X1 = R @ X0 + t``.
    * Quaternions are ``(x, y, z, w)`` (ROS / TUM order), Hamilton convention.

The essential-matrix protocol, pose error and AUC follow LoFTR's ``src/utils/metrics.py``
(reference-code facts §6) so numbers are comparable with the paper.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import cv2
import numpy as np

__all__ = [
    "RelativePose",
    "estimate_relative_pose",
    "find_fundamental",
    "choose_decomposition",
    "triangulated_depths",
    "estimate_pose_pnp",
    "relative_pose_error",
    "pose_auc",
    "symmetric_epipolar_distance",
    "essential_from_pose",
    "skew",
    "normalize_keypoints",
    "first_occurrences",
    "warp_points_homography",
    "image_corners",
    "homography_corner_error",
    "scale_homography",
    "rotation_angle_deg",
    "angle_between_deg",
    "quaternion_to_rotation",
    "rotation_to_quaternion",
    "make_se3",
    "se3_inverse",
    "se3_compose",
]


@dataclass
class RelativePose:
    """An estimated relative pose ``X1 = R @ X0 + t``.

    R: (3, 3) rotation. t: (3,) translation (unit norm from the essential matrix, metric from PnP).
    inliers: (N,) bool over the input matches.
    """

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray

    @property
    def T_0to1(self) -> np.ndarray:
        """(4, 4) homogeneous transform built from R and t."""
        return make_se3(self.R, self.t)

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def _as_points(kpts: np.ndarray, name: str) -> np.ndarray:
    pts = np.asarray(kpts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {pts.shape}")
    return pts


def normalize_keypoints(kpts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) -> normalised image coordinates (N, 2): ``(p - c) / f``."""
    K = np.asarray(K, dtype=np.float64)
    pts = _as_points(kpts, "kpts")
    return (pts - K[[0, 1], [2, 2]][None]) / K[[0, 1], [0, 1]][None]


def backproject(kpts: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) at depths (N,) -> camera points (N, 3)."""
    rays = np.concatenate([normalize_keypoints(kpts, K), np.ones((len(kpts), 1))], axis=1)
    return rays * np.asarray(depth, np.float64)[:, None]


def project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera points (N, 3) -> pixels (N, 2)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = points[:, :2] / points[:, 2:3]
    return uv * K[[0, 1], [0, 1]] + K[[0, 1], [2, 2]]


# Cheirality: a triangulated point counts as "in front" only within this many baselines of both
# cameras. Beyond it the rays are parallel to within the matching noise (1000 baselines = 0.06 deg
# of parallax, half a pixel at f = 500), so the sign of its depth says nothing about the pose.
MAX_DEPTH_BASELINES = 1000.0


def estimate_relative_pose(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    thresh_px: float = 0.5,
    confidence: float = 0.99999,
) -> Optional[RelativePose]:
    """Relative pose from matches via the essential matrix (LoFTR's ``estimate_pose``).

    kpts0, kpts1: (N, 2) pixels of image0 / image1 (undistorted); K0, K1: (3, 3).
    The RANSAC threshold is ``thresh_px`` divided by the mean focal length, applied in normalised
    coordinates. Of the four decompositions of each essential matrix OpenCV returns, the one with
    the most RANSAC inliers in front of both cameras wins (`choose_decomposition`); the inliers
    returned are the RANSAC inliers minus those that pose puts behind a camera.
    Returns None with fewer than 5 matches or when no essential matrix is found.
    """
    k0 = _as_points(kpts0, "kpts0")
    k1 = _as_points(kpts1, "kpts1")
    if len(k0) != len(k1):
        raise ValueError(f"kpts0 and kpts1 differ in length: {len(k0)} vs {len(k1)}")
    if len(k0) < 5:
        return None
    K0 = np.asarray(K0, dtype=np.float64)
    K1 = np.asarray(K1, dtype=np.float64)
    # OpenCV 5's five-point solver throws on minimal samples with coincident points, which
    # many-to-one matches (e.g. ratio-test SIFT) produce; at most one of them can be right, so
    # only the first match of each point enters RANSAC and the others count as outliers.
    keep = first_occurrences(k0) & first_occurrences(k1)
    if keep.sum() < 5:
        return None
    n0 = normalize_keypoints(k0[keep], K0)
    n1 = normalize_keypoints(k1[keep], K1)
    # Same (slightly odd) mean as the reference: K0[0,0] and K1[1,1], each twice.
    ransac_thr = thresh_px / np.mean([K0[0, 0], K1[1, 1], K0[0, 0], K1[1, 1]])
    try:
        E, mask = cv2.findEssentialMat(
            n0, n1, np.eye(3), threshold=ransac_thr, prob=confidence, method=cv2.RANSAC
        )
    except cv2.error:  # a degenerate sample the duplicate filter did not catch
        return None
    if E is None or mask is None:
        return None
    ransac_inliers = mask.ravel() > 0
    best: Optional[RelativePose] = None
    best_score = (-1, -1)
    for E_i in np.split(E, len(E) // 3):
        R, t, front, behind = choose_decomposition(E_i, n0[ransac_inliers], n1[ransac_inliers])
        score = (int(front.sum()), -int(behind.sum()))
        if score > best_score:
            best_score = score
            inliers = np.zeros(len(k0), dtype=bool)
            inliers[np.flatnonzero(keep)[ransac_inliers]] = ~behind
            best = RelativePose(R=R, t=t, inliers=inliers)
    return best


def find_fundamental(kpts0: np.ndarray, kpts1: np.ndarray, method: int, threshold_px: float, confidence: float,
                     iterations: int) -> tuple[Optional[np.ndarray], Optional[np.ndarray]]:
    """cv2.findFundamentalMat on (N, 2) float64 points -> (F, inlier mask), or (None, None) where there is no
    geometry: OpenCV's USAC raises (instead of answering None) when every sample is degenerate, e.g. a
    dozen matches on three rows of the coarse grid, which a turned or shrunk view can give."""
    try:
        return cv2.findFundamentalMat(kpts0, kpts1, method, threshold_px, confidence, iterations)
    except cv2.error:
        return None, None


def choose_decomposition(
    E: np.ndarray, n0: np.ndarray, n1: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The decomposition (R (3, 3), unit t (3,)) of an essential matrix (3, 3) that puts the most
    matches in front of both cameras, with the matches' (M,) bool ``front`` and ``behind`` masks.

    n0, n1: (M, 2) normalised coordinates of the matches (RANSAC inliers). Done here rather than
    by ``cv2.recoverPose``, which with OpenCV 5.1 keeps none of the points of small-motion pairs
    (and then picks a rotation 180 degrees off). front: depth in (0, MAX_DEPTH_BASELINES] in both
    cameras; behind: negative depth within that distance in either camera; points further away
    (no usable parallax) are neither. Ties on ``front`` go to the fewest ``behind``.
    """
    R1, R2, t = cv2.decomposeEssentialMat(E)
    t = t.ravel() / np.linalg.norm(t)
    best: Optional[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = None
    best_score = (-1, -1)
    for R in (R1, R2):
        for sign in (1.0, -1.0):
            depth0, depth1 = triangulated_depths(n0, n1, R, sign * t)
            near = (np.abs(depth0) <= MAX_DEPTH_BASELINES) & (np.abs(depth1) <= MAX_DEPTH_BASELINES)
            front = near & (depth0 > 0) & (depth1 > 0)
            behind = near & ~front
            score = (int(front.sum()), -int(behind.sum()))
            if score > best_score:
                best_score, best = score, (R, sign * t, front, behind)
    assert best is not None
    return best


def triangulated_depths(
    n0: np.ndarray, n1: np.ndarray, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Depths (M,), (M,) along z of each match in camera 0 and camera 1 under ``X1 = R X0 + t``.

    n0, n1: (M, 2) normalised coordinates. Least squares on ``d1 x1 = d0 R x0 + t`` (the two
    depths that bring the rays closest); parallel rays give +-inf-like values, never NaN.
    """
    x0 = np.concatenate([n0, np.ones((len(n0), 1))], axis=1) @ R.T  # rays of camera 0 in camera 1 axes
    x1 = np.concatenate([n1, np.ones((len(n1), 1))], axis=1)
    # Solve [x0r, -x1] [d0, d1]^T = -t per point via the 2x2 normal equations.
    a = np.sum(x0 * x0, axis=1)
    b = -np.sum(x0 * x1, axis=1)
    c = np.sum(x1 * x1, axis=1)
    r0 = -x0 @ t
    r1 = x1 @ t
    det = a * c - b * b
    det = np.where(np.abs(det) < 1e-15, 1e-15, det)
    depth0 = (c * r0 - b * r1) / det
    depth1 = (a * r1 - b * r0) / det
    return depth0, depth1


def first_occurrences(points: np.ndarray) -> np.ndarray:
    """(N,) bool: True for the first of each group of identical rows of ``points`` (N, D)."""
    keep = np.zeros(len(points), dtype=bool)
    if len(points):
        _, first = np.unique(points, axis=0, return_index=True)
        keep[first] = True
    return keep


def estimate_pose_pnp(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    depth0: Optional[np.ndarray],
    K0: np.ndarray,
    K1: np.ndarray,
    thresh_px: float = 2.0,
    confidence: float = 0.9999,
    min_matches: int = 6,
    max_iterations: int = 1000,
    depth_at_kpts0: Optional[np.ndarray] = None,
) -> Optional[RelativePose]:
    """Metric relative pose by PnP-RANSAC: 3-D points of image0 (from depth0) against image1 pixels.

    kpts0, kpts1: (N, 2) pixels; depth0: (H0, W0) metres of image0, 0 / NaN / inf = invalid;
    K0, K1: (3, 3). Depth is sampled at the nearest pixel; matches outside the image or with invalid
    depth are skipped (and reported as outliers). depth_at_kpts0: (N,) depth of each match
    instead of sampling depth0 (pass depth0=None), for keypoints that were moved after the depth
    lookup (undistorted). Returns RelativePose with metric t and inliers (N,) over the input
    matches, or None with fewer than ``min_matches`` valid matches.
    """
    k0 = _as_points(kpts0, "kpts0")
    k1 = _as_points(kpts1, "kpts1")
    if len(k0) != len(k1):
        raise ValueError(f"kpts0 and kpts1 differ in length: {len(k0)} vs {len(k1)}")
    if depth_at_kpts0 is not None:
        z = np.asarray(depth_at_kpts0, dtype=np.float64).reshape(-1)
        if len(z) != len(k0):
            raise ValueError(f"depth_at_kpts0 has {len(z)} values for {len(k0)} matches")
        inside = np.ones(len(k0), dtype=bool)
    else:
        depth0 = np.asarray(depth0, dtype=np.float64)
        if depth0.ndim != 2:
            raise ValueError(f"depth0 must have shape (H, W), got {depth0.shape}")
        h, w = depth0.shape
        xi = np.round(k0[:, 0]).astype(np.int64)
        yi = np.round(k0[:, 1]).astype(np.int64)
        inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        z = np.zeros(len(k0))
        z[inside] = depth0[yi[inside], xi[inside]]
    with np.errstate(invalid="ignore"):
        valid = inside & np.isfinite(z) & (z > 0)
    if valid.sum() < max(min_matches, 4):
        return None
    rays = np.concatenate([normalize_keypoints(k0[valid], K0), np.ones((valid.sum(), 1))], axis=1)
    points3d = rays * z[valid, None]
    K1 = np.asarray(K1, dtype=np.float64)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            points3d,
            k1[valid],
            K1,
            None,
            iterationsCount=max_iterations,
            reprojectionError=float(thresh_px),
            confidence=float(confidence),
            flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inl is None or len(inl) < 4:
            return None
        # Refine on the inliers (EPnP minimal solutions are noisy).
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(points3d[inl], k1[valid][inl], K1, None, rvec, tvec)
    except cv2.error:  # degenerate configurations (e.g. all points on a line) raise in OpenCV
        return None
    R, _ = cv2.Rodrigues(rvec)
    inliers = np.zeros(len(k0), dtype=bool)
    inliers[np.flatnonzero(valid)[inl]] = True
    return RelativePose(R=R, t=tvec.ravel().astype(np.float64), inliers=inliers)


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix (3, 3) in degrees, in [0, 180]."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.rad2deg(np.arccos(cos)))


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees between two (3,) vectors (0 when either has zero length)."""
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return 0.0
    cos = np.clip(np.dot(a, b) / (na * nb), -1.0, 1.0)
    return float(np.rad2deg(np.arccos(cos)))


def relative_pose_error(
    R: np.ndarray, t: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray
) -> tuple[float, float]:
    """(rotation error, translation direction error) in degrees, as LoFTR.

    R, R_gt: (3, 3); t, t_gt: (3,). The translation error is ``min(e, 180 - e)`` because the
    essential matrix fixes t only up to sign.
    """
    t_err = angle_between_deg(np.ravel(t), np.ravel(t_gt))
    t_err = min(t_err, 180.0 - t_err)
    R_err = rotation_angle_deg(np.asarray(R).T @ np.asarray(R_gt))
    return R_err, t_err


def pose_auc(errors: Sequence[float], thresholds: Sequence[float] = (5, 10, 20)) -> dict[float, float]:
    """Area under the recall-vs-error curve up to each threshold, in [0, 1] (SuperGlue style).

    errors: per-pair errors (degrees or pixels); failures must be ``inf``. Unlike the reference
    (hard-coded [5, 10, 20]) the thresholds are honoured. Returns {threshold: auc}.
    """
    errs = np.sort(np.asarray(list(errors), dtype=np.float64))
    out: dict[float, float] = {}
    if len(errs) == 0:
        return {thr: 0.0 for thr in thresholds}
    recall = (np.arange(len(errs)) + 1) / len(errs)
    errs = np.concatenate([[0.0], errs])
    recall = np.concatenate([[0.0], recall])
    for thr in thresholds:
        last = int(np.searchsorted(errs, thr))
        e = np.concatenate([errs[:last], [thr]])
        r = np.concatenate([recall[:last], [recall[last - 1]]])
        out[thr] = float(np.trapezoid(r, x=e) / thr)
    return out


def skew(v: np.ndarray) -> np.ndarray:
    """(3,) vector -> (3, 3) cross-product matrix ``[v]x``."""
    x, y, z = np.ravel(v)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def essential_from_pose(T_0to1: np.ndarray) -> np.ndarray:
    """E = [t]x R (3, 3) from a (4, 4) (or (3, 4)) relative pose."""
    T = np.asarray(T_0to1, dtype=np.float64)
    return skew(T[:3, 3]) @ T[:3, :3]


def symmetric_epipolar_distance(
    kpts0: np.ndarray, kpts1: np.ndarray, T_0to1: np.ndarray, K0: np.ndarray, K1: np.ndarray
) -> np.ndarray:
    """Squared symmetric epipolar distance (N,) in normalised coordinates (LoFTR's metric).

    kpts0, kpts1: (N, 2) pixels; T_0to1: (4, 4) ground truth; K0, K1: (3, 3).
    ``d = (p1' E p0)^2 * (1/((E p0)_x^2 + (E p0)_y^2) + 1/((E' p1)_x^2 + (E' p1)_y^2))``.
    """
    n0 = normalize_keypoints(kpts0, K0)
    n1 = normalize_keypoints(kpts1, K1)
    p0 = np.concatenate([n0, np.ones((len(n0), 1))], axis=1)
    p1 = np.concatenate([n1, np.ones((len(n1), 1))], axis=1)
    E = essential_from_pose(T_0to1)
    Ep0 = p0 @ E.T
    Etp1 = p1 @ E
    num = np.sum(p1 * Ep0, axis=1) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        d = num * (1.0 / (Ep0[:, 0] ** 2 + Ep0[:, 1] ** 2) + 1.0 / (Etp1[:, 0] ** 2 + Etp1[:, 1] ** 2))
    return np.nan_to_num(d, nan=np.inf)


def warp_points_homography(points: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Apply a (3, 3) homography to (N, 2) points; points mapping to infinity come back as inf."""
    pts = _as_points(points, "points")
    homog = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ np.asarray(H, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        out = homog[:, :2] / homog[:, 2:3]
    return np.where(np.isfinite(out), out, np.inf)


def image_corners(width: int, height: int) -> np.ndarray:
    """The four corner pixel centres (4, 2): (0,0), (w-1,0), (w-1,h-1), (0,h-1)."""
    return np.array(
        [[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], dtype=np.float64
    )


def homography_corner_error(H_est: np.ndarray, H_gt: np.ndarray, width: int, height: int) -> float:
    """Mean L2 distance (px) between the image-0 corners warped by H_est and by H_gt.

    width, height: size of image 0 (whose corners are warped).
    """
    corners = image_corners(width, height)
    d = np.linalg.norm(warp_points_homography(corners, H_est) - warp_points_homography(corners, H_gt), axis=1)
    return float(np.mean(d))


def scale_homography(H: np.ndarray, scale0: Sequence[float], scale1: Sequence[float]) -> np.ndarray:
    """Re-express H (image0 -> image1 pixels) for resized images.

    scale0, scale1: (sx, sy) with ``new_px = old_px * s`` for image 0 / image 1.
    Returns ``S1 @ H @ S0^-1``.
    """
    S0 = np.diag([scale0[0], scale0[1], 1.0])
    S1 = np.diag([scale1[0], scale1[1], 1.0])
    return S1 @ np.asarray(H, np.float64) @ np.linalg.inv(S0)


def quaternion_to_rotation(q: Sequence[float]) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> rotation matrix (3, 3). The input is normalised first."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion (4,) (x, y, z, w) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q_arr = np.asarray(q)
    q_arr /= np.linalg.norm(q_arr)
    return -q_arr if q_arr[3] < 0 else q_arr


def make_se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3, 3) rotation and (3,) translation -> (4, 4) homogeneous transform."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform, computed as [R' | -R' t]."""
    T = np.asarray(T, dtype=np.float64)
    R = T[:3, :3]
    return make_se3(R.T, -R.T @ T[:3, 3])


def se3_compose(T_b_from_a: np.ndarray, T_a_from_x: np.ndarray) -> np.ndarray:
    """Composition (4, 4) ``T_b_from_x = T_b_from_a @ T_a_from_x``."""
    return np.asarray(T_b_from_a, np.float64) @ np.asarray(T_a_from_x, np.float64)
