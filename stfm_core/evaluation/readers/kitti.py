"""KITTI odometry reader (left grayscale camera, cam0).

Pose convention: a poses file has one line per frame (line index = frame number = image file
number), 12 numbers = row-major 3x4 ``[R|t]`` = pose of cam0 at frame i in cam0 at frame 0,
camera-to-world ``T_w_ci``; so ``T_i_to_j = inv(T_w_cj) @ T_w_ci``. K = P0[:, :3] from
``calib.txt`` (lines ``P0: ...`` or bare 12 numbers, first line = P0); images are rectified.

Layouts: ``<seq>/image_0|image_l/NNNNNN.png`` with ``<seq>/poses*.txt`` (or the official
``sequences/XX`` + ``poses/XX.txt``). Without ``calib.txt`` the published P0 of the sequence
number (read from ``poses_XX.txt`` / ``XX``) is used.

Pairs: frames (i, i + 5) with i = 0, 5, 10, ... over the sorted frames of each sequence (~5 m).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from stfm_core.evaluation.readers.base import DatasetError, PairReader, frame_pairs
from stfm_core.evaluation.types import EvalPair, PoseGT
from stfm_core.geometry import se3_compose, se3_inverse
from stfm_core.image_io import read_rgb

DEFAULT_GAP = 5
IMAGE_DIRS = ("image_0", "image_l")

# Published left-gray (P0) intrinsics fx, cx, cy (fx = fy) per odometry sequence.
_P0_BY_SEQUENCE = {
    **{s: (718.856, 607.1928, 185.2157) for s in (0, 1, 2)},
    3: (721.5377, 609.5593, 172.854),
    **{s: (707.0912, 601.8873, 183.1104) for s in range(4, 22)},
}


def read_calib_K(path: Path) -> np.ndarray:
    """K (3, 3) = P0[:, :3] from a KITTI ``calib.txt``."""
    for line in path.read_text().splitlines():
        fields = line.split()
        if not fields:
            continue
        if fields[0].endswith(":"):
            if fields[0] != "P0:":
                continue
            fields = fields[1:]
        if len(fields) != 12:
            raise DatasetError(f"{path}: P0 must have 12 numbers, got {len(fields)}")
        return np.array(fields, dtype=np.float64).reshape(3, 4)[:, :3]
    raise DatasetError(f"{path}: no P0 line")


def read_poses(path: Path) -> np.ndarray:
    """Poses file -> (M, 4, 4) camera-to-world transforms."""
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DatasetError(f"{path}: {exc}") from exc
    if rows.shape[1] != 12:
        raise DatasetError(f"{path}: expected 12 numbers per line, got {rows.shape[1]}")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return poses


@dataclass(frozen=True)
class KittiSequence:
    """One sequence: its images in frame order, camera-to-world poses (M, 4, 4) indexed by frame
    number, and K (3, 3) of cam0."""

    name: str
    images: list[Path]
    poses: np.ndarray
    K: np.ndarray


class KittiOdometryReader(PairReader):
    """KITTI odometry: ``root`` is one sequence folder or a folder of them."""

    name = "kitti"
    task = "pose"
    description = "KITTI odometry cam0, frames (i, i+5)"

    def __init__(self, root: Path | str, gap: int = DEFAULT_GAP) -> None:
        super().__init__(root)
        self._pairs: list[tuple[Path, Path, np.ndarray, np.ndarray]] = []
        for seq_dir in self._sequence_dirs(self.root):
            seq = self.read_sequence(seq_dir)
            for i, j in frame_pairs(len(seq.images), [gap], stride=gap):
                a, b = seq.images[i], seq.images[j]
                T = se3_compose(se3_inverse(seq.poses[int(b.stem)]), seq.poses[int(a.stem)])
                self._pairs.append((a, b, seq.K, T))
                self.pair_names.append(f"{seq.name}/{a.stem}_{b.stem}")
        self._require_pairs()

    @staticmethod
    def _image_dir(seq: Path) -> Optional[Path]:
        return next((seq / d for d in IMAGE_DIRS if (seq / d).is_dir()), None)

    @classmethod
    def _sequence_dirs(cls, root: Path) -> list[Path]:
        if cls._image_dir(root) is not None:
            return [root]
        candidates = [root / "sequences"] if (root / "sequences").is_dir() else [root]
        return sorted(d for c in candidates for d in c.iterdir() if cls._image_dir(d) is not None)

    @classmethod
    def detect(cls, root: Path) -> bool:
        return any(cls._poses_file(d) is not None for d in cls._sequence_dirs(root))

    @staticmethod
    def _poses_file(seq: Path) -> Optional[Path]:
        local = sorted(seq.glob("poses*.txt"))
        if local:
            return local[0]
        official = seq.parent.parent / "poses" / f"{seq.name}.txt"
        return official if official.is_file() else None

    @classmethod
    def read_sequence(cls, seq: Path) -> KittiSequence:
        """The sequence in folder ``seq``; raises DatasetError."""
        poses_path = cls._poses_file(seq)
        if poses_path is None:
            raise DatasetError(f"kitti: no poses*.txt for sequence {seq}")
        poses = read_poses(poses_path)
        image_dir = cls._image_dir(seq)
        assert image_dir is not None
        images = sorted(image_dir.glob("*.png"), key=lambda p: int(p.stem))
        beyond = [p.name for p in images if int(p.stem) >= len(poses)]
        if beyond:
            raise DatasetError(f"kitti: {poses_path} has {len(poses)} poses but images up to {beyond[-1]}")
        return KittiSequence(seq.name, images, poses, cls._intrinsics(seq, poses_path))

    @staticmethod
    def _intrinsics(seq: Path, poses_path: Path) -> np.ndarray:
        if (seq / "calib.txt").is_file():
            return read_calib_K(seq / "calib.txt")
        match = re.search(r"(\d+)$", poses_path.stem) or re.search(r"(\d+)$", seq.name)
        if match is None or int(match.group(1)) not in _P0_BY_SEQUENCE:
            raise DatasetError(f"kitti: no calib.txt in {seq} and no sequence number to look P0 up")
        fx, cx, cy = _P0_BY_SEQUENCE[int(match.group(1))]
        return np.array([[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]])

    def load(self, index: int) -> EvalPair:
        a, b, K, T = self._pairs[index]
        return EvalPair(self.pair_names[index], read_rgb(a), read_rgb(b), PoseGT(K, K.copy(), T))
