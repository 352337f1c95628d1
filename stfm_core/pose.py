"""Relative pose with a covariance derived from the residuals: the one home of pose estimation
for the ROS pair pipeline, the front end and the covariance evaluation (numpy + OpenCV, no torch).

Convention as `stfm_core.geometry`: ``T_0to1`` maps camera-0 to camera-1 coordinates,
``X1 = R X0 + t``; keypoints are undistorted pixels (`stfm_core.camera` undistorts raw ones).

Covariance model (what ``EstimatedPose.covariance`` means):
    * The pose is refined by Gauss-Newton on the inliers (Sampson errors for the essential
      matrix, reprojection errors for PnP); J (n, p) is the residual Jacobian in pixels.
    * The matcher's error per match has an independent part, of variance sigma^2 estimated from
      the inlier residuals (median-based, floored at MIN_PIXEL_STD), and a part shared by the
      matches of one small region (its errors come from the same texture and the same coarse
      features): the matches are binned into cells of 1/SHARED_ERROR_CELLS of their extent
      (16 px at 640 px, two of the matcher's coarse cells: on held-out synthetic ground truth the
      match errors correlate at 0.26 below 9 px, 0.09 at 9-17 px and < 0.02 beyond), and each
      cell's matches share an error of std c. The shared part averages out over cells, not over
      matches: with H = J^T J and S_b the sum of the Jacobian rows of cell b, the parameter
      covariance is ``sigma^2 H^-1 + c^2 H^-1 (sum_b S_b^T S_b) H^-1``.
    * c is calibrated per residual type, because the two measure the match error differently (a
      Sampson error is its 1-D component across the epipolar line, a reprojection error both
      components): SYSTEMATIC_SAMPSON_STD for the essential matrix, SYSTEMATIC_PIXEL_STD for
      reprojections (PnP, rotation only). Both are fitted by `scripts/eval_covariance.py
      --calibrate` on held-out synthetic pairs at 640x480, the resolution users run, and never on
      the real sets. They are effective values, not measured match errors (those are ~1 px per
      axis on that ground truth, about twice what the inlier residuals show, since RANSAC keeps
      the matches with small residuals): the pose errors are larger than the inlier residuals
      explain, and c is what makes them calibrated on the synthetic pairs, so it also carries
      error sources the model does not name.
    * Both constants and MIN_PIXEL_STD are errors of the matcher at its calibration (a 640x480
      image matched at its own size). An image the matcher downscales (1280x960 matched at
      640x480: 2 image pixels per matcher pixel, `stfm_core.matchers.matcher_pixel_scale`) has
      larger errors in image pixels, but less than 2x larger: the downscaled image is cleaner (each
      of its pixels averages several), so the matcher localises better in its own pixels. Every
      function here takes ``error_scale``, which multiplies the three (1: as calibrated);
      `pixel_error_scale` gives it for a pixel scale, ``pixel_scale ** ERROR_SCALE_EXPONENT``.
    * Published as ROS reads PoseWithCovariance: (x, y, z, rot x, rot y, rot z) of the pose of
      camera 1 in camera 0's frame, position and rotation perturbations about camera 0's axes.
    * Essential matrix (no depth): the translation is a unit direction. Its 3x3 block is the
      2-DOF covariance of the direction across it (radians^2 ~ unit-vector^2) plus
      UNOBSERVED_VARIANCE along it: the magnitude is unknown, not "1 m, uncertain".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import cv2
import numpy as np

from stfm_core.geometry import (
    RelativePose,
    estimate_pose_pnp,
    estimate_relative_pose,
    make_se3,
    normalize_keypoints,
    project,
    se3_inverse,
    skew,
)

__all__ = [
    "EstimatedPose",
    "UNOBSERVED_VARIANCE",
    "SYSTEMATIC_PIXEL_STD",
    "SYSTEMATIC_SAMPSON_STD",
    "MIN_PIXEL_STD",
    "ERROR_SCALE_EXPONENT",
    "pixel_error_scale",
    "essential_pose",
    "pnp_pose",
    "pnp_covariance",
    "refine_essential",
    "sampson_residuals",
    "essential_covariance",
    "reprojection_covariance",
    "rotation_covariance",
    "covariance_in_parent_axes",
    "direction_basis",
    "magnitude_unknown",
    "mark_magnitude_unknown",
    "so3_exp",
    "so3_log",
    "pixel_variance",
    "parameter_covariance",
    "numeric_jacobian",
    "projection_jacobian",
    "reprojection_jacobian",
]

# Variance (squared units) of pose components the measurements do not determine at all: large
# enough that any fusion ignores them, finite for ROS messages.
UNOBSERVED_VARIANCE = 1e6
# It is also the variance added along the translation direction of a unit-translation pose (its
# magnitude is not observed).
# px; floor on the independent noise estimate (exact synthetic matches would give 0).
MIN_PIXEL_STD = 0.25
# px; error shared by the matches of one cell (see the module docstring), for reprojection and
# for Sampson residuals. Calibrated on held-out synthetic pairs at 640x480 with
# scripts/eval_covariance.py --calibrate, for the embedded student (they are the matcher's
# error, so they move with its weights: recalibrate after promoting new ones); never on the real sets.
SYSTEMATIC_PIXEL_STD = 1.87
SYSTEMATIC_SAMPSON_STD = 2.58
# How the matcher's errors in image pixels grow with the image pixels per matcher pixel p: as
# p ** 0.5. Fitted on the held-out synthetic pairs rendered at 1280x960 (p = 2) with the constants
# above, scripts/eval_covariance.py --sets synthetic,synthetic1280 (median |error| / sigma with p ** 1:
# 0.37-0.51, too wide; with p ** 0: 0.74-1.02, too tight); checked on KITTI (p = 1.23).
ERROR_SCALE_EXPONENT = 0.5
# Cells per side of the matches' extent over which the shared error is binned.
SHARED_ERROR_CELLS = 40
# A chi-square with 1 / 2 degrees of freedom has median 0.4549 / 2 ln 2: median(r^2) divided by
# it estimates the per-axis pixel variance robustly (outliers left by RANSAC barely move it).
MEDIAN_CHI2_1 = 0.454936
MEDIAN_CHI2_2 = 2.0 * np.log(2.0)
GAUSS_NEWTON_ITERATIONS = 10


@dataclass(frozen=True)
class EstimatedPose:
    """A relative pose and its covariance.

    relative: ``T_0to1`` (R, t, inliers (N,) bool over the input matches); t is a unit vector
    when ``metric`` is False, metres (or the depth's unit) when True. covariance: (6, 6), see the
    module docstring (pose of camera 1 in camera 0's frame, camera 0's axes).
    residual_std_px: the independent per-match noise estimated from the inliers (pixels).
    """

    relative: RelativePose
    metric: bool
    covariance: np.ndarray
    residual_std_px: float

    @property
    def T_1in0(self) -> np.ndarray:
        """(4, 4) pose of camera 1 in camera 0's frame (maps camera-1 points to camera-0 points)."""
        return se3_inverse(self.relative.T_0to1)

    @property
    def num_inliers(self) -> int:
        return self.relative.num_inliers


# ------------------------------------------------------------------------------ noise model

def pixel_error_scale(pixel_scale: float) -> float:
    """The ``error_scale`` of this module's functions for an image with ``pixel_scale`` (>= 1) image
    pixels per pixel of the matcher's working resolution (module docstring)."""
    return float(pixel_scale) ** ERROR_SCALE_EXPONENT


def pixel_variance(residuals: np.ndarray, error_scale: float = 1.0) -> float:
    """Per-axis pixel variance from residuals: (M,) scalar (1-D, e.g. Sampson) or (M, 2)
    (reprojection), robust (median-based), at least (MIN_PIXEL_STD * error_scale)^2."""
    r = np.asarray(residuals, np.float64)
    floor = (MIN_PIXEL_STD * error_scale) ** 2
    if r.size == 0:
        return floor
    if r.ndim == 1:
        variance = float(np.median(r**2) / MEDIAN_CHI2_1)
    else:
        variance = float(np.median(np.sum(r**2, axis=1)) / MEDIAN_CHI2_2)
    return max(variance, floor)


def parameter_covariance(J: np.ndarray, keypoints: np.ndarray, variance: float,
                         systematic_std: float | np.ndarray) -> np.ndarray:
    """(p, p) covariance of the parameters of a least-squares fit under the noise model of the
    module docstring.

    J: residual Jacobian, (M, p) for scalar residuals (Sampson) or (M, k, p) for k-vector ones
    (reprojection); keypoints: (M, 2) pixel position of each residual (binned into the cells of
    the shared error); variance: independent per-axis pixel variance; systematic_std: the shared
    error per cell, px (SYSTEMATIC_SAMPSON_STD or SYSTEMATIC_PIXEL_STD), or (M,) one per residual
    for a fit that mixes the two.
    """
    J = np.asarray(J, np.float64)
    rows = J if J.ndim == 3 else J[:, None, :]
    covariance = _inverse_information(np.einsum("mki,mkj->ij", rows, rows))
    shared_std = np.broadcast_to(np.asarray(systematic_std, np.float64), (len(rows),))
    if not np.any(shared_std) or len(rows) == 0 or np.any(np.diag(covariance) >= UNOBSERVED_VARIANCE):
        return covariance * variance
    k = np.asarray(keypoints, np.float64)
    cell = max(float(np.ptp(k[:, 0])), float(np.ptp(k[:, 1])), 1e-9) / SHARED_ERROR_CELLS
    ix = np.floor((k - k.min(axis=0)) / cell).astype(np.int64)
    _, cell_of = np.unique(ix[:, 0] * (SHARED_ERROR_CELLS + 1) + ix[:, 1], return_inverse=True)
    sums = np.zeros((int(cell_of.max()) + 1, *rows.shape[1:]))
    np.add.at(sums, cell_of.ravel(), rows * shared_std[:, None, None])
    shared = covariance @ np.einsum("bki,bkj->ij", sums, sums) @ covariance
    out = variance * covariance + shared
    return np.clip(0.5 * (out + out.T), -UNOBSERVED_VARIANCE, UNOBSERVED_VARIANCE)


def _inverse_information(information: np.ndarray) -> np.ndarray:
    """Covariance from an information matrix; UNOBSERVED_VARIANCE on the diagonal where it is
    singular, and every entry capped at UNOBSERVED_VARIANCE."""
    try:
        covariance = np.linalg.inv(information)
    except np.linalg.LinAlgError:
        return np.diag(np.full(len(information), UNOBSERVED_VARIANCE))
    covariance = 0.5 * (covariance + covariance.T)
    if not np.all(np.isfinite(covariance)) or np.any(np.diag(covariance) <= 0):
        return np.diag(np.full(len(information), UNOBSERVED_VARIANCE))
    return np.clip(covariance, -UNOBSERVED_VARIANCE, UNOBSERVED_VARIANCE)


def numeric_jacobian(f: Callable[[np.ndarray], np.ndarray], dim: int, step: float = 1e-6) -> np.ndarray:
    """(M, dim) central-difference Jacobian of f: (dim,) -> (M,) at 0 (step in f's input units)."""
    columns = []
    for i in range(dim):
        d = np.zeros(dim)
        d[i] = step
        columns.append((f(d) - f(-d)) / (2 * step))
    return np.stack(columns, axis=1)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) of a rotation vector (3,) (Rodrigues), exact down to zero angle."""
    w = np.asarray(w, np.float64)
    angle = float(np.linalg.norm(w))
    W = skew(w)
    if angle < 1e-8:
        return np.eye(3) + W + 0.5 * W @ W
    return np.eye(3) + np.sin(angle) / angle * W + (1 - np.cos(angle)) / angle**2 * W @ W


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) of a rotation (3, 3) within 180 deg. Unlike ``cv2.Rodrigues``, which
    rounds angles below ~1e-5 rad to zero, exact for the tiny steps of numeric Jacobians."""
    R = np.asarray(R, np.float64)
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-6:
        return v
    if np.pi - angle < 1e-4:  # near 180 deg the antisymmetric part vanishes; fall back to OpenCV
        return cv2.Rodrigues(R)[0].ravel()
    return v * angle / np.sin(angle)


def direction_basis(direction: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane perpendicular to a (3,) vector."""
    d = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    _, _, Vt = np.linalg.svd(d[None])
    return Vt[1:].T


# ------------------------------------------------------------------------------ essential matrix

def sampson_residuals(kpts0: np.ndarray, kpts1: np.ndarray, R: np.ndarray, t: np.ndarray, K0: np.ndarray,
                      K1: np.ndarray) -> np.ndarray:
    """(N,) signed Sampson errors in pixels of the pose (R, t) for pixel matches (N, 2), (N, 2).

    With F = K1^-T [t]x R K0^-1: ``x1' F x0 / sqrt((F x0)_1^2 + (F x0)_2^2 + (F' x1)_1^2 +
    (F' x1)_2^2)``, the first-order distance of the match to the epipolar geometry in the joint
    (x0, y0, x1, y1) space: for independent noise of sigma px per coordinate it has std sigma.
    """
    F = np.linalg.inv(K1).T @ skew(t) @ R @ np.linalg.inv(K0)
    x0 = np.concatenate([kpts0, np.ones((len(kpts0), 1))], axis=1)
    x1 = np.concatenate([kpts1, np.ones((len(kpts1), 1))], axis=1)
    Fx0 = x0 @ F.T
    Ftx1 = x1 @ F
    num = np.sum(x1 * Fx0, axis=1)
    den = np.sqrt(Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2)
    return num / np.maximum(den, 1e-300)


def _essential_perturbed(R: np.ndarray, t: np.ndarray, B: np.ndarray,
                         theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) moved by theta (5,): ``R exp([theta[:3]]x)``, ``normalize(t + B theta[3:])``."""
    R_new = R @ so3_exp(theta[:3])
    t_new = t + B @ theta[3:]
    return R_new, t_new / np.linalg.norm(t_new)


def refine_essential(kpts0: np.ndarray, kpts1: np.ndarray, R: np.ndarray, t: np.ndarray, K0: np.ndarray,
                     K1: np.ndarray, iterations: int = GAUSS_NEWTON_ITERATIONS) -> tuple[np.ndarray, np.ndarray]:
    """(R, unit t) minimising the squared Sampson errors of the (inlier) matches (N, 2), (N, 2),
    by damped Gauss-Newton on the 5-DOF manifold, from the RANSAC estimate (R, t). A step is taken
    only if it lowers the cost, so the result is never worse than the start."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64) / np.linalg.norm(t)
    cost = float(np.sum(sampson_residuals(kpts0, kpts1, R, t, K0, K1) ** 2))
    damping = 1e-3
    for _ in range(iterations):
        B = direction_basis(t)
        r = sampson_residuals(kpts0, kpts1, R, t, K0, K1)

        def perturbed(theta: np.ndarray, R: np.ndarray = R, t: np.ndarray = t, B: np.ndarray = B) -> np.ndarray:
            return sampson_residuals(kpts0, kpts1, *_essential_perturbed(R, t, B, theta), K0, K1)

        J = numeric_jacobian(perturbed, 5)
        H, g = J.T @ J, J.T @ r
        improved = False
        for _ in range(8):
            try:
                step = -np.linalg.solve(H + damping * np.diag(np.diag(H) + 1e-12), g)
            except np.linalg.LinAlgError:
                break
            R_new, t_new = _essential_perturbed(R, t, B, step)
            new_cost = float(np.sum(sampson_residuals(kpts0, kpts1, R_new, t_new, K0, K1) ** 2))
            if new_cost < cost:
                R, t, cost, damping, improved = R_new, t_new, new_cost, damping * 0.3, True
                break
            damping *= 10.0
        if not improved or np.linalg.norm(step) < 1e-10:
            break
    return R, t


def essential_covariance(kpts0: np.ndarray, kpts1: np.ndarray, R: np.ndarray, t: np.ndarray, K0: np.ndarray,
                         K1: np.ndarray, error_scale: float = 1.0) -> tuple[np.ndarray, float]:
    """((6, 6) published covariance, residual std px) of a unit-translation pose from its inlier
    matches (N, 2), (N, 2); see the module docstring for the model, the convention and ``error_scale``."""
    B = direction_basis(t)
    residuals = sampson_residuals(kpts0, kpts1, R, t, K0, K1)
    variance = pixel_variance(residuals, error_scale)

    def perturbed(theta: np.ndarray) -> np.ndarray:
        return sampson_residuals(kpts0, kpts1, *_essential_perturbed(R, t, B, theta), K0, K1)

    J = numeric_jacobian(perturbed, 5)
    theta_covariance = parameter_covariance(J, kpts0, variance, SYSTEMATIC_SAMPSON_STD * error_scale)
    T_1in0 = se3_inverse(make_se3(R, t))

    def published(theta: np.ndarray) -> np.ndarray:
        """(6,) (position, rotation vector about camera-0 axes) of the perturbed published pose
        relative to T_1in0."""
        R_p, t_p = _essential_perturbed(R, t, B, theta)
        T = se3_inverse(make_se3(R_p, t_p))
        rotation = so3_log(T[:3, :3] @ T_1in0[:3, :3].T)
        return np.concatenate([T[:3, 3] - T_1in0[:3, 3], rotation])

    Fj = numeric_jacobian(published, 5)
    covariance = Fj @ theta_covariance @ Fj.T
    covariance = mark_magnitude_unknown(0.5 * (covariance + covariance.T), T_1in0[:3, 3])
    return covariance, float(np.sqrt(variance))


def essential_pose(kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray, thresh_px: float = 1.0,
                   confidence: float = 0.99999, error_scale: float = 1.0) -> Optional[EstimatedPose]:
    """Unit-translation pose from pixel matches (N, 2), (N, 2) (undistorted) and K0, K1 (3, 3):
    RANSAC essential matrix with the own cheirality check (`geometry.estimate_relative_pose`),
    Gauss-Newton refinement on the inlier Sampson errors, covariance (``error_scale``: module
    docstring). None when RANSAC finds no pose or fewer than 6 inliers remain."""
    rough = estimate_relative_pose(kpts0, kpts1, K0, K1, thresh_px=thresh_px, confidence=confidence)
    if rough is None or rough.num_inliers < 6:
        return None
    k0, k1 = np.asarray(kpts0, np.float64)[rough.inliers], np.asarray(kpts1, np.float64)[rough.inliers]
    R, t = refine_essential(k0, k1, rough.R, rough.t, K0, K1)
    covariance, std = essential_covariance(k0, k1, R, t, K0, K1, error_scale)
    return EstimatedPose(RelativePose(R=R, t=t, inliers=rough.inliers), metric=False, covariance=covariance,
                         residual_std_px=std)


# ------------------------------------------------------------------------------ PnP / reprojection

def projection_jacobian(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(M, 2, 3) derivative of the pixel projection at camera points (M, 3)."""
    x, y, z = points.T
    fx, fy = K[0, 0], K[1, 1]
    J = np.zeros((len(points), 2, 3))
    J[:, 0, 0] = fx / z
    J[:, 0, 2] = -fx * x / z**2
    J[:, 1, 1] = fy / z
    J[:, 1, 2] = -fy * y / z**2
    return J


def _skew_rows(points: np.ndarray) -> np.ndarray:
    """(M, 3, 3) [p]x of each of the points (M, 3)."""
    x, y, z = np.asarray(points, np.float64).T
    S = np.zeros((len(x), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -z, y, -x
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = z, -y, x
    return S


def reprojection_jacobian(points1: np.ndarray, K1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(d pixel / d point (M, 2, 3), d pixel / d xi (M, 2, 6)) at camera-1 points (M, 3) for the right
    perturbation ``T_1in0 = T_hat @ exp(xi)``, xi = (translation, rotation) in camera 1's axes: the
    points move as ``X1 = exp(-xi) X1_hat``, ``dX1/d(trans) = -I``, ``dX1/d(rot) = [X1]x``."""
    Jp = projection_jacobian(points1, K1)
    dX = np.concatenate([np.broadcast_to(-np.eye(3), (len(points1), 3, 3)), _skew_rows(points1)], axis=2)
    return Jp, Jp @ dX


def reprojection_covariance(points1: np.ndarray, pixels1: np.ndarray, K1: np.ndarray,
                            error_scale: float = 1.0) -> tuple[np.ndarray, float]:
    """((6, 6) right-perturbation covariance of T_1in0, residual std px) from reprojections.

    points1: (M, 3) the matched points in camera-1 coordinates, as the estimated pose puts them;
    pixels1: (M, 2) their observed pixels; perturbation as in `reprojection_jacobian`. The points are
    taken as exact; depth noise
    and the matcher's shared error enter through SYSTEMATIC_PIXEL_STD.
    """
    if len(points1) < 3:
        return np.diag(np.full(6, UNOBSERVED_VARIANCE)), float("nan")
    J = reprojection_jacobian(points1, K1)[1]
    variance = pixel_variance(project(points1, K1) - pixels1, error_scale)
    return parameter_covariance(J, pixels1, variance, SYSTEMATIC_PIXEL_STD * error_scale), float(np.sqrt(variance))


def rotation_covariance(rays1: np.ndarray, pixels1: np.ndarray, K1: np.ndarray, error_scale: float = 1.0) -> np.ndarray:
    """(6, 6) right-perturbation covariance of a rotation-only pose: rays1 (M, 3) the matched
    directions in camera-1 coordinates, pixels1 (M, 2). Translation: UNOBSERVED_VARIANCE."""
    covariance = np.diag(np.full(6, UNOBSERVED_VARIANCE))
    if len(rays1) < 2:
        return covariance
    J = projection_jacobian(rays1, K1) @ _skew_rows(rays1)
    variance = pixel_variance(project(rays1, K1) - pixels1, error_scale)
    covariance[3:, 3:] = parameter_covariance(J, pixels1, variance, SYSTEMATIC_PIXEL_STD * error_scale)
    return covariance


def covariance_in_parent_axes(T_parent_child: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """(6, 6) covariance of (position, rotation vector) in the parent frame's axes, the way ROS
    reads PoseWithCovariance, from a right-perturbation covariance of ``T_parent_child``.

    With ``T exp(xi)`` the position moves by ``R @ xi[:3]`` and the rotation by ``R @ xi[3:]``
    about parent axes, so the map is ``blockdiag(R, R)``.
    """
    R = np.asarray(T_parent_child, np.float64)[:3, :3]
    J = np.zeros((6, 6))
    J[:3, :3] = R
    J[3:, 3:] = R
    return J @ covariance @ J.T


def pnp_pose(kpts0: np.ndarray, kpts1: np.ndarray, depth_at_kpts0: np.ndarray, K0: np.ndarray, K1: np.ndarray,
             thresh_px: float = 2.0, confidence: float = 0.9999, error_scale: float = 1.0) -> Optional[EstimatedPose]:
    """Metric pose by PnP-RANSAC (`geometry.estimate_pose_pnp`) from matches (N, 2), (N, 2)
    (undistorted pixels) and the depth (N,) of image 0 at each match (metres; 0 / NaN = none),
    with its reprojection covariance in the published convention (``error_scale``: module docstring).
    None when PnP finds no pose."""
    relative = estimate_pose_pnp(kpts0, kpts1, None, K0, K1, thresh_px=thresh_px, confidence=confidence,
                                 depth_at_kpts0=depth_at_kpts0)
    if relative is None:
        return None
    covariance, std = pnp_covariance(relative, kpts0, kpts1, depth_at_kpts0, K0, K1, error_scale)
    return EstimatedPose(relative, metric=True, covariance=covariance, residual_std_px=std)


def pnp_covariance(relative: RelativePose, kpts0: np.ndarray, kpts1: np.ndarray, depth_at_kpts0: np.ndarray,
                   K0: np.ndarray, K1: np.ndarray, error_scale: float = 1.0) -> tuple[np.ndarray, float]:
    """((6, 6) published covariance, residual std px) of a PnP pose from its inliers among the
    matches (N, 2), (N, 2) with image-0 depths (N,)."""
    k0 = np.asarray(kpts0, np.float64)[relative.inliers]
    z = np.asarray(depth_at_kpts0, np.float64)[relative.inliers]
    rays = np.concatenate([normalize_keypoints(k0, K0), np.ones((len(k0), 1))], axis=1)
    points1 = (rays * z[:, None]) @ relative.R.T + relative.t
    right, std = reprojection_covariance(points1, np.asarray(kpts1, np.float64)[relative.inliers], K1, error_scale)
    return covariance_in_parent_axes(se3_inverse(relative.T_0to1), right), std


def mark_magnitude_unknown(covariance: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(6, 6) covariance with UNOBSERVED_VARIANCE added along the (3,) translation: the
    convention for a translation whose direction is measured but not its magnitude (a unit
    translation, a scale-free trajectory). Unchanged for a zero translation."""
    t = np.asarray(translation, np.float64)
    norm = float(np.linalg.norm(t))
    out = np.array(covariance, dtype=np.float64, copy=True)
    if norm > 0:
        out[:3, :3] += UNOBSERVED_VARIANCE * np.outer(t / norm, t / norm)
    return out


def magnitude_unknown(covariance: np.ndarray, translation: np.ndarray) -> bool:
    """Whether a published (6, 6) covariance marks the (3,) translation's magnitude as unknown
    (variance >= UNOBSERVED_VARIANCE / 2 along it): True for essential-matrix poses and for
    scale-free odometry; False for metric poses and for a zero translation."""
    t = np.asarray(translation, np.float64)
    norm = float(np.linalg.norm(t))
    if norm == 0:
        return False
    u = t / norm
    return float(u @ np.asarray(covariance)[:3, :3] @ u) >= 0.5 * UNOBSERVED_VARIANCE
