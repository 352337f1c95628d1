"""ScanNet pairs in the layout LoFTR and 3DG-STFM read (ScanNet python SensReader export).

    <root>/sceneXXXX_YY/color/<id>.jpg    colour, any size (1296x968 in ScanNet), resized here
    <root>/sceneXXXX_YY/depth/<id>.png    16-bit depth in millimetres, 640x480, 0 = no measurement
    <root>/sceneXXXX_YY/pose/<id>.txt     4x4 camera-to-world pose (ScanNet writes -inf when lost)
    index .npz per scene set:  name (N, 4) [scene_id, sub_scene_id, id0, id1], optional score (N,)
    intrinsics .npz:           scene name -> K of the DEPTH camera (9-vector or 3x3)

The colour image is resized to the depth resolution (640x480) so that K, depth and image agree;
``T_0to1 = inv(P1_c2w) @ P0_c2w`` maps camera-0 points to camera-1 points. Pairs whose overlap
score is not above ``min_overlap`` are dropped (LoFTR: 0.4 for training); index files without
``score`` (the test index) are kept whole. Depth is returned in metres, not normalised: the model
does the teacher's depth / 10 m itself.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence, Union

import cv2
import numpy as np
import torch.utils.data

from stfm_core.data.sample import RGBDPair
from stfm_core.errors import InputError
from stfm_core.geometry import se3_inverse
from stfm_core.image_io import read_rgb

SCANNET_SIZE = (640, 480)  # (W, H) of ScanNet depth maps, and of the images LoFTR feeds


def scene_name(scene_id: int, sub_scene_id: int) -> str:
    return f"scene{scene_id:04d}_{sub_scene_id:02d}"


@dataclass(frozen=True)
class ScanNetPairRef:
    scene: str
    frame0: int
    frame1: int
    score: float  # NaN when the index has no scores


def read_index(path: Path, min_overlap: float = 0.4) -> list[ScanNetPairRef]:
    """Pairs listed in one index npz, those with ``score > min_overlap`` when scores exist."""
    with np.load(path) as index:
        if "name" not in index:
            raise InputError(f"{path}: ScanNet index needs a 'name' array (N, 4), found {list(index.keys())}")
        names = np.asarray(index["name"]).astype(np.int64)
        scores = np.asarray(index["score"], np.float64) if "score" in index else np.full(len(names), np.nan)
    if names.ndim != 2 or names.shape[1] != 4 or len(scores) != len(names):
        raise InputError(f"{path}: 'name' must be (N, 4) with one score each, got {names.shape} and {scores.shape}")
    keep = np.isnan(scores) | (scores > min_overlap)
    return [ScanNetPairRef(scene_name(a, b), int(i0), int(i1), float(s))
            for (a, b, i0, i1), s in zip(names[keep], scores[keep])]


def read_intrinsics(path: Path) -> dict[str, np.ndarray]:
    """Scene name -> (3, 3) float64 K, from an npz of 9-vectors or 3x3 matrices."""
    with np.load(path) as data:
        out = {}
        for scene, value in data.items():
            K = np.asarray(value, np.float64)
            if K.size != 9:
                raise InputError(f"{path}: intrinsics of {scene} must have 9 values, got shape {K.shape}")
            out[scene] = K.reshape(3, 3)
    return out


def read_pose(path: Path) -> np.ndarray:
    """(4, 4) camera-to-world pose; raises InputError when ScanNet marked it invalid (inf/NaN)."""
    pose = np.loadtxt(path, dtype=np.float64)
    if pose.shape != (4, 4):
        raise InputError(f"{path}: pose must be a 4x4 matrix, got shape {pose.shape}")
    if not np.isfinite(pose).all():
        raise InputError(f"{path}: pose is not finite (tracking was lost for this frame)")
    return pose


def read_depth_mm(path: Path) -> np.ndarray:
    """16-bit PNG in millimetres -> (H, W) float32 metres (0 = invalid)."""
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise InputError(f"cannot read depth {path}")
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise InputError(f"{path}: depth must be a 16-bit single-channel PNG, got {depth.dtype} {depth.shape}")
    return depth.astype(np.float32) * np.float32(1e-3)


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize to (W, H): area averaging when shrinking, bilinear when enlarging."""
    if image.shape[1::-1] == tuple(size):
        return image
    shrinking = size[0] < image.shape[1]
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of an image resized by (sx, sy) = new size / old size, pixel centres at integers
    (cv2.resize's convention): x_new = (x_old + 0.5) * sx - 0.5."""
    K = K.astype(np.float64).copy()
    K[0, 0], K[0, 1], K[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5
    K[1, 1], K[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
    return K


class ScanNetPairs(torch.utils.data.Dataset):
    """ScanNet RGB-D pairs as RGBDPair.

    root: folder holding the scene folders; index_files: one or more index npz; intrinsics: the
    intrinsics npz; image_size: (W, H) of the returned images and depth (K and depth follow).
    """

    def __init__(self, root: Path, index_files: Union[Path, Sequence[Path]], intrinsics: Path,
                 min_overlap: float = 0.4, image_size: tuple[int, int] = SCANNET_SIZE) -> None:
        self.root = Path(root)
        files = [Path(index_files)] if isinstance(index_files, (str, Path)) else [Path(p) for p in index_files]
        self.pairs = [ref for path in files for ref in read_index(path, min_overlap)]
        self.intrinsics = read_intrinsics(Path(intrinsics))
        missing = sorted({ref.scene for ref in self.pairs} - set(self.intrinsics))
        if missing:
            raise InputError(f"{intrinsics}: no intrinsics for scenes {missing[:5]}{'...' if len(missing) > 5 else ''}")
        self.image_size = (int(image_size[0]), int(image_size[1]))

    def __len__(self) -> int:
        return len(self.pairs)

    def _frame(self, scene: str, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        folder = self.root / scene
        depth = read_depth_mm(folder / "depth" / f"{frame}.png")
        K = self.intrinsics[scene]
        if depth.shape[::-1] != self.image_size:  # K belongs to the depth map's resolution
            height, width = depth.shape
            K = scale_intrinsics(K, self.image_size[0] / width, self.image_size[1] / height)
            depth = cv2.resize(depth, self.image_size, interpolation=cv2.INTER_NEAREST)
        image = resize_image(read_rgb(folder / "color" / f"{frame}.jpg"), self.image_size)
        return image, depth, K, read_pose(folder / "pose" / f"{frame}.txt")

    def __getitem__(self, index: int) -> RGBDPair:
        ref = self.pairs[index]
        image0, depth0, K0, pose0 = self._frame(ref.scene, ref.frame0)
        image1, depth1, K1, pose1 = self._frame(ref.scene, ref.frame1)
        return RGBDPair(
            image0=image0, image1=image1, depth0=depth0, depth1=depth1, K0=K0, K1=K1,
            T_0to1=se3_inverse(pose1) @ pose0, name=f"{ref.scene}:{ref.frame0}-{ref.frame1}",
        )
