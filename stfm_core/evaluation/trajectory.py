"""Pose and trajectory metrics: the relative pose error of one pair, pose AUC over pairs, and the
error of an odometry trajectory against ground truth (evo APE and RPE, Sim(3) alignment with a
scale-only fallback, drift).

Used by ``stfm-replay`` (pairs and ``--frontend``) and ``scripts/eval_vo.py``, so both report the
same numbers for the same poses. evo is imported only when a trajectory is scored (an evaluation
dependency, not one of the node's).

Conventions: T_0to1 (4, 4) maps camera-0 coordinates to camera 1 (X1 = R X0 + t); trajectories
are camera-to-world poses (N, 4, 4) in a shared world frame, both starting at the identity when
drift is asked for.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING, Optional, Sequence

import numpy as np

from stfm_core.errors import import_optional
from stfm_core.geometry import pose_auc, relative_pose_error, rotation_to_quaternion, se3_inverse

if TYPE_CHECKING:
    from evo.core.trajectory import PoseTrajectory3D

AUC_THRESHOLDS_DEG = (5.0, 10.0, 20.0)
ALIGNMENTS = ("none", "sim3", "scale", "failed")  # see align_trajectory


def pose_error_deg(T_0to1: Optional[np.ndarray], T_0to1_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error, translation-direction error) in degrees of a (4, 4) relative pose against
    the ground truth's (LoFTR protocol); (inf, inf) when no pose was found (T_0to1 None)."""
    if T_0to1 is None:
        return math.inf, math.inf
    return relative_pose_error(T_0to1[:3, :3], T_0to1[:3, 3], T_0to1_gt[:3, :3], T_0to1_gt[:3, 3])


@dataclass(frozen=True)
class PoseAccuracy:
    """Pose errors over the pairs with ground truth. auc: threshold (deg) -> area in [0, 1] of the
    recall curve of max(R, t) error; medians over all those pairs (inf when most failed)."""

    pairs: int
    failures: int
    auc: dict[float, float]
    median_R_deg: float
    median_t_deg: float

    @classmethod
    def from_errors(cls, errors: Sequence[tuple[float, float]]) -> "PoseAccuracy":
        """errors: (rotation, translation) degrees per pair, (inf, inf) for a pair without a pose."""
        e = np.asarray(errors, np.float64).reshape(-1, 2)
        return cls(pairs=len(e), failures=int(np.sum(~np.isfinite(e[:, 0]))),
                   auc=pose_auc(e.max(axis=1) if len(e) else [], AUC_THRESHOLDS_DEG),
                   median_R_deg=float(np.median(e[:, 0])) if len(e) else math.nan,
                   median_t_deg=float(np.median(e[:, 1])) if len(e) else math.nan)

    def line(self) -> str:
        auc = " / ".join(f"{100 * self.auc[t]:.1f}" for t in AUC_THRESHOLDS_DEG)
        return (f"pose AUC@5/10/20 = {auc} % over {self.pairs} pairs ({self.failures} without a pose); "
                f"median error R {self.median_R_deg:.2f} deg, t {self.median_t_deg:.2f} deg")


def consecutive_pose_errors(poses: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation-direction errors (deg), each (N - 1,), of the consecutive-frame
    motions of camera-to-world poses (N, 4, 4) against gt (N, 4, 4); a motion without translation
    (LOW_PARALLAX, LOST) counts as a translation failure (inf)."""
    rotation, translation = [], []
    for i in range(len(poses) - 1):
        T = se3_inverse(poses[i + 1]) @ poses[i]  # T_i_to_i+1
        T_gt = se3_inverse(gt[i + 1]) @ gt[i]
        r_err, t_err = pose_error_deg(T, T_gt)
        rotation.append(r_err)
        translation.append(t_err if np.linalg.norm(T[:3, 3]) > 1e-9 else math.inf)
    return np.array(rotation), np.array(translation)


def _evo(module: str) -> ModuleType:
    """An evo module; evo is an extra the node's lean install leaves out (a clear error if missing)."""
    return import_optional(module, "pip install .[eval]", "trajectory metrics")


def evo_trajectory(stamps_s: np.ndarray, poses: np.ndarray) -> "PoseTrajectory3D":
    """evo's trajectory of camera-to-world poses (N, 4, 4) at stamps_s (N,) seconds."""
    trajectory = _evo("evo.core.trajectory")
    quat_xyzw = np.stack([rotation_to_quaternion(T[:3, :3]) for T in poses])
    return trajectory.PoseTrajectory3D(positions_xyz=poses[:, :3, 3], orientations_quat_wxyz=quat_xyzw[:, [3, 0, 1, 2]],
                                       timestamps=stamps_s)


@dataclass
class AlignedTrajectory:
    """An estimate aligned to its reference. estimate, reference: evo trajectories, the alignment
    (and ``scale``) applied to the estimate; alignment: "none" (metric: compared as it is),
    "sim3" (Umeyama), "scale" (least-squares scale about the shared origin, where the positions
    are too few or collinear for Sim(3)) or "failed" (nothing moved: compared unaligned)."""

    estimate: "PoseTrajectory3D"
    reference: "PoseTrajectory3D"
    scale: float
    alignment: str


def align_trajectory(stamps_s: np.ndarray, poses: np.ndarray, gt: np.ndarray, metric: bool) -> AlignedTrajectory:
    """Align camera-to-world poses (N, 4, 4) to gt (N, 4, 4) (see AlignedTrajectory); scale-free
    runs (metric False) get Sim(3), falling back to a scale; both must start at the identity for
    the fallback to be meaningful."""
    GeometryException = _evo("evo.core.geometry").GeometryException

    est, ref = evo_trajectory(stamps_s, poses), evo_trajectory(stamps_s, gt)
    if metric or len(poses) < 2:
        return AlignedTrajectory(est, ref, 1.0, "none")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # evo warns about the degenerate cases it then raises for
            _, _, scale = est.align(ref, correct_scale=True)
        return AlignedTrajectory(est, ref, float(scale), "sim3")
    except GeometryException:
        pass
    # Sim(3) needs three non-collinear positions (short or partly stalled runs lack them); both
    # trajectories start at the identity, so the least-squares scale about the origin remains.
    p_est, p_ref = poses[:, :3, 3], gt[:, :3, 3]
    norm = float(np.sum(p_est * p_est))
    if norm == 0.0:
        return AlignedTrajectory(est, ref, 1.0, "failed")
    scale = float(np.sum(p_est * p_ref)) / norm
    est.scale(scale)
    return AlignedTrajectory(est, ref, scale, "scale")


@dataclass(frozen=True)
class TrajectoryError:
    """Odometry against ground truth over ``frames`` frames, both relative to the first of them.
    Metric runs are compared as they are; scale-free ones after aligning the estimate to the
    ground truth (``alignment``, ``scale``: see AlignedTrajectory). ape_rmse: position RMSE;
    rpe_*: RMSE of the consecutive-frame motions (evo APE / RPE, metres or ground-truth units,
    degrees); drift_pct: end-point error over the ground-truth path length, the two trajectories
    sharing their first pose."""

    frames: int
    metric: bool
    alignment: str
    scale: float
    ape_rmse: float
    rpe_translation_rmse: float
    rpe_rotation_rmse_deg: float
    path_length: float
    drift_pct: float

    def line(self) -> str:
        how = "metric, not aligned" if self.metric else f"scale-free, {self.alignment}-aligned (scale {self.scale:.3g})"
        return (f"trajectory of {self.frames} frames ({how}): APE RMSE {self.ape_rmse:.4f} m, RPE per frame "
                f"{self.rpe_translation_rmse:.4f} m / {self.rpe_rotation_rmse_deg:.3f} deg, drift "
                f"{self.drift_pct:.2f} % of a {self.path_length:.3f} m path")


def trajectory_error(stamps_s: np.ndarray, poses: np.ndarray, gt: np.ndarray, metric: bool) -> TrajectoryError:
    """Errors of camera-to-world poses (N, 4, 4) against gt (N, 4, 4), N >= 2, both starting at the
    identity; stamps_s (N,) increasing seconds. See TrajectoryError."""
    metrics = _evo("evo.core.metrics")

    if len(poses) < 2:
        raise ValueError(f"a trajectory error needs at least 2 frames, got {len(poses)}")
    aligned = align_trajectory(stamps_s, poses, gt, metric)
    data = (aligned.reference, aligned.estimate)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data(data)
    rpe = {}
    for relation in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_deg):
        metric_rpe = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        metric_rpe.process_data(data)
        rpe[relation] = float(metric_rpe.get_statistic(metrics.StatisticsType.rmse))
    path = float(np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)))
    end = float(np.linalg.norm(aligned.scale * poses[-1, :3, 3] - gt[-1, :3, 3]))
    return TrajectoryError(frames=len(poses), metric=metric, alignment=aligned.alignment, scale=aligned.scale,
                           ape_rmse=float(ape.get_statistic(metrics.StatisticsType.rmse)),
                           rpe_translation_rmse=rpe[metrics.PoseRelation.translation_part],
                           rpe_rotation_rmse_deg=rpe[metrics.PoseRelation.rotation_angle_deg],
                           path_length=path, drift_pct=100.0 * end / path if path > 0 else math.nan)
