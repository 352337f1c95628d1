"""MegaDepth pairs in the layout LoFTR and 3DG-STFM read.

A scene-info ".npz" is a pickled dict (or an npz archive with the same keys):
    image_paths  (I,) paths relative to the data root (None for unused images)
    depth_paths  (I,) h5 files with dataset 'depth' (COLMAP's relative scale, 0 = none); may be
                 zero-padded bottom-right beyond the image (LoFTR pads to 2000x2000)
    intrinsics   (I, 3, 3) K at the original image resolution
    poses        (I, 4, 4) world-to-camera
    pair_infos   [((i0, i1), overlap_score, central_matches), ...]

Each image is resized so its long side is ``long_side`` (640, the paper's outdoor setting),
each side floored to a multiple of ``divisible_by`` (8, the coarse stride), and zero-padded
bottom-right to a square (``mask`` marks the real pixels). Unlike LoFTR, depth and K are resized
WITH the image, so the returned image, depth, mask and K all describe the same pixels (the teacher
needs depth aligned with RGB; LoFTR's MegaDepth RGB-D loader mis-aligns them). ``scale`` = original
size / resized size per axis: an original-file pixel is ``(xy + 0.5) * scale - 0.5`` (~ xy * scale).

Depth stays in COLMAP units (poses use the same units). The paper normalises it per pair to
[0, 1] for the outdoor teacher: ``minmax_normalise_pair``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence, TypeVar, Union

import cv2
import h5py
import numpy as np
import torch
import torch.utils.data

from stfm_core.data.sample import RGBDPair
from stfm_core.data.scannet import resize_image, scale_intrinsics
from stfm_core.errors import InputError
from stfm_core.geometry import se3_inverse
from stfm_core.image_io import read_rgb

SCENE_INFO_KEYS = ("image_paths", "depth_paths", "intrinsics", "poses", "pair_infos")
DepthArray = TypeVar("DepthArray", np.ndarray, torch.Tensor)


def minmax_normalise_pair(depth0: DepthArray, depth1: DepthArray) -> tuple[DepthArray, DepthArray]:
    """The paper's outdoor (MegaDepth) teacher depth input: both maps of a pair scaled jointly to
    [0, 1] by the pair's min and max, ``(d - min) / (max - min)``.

    COLMAP depth has an arbitrary scale per scene, so a fixed divisor (ScanNet's 10 m) cannot work;
    3DG-STFM normalises per pair instead. As in the reference code the min and max run over all
    pixels, invalid zeros included (so with any hole the min is 0 and holes stay 0).
    depth0, depth1: numpy (H, W) arrays, or torch tensors (..., H, W) normalised per leading index
    (e.g. a batch (B, H, W), one pair per b). A constant pair maps to zeros.
    """
    if isinstance(depth0, torch.Tensor):
        lo = torch.minimum(depth0.amin(dim=(-2, -1)), depth1.amin(dim=(-2, -1)))[..., None, None]
        hi = torch.maximum(depth0.amax(dim=(-2, -1)), depth1.amax(dim=(-2, -1)))[..., None, None]
        span = (hi - lo).clamp_min(torch.finfo(depth0.dtype).tiny)
        return (depth0 - lo) / span, (depth1 - lo) / span
    lo = min(float(depth0.min()), float(depth1.min()))
    hi = max(float(depth0.max()), float(depth1.max()))
    span = max(hi - lo, float(np.finfo(np.float32).tiny))
    return ((depth0 - lo) / span).astype(np.float32), ((depth1 - lo) / span).astype(np.float32)


def load_scene_info(path: Path) -> dict:
    """The scene-info dict of one ".npz" (pickled dict or npz archive), keys checked."""
    loaded = np.load(path, allow_pickle=True)
    if isinstance(loaded, np.lib.npyio.NpzFile):
        with loaded:
            info = {key: loaded[key] for key in loaded.files}
    elif isinstance(loaded, np.ndarray) and loaded.dtype == object and loaded.shape == ():
        info = loaded.item()
    else:
        info = loaded
    if not isinstance(info, dict) or any(key not in info for key in SCENE_INFO_KEYS):
        found = list(info) if isinstance(info, dict) else type(info).__name__
        raise InputError(f"{path}: a MegaDepth scene info needs keys {SCENE_INFO_KEYS}, found {found}")
    return info


def read_depth_h5(path: Path, image_shape: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 depth of an image of ``image_shape``; LoFTR-style zero padding is cropped."""
    with h5py.File(path, "r") as f:
        if "depth" not in f:
            raise InputError(f"{path}: no 'depth' dataset, found {list(f.keys())}")
        depth = np.asarray(f["depth"], dtype=np.float32)
    height, width = image_shape
    if depth.ndim != 2 or depth.shape[0] < height or depth.shape[1] < width:
        raise InputError(f"{path}: depth {depth.shape} does not cover the image {image_shape}")
    return np.ascontiguousarray(depth[:height, :width])


def network_size(width: int, height: int, long_side: Optional[int], divisible_by: int) -> tuple[int, int]:
    """LoFTR's resize: long side to long_side (None: keep), then each side floored to a multiple."""
    if long_side is not None:
        scale = long_side / max(width, height)
        width, height = int(round(width * scale)), int(round(height * scale))
    width, height = width // divisible_by * divisible_by, height // divisible_by * divisible_by
    if width == 0 or height == 0:
        raise InputError(f"image of {width}x{height} is smaller than divisible_by={divisible_by}")
    return width, height


def _pad(array: np.ndarray, side: int) -> np.ndarray:
    """Zero-pad bottom-right to (side, side, ...)."""
    out = np.zeros((side, side) + array.shape[2:], array.dtype)
    out[: array.shape[0], : array.shape[1]] = array
    return out


@dataclass(frozen=True)
class MegaDepthPairRef:
    scene: str
    info: int  # index into MegaDepthPairs.scene_infos
    image0: int
    image1: int
    overlap: float


@dataclass(frozen=True)
class _View:
    image: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    mask: Optional[np.ndarray]
    scale: np.ndarray


class MegaDepthPairs(torch.utils.data.Dataset):
    """MegaDepth pairs as RGBDPair (padded square images with masks and scales).

    root: the data root the scene-info paths are relative to; scene_info_files: one or more
    scene-info ".npz"; pairs with overlap score not above ``min_overlap`` are dropped.
    """

    def __init__(self, root: Path, scene_info_files: Union[Path, Sequence[Path]], min_overlap: float = 0.0,
                 long_side: Optional[int] = 640, divisible_by: int = 8, pad_to_square: bool = True) -> None:
        self.root = Path(root)
        files = [Path(scene_info_files)] if isinstance(scene_info_files, (str, Path)) \
            else [Path(p) for p in scene_info_files]
        self.scene_infos = [load_scene_info(path) for path in files]
        self.pairs = [
            MegaDepthPairRef(path.stem, i, int(pair[0][0]), int(pair[0][1]), float(pair[1]))
            for i, (path, info) in enumerate(zip(files, self.scene_infos))
            for pair in info["pair_infos"]
            if float(pair[1]) > min_overlap
        ]
        self.long_side, self.divisible_by, self.pad_to_square = long_side, divisible_by, pad_to_square

    def __len__(self) -> int:
        return len(self.pairs)

    def _view(self, info: dict, index: int) -> _View:
        image_path, depth_path = info["image_paths"][index], info["depth_paths"][index]
        if image_path is None or depth_path is None:
            raise InputError(f"image {index} of the scene info has no image or depth path")
        image = read_rgb(self.root / str(image_path))
        height, width = image.shape[:2]
        depth = read_depth_h5(self.root / str(depth_path), (height, width))
        new_w, new_h = network_size(width, height, self.long_side, self.divisible_by)
        image = resize_image(image, (new_w, new_h))
        depth = cv2.resize(depth, (new_w, new_h), interpolation=cv2.INTER_NEAREST)
        K = scale_intrinsics(np.asarray(info["intrinsics"][index], np.float64), new_w / width, new_h / height)
        mask = None
        if self.pad_to_square:
            side = max(new_w, new_h)
            mask = _pad(np.ones((new_h, new_w), bool), side)
            image, depth = _pad(image, side), _pad(depth, side)
        return _View(image, depth, K, mask, np.array([width / new_w, height / new_h]))

    def __getitem__(self, index: int) -> RGBDPair:
        ref = self.pairs[index]
        info = self.scene_infos[ref.info]
        view0, view1 = self._view(info, ref.image0), self._view(info, ref.image1)
        poses = info["poses"]
        T_0to1 = np.asarray(poses[ref.image1], np.float64) @ se3_inverse(np.asarray(poses[ref.image0], np.float64))
        return RGBDPair(
            image0=view0.image, image1=view1.image, depth0=view0.depth, depth1=view1.depth, K0=view0.K, K1=view1.K,
            T_0to1=T_0to1, name=f"{ref.scene}:{ref.image0}-{ref.image1}",
            mask0=view0.mask, mask1=view1.mask, scale0=view0.scale, scale1=view1.scale,
        )
