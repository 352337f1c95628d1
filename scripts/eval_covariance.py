#!/usr/bin/env python3
"""How honest the published pose covariance is: median |error| / sigma per axis group.

    .venv/bin/python scripts/eval_covariance.py --data ../shared/data               # all sets
    .venv/bin/python scripts/eval_covariance.py --sets synthetic --calibrate        # fit the constant
    .venv/bin/python scripts/eval_covariance.py --sets tum,kitti --max-pairs 10 --weights runs/x/model.pt

Runs the matcher (the embedded student by default) on held-out synthetic pairs, TUM RGB-D and
KITTI (``--data``: the shared folder; read with stfm_core.evaluation.readers), then the
pipeline's pose estimation (stfm_core.pose: essential matrix; and PnP on depth where the set has
depth) and compares each error with the published covariance (pose of camera 1 in camera 0's
frame, camera-0 axes), per axis group and pose model (E: essential matrix, unit translation;
PnP: on the set's depth, metric):

    rotation (E), rotation (PnP)   3 axes, rotation vector of R_gt R_est^T (rad) / sigma
    translation dir (E)            2 axes across the estimated unit direction (magnitude unknown)
    translation metric (PnP)       3 axes, metres

Sets: ``synthetic`` = the held-out validation seeds of the training renderer at 640x480, the
resolution users run (`stfm_core.training.validation.validation_pairs`; rooms as in data mix v1 and
KITTI-like streets, half each; textures from ``--texture-dir``, the training photos);
``synthetic1280`` = the same held-out seeds rendered at 1280x960, which the matcher downscales to
640x480: the check of how the errors the covariance assumes grow with the image pixels per matcher
pixel p (`stfm_core.matchers.matcher_pixel_scale`; 2 there, 1.23 on KITTI): the model's
``p ** ERROR_SCALE_EXPONENT`` (stfm_core.pose), and, on such a set, two more rows, ``(p^0)`` (the
errors taken as in the matcher's pixels, the model before it took p into account) and ``(p^1)``
(errors growing with the downscale); ``synthetic320`` = the 320x240 procedural rooms of ``stfm eval
--dataset synthetic`` (a reference: the matcher's shared error in pixels is larger on those small
images); ``tum``, ``kitti``.

For a Gaussian error with the right sigma, median |error| / sigma = 0.674; the target band is
0.5 - 2. ``--calibrate`` picks the shared-error constants of stfm_core.pose so that the pooled
median over the ``synthetic`` set's groups of each pose model is 0.674: SYSTEMATIC_SAMPSON_STD
from the E groups, SYSTEMATIC_PIXEL_STD from the PnP groups; it refuses to calibrate on any other
set (the real sets are a check, never a fit). Pairs: up to ``--max-pairs`` per set,
evenly spaced (``synthetic``: the first seeds of each family).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Optional

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stfm_core import pose as P  # noqa: E402
from stfm_core.errors import StfmError  # noqa: E402
from stfm_core.evaluation.readers import open_dataset  # noqa: E402
from stfm_core.evaluation.types import EvalPair, PoseGT  # noqa: E402
from stfm_core.geometry import se3_inverse  # noqa: E402
from stfm_core.matchers import PairMatcher, load_matcher, matcher_pixel_scale  # noqa: E402
from stfm_core.training.validation import validation_pairs  # noqa: E402

READER_SETS = {"synthetic320": ("synthetic", None), "tum": ("tum-rgbd", "tum-rgbd"),
               "kitti": ("kitti", "kitti-odometry")}
SYNTHETIC_SIZES = {"synthetic": (640, 480), "synthetic1280": (1280, 960)}
SETS = (*SYNTHETIC_SIZES, *READER_SETS)
SYNTHETIC_FAMILIES = ("rooms_v1", "street")
GAUSSIAN_MEDIAN_ABS = 0.674
GROUPS = ("rotation (E)", "translation dir (E)", "rotation (PnP)", "translation metric (PnP)")
ESSENTIAL_GROUPS, PNP_GROUPS = GROUPS[:2], GROUPS[2:]


@dataclass
class GroupSample:
    """The error of one pose's axes in one group and the two parts of its variance, so that
    sigma can be recomputed for any shared-error constant c: ``variance = independent + c^2 *
    shared_per_c2`` (the covariance of stfm_core.pose is linear in c^2)."""

    error: np.ndarray  # (axes,) radians or metres
    independent: np.ndarray  # (axes,) variance with c = 0
    shared_per_c2: np.ndarray  # (axes,) variance added per unit c^2

    def z(self, systematic: float) -> np.ndarray:
        """(axes,) |error| / sigma with the constant ``systematic`` (px)."""
        return np.abs(self.error) / np.sqrt(self.independent + systematic**2 * self.shared_per_c2)


@contextlib.contextmanager
def shared_error_std(std: float) -> Iterator[None]:
    """Both constants of stfm_core.pose set to ``std`` px for the duration."""
    saved = P.SYSTEMATIC_SAMPSON_STD, P.SYSTEMATIC_PIXEL_STD
    P.SYSTEMATIC_SAMPSON_STD = P.SYSTEMATIC_PIXEL_STD = std
    try:
        yield
    finally:
        P.SYSTEMATIC_SAMPSON_STD, P.SYSTEMATIC_PIXEL_STD = saved


def evaluate_pose(T_est: np.ndarray, covariance: Callable[[], np.ndarray], gt: PoseGT,
                  metric: bool) -> dict[str, GroupSample]:
    """Per group, the error of the estimated pose of camera 1 in camera 0 (4, 4) against the
    ground truth, with the variance parts of ``covariance()`` (the pose's published (6, 6))."""
    with shared_error_std(0.0):
        C0 = covariance()
    with shared_error_std(1.0):
        C1 = covariance()
    T_gt = se3_inverse(gt.T_0to1)
    out: dict[str, GroupSample] = {}

    def sample(error: np.ndarray, A: np.ndarray) -> GroupSample:
        """A (axes, 6) picks the group's axes of the published covariance."""
        v0, v1 = np.diag(A @ C0 @ A.T), np.diag(A @ C1 @ A.T)
        return GroupSample(error, v0, v1 - v0)

    rotation_axes = np.eye(6)[3:]
    rotation_group = "rotation (PnP)" if metric else "rotation (E)"
    out[rotation_group] = sample(P.so3_log(T_gt[:3, :3] @ T_est[:3, :3].T), rotation_axes)
    c_est, c_gt = T_est[:3, 3], T_gt[:3, 3]
    if metric:
        out["translation metric (PnP)"] = sample(c_gt - c_est, np.eye(6)[:3])
    elif np.linalg.norm(c_gt) > 1e-9:
        B = P.direction_basis(c_est)  # small-angle direction error across c_est
        across = np.concatenate([B.T, np.zeros((2, 3))], axis=1)
        out["translation dir (E)"] = sample(B.T @ (c_gt / np.linalg.norm(c_gt)), across)
    return out


def run_pair(matcher: PairMatcher, pair: EvalPair, ransac_px: float,
             error_scales: tuple[float, ...]) -> list[list[dict[str, GroupSample]]]:
    """Essential-matrix (and, with depth, PnP) pose of one pair, evaluated with the covariance at
    each of ``error_scales`` (stfm_core.pose); per scale, [] when no pose."""
    gt = pair.gt
    assert isinstance(gt, PoseGT)
    result = matcher.match(pair.image0, pair.image1)
    k0 = np.asarray(result.keypoints0, np.float64)
    k1 = np.asarray(result.keypoints1, np.float64)
    return [_evaluated(k0, k1, gt, pair.depth0, ransac_px, scale) for scale in error_scales]


def _evaluated(k0: np.ndarray, k1: np.ndarray, gt: PoseGT, depth0: Optional[np.ndarray], ransac_px: float,
               error_scale: float) -> list[dict[str, GroupSample]]:
    samples = []
    est = P.essential_pose(k0, k1, gt.K0, gt.K1, thresh_px=ransac_px, error_scale=error_scale)
    if est is not None and est.num_inliers >= 15:
        rel, inl = est.relative, est.relative.inliers
        samples.append(evaluate_pose(
            est.T_1in0,
            lambda: P.essential_covariance(k0[inl], k1[inl], rel.R, rel.t, gt.K0, gt.K1, error_scale)[0], gt,
            metric=False))
    if depth0 is not None:
        h, w = depth0.shape
        xi = np.clip(np.round(k0[:, 0]).astype(int), 0, w - 1)
        yi = np.clip(np.round(k0[:, 1]).astype(int), 0, h - 1)
        depth = depth0[yi, xi]
        est = P.pnp_pose(k0, k1, depth, gt.K0, gt.K1, thresh_px=ransac_px, error_scale=error_scale)
        if est is not None and est.num_inliers >= 15:
            rel = est.relative
            samples.append(evaluate_pose(
                est.T_1in0, lambda: P.pnp_covariance(rel, k0, k1, depth, gt.K0, gt.K1, error_scale)[0], gt,
                metric=True))
    return samples


def synthetic_pairs(max_pairs: int, texture_dir: Optional[Path], size: tuple[int, int]) -> list[EvalPair]:
    """The held-out validation pairs at ``size`` (W, H), max_pairs split over SYNTHETIC_FAMILIES."""
    per_family = max(1, max_pairs // len(SYNTHETIC_FAMILIES))
    texture = None if texture_dir is None else str(texture_dir)
    return [EvalPair(name=p.name, image0=p.image0, image1=p.image1, gt=PoseGT(K0=p.K0, K1=p.K1, T_0to1=p.T_0to1),
                     depth0=p.depth0, depth1=p.depth1)
            for family in SYNTHETIC_FAMILIES
            for p in validation_pairs(per_family, *size, texture, family)]


def set_pairs(name: str, data: Path, max_pairs: int, texture_dir: Optional[Path]) -> Iterator[EvalPair]:
    """Up to max_pairs pairs of one set (evenly spaced for the reader sets)."""
    if name in SYNTHETIC_SIZES:
        yield from synthetic_pairs(max_pairs, texture_dir, SYNTHETIC_SIZES[name])
        return
    reader_name, folder = READER_SETS[name]
    reader = open_dataset(reader_name, None if folder is None else data / folder)
    indices = np.unique(np.linspace(0, len(reader) - 1, min(max_pairs, len(reader))).round().astype(int))
    for i in indices:
        yield reader.load(int(i))


ERROR_MODELS = ("", " (p^0)", " (p^1)")  # the model's exponent, then 0 and 1: row suffixes


def collect(matcher: PairMatcher, pairs: Iterable[EvalPair],
            ransac_px: float) -> dict[str, dict[str, list[GroupSample]]]:
    """Per error model (ERROR_MODELS: row suffix) the samples per group; the references p^0, p^1 only
    when some pair's pixel scale p is not 1."""
    out: dict[str, dict[str, list[GroupSample]]] = {m: {g: [] for g in GROUPS} for m in ERROR_MODELS}
    any_scaled = False
    for pair in pairs:
        p = matcher_pixel_scale(matcher, pair.image0.shape, pair.image1.shape)
        any_scaled |= p != 1.0
        scales = (P.pixel_error_scale(p), 1.0, p) if p != 1.0 else (1.0,)
        for model, samples in zip(ERROR_MODELS, run_pair(matcher, pair, ransac_px, scales)):
            for sample in samples:
                for group, value in sample.items():
                    out[model][group].append(value)
    return out if any_scaled else {"": out[""]}


def median_ratio(samples: list[GroupSample], systematic: float) -> float:
    """Median |error| / sigma over the samples' axes with the constant ``systematic`` (px)."""
    if not samples:
        return float("nan")
    return float(np.median(np.concatenate([s.z(systematic) for s in samples])))


def calibrate(groups: dict[str, list[GroupSample]], names: tuple[str, ...]) -> float:
    """The constant (px) whose pooled median |error| / sigma over the groups ``names`` is
    GAUSSIAN_MEDIAN_ABS."""
    pooled = [s for g in names for s in groups[g]]
    lo, hi = 0.0, 20.0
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
    parser.add_argument("--sets", default="synthetic,synthetic320,tum,kitti",
                        help=f"comma-separated of {', '.join(SETS)}")
    parser.add_argument("--texture-dir", type=Path, default=Path("../shared/data/train-photos"),
                        help="training photos for the synthetic set's textures (as in training)")
    parser.add_argument("--max-pairs", type=int, default=12, help="pairs per set (evenly spaced), default 12")
    parser.add_argument("--weights", default=None, help="checkpoint or a name of stfm_core.matchers.MATCHER_NAMES "
                        "(default: the embedded student)")
    parser.add_argument("--ransac-px", type=float, default=1.0, help="RANSAC threshold, px (the node's default)")
    parser.add_argument("--calibrate", action="store_true",
                        help="fit the shared-error constants on the synthetic set (only) and print them")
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
            pairs = tqdm(list(set_pairs(name, args.data, args.max_pairs, args.texture_dir)), desc=name,
                         unit="pair", file=sys.stderr)
            for model, groups in collect(matcher, pairs, args.ransac_px).items():
                results[name + model] = groups
            print(f"# {name}: {time.perf_counter() - start:.0f} s", file=sys.stderr)
    except StfmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    constants = {g: P.SYSTEMATIC_SAMPSON_STD if g in ESSENTIAL_GROUPS else P.SYSTEMATIC_PIXEL_STD for g in GROUPS}
    if args.calibrate:
        sampson = calibrate(results["synthetic"], ESSENTIAL_GROUPS)
        pixel = calibrate(results["synthetic"], PNP_GROUPS)
        constants = {g: sampson if g in ESSENTIAL_GROUPS else pixel for g in GROUPS}
    print(f"median |error| / sigma (Gaussian: {GAUSSIAN_MEDIAN_ABS}; target 0.5-2), "
          f"SYSTEMATIC_SAMPSON_STD = {constants[GROUPS[0]]:.4g} px (E), "
          f"SYSTEMATIC_PIXEL_STD = {constants[GROUPS[-1]]:.4g} px (PnP), "
          f"errors grow as p ** {P.ERROR_SCALE_EXPONENT:g}, "
          f"weights: {args.weights or 'the embedded student'}")
    print(f"{'set':<24} " + " ".join(f"{g:>25}" for g in GROUPS))
    for name, groups in results.items():
        cells = []
        for g in GROUPS:
            ratio = median_ratio(groups[g], constants[g])
            cells.append("n/a" if np.isnan(ratio) else f"{ratio:.2f} (n={len(groups[g])})")
        print(f"{name:<24} " + " ".join(f"{c:>25}" for c in cells))
    if args.calibrate:
        print(f"calibrated: SYSTEMATIC_SAMPSON_STD = {constants[GROUPS[0]]:.4f} px, SYSTEMATIC_PIXEL_STD = "
              f"{constants[GROUPS[-1]]:.4f} px (set them in stfm_core/pose.py)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
