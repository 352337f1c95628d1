"""TUM RGB-D reader.

Pose convention: ``groundtruth.txt`` lines ``timestamp tx ty tz qx qy qz qw`` are the colour
camera's pose in the mocap world, camera-to-world ``T_w_c``; so ``T_0to1 = inv(T_w_c1) @ T_w_c0``.
Depth PNG: uint16, metres = value / 5000, 0 = missing, registered to the colour image.
Images (and depth, nearest) are undistorted with TUM's published colour calibration, keeping K.

Pairs: frames (file names = timestamps) of ``rgb/`` that have a GT pose within 20 ms, sorted by
time; pairs (i, i + gap) for every i, gap = ``DEFAULT_GAP`` (0.5 s at the 10 Hz sampling of the
shipped clips; shrinks for shorter clips). Sequences without ``groundtruth.txt`` are left out.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from stfm_core.evaluation.readers.base import (
    DatasetError,
    PairReader,
    frame_pairs,
    read_depth_png,
    undistort_with_intrinsics,
)
from stfm_core.evaluation.types import EvalPair, PoseGT
from stfm_core.geometry import make_se3, quaternion_to_rotation, se3_compose, se3_inverse
from stfm_core.image_io import read_rgb

DEPTH_UNITS_PER_METRE = 5000.0
MAX_TIME_GAP_S = 0.02  # TUM's associate.py default
DEFAULT_GAP = 5


@dataclass(frozen=True)
class TumCamera:
    """Colour intrinsics fx fy cx cy and OpenCV distortion k1 k2 p1 p2 k3 (TUM's calibration page)."""

    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float]

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


TUM_CAMERAS = {
    "freiburg1": TumCamera(517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": TumCamera(520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": TumCamera(535.4, 539.2, 320.1, 247.6, (0.0, 0.0, 0.0, 0.0, 0.0)),
}


def camera_for_sequence(name: str) -> TumCamera:
    """``fr1_xyz`` / ``rgbd_dataset_freiburg1_xyz`` -> the freiburg1 camera, etc."""
    lowered = name.lower()
    for number in ("1", "2", "3"):
        if f"freiburg{number}" in lowered or lowered.startswith(f"fr{number}"):
            return TUM_CAMERAS[f"freiburg{number}"]
    raise DatasetError(f"tum-rgbd: cannot tell the camera (fr1/fr2/fr3) from sequence name {name!r}")


def read_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``groundtruth.txt`` -> timestamps (M,), camera-to-world poses (M, 4, 4)."""
    rows = []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            values = line.split()
            if len(values) != 8:
                raise DatasetError(f"{path}: expected 8 numbers per line, got {line!r}")
            rows.append([float(v) for v in values])
    if not rows:
        raise DatasetError(f"{path}: no poses")
    data = np.array(rows)
    poses = np.stack([make_se3(quaternion_to_rotation(r[4:8]), r[1:4]) for r in data])
    return data[:, 0], poses


def nearest(times: np.ndarray, t: float) -> tuple[int, float]:
    """Index of the sorted ``times`` entry nearest to t, and the gap |times[i] - t|."""
    i = int(np.clip(np.searchsorted(times, t), 1, len(times) - 1)) if len(times) > 1 else 0
    if len(times) > 1 and abs(times[i - 1] - t) <= abs(times[i] - t):
        i -= 1
    return i, abs(float(times[i]) - t)


@dataclass(frozen=True)
class TumFrame:
    """One colour frame of a sequence: its PNG, the nearest depth PNG (None: none within 20 ms),
    the nearest ground-truth pose T_w_c (4, 4) and the camera."""

    rgb: Path
    depth: Optional[Path]
    T_w_c: np.ndarray
    camera: TumCamera


def _stamped_files(folder: Path) -> tuple[np.ndarray, list[Path]]:
    files = sorted(folder.glob("*.png"), key=lambda p: float(p.stem)) if folder.is_dir() else []
    return np.array([float(p.stem) for p in files]), files


class TumRgbdReader(PairReader):
    """TUM RGB-D sequences: ``root`` is one sequence folder or a folder of them."""

    name = "tum-rgbd"
    task = "pose"
    description = "TUM RGB-D, frames (i, i+5), undistorted"

    def __init__(self, root: Path | str, gap: int = DEFAULT_GAP) -> None:
        super().__init__(root)
        self._pairs: list[tuple[TumFrame, TumFrame]] = []
        self.skipped_sequences: list[str] = []
        for seq in self._sequence_dirs(self.root):
            if not (seq / "groundtruth.txt").is_file():
                self.skipped_sequences.append(seq.name)
                continue
            frames = self.sequence_frames(seq)
            for i, j in frame_pairs(len(frames), [gap]):
                self._pairs.append((frames[i], frames[j]))
                self.pair_names.append(f"{seq.name}/{frames[i].rgb.stem}_{frames[j].rgb.stem}")
        self._require_pairs()

    @staticmethod
    def _sequence_dirs(root: Path) -> list[Path]:
        if (root / "rgb").is_dir():
            return [root]
        return sorted(d for d in root.iterdir() if (d / "rgb").is_dir())

    @classmethod
    def detect(cls, root: Path) -> bool:
        return any((d / "groundtruth.txt").is_file() for d in cls._sequence_dirs(root))

    @staticmethod
    def sequence_frames(seq: Path) -> list[TumFrame]:
        """The frames of sequence folder ``seq`` that have a ground-truth pose, in time order."""
        camera = camera_for_sequence(seq.name)
        gt_times, gt_poses = read_trajectory(seq / "groundtruth.txt")
        order = np.argsort(gt_times)
        gt_times, gt_poses = gt_times[order], gt_poses[order]
        depth_times, depth_files = _stamped_files(seq / "depth")
        rgb_times, rgb_files = _stamped_files(seq / "rgb")
        frames = []
        for t, rgb in zip(rgb_times, rgb_files):
            k, gap = nearest(gt_times, t)
            if gap > MAX_TIME_GAP_S:
                continue
            depth = None
            if len(depth_times):
                d, dgap = nearest(depth_times, t)
                depth = depth_files[d] if dgap <= MAX_TIME_GAP_S else None
            frames.append(TumFrame(rgb, depth, gt_poses[k], camera))
        return frames

    @staticmethod
    def load_frame(frame: TumFrame) -> tuple[np.ndarray, Optional[np.ndarray]]:
        """image (H, W, 3) uint8 RGB and depth (H, W) float32 m or None, both undistorted."""
        depth = read_depth_png(frame.depth, DEPTH_UNITS_PER_METRE) if frame.depth else None
        return undistort_with_intrinsics(read_rgb(frame.rgb), frame.camera.K, frame.camera.dist, depth)

    def load(self, index: int) -> EvalPair:
        f0, f1 = self._pairs[index]
        image0, depth0 = self.load_frame(f0)
        image1, depth1 = self.load_frame(f1)
        T_0to1 = se3_compose(se3_inverse(f1.T_w_c), f0.T_w_c)
        both = depth0 is not None and depth1 is not None
        return EvalPair(
            self.pair_names[index], image0, image1, PoseGT(f0.camera.K, f1.camera.K, T_0to1),
            depth0=depth0 if both else None, depth1=depth1 if both else None,
        )
