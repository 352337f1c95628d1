"""Robust estimators used by the protocols: OpenCV (reference) and, optionally, PoseLib (LO-RANSAC).

Every method is scored with the same estimator, so differences come from the matches alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol

import cv2
import numpy as np

from stfm_core.geometry import RelativePose, estimate_relative_pose, find_fundamental


class Estimator(Protocol):
    """The three two-view models the protocols need. Points are (N, 2) float64 pixels."""

    name: str

    def relative_pose(self, kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray,
                      K1: np.ndarray) -> Optional[RelativePose]:
        """Pose with unit t (X1 = R X0 + t) or None."""
        ...

    def homography(self, kpts0: np.ndarray, kpts1: np.ndarray) -> Optional[np.ndarray]:
        """H (3, 3) with x1 ~ H x0, or None."""
        ...

    def fundamental(self, kpts0: np.ndarray, kpts1: np.ndarray) -> Optional[np.ndarray]:
        """F (3, 3) with x1' F x0 = 0, or None."""
        ...


@dataclass
class OpenCVEstimator:
    """The reference protocol: LoFTR's essential-matrix RANSAC, findHomography RANSAC,
    and USAC-MAGSAC for the fundamental matrix."""

    pose_thresh_px: float = 0.5
    pose_confidence: float = 0.99999
    homography_thresh_px: float = 3.0
    fundamental_thresh_px: float = 1.0
    name: str = "opencv"

    def relative_pose(self, kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray,
                      K1: np.ndarray) -> Optional[RelativePose]:
        return estimate_relative_pose(kpts0, kpts1, K0, K1, self.pose_thresh_px, self.pose_confidence)

    def homography(self, kpts0: np.ndarray, kpts1: np.ndarray) -> Optional[np.ndarray]:
        if len(kpts0) < 4:
            return None
        H, _ = cv2.findHomography(kpts0, kpts1, cv2.RANSAC, self.homography_thresh_px)
        return H

    def fundamental(self, kpts0: np.ndarray, kpts1: np.ndarray) -> Optional[np.ndarray]:
        if len(kpts0) < 8:
            return None
        F, _ = find_fundamental(kpts0, kpts1, cv2.USAC_MAGSAC, self.fundamental_thresh_px, 0.99999, 10000)
        return F[:3] if F is not None and F.shape[0] >= 3 else None


@dataclass
class PoseLibEstimator:
    """PoseLib LO-RANSAC with non-linear refinement (``pip install poselib``).

    The pose threshold is 2 px as EfficientLoFTR uses for its LO-RANSAC variant (PoseLib's
    refinement tolerates a looser threshold than plain RANSAC's 0.5 px).
    """

    pose_thresh_px: float = 2.0
    homography_thresh_px: float = 3.0
    fundamental_thresh_px: float = 1.0
    name: str = "poselib"

    def __post_init__(self) -> None:
        import poselib  # noqa: F401  (fail at construction, not mid-run)

    @staticmethod
    def _camera(K: np.ndarray) -> dict:
        return {"model": "PINHOLE", "width": 0, "height": 0, "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}

    def relative_pose(self, kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray,
                      K1: np.ndarray) -> Optional[RelativePose]:
        import poselib

        if len(kpts0) < 5:
            return None
        pose, info = poselib.estimate_relative_pose(
            kpts0, kpts1, self._camera(K0), self._camera(K1), {"max_epipolar_error": self.pose_thresh_px}
        )
        inliers = np.asarray(info.get("inliers", []), dtype=bool)
        if inliers.sum() < 5:
            return None
        t = np.asarray(pose.t, np.float64)
        return RelativePose(R=np.asarray(pose.R, np.float64), t=t / max(float(np.linalg.norm(t)), 1e-12),
                            inliers=inliers)

    def homography(self, kpts0: np.ndarray, kpts1: np.ndarray) -> Optional[np.ndarray]:
        import poselib

        if len(kpts0) < 4:
            return None
        H, info = poselib.estimate_homography(kpts0, kpts1, {"max_reproj_error": self.homography_thresh_px})
        return np.asarray(H, np.float64) if info.get("num_inliers", 0) >= 4 else None

    def fundamental(self, kpts0: np.ndarray, kpts1: np.ndarray) -> Optional[np.ndarray]:
        import poselib

        if len(kpts0) < 8:
            return None
        F, info = poselib.estimate_fundamental(kpts0, kpts1, {"max_epipolar_error": self.fundamental_thresh_px})
        return np.asarray(F, np.float64) if info.get("num_inliers", 0) >= 8 else None


def make_estimator(name: str) -> Estimator:
    """``opencv`` or ``poselib`` (ImportError with an install hint when PoseLib is missing)."""
    if name == "opencv":
        return OpenCVEstimator()
    if name == "poselib":
        try:
            return PoseLibEstimator()
        except ImportError as exc:
            raise ImportError("--estimator poselib needs PoseLib: pip install poselib==2.0.5") from exc
    raise ValueError(f"unknown estimator {name!r}; choose opencv or poselib")
