#!/usr/bin/env python3
"""How honest the front end's covariances are: median |error| / sigma of the odometry on real sequences.

    .venv/bin/python scripts/eval_odometry_covariance.py                         # fr2_desk, fr1_xyz, 20 frames
    .venv/bin/python scripts/eval_odometry_covariance.py --sequences fr2_desk --max-frames 20
    .venv/bin/python scripts/eval_odometry_covariance.py --sequences fr2_desk,KITTI_sequence_1 --weights runs/x/model.pt
    .venv/bin/python scripts/eval_odometry_covariance.py --sequences "" --synthetic room_clip,street_drive@1241x376

Runs `stfm_core.frontend.FrontEnd` with the embedded student (or ``--weights``) over the sequences
of ``scripts/eval_vo.py`` (read and associated with ground truth by its ``find_sequences``): RGB
only (scale-free) always, and with depth (metric) where the sequence has depth. ``--synthetic``
adds the held-out synthetic clips of the promotion suite (`stfm_core.training.sequence_validation`,
validation seeds only: ``room_clip`` at 640x480, ``street_drive`` and ``corridor_walk`` at 1008x304,
or ``FAMILY@WxH``), ``--clips`` of them per family pooled into one row, RGB only and RGB-D: where
the real clips are outside the band, these say whether the model or the real data is to blame. Errors are
right perturbations, as the covariances (`stfm_core.frontend.types`): for an estimate T_hat and the
ground truth T, ``xi = (R_hat^T (t - t_hat), log(R_hat^T R))`` (translation first, the estimate's
camera axes), and each axis of xi is divided by the square root of the covariance's diagonal
entry for it. Axes whose variance is 0 (a segment's first frame) or UNOBSERVED_VARIANCE (the
translation of LOW_PARALLAX frames, LOST frames) are left out. Per table cell, the median of
|xi_i| / sigma_i pooled over the 3 rotation or the 3 position axes of all frames (n = axes
counted). A calibrated Gaussian gives 0.674; the target band is 0.5 - 2.

    (a) relative: ``T_keyframe_camera`` against ``inv(T_gt[keyframe]) @ T_gt[frame]`` with
        ``covariance``. Scale-free runs are in units of their segment's first baseline (the
        convention), so the ground-truth translation is divided by the true length of that
        baseline (the translation of the segment's first frame with a translation, in its
        keyframe); that frame's error along the baseline is then 0 by definition.
    (b) world, aligned: ``T_world_camera`` against the ground truth (both in the first camera's
        frame) after `stfm_core.evaluation.trajectory.align_trajectory`: Sim(3) (Umeyama; a scale
        about the origin where too few positions) for scale-free runs; metric runs are compared as
        they are (the rigid alignment the shared first pose fixes, the one ``world_covariance``
        refers to). Position errors of scale-free runs are divided by the alignment's scale
        (metres -> segment units) before dividing by sigma, with ``world_covariance``.
    (c) world, anchored: as (b) without any fitted alignment: the shared first pose and, for
        scale-free runs, the unit of (a). This is what ``world_covariance`` claims exactly; (b)
        also lets the alignment absorb part of the error, and moves the first frames, whose
        covariance is small, off their pose: its rotation column is inflated by that, and it is
        meaningless where few frames translate (Sim(3) of a nearly still trajectory, e.g. KITTI
        clips tracked mostly FEW_MATCHES / rotation only).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from eval_vo import Sequence, find_sequences, make_matchers  # noqa: E402

from stfm_core import pose as stfm_pose  # noqa: E402
from stfm_core.evaluation.trajectory import align_trajectory  # noqa: E402
from stfm_core.frontend import UNOBSERVED_VARIANCE, FrameResult, FrontEnd, FrontEndConfig  # noqa: E402
from stfm_core.geometry import se3_inverse  # noqa: E402
from stfm_core.matchers import PairMatcher  # noqa: E402
from stfm_core.training.sequence_validation import SEQUENCE_FAMILIES, validation_sequences  # noqa: E402
from stfm_core.training.validation import PROMOTION_SUITE  # noqa: E402

GAUSSIAN_MEDIAN_ABS = 0.674
DEFAULT_SEQUENCES = "fr2_desk,fr1_xyz"
# the suite's format of each clip family
SUITE_SIZES = {family: (width, height) for family, width, height in PROMOTION_SUITE if family in SEQUENCE_FAMILIES}


def right_error(T_est: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """(6,) xi with ``T_gt = T_est exp(xi)`` to first order: (R_est^T (t_gt - t_est), log(R_est^T R_gt))."""
    R = T_est[:3, :3]
    return np.concatenate([R.T @ (T_gt[:3, 3] - T_est[:3, 3]), stfm_pose.so3_log(R.T @ T_gt[:3, :3])])


def ratios(error: np.ndarray, covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|error| / sigma of the (rotation (<=3,), position (<=3,)) axes of a (6,) error with a (6, 6)
    covariance, leaving out axes with variance 0 or UNOBSERVED_VARIANCE."""
    variance = np.diag(covariance)
    known = (variance > 0) & (variance < 0.5 * UNOBSERVED_VARIANCE)
    z = np.abs(error) / np.sqrt(np.where(known, variance, 1.0))
    return z[3:][known[3:]], z[:3][known[:3]]


@dataclass
class Pooled:
    """|error| / sigma values of one table cell: rotation and position axes."""

    rotation: list[float]
    position: list[float]

    def add(self, z: tuple[np.ndarray, np.ndarray]) -> None:
        self.rotation.extend(z[0].tolist())
        self.position.extend(z[1].tolist())

    @staticmethod
    def cell(values: list[float]) -> str:
        return f"{np.median(values):.2f} ({len(values)})" if values else "n/a"


@dataclass
class Row:
    sequence: str
    mode: str
    frames: int
    statuses: str
    alignment: str
    relative: Pooled
    aligned: Pooled
    anchored: Pooled


def run_sequence(sequence: Sequence, matcher: PairMatcher, use_depth: bool) -> tuple[list[FrameResult], np.ndarray]:
    """Front-end results per frame and the ground truth (F, 4, 4) in the first camera's frame."""
    mode = "metric" if use_depth else "scale-free"
    frames = tqdm(sequence.frames(), total=sequence.num_frames, desc=f"{sequence.name} {mode}", unit="frame",
                  leave=False)
    return run_frames(((f.image, f.stamp, f.K, f.depth, f.T_world_camera) for f in frames), matcher, use_depth)


def run_frames(frames: Iterable[tuple[np.ndarray, float, np.ndarray, Optional[np.ndarray], np.ndarray]],
               matcher: PairMatcher, use_depth: bool) -> tuple[list[FrameResult], np.ndarray]:
    """The front end over (image, stamp s, K, depth, T_world_camera) frames: results per frame and
    the ground truth (F, 4, 4) in the first camera's frame."""
    frontend = FrontEnd(matcher, FrontEndConfig())
    results, gt = [], []
    for image, stamp, K, depth, T_world_camera in frames:
        results.append(frontend.process(image, stamp, K, depth=depth if use_depth else None))
        gt.append(T_world_camera)
    gt_arr = np.stack(gt)
    return results, np.einsum("ij,fjk->fik", se3_inverse(gt_arr[0]), gt_arr)


def synthetic_rows(spec: str, clips: int, texture_dir: Optional[Path], matcher: PairMatcher) -> list[Row]:
    """One scale-free and one metric row pooling ``clips`` held-out clips of ``FAMILY[@WxH]``."""
    family, _, size = spec.partition("@")
    if family not in SUITE_SIZES:
        raise SystemExit(f"unknown synthetic family {family!r}; known: {', '.join(SUITE_SIZES)}")
    try:
        width, height = (int(v) for v in size.split("x")) if size else SUITE_SIZES[family]
    except ValueError:
        raise SystemExit(f"--synthetic {spec!r}: the size is WxH, e.g. {family}@1241x376") from None
    sequences = validation_sequences(clips, width, height, None if texture_dir is None else str(texture_dir), family)
    rows = []
    for use_depth in (False, True):
        mode = "metric" if use_depth else "scale-free"
        per_clip = [evaluate("", *run_frames(((f.image, f.stamp_s, f.K, f.depth, f.T_world_camera) for f in clip),
                                             matcher, use_depth))
                    for clip in tqdm(sequences, desc=f"{spec} {mode}", unit="clip", leave=False)]
        rows.append(pooled_row(f"synthetic {family} {width}x{height} x{clips}", per_clip))
    return rows


def pooled_row(name: str, rows: list[Row]) -> Row:
    """The rows of several clips as one: their |error| / sigma values and statuses together."""
    counts: dict[str, int] = {}
    for row in rows:
        for item in row.statuses.split():
            key, value = item.split("=")
            counts[key] = counts.get(key, 0) + int(value)
    alignments = sorted({row.alignment for row in rows})
    return Row(name, rows[0].mode, sum(r.frames for r in rows), " ".join(f"{k}={v}" for k, v in counts.items()),
               "/".join(alignments),
               *(Pooled([v for r in rows for v in getattr(r, cell).rotation],
                        [v for r in rows for v in getattr(r, cell).position])
                 for cell in ("relative", "aligned", "anchored")))


def segment_units(results: list[FrameResult], gt: np.ndarray) -> dict[int, float]:
    """Segment -> metres per unit: 1 for metric segments, else the true length of the segment's
    first baseline (its first frame whose translation is observed); segments without one are left out."""
    units: dict[int, float] = {}
    for r in results:
        if r.segment in units or r.frame_index == r.keyframe_index:
            continue
        if r.metric_scale:
            units[r.segment] = 1.0
        elif np.all(np.diag(r.covariance)[:3] < 0.5 * UNOBSERVED_VARIANCE):
            T_gt = se3_inverse(gt[r.keyframe_index]) @ gt[r.frame_index]
            units[r.segment] = float(np.linalg.norm(T_gt[:3, 3]))
    return units


def in_units(T: np.ndarray, unit: float) -> np.ndarray:
    out = T.copy()
    out[:3, 3] /= unit
    return out


def evaluate(name: str, results: list[FrameResult], gt: np.ndarray) -> Row:
    metric = results[0].metric_scale
    units = segment_units(results, gt)
    relative, aligned, anchored = Pooled([], []), Pooled([], []), Pooled([], [])
    stamps = np.array([r.stamp for r in results])
    poses = np.stack([r.T_world_camera for r in results])
    alignment = align_trajectory(stamps, poses, gt, metric)
    aligned_poses = alignment.estimate.poses_se3
    for r in results:
        if r.segment not in units:
            continue
        unit = units[r.segment]
        T_gt_rel = se3_inverse(gt[r.keyframe_index]) @ gt[r.frame_index]
        relative.add(ratios(right_error(r.T_keyframe_camera, in_units(T_gt_rel, unit)), r.covariance))
        error = right_error(aligned_poses[r.frame_index], gt[r.frame_index])
        error[:3] /= alignment.scale
        aligned.add(ratios(error, r.world_covariance))
        anchored.add(ratios(right_error(r.T_world_camera, in_units(gt[r.frame_index], unit)), r.world_covariance))
    counts: dict[str, int] = {}
    for r in results:
        counts[r.status.name] = counts.get(r.status.name, 0) + 1
    statuses = " ".join(f"{k[:4]}={v}" for k, v in counts.items())
    return Row(name, "metric" if metric else "scale-free", len(results), statuses,
               alignment.alignment, relative, aligned, anchored)


def table(rows: list[Row]) -> str:
    header = (f"{'sequence':<32} {'mode':<10} {'frames':>6} {'align':<5} "
              f"{'(a) rel rot':>12} {'(a) rel pos':>12} {'(b) aln rot':>12} {'(b) aln pos':>12} "
              f"{'(c) anc rot':>12} {'(c) anc pos':>12}  statuses")
    lines = [header, "-" * len(header)]
    for r in rows:
        cells = [r.relative.rotation, r.relative.position, r.aligned.rotation, r.aligned.position,
                 r.anchored.rotation, r.anchored.position]
        lines.append(f"{r.sequence:<32} {r.mode:<10} {r.frames:>6} {r.alignment:<5} "
                     + " ".join(f"{Pooled.cell(c):>12}" for c in cells) + f"  {r.statuses}")
    return "\n".join(lines)


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("../shared/data"),
                        help="the shared evaluation data (holds tum-rgbd/ and kitti-odometry/)")
    parser.add_argument("--sequences", default=DEFAULT_SEQUENCES,
                        help=f"comma-separated names of scripts/eval_vo.py's sequences (default: {DEFAULT_SEQUENCES})")
    parser.add_argument("--max-frames", type=int, default=20, help="first N frames of each sequence (default 20)")
    parser.add_argument("--weights", type=Path, default=None, help="stfm checkpoint (default: the embedded student)")
    parser.add_argument("--threads", type=int, default=1, help="torch / OpenCV threads")
    parser.add_argument("--synthetic", default="",
                        help="comma-separated held-out synthetic clip families, FAMILY or FAMILY@WxH "
                             f"({', '.join(SUITE_SIZES)}); default none")
    parser.add_argument("--clips", type=int, default=8, help="held-out clips per synthetic family (default 8)")
    parser.add_argument("--texture-dir", type=Path, default=Path("../shared/data/train-photos"),
                        help="training photos for the synthetic clips' textures (as in the suite)")
    args = parser.parse_args(argv)

    import cv2
    import torch

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    if args.max_frames < 2:
        raise SystemExit("--max-frames must be >= 2")
    names = [s.strip() for s in args.sequences.split(",") if s.strip()]
    if names and not args.data.is_dir():
        raise SystemExit(f"no data folder {args.data}")
    if args.clips < 1:
        raise SystemExit("--clips must be >= 1")
    matcher = make_matchers(["stfm"], args.weights, {})["stfm"]
    sequences = find_sequences(args.data, names, args.max_frames) if names else []
    rows = []
    for spec in (s.strip() for s in args.synthetic.split(",") if s.strip()):
        rows += synthetic_rows(spec, args.clips, args.texture_dir if args.texture_dir.is_dir() else None, matcher)
    for sequence in sequences:
        if sequence.num_frames < 2:
            print(f"skipping {sequence.name}: {sequence.num_frames} frame(s) with ground truth", file=sys.stderr)
            continue
        for use_depth in (False, True) if sequence.has_depth else (False,):
            results, gt = run_sequence(sequence, matcher, use_depth)
            rows.append(evaluate(sequence.name, results, gt))
    print("$ " + " ".join(["python", *sys.argv]))
    print(f"median |error| / sigma (n axes) of the front end's covariances; Gaussian {GAUSSIAN_MEDIAN_ABS}, "
          f"target 0.5-2; SYSTEMATIC_PIXEL_STD = {stfm_pose.SYSTEMATIC_PIXEL_STD:.4g} px; "
          f"weights: {args.weights or 'the embedded student'}")
    print(table(rows))
    return 0 if rows else 1


if __name__ == "__main__":
    sys.exit(main())
