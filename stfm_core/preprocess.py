"""Images as users have them -> network input tensors, and network pixels -> image pixels.

Kept apart from the network so the trainer, the Matcher and the benchmarks normalise the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np
import torch
from torch import Tensor

from .errors import InputError
from .model.network import COARSE_SCALE

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DEPTH_RANGE_M = 10.0  # the teacher sees depth / 10 m, clipped to [0, 1] (ScanNet's range, the paper)


def normalise_images(rgb: Tensor, in_channels: int, depth: Optional[Tensor] = None) -> Tensor:
    """rgb (B, 3, H, W) in [0, 1], depth (B, H, W) metres (0 = invalid) -> (B, in_channels, H, W).

    1: grey (ITU-R 601 weights, what cv2 uses when LoFTR reads grey images); 3: ImageNet-normalised RGB
    (3DG-STFM student); 4: that plus depth / 10 m in [0, 1], 0 where invalid (teacher).
    """
    if in_channels == 1:
        weights = rgb.new_tensor([0.299, 0.587, 0.114])[None, :, None, None]
        return (rgb * weights).sum(dim=1, keepdim=True)
    mean = rgb.new_tensor(IMAGENET_MEAN)[None, :, None, None]
    std = rgb.new_tensor(IMAGENET_STD)[None, :, None, None]
    out = (rgb - mean) / std
    if in_channels == 3:
        return out
    if depth is None:
        raise InputError("the RGB-D teacher needs depth for both images")
    d = torch.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0).clamp(min=0.0)
    return torch.cat([out, (d / DEPTH_RANGE_M).clamp(0.0, 1.0)[:, None]], dim=1)


@dataclass
class PreparedImage:
    """One image resized and padded for the network.

    rgb (1, 3, Hn, Wn) in [0, 1]; depth (1, Hn, Wn) or None; mask (1, Hn, Wn) bool or None when nothing
    is padded; scale (sx, sy): image px = network px * scale.
    """

    rgb: Tensor
    depth: Optional[Tensor]
    mask: Optional[Tensor]
    scale: tuple[float, float]
    size: tuple[int, int]  # (W, H) of the image as given


def check_image(image: np.ndarray, name: str) -> np.ndarray:
    """uint8 HxW or HxWx3 (RGB) -> HxWx3 uint8, or InputError saying what is wrong."""
    if not isinstance(image, np.ndarray):
        raise InputError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise InputError(f"{name} must be uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] != 3:
        raise InputError(f"{name} must be HxW or HxWx3, got shape {image.shape}")
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise InputError(f"{name} is {image.shape[1]}x{image.shape[0]}: at least 8x8 pixels are needed")
    return image


def check_depth(depth: Optional[np.ndarray], image: np.ndarray, name: str) -> Optional[np.ndarray]:
    """float HxW metres of the image's size -> float32 with invalid (NaN, inf, <= 0) set to 0."""
    if depth is None:
        return None
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        raise InputError(f"{name} must be an HxW numpy array, got {getattr(depth, 'shape', type(depth))}")
    if depth.shape != image.shape[:2]:
        raise InputError(f"{name} is {depth.shape[1]}x{depth.shape[0]} but its image is "
                         f"{image.shape[1]}x{image.shape[0]}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise InputError(f"{name} must be float metres, got {depth.dtype} (convert 16UC1 mm with / 1000)")
    d = depth.astype(np.float32, copy=True)
    d[~np.isfinite(d) | (d < 0)] = 0.0
    return d


def network_size(width: int, height: int, long_side: Optional[int],
                 max_pixels: Optional[int] = None) -> tuple[int, int, int, int]:
    """(resized W, H, padded W, H) for an image of `width` x `height`.

    `long_side` (MatchSettings.resize_long_side) and `max_pixels` (MatchSettings.max_pixels) are caps:
    an image whose long side exceeds `long_side` is downscaled to it (rounded), then one whose pixel
    count still exceeds `max_pixels` is downscaled to fit (rounded down), aspect kept. An image within
    both, or any image when both are None, keeps its own size, since upscaling adds no detail, only
    work. Then padded bottom-right up to a multiple of 8 (the coarse grid).
    """
    if long_side is not None and max(width, height) > long_side:
        s = long_side / max(width, height)
        width, height = max(8, round(width * s)), max(8, round(height * s))
    if max_pixels is not None and width * height > max_pixels:
        s = math.sqrt(max_pixels / (width * height))  # rounded down: the budget is never exceeded
        width, height = max(8, math.floor(width * s)), max(8, math.floor(height * s))
    return (width, height, int(math.ceil(width / COARSE_SCALE) * COARSE_SCALE),
            int(math.ceil(height / COARSE_SCALE) * COARSE_SCALE))


def resize_image(image: np.ndarray, depth: Optional[np.ndarray], size: tuple[int, int]
                 ) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """An image (and its HxW depth) at `size` (W, H): area interpolation when shrinking, bilinear when
    enlarging, nearest neighbours for depth; unchanged at its own size. The one resize of the network's input
    (`prepare`, and the views of `stfm_core.search`)."""
    h, w = image.shape[:2]
    if size == (w, h):
        return image, depth
    image = cv2.resize(image, size, interpolation=cv2.INTER_AREA if size[0] < w else cv2.INTER_LINEAR)
    return image, None if depth is None else cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)


def prepare(image: np.ndarray, depth: Optional[np.ndarray], long_side: Optional[int],
            device: torch.device, max_pixels: Optional[int] = None) -> PreparedImage:
    """Downscale to the `long_side` and `max_pixels` caps (area interpolation; see network_size), pad
    bottom-right to multiples of 8."""
    h, w = image.shape[:2]
    rw, rh, pw, ph = network_size(w, h, long_side, max_pixels)
    image, depth = resize_image(image, depth, (rw, rh))
    rgb = torch.zeros((1, 3, ph, pw), dtype=torch.float32)
    rgb[0, :, :rh, :rw] = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0
    depth_t = None
    if depth is not None:
        depth_t = torch.zeros((1, ph, pw), dtype=torch.float32)
        depth_t[0, :rh, :rw] = torch.from_numpy(depth)
    mask = None
    if (pw, ph) != (rw, rh):
        mask = torch.zeros((1, ph, pw), dtype=torch.bool)
        mask[0, :rh, :rw] = True
        mask = mask.to(device)
    return PreparedImage(rgb.to(device), None if depth_t is None else depth_t.to(device), mask,
                         (w / rw, h / rh), (w, h))
