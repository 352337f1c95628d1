#!/usr/bin/env python3
"""Visual odometry of the stfm front end on the real sequences with ground truth, beside SIFT and the peers.

    .venv/bin/python scripts/eval_vo.py --data ../shared/data              # embedded student + SIFT
    .venv/bin/python scripts/eval_vo.py --data ../shared/data --weights runs/x/model.pt --max-frames 10
    .venv/bin/python scripts/eval_vo.py --data ../shared/data --methods sift --sequences fr2_desk,KITTI_sequence_1
    .venv/bin/python scripts/eval_vo.py --data ../shared/data --methods stfm,sift,xfeat_lighterglue,aliked_lightglue

Runs `stfm_core.frontend.FrontEnd` over TUM fr2_desk (RGB, scale-free), TUM fr1_xyz (RGB-D,
metric: 2 frames only) and the three KITTI clips (gray, scale-free), once per matcher in the same
run (any of VO_METHODS, loaded by stfm_core.matchers.load_matcher), and prints per sequence and matcher:
  * tracking: frames per status (VALID / FEW_MATCHES / LOW_PARALLAX / LOST), keyframes, mean
    track length (frames per track id), seconds per frame;
  * evo APE (translation RMSE, m) and RPE between consecutive frames (translation RMSE, m;
    rotation RMSE, deg). Metric runs are compared in the first camera's frame as they are;
    scale-free runs are Sim(3)-aligned (Umeyama; scale only when the positions are too few or
    collinear for Sim(3); the "align" column says which);
  * relative pose error per frame pair, LoFTR style: median rotation and translation-direction
    error (deg) of consecutive-frame motions (a pair without translation, e.g. LOW_PARALLAX or
    LOST, counts as a translation failure: inf);
  * drift: end-point position error over the ground-truth path length (%), the trajectories
    sharing their first pose (and, scale-free, the Sim(3) scale).
Writes TUM-format trajectories, results.json and a top-down trajectory plot (PNG) under --out.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stfm_core.errors import StfmError  # noqa: E402
from stfm_core.evaluation.readers.kitti import KittiOdometryReader  # noqa: E402
from stfm_core.evaluation.readers.tum import TumRgbdReader  # noqa: E402
from stfm_core.evaluation.trajectory import align_trajectory, consecutive_pose_errors, trajectory_error  # noqa: E402
from stfm_core.frontend import FrameResult, FrontEnd, FrontEndConfig, TrackingStatus  # noqa: E402
from stfm_core.geometry import rotation_to_quaternion, se3_inverse  # noqa: E402
from stfm_core.image_io import read_rgb  # noqa: E402
from stfm_core.matchers import PairMatcher, load_matcher  # noqa: E402
from stfm_core.settings import add_setting_flags, settings_from_flags  # noqa: E402

KITTI_FPS = 10.0  # the clips carry no time stamps; KITTI odometry runs at 10 Hz


@dataclass(frozen=True)
class SequenceFrame:
    """image (H, W, 3) uint8 RGB, undistorted; depth (H, W) float32 m or None; T_world_camera GT."""

    stamp: float
    image: np.ndarray
    depth: Optional[np.ndarray]
    K: np.ndarray
    T_world_camera: np.ndarray


@dataclass(frozen=True)
class Sequence:
    name: str
    has_depth: bool
    num_frames: int
    frames: Callable[[], Iterator[SequenceFrame]]  # loads lazily, one frame at a time


# -- data ------------------------------------------------------------------------------------------
def tum_sequence(folder: Path, max_frames: Optional[int]) -> Sequence:
    """Frames of a TUM folder with their nearest GT pose (the evaluation reader's association)."""
    frames = TumRgbdReader.sequence_frames(folder)[:max_frames]
    has_depth = bool(frames) and all(f.depth is not None for f in frames)

    def load() -> Iterator[SequenceFrame]:
        for f in frames:
            image, depth = TumRgbdReader.load_frame(f)
            yield SequenceFrame(float(f.rgb.stem), image, depth, f.camera.K, f.T_w_c)

    return Sequence(f"tum/{folder.name}", has_depth, len(frames), load)


def kitti_sequence(folder: Path, max_frames: Optional[int]) -> Sequence:
    seq = KittiOdometryReader.read_sequence(folder)
    images = seq.images[:max_frames]

    def load() -> Iterator[SequenceFrame]:
        for path in images:
            index = int(path.stem)
            yield SequenceFrame(index / KITTI_FPS, read_rgb(path), None, seq.K, seq.poses[index])

    return Sequence(f"kitti/{folder.name}", False, len(images), load)


def find_sequences(data: Path, names: Optional[list[str]], max_frames: Optional[int]) -> list[Sequence]:
    candidates = {
        "fr2_desk": lambda: tum_sequence(data / "tum-rgbd" / "fr2_desk", max_frames),
        "fr1_xyz": lambda: tum_sequence(data / "tum-rgbd" / "fr1_xyz", max_frames),
        **{name: (lambda name=name: kitti_sequence(data / "kitti-odometry" / name, max_frames))
           for name in ("KITTI_sequence_1", "KITTI_sequence_2", "seq00_frames000100-000119")},
    }
    unknown = set(names or []) - set(candidates)
    if unknown:
        raise SystemExit(f"unknown sequences {sorted(unknown)}; choose from {', '.join(candidates)}")
    sequences = []
    for name in names or list(candidates):
        try:
            sequences.append(candidates[name]())
        except (StfmError, OSError) as exc:
            print(f"skipping {name}: {exc}", file=sys.stderr)
    return sequences


# -- running ---------------------------------------------------------------------------------------
@dataclass
class Run:
    sequence: str
    method: str
    metric_scale: bool
    stamps: np.ndarray  # (F,)
    poses: np.ndarray  # (F, 4, 4) estimated T_world_camera
    gt: np.ndarray  # (F, 4, 4) ground truth, in the first camera's frame
    statuses: list[str]
    keyframes: int
    mean_track_length: float
    seconds_per_frame: float


def run_frontend(sequence: Sequence, method: str, matcher: PairMatcher, use_depth: bool) -> Run:
    frontend = FrontEnd(matcher, FrontEndConfig())
    results: list[FrameResult] = []
    gt = []
    track_lengths: dict[int, int] = {}
    start = time.perf_counter()
    for frame in tqdm(sequence.frames(), total=sequence.num_frames, desc=f"{sequence.name} {method}", unit="frame",
                      leave=False):
        r = frontend.process(frame.image, frame.stamp, frame.K, depth=frame.depth if use_depth else None)
        results.append(r)
        gt.append(frame.T_world_camera)
        for track_id in r.tracks.ids.tolist():
            track_lengths[track_id] = track_lengths.get(track_id, 0) + 1
    elapsed = time.perf_counter() - start
    gt_arr = np.stack(gt)
    gt_arr = np.einsum("ij,fjk->fik", se3_inverse(gt_arr[0]), gt_arr)
    return Run(
        sequence=sequence.name, method=method, metric_scale=results[0].metric_scale,
        stamps=np.array([r.stamp for r in results]), poses=np.stack([r.T_world_camera for r in results]), gt=gt_arr,
        statuses=[r.status.name for r in results], keyframes=sum(r.is_keyframe for r in results),
        mean_track_length=float(np.mean(list(track_lengths.values()))) if track_lengths else 0.0,
        seconds_per_frame=elapsed / len(results))


# -- metrics (stfm_core.evaluation.trajectory: the same as stfm-replay --frontend reports) -----------
@dataclass
class Scores:
    sequence: str
    method: str
    mode: str
    alignment: str
    frames: int
    valid: int
    few: int
    low_parallax: int
    lost: int
    keyframes: int
    track_length: float
    ape_m: float
    rpe_trans_m: float
    rpe_rot_deg: float
    pair_rot_deg: float
    pair_trans_deg: float
    drift_pct: float
    s_per_frame: float


def score(run: Run) -> Scores:
    error = trajectory_error(run.stamps, run.poses, run.gt, run.metric_scale)
    rot, trans = consecutive_pose_errors(run.poses, run.gt)
    counts = {s: run.statuses.count(s.name) for s in TrackingStatus}
    return Scores(
        sequence=run.sequence, method=run.method, mode="metric" if run.metric_scale else "scale-free",
        alignment=error.alignment, frames=error.frames, valid=counts[TrackingStatus.VALID],
        few=counts[TrackingStatus.FEW_MATCHES],
        low_parallax=counts[TrackingStatus.LOW_PARALLAX], lost=counts[TrackingStatus.LOST], keyframes=run.keyframes,
        track_length=run.mean_track_length, ape_m=error.ape_rmse, rpe_trans_m=error.rpe_translation_rmse,
        rpe_rot_deg=error.rpe_rotation_rmse_deg, pair_rot_deg=float(np.median(rot)),
        pair_trans_deg=float(np.median(trans)), drift_pct=error.drift_pct, s_per_frame=run.seconds_per_frame)


# -- output ----------------------------------------------------------------------------------------
COLUMNS = [("sequence", "{:<34}"), ("method", "{:<17}"), ("mode", "{:<10}"), ("alignment", "{:<6}"),
           ("frames", "{:>6}"), ("valid", "{:>5}"),
           ("few", "{:>4}"), ("low_parallax", "{:>5}"), ("lost", "{:>4}"), ("keyframes", "{:>4}"),
           ("track_length", "{:>6.1f}"), ("ape_m", "{:>8.3f}"), ("rpe_trans_m", "{:>8.3f}"),
           ("rpe_rot_deg", "{:>7.2f}"), ("pair_rot_deg", "{:>7.2f}"), ("pair_trans_deg", "{:>7.2f}"),
           ("drift_pct", "{:>7.1f}"), ("s_per_frame", "{:>6.2f}")]
HEADERS = {"alignment": "align", "low_parallax": "lowp", "keyframes": "kfs", "track_length": "trk", "ape_m": "APE m",
           "rpe_trans_m": "RPEt m", "rpe_rot_deg": "RPEr°", "pair_rot_deg": "pR°", "pair_trans_deg": "pt°",
           "drift_pct": "drift%", "s_per_frame": "s/fr"}


def table(scores: list[Scores]) -> str:
    def width(fmt: str) -> int:
        return int("".join(c for c in fmt.split(":")[1] if c.isdigit() or c == ".").split(".")[0])

    header = " ".join(HEADERS.get(k, k).rjust(width(f)) if ">" in f else HEADERS.get(k, k).ljust(width(f))
                      for k, f in COLUMNS)
    rows = [" ".join(f.format(getattr(s, k)) for k, f in COLUMNS) for s in scores]
    return "\n".join([header, "-" * len(header), *rows])


def write_tum(path: Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    lines = []
    for stamp, T in zip(stamps, poses):
        q = rotation_to_quaternion(T[:3, :3])
        lines.append(f"{stamp:.6f} " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], *q)))
    path.write_text("\n".join(lines) + "\n")


def plot(runs: list[Run], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r.sequence for r in runs))
    cols = min(3, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 4.5 * rows), squeeze=False)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    for ax, name in zip(axes.ravel(), names):
        group = [r for r in runs if r.sequence == name]
        gt = group[0].gt[:, :3, 3]
        ax.plot(gt[:, 0], gt[:, 2], "k-", lw=2, label="ground truth")
        for r in group:
            aligned = align_trajectory(r.stamps, r.poses, r.gt, r.metric_scale)
            xyz = aligned.estimate.positions_xyz
            label = f"{r.method} ({'metric' if r.metric_scale else aligned.alignment})"
            ax.plot(xyz[:, 0], xyz[:, 2], "o-", ms=2, lw=1, label=label)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=7)
    fig.suptitle("Front-end odometry, top view (camera x right, z forward of the first frame)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# -- main ------------------------------------------------------------------------------------------
VO_METHODS = ("stfm", "sift", "orb", "xfeat", "xfeat_star", "xfeat_lighterglue", "aliked_lightglue")


def make_matchers(methods: list[str], weights: Optional[Path], settings: dict[str, Any]) -> dict[str, PairMatcher]:
    """Method name -> matcher, by `stfm_core.matchers.load_matcher` ("stfm": the embedded student or
    ``weights`` with the match ``settings`` given; the others at full size with their defaults).
    Raises StfmError (a checkpoint that cannot load) and ImportError (a peer not installed)."""
    return {method: load_matcher((weights or "student") if method == "stfm" else method,
                                 **(settings if method == "stfm" else {}))
            for method in methods}


def main(argv: Optional[list[str]] = None) -> int:

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, metavar="DIR",
                        help="the shared evaluation data (holds tum-rgbd/ and kitti-odometry/), e.g. ../shared/data")
    parser.add_argument("--methods", default="stfm,sift",
                        help=f"comma-separated, from: {', '.join(VO_METHODS)} (the peers need requirements-peers.txt)")
    parser.add_argument("--weights", type=Path, default=None, help="checkpoint for stfm (default: embedded student)")
    parser.add_argument("--sequences", default=None, help="comma-separated subset (default: all)")
    parser.add_argument("--max-frames", type=int, default=None, help="first N frames of each sequence")
    parser.add_argument("--scale-free", action="store_true", help="ignore depth (fr1_xyz) and run scale-free")
    parser.add_argument("--out", type=Path, default=Path("out/eval_vo"))
    add_setting_flags(parser.add_argument_group(
        "match settings of stfm (the node's parameters, as in stfm eval; default: the Matcher's); "
        "--threads also sets OpenCV's and the other methods' torch threads"))
    args = parser.parse_args(argv)

    import cv2
    import torch

    if not args.data.is_dir():
        parser.error(f"no data folder {args.data}")
    if args.max_frames is not None and args.max_frames < 2:
        parser.error("--max-frames must be >= 2")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in VO_METHODS]
    if unknown:
        parser.error(f"unknown methods {unknown}; choose from {', '.join(VO_METHODS)}")
    if args.threads:
        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)  # SIFT / ORB and the RANSAC of the front end: the same budget for all
    try:
        matchers = make_matchers(methods, args.weights, settings_from_flags(args))
    except (StfmError, ImportError) as exc:
        parser.error(str(exc))
    names = [s.strip() for s in args.sequences.split(",")] if args.sequences else None
    sequences = find_sequences(args.data, names, args.max_frames)
    args.out.mkdir(parents=True, exist_ok=True)

    runs: list[Run] = []
    for sequence in sequences:
        if sequence.num_frames < 2:
            print(f"skipping {sequence.name}: {sequence.num_frames} frame(s) with ground truth, 2 needed",
                  file=sys.stderr)
            continue
        for method, matcher in matchers.items():
            if matcher.is_teacher and not sequence.has_depth:
                print(f"skipping {sequence.name} for {method}: the RGB-D teacher needs depth", file=sys.stderr)
                continue
            use_depth = sequence.has_depth and not args.scale_free
            run = run_frontend(sequence, method, matcher, use_depth)
            runs.append(run)
            stem = f"{sequence.name.replace('/', '_')}_{method}"
            write_tum(args.out / f"{stem}.txt", run.stamps, run.poses)
            write_tum(args.out / f"{sequence.name.replace('/', '_')}_gt.txt", run.stamps, run.gt)
    if not runs:
        raise SystemExit("nothing ran")
    scores = [score(r) for r in runs]
    print(table(scores))
    plot(runs, args.out / "trajectories.png")
    (args.out / "results.json").write_text(json.dumps(
        {"args": {k: str(v) for k, v in vars(args).items()}, "scores": [asdict(s) for s in scores]}, indent=2))
    print(f"\ntrajectories (TUM format), results.json and trajectories.png in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
