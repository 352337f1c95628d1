"""A frame's pose in its keyframe fitted on all its verified matches, each weighted by what it knows.

PnP fits the pose to the depth-backed matches alone and takes their depths as exact. In a
scale-free segment those depths were triangulated on the keyframes' own short baselines: a far
point's depth is poor, and unweighted PnP draws its translation from it (KITTI drives: 5-20 deg
translation-direction errors where the essential matrix of the same matches has 0.4). Yet every
match, with or without depth, pins the epipolar geometry exactly. The fit here is the maximum-
likelihood one under the front end's error model (`stfm_core.frontend.uncertainty`):

* a depth-backed match contributes its reprojection with covariance ``s^2 I + var_z j j^T``
  (s: pixel noise; var_z: its depth's independent variance; j: how its pixel moves with that
  depth, along the epipolar line), so a poorly known depth still counts fully across the
  epipolar line and little along it;
* a match without depth contributes its distance to the epipolar line, with variance s^2.

The fit starts from RANSAC's inliers, then verifies every match under its pose as this model
has it (a depth-backed match's reprojection within the PnP threshold up to its depth's
uncertainty; any other match, or one whose depth is off, by its epipolar distance) and fits
again: RANSAC's raw reprojection threshold drops the matches whose depth is poorest, and
those are many after a narrow baseline.

The depths' shared error (the factor ``L``) moves the estimate by ``S = P L``, ``P`` the weighted
fit's sensitivity to the depths; its covariance is the weighted information's inverse (with
the matcher's shared pixel error, `stfm_core.pose.parameter_covariance`) plus ``S S^T``.
Conventions as in `stfm_core.frontend.motion`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from stfm_core import pose
from stfm_core.frontend.uncertainty import DepthErrors, right_perturbed
from stfm_core.geometry import essential_from_pose, normalize_keypoints, project
from stfm_core.pose import (
    MEDIAN_CHI2_1,
    numeric_jacobian,
    parameter_covariance,
    pixel_variance,
    projection_jacobian,
)

__all__ = ["JointFit", "fit_on_all_matches", "epipolar_distance_px"]

# Gauss-Newton steps from the RANSAC pose (it is close: a few suffice), and the Huber threshold of
# the whitened residuals (standard deviations): RANSAC's inlier band is wide for a match whose
# reprojection is whitened by its depth, so a few outliers may remain among them
ITERATIONS = 5
HUBER = 2.0
# verify-and-fit rounds after the first fit on RANSAC's inliers: those are a start, the model's own
# verification is the end
ROUNDS = 2
# Step of the numeric Jacobian (metres / radians of the pose): far below noise, far above rounding
POSE_STEP = 1e-6


@dataclass(frozen=True)
class JointFit:
    """T_0to1: (4, 4) the fitted pose; covariance: (6, 6) of T_keyframe_camera (right perturbation,
    translation first); pixel_std: the independent per-match noise (pixels) it was weighted by;
    sensitivity: (6, r) ``S`` to the depths' shared error sources, None without carried depths;
    with_depth: (N,) bool, the depth-backed matches verified with their depth; on_line: (N,) bool,
    the matches verified by their epipolar distance alone (depth-backed ones whose depth is off
    among them: fitted as such, but not to be tracked with that depth)."""

    T_0to1: np.ndarray
    covariance: np.ndarray
    pixel_std: float
    sensitivity: Optional[np.ndarray]
    with_depth: np.ndarray
    on_line: np.ndarray


def epipolar_distance_px(kpts0: np.ndarray, kpts1: np.ndarray, T_0to1: np.ndarray, K0: np.ndarray,
                         K1: np.ndarray) -> np.ndarray:
    """(N,) signed distance (pixels) of kpts1 (N, 2) to the epipolar lines of kpts0 (N, 2) in image 1.
    The keyframe's keypoints sit on the matcher's grid, so the noise is the frame's."""
    ones = np.ones((len(kpts0), 1))
    F = np.linalg.inv(K1).T @ essential_from_pose(T_0to1) @ np.linalg.inv(K0)
    lines = np.concatenate([kpts0, ones], axis=1) @ F.T
    return np.sum(np.concatenate([kpts1, ones], axis=1) * lines, axis=1) / np.maximum(
        np.linalg.norm(lines[:, :2], axis=1), 1e-12)


class _Problem:
    """The whitened residuals of N matches under a pose: reprojections of the depth-backed ones
    (M), epipolar distances of the others (K), for the sets and noise it is built with."""

    def __init__(self, kpts0: np.ndarray, kpts1: np.ndarray, depth0: np.ndarray, variance: np.ndarray,
                 with_depth: np.ndarray, on_line: np.ndarray, K0: np.ndarray, K1: np.ndarray, s: float) -> None:
        self.rays0 = np.concatenate([normalize_keypoints(kpts0[with_depth], K0),
                                     np.ones((int(with_depth.sum()), 1))], axis=1)
        self.points0 = self.rays0 * depth0[with_depth, None]
        self.variance = variance[with_depth]
        self.observed1, self.free0, self.free1 = kpts1[with_depth], kpts0[on_line], kpts1[on_line]
        self.K0, self.K1, self.s = K0, K1, s

    @property
    def m(self) -> int:
        return len(self.points0)

    def along_depth(self, T: np.ndarray) -> np.ndarray:
        """(M, 2) d pixel / d depth of the depth-backed matches."""
        points1 = self.points0 @ T[:3, :3].T + T[:3, 3]
        return np.einsum("mij,mj->mi", projection_jacobian(points1, self.K1), self.rays0 @ T[:3, :3].T)

    def whitener(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit direction (M, 2) of along_depth, and the share (M,) of a residual along it that
        the depth's variance discounts: the covariance's inverse square root is
        ``(I - discount u u^T) / s``."""
        j = self.along_depth(T)
        length = np.linalg.norm(j, axis=1)
        s = self.s
        return j / np.maximum(length, 1e-12)[:, None], 1.0 - s / np.sqrt(s**2 + self.variance * length**2)

    def residuals(self, T: np.ndarray, whitening: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """(2 M + K,) whitened residuals: reprojections, then epipolar distances."""
        direction, discount = whitening
        r = project(self.points0 @ T[:3, :3].T + T[:3, 3], self.K1) - self.observed1
        r = (r - (discount * np.sum(r * direction, axis=1))[:, None] * direction) / self.s
        return np.concatenate([r.ravel(), epipolar_distance_px(self.free0, self.free1, T, self.K0, self.K1) / self.s])

    def sizes(self, r: np.ndarray) -> np.ndarray:
        """(M + K,) whitened residual size of each match."""
        m = self.m
        return np.concatenate([np.linalg.norm(r[:2 * m].reshape(-1, 2), axis=1), np.abs(r[2 * m:])])

    def huber_weights(self, r: np.ndarray) -> np.ndarray:
        """(2 M + K,) IRLS weights, one per match (a reprojection's two rows share theirs)."""
        w = np.minimum(1.0, HUBER / np.maximum(self.sizes(r), 1e-12))
        return np.concatenate([np.repeat(w[:self.m], 2), w[self.m:]])

    def cost(self, r: np.ndarray) -> float:
        a = self.sizes(r)
        return float(np.sum(np.where(a <= HUBER, 0.5 * a**2, HUBER * (a - 0.5 * HUBER))))

    def jacobian(self, T: np.ndarray, whitening: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """(2 M + K, 6) of the residuals in the right perturbation of T's inverse, the whitening held."""
        return numeric_jacobian(lambda delta: self.residuals(right_perturbed(T, delta), whitening), 6, POSE_STEP)

    def solve(self, T: np.ndarray) -> np.ndarray:
        """The pose (4, 4) of least Huber cost, by Gauss-Newton from T."""
        T = np.array(T, np.float64, copy=True)
        whitening = self.whitener(T)
        for _ in range(ITERATIONS):
            r = self.residuals(T, whitening)
            J = self.jacobian(T, whitening)
            weighted = J * self.huber_weights(r)[:, None]
            try:
                step = -np.linalg.solve(weighted.T @ J, weighted.T @ r)
            except np.linalg.LinAlgError:
                break
            candidate = right_perturbed(T, step)
            if not self.cost(self.residuals(candidate, whitening)) < self.cost(r):
                break
            T = candidate
            whitening = self.whitener(T)
        return T

    def covariance(self, T: np.ndarray, factor: Optional[np.ndarray],
                   error_scale: float) -> tuple[np.ndarray, Optional[np.ndarray]]:
        """(covariance (6, 6), sensitivity (6, r) or None) at T; factor: (M, r) the depths' shared
        error; error_scale: the matcher's errors relative to their calibration (`stfm_core.pose`)."""
        whitening = self.whitener(T)
        J = self.jacobian(T, whitening)
        m, s = self.m, self.s
        rows = np.zeros((m + len(self.free0), 2, 6))
        rows[:m] = J[:2 * m].reshape(m, 2, 6)
        rows[m:, 0] = J[2 * m:]
        # rows in pixels of noise s: the independent part is (J^T J)^-1 s^2, the shared one in pixels,
        # of the model's std per residual type (`stfm_core.pose`): reprojections, then epipolar
        # distances (1-D across the line, as a Sampson error); read at call time: one home
        shared_std = error_scale * np.concatenate([np.full(m, pose.SYSTEMATIC_PIXEL_STD),
                                                   np.full(len(self.free0), pose.SYSTEMATIC_SAMPSON_STD)])
        covariance = parameter_covariance(s * rows, np.concatenate([self.observed1, self.free1]), s**2,
                                         shared_std)
        if factor is None or m < 3:
            return covariance, None
        z_rows = (1.0 - whitening[1])[:, None] * self.along_depth(T) / s  # (M, 2) d whitened residual / d depth
        try:
            H_inv = np.linalg.inv(np.einsum("mki,mkj->ij", rows, rows))
        except np.linalg.LinAlgError:
            return covariance, None
        P = H_inv @ np.einsum("mki,mk->im", rows[:m], z_rows)  # (6, M): xi = P e_z
        sensitivity = P @ factor
        return covariance + sensitivity @ sensitivity.T, sensitivity


def fit_on_all_matches(T_0to1: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray, depth0: np.ndarray,
                       start: np.ndarray, K0: np.ndarray, K1: np.ndarray, depth_errors: Optional[DepthErrors],
                       reprojection_px: float, epipolar_px: float, error_scale: float = 1.0) -> JointFit:
    """Refine the RANSAC PnP pose T_0to1 (4, 4) on N matches (module docstring).

    kpts0, kpts1: (N, 2) pixels; depth0: (N,) keyframe depth at kpts0 (NaN / <= 0: none); start:
    (N,) bool, RANSAC's verified matches; depth_errors: of depth0 (None: all exact, e.g. sensor
    depth); reprojection_px, epipolar_px: the verification thresholds (whitened reprojection of a
    depth-backed match, epipolar distance of any other); error_scale: the matcher's errors
    relative to their calibration (noise floor and shared error, `stfm_core.pose.pixel_error_scale`).
    """
    backed = np.isfinite(depth0) & (depth0 > 0)
    variance = np.zeros(len(kpts0)) if depth_errors is None else np.asarray(depth_errors.variance, np.float64)

    def fit(with_depth: np.ndarray, on_line: np.ndarray, T: np.ndarray) -> tuple[_Problem, np.ndarray]:
        used = with_depth | on_line
        # The pixel noise from the epipolar distances: unlike reprojections, they hold no depth errors.
        s = float(np.sqrt(pixel_variance(epipolar_distance_px(kpts0[used], kpts1[used], T, K0, K1), error_scale)))
        problem = _Problem(kpts0, kpts1, depth0, variance, with_depth, on_line, K0, K1, s)
        return problem, problem.solve(T)

    def verify(T: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
        everyone = _Problem(kpts0, kpts1, depth0, variance, backed, ~backed, K0, K1, s)
        sizes = everyone.sizes(everyone.residuals(T, everyone.whitener(T))) * s  # px, a depth's share discounted
        with_depth = np.zeros(len(kpts0), bool)
        with_depth[backed] = sizes[:everyone.m] <= reprojection_px
        return with_depth, ~with_depth & (np.abs(epipolar_distance_px(kpts0, kpts1, T, K0, K1)) <= epipolar_px)

    problem, T = fit(start & backed, start & ~backed, np.array(T_0to1, np.float64, copy=True))
    for _ in range(ROUNDS):
        with_depth, on_line = verify(T, problem.s)
        problem, T = fit(with_depth, on_line, T)
    s = problem.s
    # What the fit's own residuals say of the noise (each whitened component N(0, 1) if the model
    # holds): more, and the covariance grows with it -- depth errors the model does not know of
    # (a carried track's depth read a few pixels off its point) -- never less than the pixel noise.
    components = problem.residuals(T, problem.whitener(T))
    excess = float(np.sqrt(np.median(components**2) / MEDIAN_CHI2_1)) if len(components) else 1.0
    s_fit = s * max(1.0, excess)
    problem = _Problem(kpts0, kpts1, depth0, variance, with_depth, on_line, K0, K1, s_fit)
    factor = None if depth_errors is None else depth_errors.factor[with_depth]
    covariance, sensitivity = problem.covariance(T, factor, error_scale)
    return JointFit(T, 0.5 * (covariance + covariance.T), s_fit, sensitivity, with_depth, on_line)
