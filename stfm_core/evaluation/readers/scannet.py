"""ScanNet readers: SuperGlue's pair list with GT, and LoFTR's ScanNet-1500 npz.

Pose convention (both): ``T_0to1`` maps camera-0 coordinates to camera-1 coordinates,
``X1 = R X0 + t`` (metres); with ScanNet's camera-to-world pose files that is
``inv(T_world_cam1) @ T_world_cam0``. Images are evaluated at 640x480 as in SuperGlue / LoFTR,
with K scaled accordingly.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from stfm_core.evaluation.readers.base import (
    DatasetError,
    PairReader,
    read_depth_png,
    resize_with_intrinsics,
)
from stfm_core.evaluation.types import EvalPair, PoseGT
from stfm_core.image_io import read_rgb

EVAL_SIZE = (640, 480)  # (W, H) of the SuperGlue / LoFTR ScanNet protocol
PAIRS_FILE_GLOB = "*pairs_with_gt*.txt"


@dataclass(frozen=True)
class _PairLine:
    image0: Path
    image1: Path
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray


def _parse_pairs_line(line: str, image_dir: Path, where: str) -> _PairLine:
    fields = line.split()
    if len(fields) != 38:
        raise DatasetError(f"{where}: expected 38 fields (2 names, 2 rotations, 9+9+16 numbers), got {len(fields)}")
    try:
        rot0, rot1 = int(fields[2]), int(fields[3])
        numbers = np.array(fields[4:], dtype=np.float64)
    except ValueError as exc:
        raise DatasetError(f"{where}: {exc}") from exc
    if rot0 % 4 or rot1 % 4:
        raise DatasetError(f"{where}: EXIF rotations ({rot0}, {rot1}) are not supported; only 0")
    return _PairLine(
        image0=image_dir / fields[0],
        image1=image_dir / fields[1],
        K0=numbers[0:9].reshape(3, 3),
        K1=numbers[9:18].reshape(3, 3),
        T_0to1=numbers[18:34].reshape(4, 4),
    )


class ScanNetPairsReader(PairReader):
    """SuperGlue's ``scannet_sample_pairs_with_gt.txt`` format.

    Line: ``name0 name1 rot0 rot1 K0(9, row-major) K1(9) T_0to1(16, row-major)``; K for the images
    as stored. Images are looked up in ``root/images/`` then ``root/``. No depth.
    """

    name = "scannet"
    task = "pose"
    description = "ScanNet pairs with GT (SuperGlue txt), 640x480"

    def __init__(self, root: Path | str, pairs_file: Optional[Path | str] = None) -> None:
        super().__init__(root)
        path = Path(pairs_file) if pairs_file else self._find_pairs_file(self.root)
        if path is None or not path.is_file():
            raise DatasetError(f"scannet: no {PAIRS_FILE_GLOB} under {self.root}")
        image_dir = self.root / "images" if (self.root / "images").is_dir() else self.root
        self._pairs: list[_PairLine] = []
        for number, line in enumerate(path.read_text().splitlines(), start=1):
            if line.strip() and not line.lstrip().startswith("#"):
                self._pairs.append(_parse_pairs_line(line, image_dir, f"{path}:{number}"))
        self.pair_names = [f"{p.image0.stem}_{p.image1.stem}" for p in self._pairs]
        self._require_pairs()

    @staticmethod
    def _find_pairs_file(root: Path) -> Optional[Path]:
        found = sorted(root.glob(PAIRS_FILE_GLOB))
        return found[0] if found else None

    @classmethod
    def detect(cls, root: Path) -> bool:
        return cls._find_pairs_file(root) is not None

    def load(self, index: int) -> EvalPair:
        p = self._pairs[index]
        image0, K0, _ = resize_with_intrinsics(read_rgb(p.image0), p.K0, EVAL_SIZE)
        image1, K1, _ = resize_with_intrinsics(read_rgb(p.image1), p.K1, EVAL_SIZE)
        return EvalPair(self.pair_names[index], image0, image1, PoseGT(K0, K1, p.T_0to1))


@dataclass(frozen=True)
class _Frame:
    scene: str
    frame: int


class ScanNet1500Reader(PairReader):
    """LoFTR's ScanNet-1500 test GT (``test.npz`` + ``intrinsics.npz``) over ScanNet images.

    ``test.npz['name']`` rows ``[scene_id, sub_scene_id, frame0, frame1]``, ``rel_pose`` rows =
    first 3 rows of T_0to1 (row-major); ``intrinsics.npz[scene]`` = K for 640x480. The npz files
    are looked for in ``root`` and ``root/loftr_scannet_test_1500``. Images (and depth, mm) are found
    under ``images_root`` (default ``root``) in the first layout that has them:

    * LoFTR: ``<scene>/color/<frame>.jpg``, ``<scene>/depth/<frame>.png``
    * ScanNet SensReader: ``scans_test/<scene>/sens/frame-<%06d>.color.jpg`` / ``.depth.pgm``
    * flat (SuperGlue assets): ``images/<scene>_frame-<%06d>.jpg`` (no depth)

    Pairs whose images are missing are left out (the count is in ``missing``).
    """

    name = "scannet-1500"
    task = "pose"
    description = "ScanNet-1500 (LoFTR npz), 640x480"

    def __init__(self, root: Path | str, images_root: Optional[Path | str] = None) -> None:
        super().__init__(root)
        npz_dir = self._find_npz_dir(self.root)
        if npz_dir is None:
            raise DatasetError(f"scannet-1500: no test.npz + intrinsics.npz under {self.root}")
        self.images_root = Path(images_root) if images_root else self.root
        test = np.load(npz_dir / "test.npz")
        intrinsics = np.load(npz_dir / "intrinsics.npz")
        names, rel_poses = test["name"], test["rel_pose"]
        self._entries: list[tuple[_Frame, _Frame, np.ndarray, np.ndarray]] = []
        self.missing = 0
        for (scene_id, sub_id, f0, f1), rel in zip(names, rel_poses):
            scene = f"scene{int(scene_id):04d}_{int(sub_id):02d}"
            a, b = _Frame(scene, int(f0)), _Frame(scene, int(f1))
            if self._color_path(a) is None or self._color_path(b) is None:
                self.missing += 1
                continue
            T = np.eye(4)
            T[:3] = np.asarray(rel, np.float64).reshape(3, 4)
            self._entries.append((a, b, np.asarray(intrinsics[scene], np.float64), T))
            self.pair_names.append(f"{scene}_{a.frame}_{b.frame}")
        self._require_pairs()

    @staticmethod
    def _find_npz_dir(root: Path) -> Optional[Path]:
        for folder in (root, root / "loftr_scannet_test_1500"):
            if (folder / "test.npz").is_file() and (folder / "intrinsics.npz").is_file():
                return folder
        return None

    @classmethod
    def detect(cls, root: Path) -> bool:
        return cls._find_npz_dir(root) is not None

    def _layouts(self, f: _Frame) -> list[tuple[Path, Optional[Path]]]:
        r = self.images_root
        return [
            (r / f.scene / "color" / f"{f.frame}.jpg", r / f.scene / "depth" / f"{f.frame}.png"),
            (
                r / "scans_test" / f.scene / "sens" / f"frame-{f.frame:06d}.color.jpg",
                r / "scans_test" / f.scene / "sens" / f"frame-{f.frame:06d}.depth.pgm",
            ),
            (r / "images" / f"{f.scene}_frame-{f.frame:06d}.jpg", None),
        ]

    def _color_path(self, f: _Frame) -> Optional[Path]:
        return next((c for c, _ in self._layouts(f) if c.is_file()), None)

    def _depth(self, f: _Frame) -> Optional[np.ndarray]:
        for color, depth in self._layouts(f):
            if color.is_file():
                return read_depth_png(depth, 1000.0) if depth is not None and depth.is_file() else None
        return None

    def load(self, index: int) -> EvalPair:
        a, b, K, T = self._entries[index]
        images, depths = [], []
        for f in (a, b):
            color = self._color_path(f)
            assert color is not None  # checked in __init__
            image, _, depth = resize_with_intrinsics(read_rgb(color), K, EVAL_SIZE, self._depth(f))
            images.append(image)
            depths.append(depth)
        has_depth = depths[0] is not None and depths[1] is not None
        return EvalPair(
            self.pair_names[index], images[0], images[1], PoseGT(K, K.copy(), T),
            depth0=depths[0] if has_depth else None, depth1=depths[1] if has_depth else None,
        )
