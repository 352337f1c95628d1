"""The evaluation protocols: per-pair scoring and per-data-set summaries.

* pose (LoFTR / SuperGlue): relative pose AUC@5/10/20 deg of max(R error, t angle error), the
  essential matrix from RANSAC at 0.5 px; epipolar precision = share of matches whose squared
  symmetric epipolar distance (normalised coordinates) is below 5e-4 / 1e-4, mean over pairs.
* homography (LoFTR's HPatches protocol): each image resized so its short side is 480 px and
  every pixel error measured there; H from the 1000 most confident matches by RANSAC (3 px);
  AUC@3/5/10 px of the mean corner error; MMA@1..10 px of all matches under the GT H.
* correspondence (WxBS): F from the matches (MAGSAC, 1 px); the GT correspondences' symmetric
  epipolar distance ``sqrt(d0^2 + d1^2)`` (px) under that F; recall at 1..10 px, mAA = its mean.

Summary values named ``auc@*``, ``prec@*``, ``mma@*``, ``recall@*``, ``maa*`` are percentages.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Sequence, Union

import cv2
import numpy as np

from stfm_core.evaluation.estimators import Estimator
from stfm_core.evaluation.types import CorrespondenceGT, EvalPair, HomographyGT, PoseGT
from stfm_core.geometry import (
    homography_corner_error,
    pose_auc,
    relative_pose_error,
    scale_homography,
    symmetric_epipolar_distance,
    warp_points_homography,
)

POSE_AUC_THRESHOLDS_DEG = (5.0, 10.0, 20.0)
EPIPOLAR_THRESHOLDS = (5e-4, 1e-4)
HOMOGRAPHY_AUC_THRESHOLDS_PX = (3.0, 5.0, 10.0)
PIXEL_THRESHOLDS = tuple(float(t) for t in range(1, 11))  # MMA and WxBS recall, 1..10 px
HOMOGRAPHY_SHORT_SIDE = 480
HOMOGRAPHY_TOP_MATCHES = 1000
HOMOGRAPHY_DRAW_THRESHOLD_PX = 3.0
WXBS_DRAW_THRESHOLD_PX = 3.0


@dataclass
class Matches:
    """A method's output on one pair: kpts0, kpts1 (N, 2) float64 pixels, confidence (N,), seconds, and
    whether the rotation / scale search found them in another view (`stfm_core.search`)."""

    kpts0: np.ndarray
    kpts1: np.ndarray
    confidence: np.ndarray
    time_s: float
    searched: bool = False

    def __len__(self) -> int:
        return len(self.kpts0)

    @classmethod
    def empty(cls, time_s: float = 0.0) -> "Matches":
        return cls(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), time_s)


@dataclass
class PosePairResult:
    name: str
    num_matches: int
    time_s: float
    err_R: float  # degrees, inf on failure
    err_t: float
    num_inliers: int
    precision: dict[float, float] = field(default_factory=dict)  # epipolar threshold -> share
    num_correct: dict[float, int] = field(default_factory=dict)
    searched: bool = False  # matched in a view of the rotation / scale search

    @property
    def pose_error(self) -> float:
        return max(self.err_R, self.err_t)


@dataclass
class HomographyPairResult:
    name: str
    num_matches: int
    time_s: float
    corner_error: float  # px at short side 480, inf on failure
    mma: dict[float, float] = field(default_factory=dict)  # px threshold -> share of matches
    searched: bool = False


@dataclass
class CorrespondencePairResult:
    name: str
    num_matches: int
    time_s: float
    median_gt_error: float  # px, inf on failure
    recall: dict[float, float] = field(default_factory=dict)  # px threshold -> share of GT corrs
    searched: bool = False


PairResult = Union[PosePairResult, HomographyPairResult, CorrespondencePairResult]


def _common_summary(results: Sequence[PairResult]) -> dict[str, float]:
    return {
        "pairs": float(len(results)),
        "matches": float(np.mean([r.num_matches for r in results])) if results else 0.0,
        "time_ms": float(np.mean([r.time_s for r in results]) * 1000) if results else 0.0,
        "searched": float(sum(r.searched for r in results)),
    }


def _key(prefix: str, threshold: float) -> str:
    return f"{prefix}@{threshold:g}"


def _shares_below(errors: np.ndarray, thresholds: Sequence[float]) -> dict[float, float]:
    return {t: float(np.mean(errors < t)) if len(errors) else 0.0 for t in thresholds}


def recall_curve(errors: Sequence[float], max_error: float, num: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Share of pairs (0..1) with error <= x for x in [0, max_error]: (x (num,), recall (num,))."""
    x = np.linspace(0.0, max_error, num)
    e = np.asarray(list(errors), np.float64)
    recall = (e[None, :] <= x[:, None]).mean(axis=1) if len(e) else np.zeros_like(x)
    return x, recall


class PoseProtocol:
    """Calibrated relative pose (data sets with PoseGT)."""

    task: ClassVar[str] = "pose"
    curve_label: ClassVar[str] = "pose error max(R, t) [deg]"
    curve_max: ClassVar[float] = 20.0

    def prepare(self, pair: EvalPair) -> EvalPair:
        return pair

    def evaluate(self, pair: EvalPair, matches: Matches, estimator: Estimator) -> PosePairResult:
        gt = pair.gt
        assert isinstance(gt, PoseGT)
        epi = symmetric_epipolar_distance(matches.kpts0, matches.kpts1, gt.T_0to1, gt.K0, gt.K1)
        pose = estimator.relative_pose(matches.kpts0, matches.kpts1, gt.K0, gt.K1)
        if pose is None:
            err_R, err_t, inliers = np.inf, np.inf, 0
        else:
            err_R, err_t = relative_pose_error(pose.R, pose.t, gt.T_0to1[:3, :3], gt.T_0to1[:3, 3])
            inliers = pose.num_inliers
        return PosePairResult(
            name=pair.name, num_matches=len(matches), time_s=matches.time_s, searched=matches.searched, err_R=err_R,
            err_t=err_t, num_inliers=inliers, precision=_shares_below(epi, EPIPOLAR_THRESHOLDS),
            num_correct={t: int((epi < t).sum()) for t in EPIPOLAR_THRESHOLDS},
        )

    def summarize(self, results: Sequence[PosePairResult]) -> dict[str, float]:
        aucs = pose_auc([r.pose_error for r in results], POSE_AUC_THRESHOLDS_DEG)
        out = {_key("auc", t): 100 * v for t, v in aucs.items()}
        for t in EPIPOLAR_THRESHOLDS:
            out[_key("prec", t)] = 100 * float(np.mean([r.precision[t] for r in results])) if results else 0.0
            out[_key("correct", t)] = float(np.mean([r.num_correct[t] for r in results])) if results else 0.0
        out["inliers"] = float(np.mean([r.num_inliers for r in results])) if results else 0.0
        out["failures"] = float(sum(not np.isfinite(r.pose_error) for r in results))
        return {**out, **_common_summary(results)}

    def match_errors(self, pair: EvalPair, matches: Matches) -> tuple[np.ndarray, float, str]:
        """Per-match error for drawing, its threshold, and what it is."""
        gt = pair.gt
        assert isinstance(gt, PoseGT)
        epi = symmetric_epipolar_distance(matches.kpts0, matches.kpts1, gt.T_0to1, gt.K0, gt.K1)
        return epi, EPIPOLAR_THRESHOLDS[0], "epipolar error"

    def curve_errors(self, results: Sequence[PosePairResult]) -> list[float]:
        return [r.pose_error for r in results]


def resize_short_side(image: np.ndarray, short_side: int) -> tuple[np.ndarray, tuple[float, float]]:
    """Resize so min(H, W) == short_side; returns the image and (sx, sy) with new = old * s."""
    h, w = image.shape[:2]
    scale = short_side / min(h, w)
    W, H = int(round(w * scale)), int(round(h * scale))
    resized = cv2.resize(image, (W, H), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    return resized, (W / w, H / h)


class HomographyProtocol:
    """Planar scenes (data sets with HomographyGT), at short side 480."""

    task: ClassVar[str] = "homography"
    curve_label: ClassVar[str] = "mean corner error [px @ short side 480]"
    curve_max: ClassVar[float] = 10.0

    def prepare(self, pair: EvalPair) -> EvalPair:
        gt = pair.gt
        assert isinstance(gt, HomographyGT)
        image0, s0 = resize_short_side(pair.image0, HOMOGRAPHY_SHORT_SIDE)
        image1, s1 = resize_short_side(pair.image1, HOMOGRAPHY_SHORT_SIDE)
        return EvalPair(pair.name, image0, image1, HomographyGT(scale_homography(gt.H_0to1, s0, s1)))

    def evaluate(self, pair: EvalPair, matches: Matches, estimator: Estimator) -> HomographyPairResult:
        gt = pair.gt
        assert isinstance(gt, HomographyGT)
        top = np.argsort(-matches.confidence, kind="stable")[:HOMOGRAPHY_TOP_MATCHES]
        H = estimator.homography(matches.kpts0[top], matches.kpts1[top])
        h, w = pair.image0.shape[:2]
        corner = homography_corner_error(H, gt.H_0to1, w, h) if H is not None else np.inf
        if not np.isfinite(corner):
            corner = np.inf
        reproj = np.linalg.norm(warp_points_homography(matches.kpts0, gt.H_0to1) - matches.kpts1, axis=1)
        return HomographyPairResult(
            name=pair.name, num_matches=len(matches), time_s=matches.time_s, searched=matches.searched,
            corner_error=corner, mma=_shares_below(reproj, PIXEL_THRESHOLDS),
        )

    def summarize(self, results: Sequence[HomographyPairResult]) -> dict[str, float]:
        aucs = pose_auc([r.corner_error for r in results], HOMOGRAPHY_AUC_THRESHOLDS_PX)
        out = {_key("auc", t): 100 * v for t, v in aucs.items()}
        for t in PIXEL_THRESHOLDS:
            out[_key("mma", t)] = 100 * float(np.mean([r.mma[t] for r in results])) if results else 0.0
        out["mma"] = float(np.mean([out[_key("mma", t)] for t in PIXEL_THRESHOLDS]))
        out["failures"] = float(sum(not np.isfinite(r.corner_error) for r in results))
        return {**out, **_common_summary(results)}

    def match_errors(self, pair: EvalPair, matches: Matches) -> tuple[np.ndarray, float, str]:
        gt = pair.gt
        assert isinstance(gt, HomographyGT)
        reproj = np.linalg.norm(warp_points_homography(matches.kpts0, gt.H_0to1) - matches.kpts1, axis=1)
        return reproj, HOMOGRAPHY_DRAW_THRESHOLD_PX, "reprojection error [px]"

    def curve_errors(self, results: Sequence[HomographyPairResult]) -> list[float]:
        return [r.corner_error for r in results]


def epipolar_distance_px(points0: np.ndarray, points1: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Symmetric epipolar distance sqrt(d0^2 + d1^2) (N,) in pixels (kornia's, squared=False).

    d1: distance of points1 to the line F x0; d0: of points0 to F' x1.
    """
    p0 = np.concatenate([points0, np.ones((len(points0), 1))], axis=1)
    p1 = np.concatenate([points1, np.ones((len(points1), 1))], axis=1)
    Fp0 = p0 @ F.T
    Ftp1 = p1 @ F
    num = np.sum(p1 * Fp0, axis=1) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        d2 = num * (1.0 / (Fp0[:, 0] ** 2 + Fp0[:, 1] ** 2) + 1.0 / (Ftp1[:, 0] ** 2 + Ftp1[:, 1] ** 2))
    return np.sqrt(np.nan_to_num(d2, nan=np.inf))


class CorrespondenceProtocol:
    """Uncalibrated wide baseline with hand-labelled GT correspondences (WxBS)."""

    task: ClassVar[str] = "correspondence"
    curve_label: ClassVar[str] = "median GT epipolar error [px]"
    curve_max: ClassVar[float] = 10.0

    def prepare(self, pair: EvalPair) -> EvalPair:
        return pair

    def evaluate(self, pair: EvalPair, matches: Matches, estimator: Estimator) -> CorrespondencePairResult:
        gt = pair.gt
        assert isinstance(gt, CorrespondenceGT)
        F = estimator.fundamental(matches.kpts0, matches.kpts1)
        if F is None:
            errors = np.full(len(gt.points0), np.inf)
        else:
            errors = epipolar_distance_px(gt.points0, gt.points1, F)
        return CorrespondencePairResult(
            name=pair.name, num_matches=len(matches), time_s=matches.time_s, searched=matches.searched,
            median_gt_error=float(np.median(errors)), recall=_shares_below(errors, PIXEL_THRESHOLDS),
        )

    def summarize(self, results: Sequence[CorrespondencePairResult]) -> dict[str, float]:
        out: dict[str, float] = {}
        for t in PIXEL_THRESHOLDS:
            out[_key("recall", t)] = 100 * float(np.mean([r.recall[t] for r in results])) if results else 0.0
        out["maa@10"] = float(np.mean([out[_key("recall", t)] for t in PIXEL_THRESHOLDS]))
        out["failures"] = float(sum(not np.isfinite(r.median_gt_error) for r in results))
        return {**out, **_common_summary(results)}

    def match_errors(self, pair: EvalPair, matches: Matches) -> tuple[np.ndarray, float, str]:
        """Errors under F fitted (8-point) to the GT correspondences: for the picture only."""
        gt = pair.gt
        assert isinstance(gt, CorrespondenceGT)
        F_gt, _ = cv2.findFundamentalMat(gt.points0, gt.points1, cv2.FM_8POINT)
        if F_gt is None or len(matches) == 0:
            return np.full(len(matches), np.inf), WXBS_DRAW_THRESHOLD_PX, "epipolar error [px]"
        return (epipolar_distance_px(matches.kpts0, matches.kpts1, F_gt[:3]), WXBS_DRAW_THRESHOLD_PX,
                "epipolar error [px] (F of GT corrs)")

    def curve_errors(self, results: Sequence[CorrespondencePairResult]) -> list[float]:
        return [r.median_gt_error for r in results]


Protocol = Union[PoseProtocol, HomographyProtocol, CorrespondenceProtocol]
PROTOCOLS: dict[str, type[Protocol]] = {
    "pose": PoseProtocol, "homography": HomographyProtocol, "correspondence": CorrespondenceProtocol,
}


def protocol_for(task: str) -> Protocol:
    return PROTOCOLS[task]()


def summarize_pairs(task: str, results: Sequence[PairResult]) -> dict[str, float]:
    """Summary metrics of ``results`` under the protocol of ``task``."""
    return protocol_for(task).summarize(results)  # type: ignore[arg-type]


__all__ = [
    "Matches", "PosePairResult", "HomographyPairResult", "CorrespondencePairResult", "PairResult",
    "PoseProtocol", "HomographyProtocol", "CorrespondenceProtocol", "Protocol", "protocol_for",
    "summarize_pairs", "recall_curve", "resize_short_side", "epipolar_distance_px",
]
