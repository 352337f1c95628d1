"""How uncertain carried and triangulated track depths are, and what that does to the poses tracked on them.

A scale-free segment tracks its frames by PnP on depths it carried or triangulated itself from
the pair (previous keyframe, keyframe). Each depth then has two errors (first order):

* an independent one, from the pixel noise of its own observations: variance ``var_z``;
* one shared by all the keyframe's tracks: ``e_z = L w``, L (M, r), w ~ N(0, I_r) standard
  normal sources. At a keyframe switch the new keyframe's pose in the old one has the error
  ``delta = S w + Sigma^(1/2) u`` (``S``: its sensitivity to the old sources, ``Sigma``: the rest
  of its covariance, u ~ N(0, I_6) new sources), every depth moves with it (``-G delta``, G =
  dz / d delta, right perturbation of the new keyframe's pose in the old one), and carried
  depths keep the old error too; the new factor is ``[ray_z L_old - G S, -G Sigma^(1/2)]``
  (compressed to at most MAX_SHARED_SOURCES columns). This error does not average out.

The pose of a frame tracked on those depths (``T_keyframe_camera = T_hat exp(xi)``) is the
weighted fit of `stfm_core.frontend.joint_fit` (reprojections whitened by ``var_z``, epipolar
distances); a depth error ``e_z`` moves it by ``xi = P e_z``, ``P`` that fit's sensitivity to
the depths. Hence its covariance adds ``S S^T`` with the (6, r) sensitivity ``S = P L`` (the
independent ``var_z`` is in the fit's weights), and its error is correlated with the keyframe's
world error (`chain_covariance`): a camera that moves back to the previous keyframe gets, by PnP
on the distorted structure, the (wrong) estimated pose of the pair back, so the world error
cancels instead of adding up.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stfm_core.frontend.types import UNOBSERVED_VARIANCE
from stfm_core.geometry import make_se3, normalize_keypoints, skew
from stfm_core.pose import numeric_jacobian, so3_exp

__all__ = ["DepthErrors", "MAX_SHARED_SOURCES", "adjoint", "right_perturbed", "triangulated_depths",
           "transferred_depths", "chain_covariance", "keyframe_depth_errors"]

# Step (pixels, and metres / radians of the pair's pose) of the central differences below: the
# functions are smooth, so any step far below the noise and far above rounding will do.
PIXEL_STEP = 1e-3
POSE_STEP = 1e-6
# Columns of the shared depth-error factor kept at a keyframe switch (the largest singular
# directions): three pairs' worth of 6-DOF errors; what is left is numerically negligible
# in practice (each switch adds 6 sources, older ones are mostly re-expressed by newer ones).
MAX_SHARED_SOURCES = 18


@dataclass(frozen=True)
class DepthErrors:
    """The errors of N keyframe depths (module docstring): variance (N,) independent, factor
    (N, r) ``L`` of the shared part. Zero rows for sensor depth (taken as exact)."""

    variance: np.ndarray
    factor: np.ndarray


def adjoint(T: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint of a (4, 4) rigid transform for ``xi = (translation, rotation)``:
    ``T exp(xi) T^-1 = exp(adjoint(T) @ xi)``."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[:3, 3:] = skew(t) @ R
    A[3:, 3:] = R
    return A


def right_perturbed(T_0to1: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """(4, 4) ``T_0to1`` whose inverse ``T_1in0`` is perturbed on the right by delta (6,):
    ``inv(T_1in0 exp(delta)) = exp(-delta) T_0to1`` (exp to first order in the translation,
    which is all the derivatives here need)."""
    return make_se3(so3_exp(-delta[3:]), -delta[:3]) @ T_0to1


def _triangulated_z1(n0: np.ndarray, n1: np.ndarray, T_0to1: np.ndarray) -> np.ndarray:
    """(M,) depth in camera 1 of the linear triangulation of normalised points (M, 2), (M, 2)."""
    homog = cv2.triangulatePoints(np.eye(3, 4), T_0to1[:3], n0.T, n1.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        X0 = (homog[:3] / homog[3]).T
    return X0 @ T_0to1[2, :3] + T_0to1[2, 3]


def triangulated_depths(kpts0: np.ndarray, kpts1: np.ndarray, T_0to1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                        pixel_variance: float) -> tuple[np.ndarray, np.ndarray]:
    """Depth uncertainty in camera 1 of points triangulated from pixel matches (M, 2), (M, 2).

    Returns (var_z (M,): from independent pixel noise of ``pixel_variance`` px^2 on each of the
    four coordinates; G (M, 6): ``dz / d delta`` for the right perturbation delta of
    ``inv(T_0to1)``, camera-1 axes). The linear triangulation of `motion.triangulate`, so a
    narrow baseline or a small parallax angle gives a large var_z and G.
    """
    if len(kpts0) == 0:
        return np.zeros(0), np.zeros((0, 6))
    n0, n1 = normalize_keypoints(kpts0, K0), normalize_keypoints(kpts1, K1)
    # Pixel derivatives: one coordinate of all points at a time (each depth depends on its own pixels only).
    derivatives = []
    for axis in (0, 1):
        shift0, shift1 = np.zeros(2), np.zeros(2)
        shift0[axis], shift1[axis] = PIXEL_STEP / K0[axis, axis], PIXEL_STEP / K1[axis, axis]
        derivatives.append(_triangulated_z1(n0 + shift0, n1, T_0to1) - _triangulated_z1(n0 - shift0, n1, T_0to1))
        derivatives.append(_triangulated_z1(n0, n1 + shift1, T_0to1) - _triangulated_z1(n0, n1 - shift1, T_0to1))
    var_z = pixel_variance * np.sum(np.square(derivatives), axis=0) / (2 * PIXEL_STEP) ** 2
    G = numeric_jacobian(lambda delta: _triangulated_z1(n0, n1, right_perturbed(T_0to1, delta)), 6, POSE_STEP)
    return var_z, G


def transferred_depths(points0: np.ndarray, T_0to1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-1 depth of points (M, 3) known in camera 0: (z1 (M,), ``dz1 / dz0`` (M,) along the
    camera-0 ray, G (M, 6)). ``X1 = exp(-delta) T_0to1 X0`` moves by ``-d_trans + [X1]x d_rot``,
    so ``dz1 / d delta = (0, 0, -1, -y1, x1, 0)``."""
    R, t = T_0to1[:3, :3], T_0to1[:3, 3]
    X1 = points0 @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        along_ray = (points0 @ R[2]) / points0[:, 2]
    G = np.zeros((len(points0), 6))
    G[:, 2] = -1.0
    G[:, 3], G[:, 4] = -X1[:, 1], X1[:, 0]
    return X1[:, 2], along_ray, G


def chain_covariance(T_keyframe_camera: np.ndarray, world_keyframe: np.ndarray, keyframe_cross: np.ndarray,
                     keyframe_camera: np.ndarray, sensitivity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World covariance of a frame and its cross-covariance with the keyframe's sources, to first order.

    ``T_world_camera = T_world_keyframe @ T_keyframe_camera``; world error
    ``eps = Ad(T_camera_keyframe) eps_k + xi``. world_keyframe (6, 6): of eps_k; keyframe_cross
    (6, r): ``cov(eps_k, w)`` with the keyframe's shared depth-error sources w; keyframe_camera
    (6, 6): of xi (the shared part included); sensitivity (6, r): ``xi = S w + (independent)``.
    Returns (``cov(eps)`` capped at UNOBSERVED_VARIANCE, ``cov(eps, w)`` (6, r)).
    """
    A = adjoint(np.linalg.inv(T_keyframe_camera))
    shared = A @ keyframe_cross @ sensitivity.T  # cov(A eps_k, xi)
    world = A @ world_keyframe @ A.T + keyframe_camera + shared + shared.T
    world = np.clip(0.5 * (world + world.T), -UNOBSERVED_VARIANCE, UNOBSERVED_VARIANCE)
    return world, A @ keyframe_cross + sensitivity


def _psd_sqrt(covariance: np.ndarray) -> np.ndarray:
    """Symmetric square root of a (6, 6) covariance; negative eigenvalues (rounding) count as 0,
    UNOBSERVED_VARIANCE ones too (an unobserved component has no error to carry into depths)."""
    values, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T))
    values = np.where((values > 0) & (values < 0.5 * UNOBSERVED_VARIANCE), values, 0.0)
    return (vectors * np.sqrt(values)) @ vectors.T


def keyframe_depth_errors(along_ray: np.ndarray, old: DepthErrors, G: np.ndarray, sensitivity: np.ndarray,
                          covariance: np.ndarray, cross: np.ndarray,
                          triangulated_variance: np.ndarray) -> tuple[DepthErrors, np.ndarray]:
    """The depth errors of a new keyframe's M anchors and ``cov(world error, sources)``.

    along_ray: (M,) ``dz_new / dz_old`` (0 for triangulated depths); old: the errors of the depths
    in the old keyframe (zero rows for triangulated ones); G: (M, 6) ``dz_new / d delta``, delta
    the new keyframe's relative pose error, of covariance (6, 6) with sensitivity (6, r) to the
    old sources and cross (6, r) = ``cov(world error, old sources)``; triangulated_variance: (M,)
    independent variance of triangulated depths (0 for carried ones). Module docstring.
    """
    own = _psd_sqrt(covariance - sensitivity @ sensitivity.T)
    factor = np.concatenate([along_ray[:, None] * old.factor - G @ sensitivity, -G @ own], axis=1)
    new_cross = np.concatenate([cross, own], axis=1)  # cov(eps, u) = own: eps = ... + S w + own u
    variance = along_ray**2 * old.variance + triangulated_variance
    if factor.shape[1] > MAX_SHARED_SOURCES and len(factor):
        _, _, Vt = np.linalg.svd(factor, full_matrices=False)
        keep = Vt[:MAX_SHARED_SOURCES].T  # (r + 6, k): the k source combinations the depths feel most
        factor, new_cross = factor @ keep, new_cross @ keep
    return DepthErrors(variance, factor), new_cross
