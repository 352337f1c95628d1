#!/usr/bin/env python3
"""How honest the published pose covariance is: median |error| / sigma per axis group.

    .venv/bin/python scripts/eval_covariance.py --data ../shared/data               # all sets
    .venv/bin/python scripts/eval_covariance.py --sets synthetic --calibrate        # fit the constant
    .venv/bin/python scripts/eval_covariance.py --sets tum,kitti --max-pairs 10 --weights runs/x/model.pt

Runs the matcher (the embedded student by default) on pairs of the held-out synthetic set, TUM
RGB-D and KITTI (``--data``: the shared folder; read with stfm_core.evaluation.readers), then the
pipeline's pose estimation (stfm_core.pose: essential matrix; and PnP on depth where the set has
depth) and compares each error with the published covariance (pose of camera 1 in camera 0's
frame, camera-0 axes), per axis group:

    rotation             3 axes, rotation vector of R_gt R_est^T (rad) / sigma
    translation dir      2 axes across the estimated unit direction (the magnitude is unknown)
    translation metric   3 axes, metres (PnP on depth only)

For a Gaussian error with the right sigma, median |error| / sigma = 0.674; the target band is
0.5 - 2. ``--calibrate`` picks stfm_core.pose.SYSTEMATIC_PIXEL_STD (the one global constant) so
that the pooled median over the *synthetic* groups is 0.674; it refuses to calibrate on any other
set (the real sets are a check, never a fit). Pairs: up to ``--max-pairs`` per set, evenly spaced.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stfm_core import pose as P  # noqa: E402
from stfm_core.errors import StfmError  # noqa: E402
from stfm_core.evaluation.readers import open_dataset  # noqa: E402
from stfm_core.evaluation.types import EvalPair, PoseGT  # noqa: E402
from stfm_core.geometry import se3_inverse  # noqa: E402
from stfm_core.matchers import PairMatcher, load_matcher  # noqa: E402

SETS = {"synthetic": ("synthetic", None), "tum": ("tum-rgbd", "tum-rgbd"), "kitti": ("kitti", "kitti-odometry")}
GAUSSIAN_MEDIAN_ABS = 0.674
GROUPS = ("rotation", "translation dir", "translation metric")


@dataclass
class GroupSample:
    """|error| / sigma of one pose's axes in one group, with what the covariance was built from
    (so that it can be recomputed for another SYSTEMATIC_PIXEL_STD)."""

    z: np.ndarray  # (axes,)
    variance_px2: float
    num_inliers: int


def _noise(variance: float, n: int, systematic: float) -> float:
    return variance + n * systematic**2


def evaluate_pose(est: P.EstimatedPose, gt: PoseGT, metric: bool) -> dict[str, GroupSample]:
    """The error / sigma of one estimated pose against the ground truth, per group."""
    T_est, T_gt = est.T_1in0, se3_inverse(gt.T_0to1)
    C = est.covariance
    out: dict[str, GroupSample] = {}
    variance, n = est.residual_std_px**2, est.num_inliers
    rotation_error = P.so3_log(T_gt[:3, :3] @ T_est[:3, :3].T)
    out["rotation"] = GroupSample(np.abs(rotation_error) / np.sqrt(np.diag(C)[3:]), variance, n)
    c_est, c_gt = T_est[:3, 3], T_gt[:3, 3]
    if metric:
        out["translation metric"] = GroupSample(np.abs(c_gt - c_est) / np.sqrt(np.diag(C)[:3]), variance, n)
    elif np.linalg.norm(c_gt) > 1e-9:
        B = P.direction_basis(c_est)
        error = B.T @ (c_gt / np.linalg.norm(c_gt))  # small-angle direction error across c_est
        sigma = np.sqrt(np.diag(B.T @ C[:3, :3] @ B))
        out["translation dir"] = GroupSample(np.abs(error) / sigma, variance, n)
    return out


def run_pair(matcher: PairMatcher, pair: EvalPair, ransac_px: float) -> list[dict[str, GroupSample]]:
    """Essential-matrix (and, with depth, PnP) pose of one pair, evaluated; [] when none."""
    assert isinstance(pair.gt, PoseGT)
    result = matcher.match(pair.image0, pair.image1)
    k0 = np.asarray(result.keypoints0, np.float64)
    k1 = np.asarray(result.keypoints1, np.float64)
    samples = []
    est = P.essential_pose(k0, k1, pair.gt.K0, pair.gt.K1, thresh_px=ransac_px)
    if est is not None and est.num_inliers >= 15:
        samples.append(evaluate_pose(est, pair.gt, metric=False))
    if pair.depth0 is not None:
        h, w = pair.depth0.shape
        xi = np.clip(np.round(k0[:, 0]).astype(int), 0, w - 1)
        yi = np.clip(np.round(k0[:, 1]).astype(int), 0, h - 1)
        est = P.pnp_pose(k0, k1, pair.depth0[yi, xi], pair.gt.K0, pair.gt.K1, thresh_px=ransac_px)
        if est is not None and est.num_inliers >= 15:
            samples.append(evaluate_pose(est, pair.gt, metric=True))
    return samples


def collect(matcher: PairMatcher, name: str, data: Optional[Path], max_pairs: int,
            ransac_px: float) -> dict[str, list[GroupSample]]:
    reader_name, folder = SETS[name]
    reader = open_dataset(reader_name, None if folder is None else data / folder)
    indices = np.unique(np.linspace(0, len(reader) - 1, min(max_pairs, len(reader))).round().astype(int))
    groups: dict[str, list[GroupSample]] = {g: [] for g in GROUPS}
    for i in indices:
        for sample in run_pair(matcher, reader.load(int(i)), ransac_px):
            for group, value in sample.items():
                groups[group].append(value)
    return groups


def median_ratio(samples: list[GroupSample], systematic: float) -> float:
    """Median |error| / sigma over the samples' axes had SYSTEMATIC_PIXEL_STD been ``systematic``."""
    if not samples:
        return float("nan")
    base = P.SYSTEMATIC_PIXEL_STD
    z = [s.z * np.sqrt(_noise(s.variance_px2, s.num_inliers, base) / _noise(s.variance_px2, s.num_inliers, systematic))
         for s in samples]
    return float(np.median(np.concatenate(z)))


def calibrate(groups: dict[str, list[GroupSample]]) -> float:
    """SYSTEMATIC_PIXEL_STD (px) whose pooled median |error| / sigma is GAUSSIAN_MEDIAN_ABS."""
    pooled = [s for g in GROUPS for s in groups[g]]
    lo, hi = 0.0, 5.0
    if median_ratio(pooled, lo) <= GAUSSIAN_MEDIAN_ABS:
        return 0.0
    for _ in range(60):  # the median falls monotonically as the constant grows
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if median_ratio(pooled, mid) > GAUSSIAN_MEDIAN_ABS else (lo, mid)
    return 0.5 * (lo + hi)


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=Path("../shared/data"),
                        help="folder with tum-rgbd/ and kitti-odometry/")
    parser.add_argument("--sets", default="synthetic,tum,kitti", help=f"comma-separated of {', '.join(SETS)}")
    parser.add_argument("--max-pairs", type=int, default=12, help="pairs per set (evenly spaced), default 12")
    parser.add_argument("--weights", default=None, help="checkpoint or a name of stfm_core.matchers.MATCHER_NAMES "
                        "(default: the embedded student)")
    parser.add_argument("--ransac-px", type=float, default=1.0, help="RANSAC threshold, px (the node's default)")
    parser.add_argument("--calibrate", action="store_true",
                        help="fit SYSTEMATIC_PIXEL_STD on the synthetic set (only) and print it")
    args = parser.parse_args(argv)
    names = [s.strip() for s in args.sets.split(",") if s.strip()]
    unknown = [s for s in names if s not in SETS]
    if unknown or args.max_pairs < 1:
        print(f"error: unknown set(s) {unknown} (known: {', '.join(SETS)})" if unknown
              else "error: --max-pairs must be >= 1", file=sys.stderr)
        return 2
    if args.calibrate and names != ["synthetic"]:
        print("error: --calibrate fits on the held-out synthetic set only: use --sets synthetic", file=sys.stderr)
        return 2
    try:
        matcher = load_matcher(args.weights)
        results = {}
        for name in names:
            start = time.perf_counter()
            results[name] = collect(matcher, name, args.data, args.max_pairs, args.ransac_px)
            print(f"# {name}: {time.perf_counter() - start:.0f} s", file=sys.stderr)
    except StfmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    systematic = calibrate(results["synthetic"]) if args.calibrate else P.SYSTEMATIC_PIXEL_STD
    print(f"median |error| / sigma (Gaussian: {GAUSSIAN_MEDIAN_ABS}; target 0.5-2), "
          f"SYSTEMATIC_PIXEL_STD = {systematic:.4g} px, weights: {args.weights or 'the embedded student'}")
    print(f"{'set':<10} " + " ".join(f"{g:>22}" for g in GROUPS))
    for name, groups in results.items():
        cells = []
        for g in GROUPS:
            ratio = median_ratio(groups[g], systematic)
            cells.append("n/a" if np.isnan(ratio) else f"{ratio:.2f} (n={len(groups[g])})")
        print(f"{name:<10} " + " ".join(f"{c:>22}" for c in cells))
    if args.calibrate:
        print(f"calibrated SYSTEMATIC_PIXEL_STD = {systematic:.4f} px (set it in stfm_core/pose.py)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
