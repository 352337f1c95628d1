"""One training sample (an RGB-D image pair with ground-truth geometry) and its batched form.

Conventions: pinhole K with pixel centres at integer coordinates; camera frame x right, y down,
z forward (OpenCV); ``T_0to1`` maps camera-0 coordinates to camera-1 coordinates
(``X1 = R @ X0 + t``); depth is z-depth (not ray length), 0 where unknown.

All geometry of a pair (K, depth, mask) refers to the images as stored in the pair. ``scale``
(only set by loaders that resize and pad, e.g. MegaDepth) maps those pixels back to the pixels of
the original image file: ``original_xy = xy * scale``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any, Callable, Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor

from stfm_core.errors import InputError
from stfm_core.geometry import se3_inverse


@dataclass
class RGBDPair:
    """Two RGB-D views of one scene with their intrinsics and relative pose (numpy).

    image0, image1: (H, W, 3) uint8 RGB; depth0, depth1: (H, W) float32 metres, 0 = invalid;
    K0, K1: (3, 3) float64; T_0to1: (4, 4) float64; name: identifies the pair in logs.
    mask0, mask1: (H, W) bool, True on real (not padded) pixels; None when nothing is padded.
    scale0, scale1: (2,) float64 (sx, sy), original-file pixels per stored pixel; None when the
    images were not resized and padded.
    """

    image0: np.ndarray
    image1: np.ndarray
    depth0: np.ndarray
    depth1: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray
    name: str
    mask0: Optional[np.ndarray] = None
    mask1: Optional[np.ndarray] = None
    scale0: Optional[np.ndarray] = None
    scale1: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        views = ((self.image0, self.depth0, self.K0), (self.image1, self.depth1, self.K1))
        for i, (image, depth, K) in enumerate(views):
            if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
                raise InputError(f"{self.name}: image{i} must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
            if depth.shape != image.shape[:2] or depth.dtype != np.float32:
                raise InputError(
                    f"{self.name}: depth{i} must be float32 of the image size {image.shape[:2]}, "
                    f"got {depth.shape} {depth.dtype}"
                )
            if K.shape != (3, 3):
                raise InputError(f"{self.name}: K{i} must be (3, 3), got {K.shape}")
        if self.T_0to1.shape != (4, 4):
            raise InputError(f"{self.name}: T_0to1 must be (4, 4), got {self.T_0to1.shape}")
        self.K0 = np.asarray(self.K0, dtype=np.float64)
        self.K1 = np.asarray(self.K1, dtype=np.float64)
        self.T_0to1 = np.asarray(self.T_0to1, dtype=np.float64)

    @property
    def T_1to0(self) -> np.ndarray:
        """(4, 4) float64 inverse of T_0to1 (rigid inverse, exact)."""
        return se3_inverse(self.T_0to1)


@dataclass
class PairBatch:
    """A batch of pairs as float32 tensors.

    image0: (B, 3, H0, W0), image1: (B, 3, H1, W1) RGB in [0, 1]; depth0: (B, H0, W0),
    depth1: (B, H1, W1) metres (0 = invalid); K0, K1: (B, 3, 3); T_0to1, T_1to0: (B, 4, 4);
    names: list of B strings; mask0/mask1: (B, H, W) bool or None; scale0/scale1: (B, 2) or None.
    """

    image0: Tensor
    image1: Tensor
    depth0: Tensor
    depth1: Tensor
    K0: Tensor
    K1: Tensor
    T_0to1: Tensor
    T_1to0: Tensor
    names: list[str] = field(default_factory=list)
    mask0: Optional[Tensor] = None
    mask1: Optional[Tensor] = None
    scale0: Optional[Tensor] = None
    scale1: Optional[Tensor] = None

    def __len__(self) -> int:
        return self.image0.shape[0]

    def _map_tensors(self, fn: Callable[[Tensor], Tensor]) -> "PairBatch":
        changes: dict[str, Any] = {f.name: fn(getattr(self, f.name)) for f in fields(self)
                                   if isinstance(getattr(self, f.name), Tensor)}
        return replace(self, **changes)

    def to(self, device: Union[str, torch.device], non_blocking: bool = False) -> "PairBatch":
        """A copy with every tensor on ``device``."""
        return self._map_tensors(lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> "PairBatch":
        """Used by DataLoader(pin_memory=True)."""
        return self._map_tensors(lambda t: t.pin_memory())


def _stack_optional(arrays: Sequence[Optional[np.ndarray]], fill: np.ndarray, dtype: torch.dtype) -> Optional[Tensor]:
    """Stack per-sample arrays; None if all are None, else missing ones become ``fill``."""
    if all(a is None for a in arrays):
        return None
    return torch.from_numpy(np.stack([fill if a is None else a for a in arrays])).to(dtype)


def collate_pairs(pairs: Sequence[RGBDPair]) -> PairBatch:
    """Batch pairs whose image0s share one size and image1s share one size.

    Masks/scales: None when no pair has them; otherwise pairs without them get all-True masks and
    unit scales, so a batch mixing padded and unpadded pairs stays correct.
    """
    if not pairs:
        raise InputError("collate_pairs needs at least one pair")
    for side in ("image0", "image1"):
        shapes = {getattr(p, side).shape for p in pairs}
        if len(shapes) > 1:
            raise InputError(f"collate_pairs: all {side} must have one size, got {sorted(shapes)}")

    def images(side: str) -> Tensor:
        stacked = torch.from_numpy(np.stack([getattr(p, side) for p in pairs]))
        return stacked.permute(0, 3, 1, 2).float().div_(255.0).contiguous()

    def stack(side: str) -> Tensor:
        return torch.from_numpy(np.stack([getattr(p, side) for p in pairs])).float()

    T_0to1 = np.stack([p.T_0to1 for p in pairs])
    T_1to0 = np.stack([p.T_1to0 for p in pairs])
    shape0, shape1 = pairs[0].image0.shape[:2], pairs[0].image1.shape[:2]
    return PairBatch(
        image0=images("image0"),
        image1=images("image1"),
        depth0=stack("depth0"),
        depth1=stack("depth1"),
        K0=stack("K0"),
        K1=stack("K1"),
        T_0to1=torch.from_numpy(T_0to1).float(),
        T_1to0=torch.from_numpy(T_1to0).float(),
        names=[p.name for p in pairs],
        mask0=_stack_optional([p.mask0 for p in pairs], np.ones(shape0, dtype=bool), torch.bool),
        mask1=_stack_optional([p.mask1 for p in pairs], np.ones(shape1, dtype=bool), torch.bool),
        scale0=_stack_optional([p.scale0 for p in pairs], np.ones(2), torch.float32),
        scale1=_stack_optional([p.scale1 for p in pairs], np.ones(2), torch.float32),
    )
