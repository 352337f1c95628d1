"""Pose of a frame relative to its keyframe from matches: PnP, essential matrix or rotation only.

Convention as in `stfm_core.geometry`: ``T_0to1`` maps keyframe (0) coordinates to frame (1)
coordinates, ``X1 = R @ X0 + t``. Covariances are of the frame's pose in the keyframe,
``T_keyframe_camera = inv(T_0to1)``, under a right perturbation ``T_hat @ exp(xi)`` with
``xi = (translation, rotation)`` in the frame's camera axes. What uncertain (triangulated)
keyframe depths add to a PnP covariance: `stfm_core.frontend.uncertainty`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from stfm_core.frontend.config import FrontEndConfig
from stfm_core.frontend.joint_fit import fit_on_all_matches
from stfm_core.frontend.types import UNOBSERVED_VARIANCE, TrackingStatus
from stfm_core.frontend.uncertainty import DepthErrors
from stfm_core.geometry import (
    RelativePose,
    backproject,
    estimate_pose_pnp,
    make_se3,
    normalize_keypoints,
    project,
    rotation_angle_deg,
    symmetric_epipolar_distance,
)
from stfm_core.pose import (
    EstimatedPose,
    covariance_in_parent_axes,
    essential_pose,
    mark_magnitude_unknown,
    pixel_variance,
    rotation_covariance,
)

__all__ = ["MotionEstimate", "estimate_motion", "covariance_in_parent_axes", "published_covariance", "backproject",
           "project", "triangulate", "transfer_offsets", "fit_rotation", "rotation_parallax"]

MAX_ROTATION_DISAGREEMENT_DEG = 5.0
# Depth-backed inliers needed to scale a two-view pose on a keyframe with depth (fewer than PnP needs:
# a scale is one number, its median robust with a handful)
MIN_SCALE_POINTS = 5


@dataclass(frozen=True)
class MotionEstimate:
    """The outcome of `estimate_motion` for N matches.

    T_0to1: (4, 4); inliers: (N,) bool; covariance: (6, 6), see the module docstring;
    translation_observed: False when only the rotation is determined (the translation is zero
    and its variance ``UNOBSERVED_VARIANCE``); parallax_px: median rotation-compensated parallax
    of the matches (pixels); pixel_std: the independent per-match noise of the fit (pixels);
    sensitivity: (6, r) ``S`` of `stfm_core.frontend.uncertainty`, how the pose error follows the
    shared error sources of the keyframe's depths; None: it does not (no PnP on carried depths).
    """

    status: TrackingStatus
    T_0to1: np.ndarray
    inliers: np.ndarray
    covariance: np.ndarray
    translation_observed: bool
    parallax_px: float
    pixel_std: float
    sensitivity: Optional[np.ndarray] = None
    # the keyframe's depth-backed matches run out (PnP verified fewer than keyframe_min_inliers, or a
    # two-view pose was scaled by the few left): the frame must become the keyframe while its tracks
    # can still be given depths, or every later frame would end the same way (rotation only)
    needs_keyframe: bool = False

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def rotation_parallax(kpts0: np.ndarray, kpts1: np.ndarray, R: np.ndarray, K0: np.ndarray,
                      K1: np.ndarray) -> np.ndarray:
    """(N,) pixel distance between kpts1 and kpts0 rotated into view 1 (the parallax that only a
    translation can cause)."""
    rays = np.concatenate([normalize_keypoints(kpts0, K0), np.ones((len(kpts0), 1))], axis=1)
    return np.linalg.norm(project(rays @ R.T, K1) - kpts1, axis=1)


def fit_rotation(kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray, thresh_px: float,
                 confidence: float) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Rotation-only motion (R (3, 3), inliers (N,) bool), or None.

    Under pure rotation normalised points map by the homography R; RANSAC fits a homography in
    normalised coordinates, and the nearest rotation to it (SVD) is taken.
    """
    n0, n1 = normalize_keypoints(kpts0, K0), normalize_keypoints(kpts1, K1)
    thresh = thresh_px / np.mean([K1[0, 0], K1[1, 1]])
    H, mask = cv2.findHomography(n0, n1, cv2.RANSAC, thresh, confidence=confidence)
    if H is None or mask is None:
        return None
    if np.linalg.det(H) < 0:  # H is known up to scale, sign included
        H = -H
    U, _, Vt = np.linalg.svd(H)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    inliers = rotation_parallax(kpts0, kpts1, R, K0, K1) <= thresh_px
    return R, inliers


def epipolar_inliers(kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray, thresh_px: float,
                     confidence: float) -> np.ndarray:
    """(N,) bool: the matches consistent with the RANSAC essential matrix.

    Unlike ``estimate_relative_pose(...).inliers`` this skips the chirality test, which picks a
    translation at random when there is hardly any: at low parallax it rejects good matches.
    """
    n0, n1 = normalize_keypoints(kpts0, K0), normalize_keypoints(kpts1, K1)
    thresh = thresh_px / np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    try:
        E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), threshold=thresh, prob=confidence, method=cv2.RANSAC)
    except cv2.error:  # degenerate samples (callers remove duplicate points, not all collinear sets)
        return np.zeros(len(kpts0), bool)
    if E is None or mask is None:
        return np.zeros(len(kpts0), bool)
    return mask.ravel() > 0


def transfer_offsets(offsets: np.ndarray, kpts0: np.ndarray, R: np.ndarray, K0: np.ndarray,
                     K1: np.ndarray) -> np.ndarray:
    """Small image-0 displacements (N, 2) at kpts0 (N, 2) carried into image 1 (N, 2).

    Uses the local derivative of the rotation's homography ``K1 R K0^-1``; what the translation
    adds is second order in the (few-pixel) offsets.
    """
    H = K1 @ R @ np.linalg.inv(K0)
    x = np.concatenate([kpts0, np.ones((len(kpts0), 1))], axis=1) @ H.T
    uv = x[:, :2] / x[:, 2:3]
    J = (H[None, :2, :2] - uv[:, :, None] * H[None, 2:3, :2]) / x[:, 2, None, None]  # (N, 2, 2)
    return np.einsum("nij,nj->ni", J, offsets)


def triangulate(kpts0: np.ndarray, kpts1: np.ndarray, T_0to1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                min_angle_deg: float) -> np.ndarray:
    """Points (N, 3) in camera-0 coordinates by linear triangulation; NaN rows where a point lies
    behind a camera or its rays meet at less than ``min_angle_deg``."""
    n0, n1 = normalize_keypoints(kpts0, K0), normalize_keypoints(kpts1, K1)
    P0 = np.eye(3, 4)
    P1 = np.asarray(T_0to1, np.float64)[:3]
    homog = cv2.triangulatePoints(P0, P1, n0.T, n1.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        X0 = (homog[:3] / homog[3]).T
    X1 = X0 @ P1[:, :3].T + P1[:, 3]
    centre1 = -P1[:, :3].T @ P1[:, 3]  # camera-1 centre in camera-0 coordinates
    ray0, ray1 = X0, X0 - centre1
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.sum(ray0 * ray1, axis=1) / (np.linalg.norm(ray0, axis=1) * np.linalg.norm(ray1, axis=1))
    angle = np.rad2deg(np.arccos(np.clip(cos, -1.0, 1.0)))
    ok = (X0[:, 2] > 0) & (X1[:, 2] > 0) & (angle >= min_angle_deg) & np.isfinite(X0).all(axis=1)
    X0[~ok] = np.nan
    return X0


def published_covariance(T_parent_child: np.ndarray, covariance: np.ndarray, metric_scale: bool) -> np.ndarray:
    """The (6, 6) covariance of a front-end pose as ROS messages carry it: about the parent's axes
    (`covariance_in_parent_axes`) and, for a scale-free segment (``metric_scale`` False), with
    UNOBSERVED_VARIANCE added along the position (`stfm_core.pose.mark_magnitude_unknown`):
    the trajectory's shape is measured, its size in metres is not. Test with
    `stfm_core.pose.magnitude_unknown(covariance, position)`."""
    published = covariance_in_parent_axes(T_parent_child, covariance)
    if metric_scale:
        return published
    return mark_magnitude_unknown(published, np.asarray(T_parent_child, np.float64)[:3, 3])


def _sparse_depth(kpts0: np.ndarray, depth0: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A depth image of ``shape`` holding depth0 (N,) at the rounded kpts0 (N, 2), 0 elsewhere.

    `estimate_pose_pnp` samples image-0 depth at the nearest pixel; the keyframe depth of a track
    may come from the sensor or from an earlier keyframe, so it is written where PnP will look.
    Written in input order: when two keypoints round to one pixel the later one's depth is used
    for both (callers pass matches sorted by ascending confidence).
    """
    image = np.zeros(shape, np.float32)
    known = np.isfinite(depth0) & (depth0 > 0)
    xi = np.clip(np.round(kpts0[known, 0]).astype(np.int64), 0, shape[1] - 1)
    yi = np.clip(np.round(kpts0[known, 1]).astype(np.int64), 0, shape[0] - 1)
    image[yi, xi] = depth0[known]
    return image


def _inlier_status(num_inliers: int, config: FrontEndConfig) -> TrackingStatus:
    return TrackingStatus.VALID if num_inliers >= config.min_inliers else TrackingStatus.FEW_MATCHES


def estimate_motion(kpts0: np.ndarray, kpts1: np.ndarray, depth0: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                    image0_shape: tuple[int, int], keyframe_has_depth: bool, config: FrontEndConfig,
                    depth_errors: Optional[DepthErrors] = None, error_scale: float = 1.0) -> Optional[MotionEstimate]:
    """The frame's motion from N keyframe->frame matches, or None when tracking is lost.

    kpts0, kpts1: (N, 2) pixels (sorted by ascending confidence); depth0: (N,) keyframe depth at
    kpts0, NaN unknown; image0_shape: keyframe (H, W); keyframe_has_depth: whether the keyframe
    knows any depth (then a two-view translation would be in a different, unknown scale);
    depth_errors: how uncertain depth0 is (None: exact, as sensor depth is taken); error_scale:
    the matcher's errors relative to their calibration, for every covariance
    (`stfm_core.pose.pixel_error_scale`; ``config`` is already in image pixels).

    * >= ``min_pnp_points`` depth-backed matches: PnP RANSAC (metric, or in the segment's unit),
      then fitted on every match it verifies, each weighted by what it knows
      (`stfm_core.frontend.joint_fit`: a depth-backed match by its reprojection up to its depth's
      uncertainty, any other by its epipolar distance); its covariance includes what the depth
      errors add (`stfm_core.frontend.uncertainty`); it asks for a new keyframe when fewer than
      ``keyframe_min_inliers`` of its inliers have a depth.
    * else, median parallax < ``min_parallax_px`` and the essential matrix's translation direction
      not known to ``max_direction_std_deg`` (`_direction_known`): rotation only (LOW_PARALLAX).
    * else the essential matrix: on a keyframe without any depth (a segment that has not
      initialised) its unit translation defines the segment's unit, if VALID; on a keyframe with
      depth, a VALID pose is scaled by the depth-backed inliers left (at least
      ``MIN_SCALE_POINTS``; `_scaled_two_view`) and asks for a new keyframe; otherwise only its
      rotation is used (FEW_MATCHES).
    """
    num_depth = int(np.sum(np.isfinite(depth0) & (depth0 > 0)))
    if num_depth >= config.min_pnp_points:
        pose = estimate_pose_pnp(kpts0, kpts1, _sparse_depth(kpts0, depth0, image0_shape), K0, K1,
                                 thresh_px=config.pnp_ransac_px, confidence=config.ransac_confidence)
        if pose is not None and pose.num_inliers >= config.min_matches:
            no_depth = ~(np.isfinite(depth0) & (depth0 > 0))
            # A PnP inlier may have no depth of its own: it was sampled from another match that
            # rounds to the same pixel (`_sparse_depth`); it is verified like the others without.
            f = np.mean([K1[0, 0], K1[1, 1]])
            start = pose.inliers | (no_depth & (symmetric_epipolar_distance(kpts0, kpts1, pose.T_0to1, K0, K1)
                                                <= 2.0 * (config.ransac_px / f) ** 2))
            fit = fit_on_all_matches(pose.T_0to1, kpts0, kpts1, depth0, start, K0, K1, depth_errors,
                                     config.pnp_ransac_px, config.ransac_px, error_scale)
            # a match whose depth is off is no track: its depth would be carried on
            inliers = fit.with_depth | (fit.on_line & no_depth)
            R = fit.T_0to1[:3, :3]
            return MotionEstimate(
                status=_inlier_status(int(inliers.sum()), config), T_0to1=fit.T_0to1, inliers=inliers,
                covariance=fit.covariance, translation_observed=True,
                parallax_px=float(np.median(rotation_parallax(kpts0[inliers], kpts1[inliers], R, K0, K1))),
                pixel_std=fit.pixel_std, sensitivity=fit.sensitivity,
                needs_keyframe=int(fit.with_depth.sum()) < config.keyframe_min_inliers)

    rotation = fit_rotation(kpts0, kpts1, K0, K1, config.ransac_px, config.ransac_confidence)
    # The refined essential-matrix pose (its covariance is of another convention; recomputed below).
    estimated = essential_pose(kpts0, kpts1, K0, K1, thresh_px=config.ransac_px, confidence=config.ransac_confidence,
                               error_scale=error_scale)
    pose = None if estimated is None else estimated.relative
    if pose is not None and pose.num_inliers < config.min_matches:
        pose = None  # too few inliers for a two-view pose
    if rotation is not None:
        R, rot_inliers = rotation
    elif pose is not None:
        R, rot_inliers = pose.R, np.zeros(len(kpts0), bool)
    else:
        return None
    # A pure-rotation fit absorbs part of a small sideways translation into the rotation; the
    # essential matrix does not, so its rotation is preferred unless it is way off (degenerate E).
    if pose is not None and rotation_angle_deg(pose.R.T @ R) < MAX_ROTATION_DISAGREEMENT_DEG:
        R = pose.R
    parallax = float(np.median(rotation_parallax(kpts0, kpts1, R, K0, K1)))
    if parallax < config.min_parallax_px and not _direction_known(estimated, pose, config):
        # Matches with a little parallax miss the rotation model but still fit an epipolar
        # geometry (degenerate for the translation, not for verifying matches).
        inliers = rot_inliers | epipolar_inliers(kpts0, kpts1, K0, K1, config.ransac_px, config.ransac_confidence)
        return _rotation_only(kpts0, kpts1, K0, K1, R, inliers, TrackingStatus.LOW_PARALLAX, parallax, config,
                              error_scale)
    if pose is None:
        return None
    status = _inlier_status(pose.num_inliers, config)
    if keyframe_has_depth and status is TrackingStatus.VALID:
        assert estimated is not None
        scaled = _scaled_two_view(kpts0, kpts1, depth0, pose.T_0to1, pose.inliers, estimated.covariance, K0, K1,
                                  parallax, estimated.residual_std_px, config)
        if scaled is not None:
            return scaled
    if keyframe_has_depth or status is not TrackingStatus.VALID:
        return _rotation_only(kpts0, kpts1, K0, K1, pose.R, pose.inliers, TrackingStatus.FEW_MATCHES, parallax,
                              config, error_scale)
    assert estimated is not None
    covariance = _first_baseline_covariance(estimated.covariance, pose.T_0to1)
    return MotionEstimate(status=status, T_0to1=pose.T_0to1, inliers=pose.inliers, covariance=covariance,
                          translation_observed=True, parallax_px=parallax, pixel_std=estimated.residual_std_px)


def _direction_known(estimated: Optional[EstimatedPose], pose: Optional[RelativePose],
                     config: FrontEndConfig) -> bool:
    """Whether the essential matrix fixes the translation's direction to within
    ``max_direction_std_deg`` (its covariance's largest standard deviation across the baseline)
    with at least ``min_inliers`` inliers, so that a parallax below ``min_parallax_px`` still
    observes the translation."""
    if estimated is None or pose is None or pose.num_inliers < config.min_inliers or config.max_direction_std_deg <= 0:
        return False
    position = -pose.R.T @ pose.t  # camera 1 in camera 0's frame, the covariance's convention
    across = np.eye(3) - np.outer(position, position) / float(position @ position)
    variance = float(np.linalg.eigvalsh(across @ estimated.covariance[:3, :3] @ across)[-1])
    return math.degrees(math.sqrt(max(variance, 0.0))) <= config.max_direction_std_deg


def _scaled_two_view(kpts0: np.ndarray, kpts1: np.ndarray, depth0: np.ndarray, T_unit: np.ndarray,
                     inliers: np.ndarray, published: np.ndarray, K0: np.ndarray, K1: np.ndarray, parallax: float,
                     pixel_std: float, config: FrontEndConfig) -> Optional[MotionEstimate]:
    """The essential-matrix pose `T_unit` (unit translation) in the keyframe's scale, from the depth-backed
    inliers too few for PnP: each one triangulated at unit baseline gives the baseline length as its
    known depth over its triangulated one; the median is the scale, and its standard error (from the
    ratios' robust spread) the length's uncertainty in the covariance. None with fewer than
    MIN_SCALE_POINTS such points (then only the rotation is used)."""
    known = inliers & np.isfinite(depth0) & (depth0 > 0)
    if known.sum() < MIN_SCALE_POINTS:
        return None
    depth_at_unit = triangulate(kpts0[known], kpts1[known], T_unit, K0, K1, config.min_triangulation_deg)[:, 2]
    ratios = depth0[known][np.isfinite(depth_at_unit)] / depth_at_unit[np.isfinite(depth_at_unit)]
    if len(ratios) < MIN_SCALE_POINTS:
        return None
    scale = float(np.median(ratios))
    # the median's standard error: sqrt(pi / 2) times the mean's, for normal errors (MAD * 1.4826: their std)
    relative_std = (np.sqrt(np.pi / 2) * 1.4826 * float(np.median(np.abs(ratios / scale - 1.0)))
                    / np.sqrt(len(ratios)))
    T_0to1 = np.array(T_unit, np.float64, copy=True)
    T_0to1[:3, 3] *= scale
    covariance = _first_baseline_covariance(published, T_0to1, scale, relative_std)
    return MotionEstimate(status=TrackingStatus.VALID, T_0to1=T_0to1, inliers=inliers, covariance=covariance,
                          translation_observed=True, parallax_px=parallax, pixel_std=pixel_std, needs_keyframe=True)


def _first_baseline_covariance(published: np.ndarray, T_0to1: np.ndarray, scale: float = 1.0,
                               relative_std: float = 0.0) -> np.ndarray:
    """(6, 6) right-perturbation covariance of the frame pose (module convention) from the
    essential matrix's published one (parent axes, magnitude unknown). The Sampson errors it comes
    from leave the points out, so the poorly known depths of a narrow baseline are accounted for
    (a reprojection covariance on triangulated points would take them as exact). The baseline is
    the segment's unit, so its magnitude is exact by definition: the UNOBSERVED_VARIANCE along
    it is taken out again. With `scale` (the baseline's length when the unit one is scaled by
    depths, `_scaled_two_view`) the translation's errors grow by it, and the length's own
    uncertainty, `relative_std` of it, is put back along the baseline."""
    T_kc = np.linalg.inv(T_0to1)
    direction = T_kc[:3, 3] / np.linalg.norm(T_kc[:3, 3])
    parent = np.array(published, np.float64, copy=True)
    parent[:3, :3] -= UNOBSERVED_VARIANCE * np.outer(direction, direction)
    parent[:3, :] *= scale
    parent[:, :3] *= scale
    parent[:3, :3] += (relative_std * scale) ** 2 * np.outer(direction, direction)
    J = np.zeros((6, 6))
    J[:3, :3] = J[3:, 3:] = T_kc[:3, :3]
    right = J.T @ parent @ J
    return 0.5 * (right + right.T)


def _rotation_only(kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray, R: np.ndarray,
                   inliers: np.ndarray, status: TrackingStatus, parallax: float,
                   config: FrontEndConfig, error_scale: float) -> Optional[MotionEstimate]:
    if inliers.sum() < config.min_matches:
        return None
    rays = np.concatenate([normalize_keypoints(kpts0[inliers], K0), np.ones((int(inliers.sum()), 1))], axis=1) @ R.T
    std = float(np.sqrt(pixel_variance(project(rays, K1) - kpts1[inliers], error_scale)))
    return MotionEstimate(status=status, T_0to1=make_se3(R, np.zeros(3)), inliers=inliers,
                          covariance=rotation_covariance(rays, kpts1[inliers], K1, error_scale),
                          translation_observed=False,
                          parallax_px=parallax, pixel_std=std)
