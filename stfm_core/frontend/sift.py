"""SIFT matches in the `Matcher.match` shape, so the front end can run on a classical baseline."""

from __future__ import annotations

from typing import Optional

import numpy as np

from stfm_core.evaluation.methods import SIFT_MAX_FEATURES, SIFT_RATIO, SiftRatioMatcher
from stfm_core.matcher import MatchResult


class SiftMatcher:
    """OpenCV SIFT + Lowe ratio test (the project's evaluation baseline) as a pair matcher.

    ``match(image0, image1, depth0=None, depth1=None) -> MatchResult``; depth is ignored,
    confidence = 1 - ratio, the coarse keypoints equal the keypoints and fine_std is 0.
    """

    is_teacher = False

    def __init__(self, ratio: float = SIFT_RATIO, max_features: int = SIFT_MAX_FEATURES) -> None:
        self._sift = SiftRatioMatcher(ratio=ratio, max_features=max_features)

    def match(self, image0: np.ndarray, image1: np.ndarray, depth0: Optional[np.ndarray] = None,
              depth1: Optional[np.ndarray] = None) -> MatchResult:
        kpts0, kpts1, confidence = self._sift(image0, image1)
        kpts0 = kpts0.astype(np.float32).reshape(-1, 2)
        kpts1 = kpts1.astype(np.float32).reshape(-1, 2)
        return MatchResult(keypoints0=kpts0, keypoints1=kpts1, confidence=confidence.astype(np.float32),
                           coarse_keypoints0=kpts0.copy(), coarse_keypoints1=kpts1.copy(),
                           fine_std=np.zeros(len(kpts0), np.float32))
