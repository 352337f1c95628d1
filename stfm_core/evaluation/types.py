"""What an evaluation pair is: two images, optional depth, and one kind of ground truth."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Union

import numpy as np

from stfm_core.geometry import se3_inverse


@dataclass
class PoseGT:
    """Calibrated two-view ground truth.

    K0, K1: (3, 3) intrinsics of the images *as delivered* (after any resize / undistortion the
    reader did). T_0to1: (4, 4) with X1 = R X0 + t (camera-0 to camera-1 coordinates), metres or
    the set's scene units.
    """

    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray

    @property
    def T_1to0(self) -> np.ndarray:
        return se3_inverse(self.T_0to1)


@dataclass
class HomographyGT:
    """Planar ground truth: H_0to1 (3, 3) maps image-0 pixels to image-1 pixels (x1 ~ H x0)."""

    H_0to1: np.ndarray


@dataclass
class CorrespondenceGT:
    """Hand-labelled correspondences (WxBS): points0, points1 (M, 2) pixels, image0 -> image1."""

    points0: np.ndarray
    points1: np.ndarray


GroundTruth = Union[PoseGT, HomographyGT, CorrespondenceGT]


@dataclass
class EvalPair:
    """One pair to evaluate.

    image0, image1: uint8 (H, W, 3) RGB (sizes may differ).
    depth0, depth1: Optional float32 (H, W) metres, 0 = invalid (only sets with depth).
    gt: the pair's ground truth; name: unique id within its data set.
    """

    name: str
    image0: np.ndarray
    image1: np.ndarray
    gt: GroundTruth
    depth0: Optional[np.ndarray] = None
    depth1: Optional[np.ndarray] = None

    @property
    def has_depth(self) -> bool:
        return self.depth0 is not None and self.depth1 is not None
