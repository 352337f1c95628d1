"""Matching methods under evaluation: the learned matchers and the classical baselines.

A method is any ``MatchFn(image0, image1, depth0, depth1) -> (kpts0 (N, 2), kpts1 (N, 2),
confidence (N,))``: images uint8 (H, W, 3) RGB, depth float32 (H, W) metres or None, keypoints in
pixels of the images as given. Higher confidence = more trusted (the homography protocol keeps
the top 1000).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Optional, Protocol

import cv2
import numpy as np

if TYPE_CHECKING:
    from stfm_core import Matcher

SIFT_RATIO = 0.8
SIFT_MAX_FEATURES = 8000  # bounds time on the larger images; enough for every shared set
ORB_FEATURES = 5000


MatchOutput = tuple[np.ndarray, np.ndarray, np.ndarray]  # kpts0 (N, 2), kpts1 (N, 2), confidence (N,)


class MatchFn(Protocol):
    def __call__(
        self, image0: np.ndarray, image1: np.ndarray, depth0: Optional[np.ndarray], depth1: Optional[np.ndarray]
    ) -> MatchOutput: ...


@dataclass
class Method:
    """A named MatchFn; ``needs_depth`` methods are run only on data sets with depth."""

    name: str
    match: MatchFn
    needs_depth: bool = False


def _gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def _points(keypoints: list, indices: list[int]) -> np.ndarray:
    return np.array([keypoints[i].pt for i in indices], dtype=np.float64).reshape(-1, 2)


class SiftRatioMatcher:
    """OpenCV SIFT, brute-force L2 2-NN, Lowe ratio test; confidence = 1 - ratio."""

    def __init__(self, ratio: float = SIFT_RATIO, max_features: int = SIFT_MAX_FEATURES) -> None:
        self.ratio = ratio
        self.sift = cv2.SIFT_create(nfeatures=max_features)
        self.matcher = cv2.BFMatcher(cv2.NORM_L2)

    def __call__(
        self, image0: np.ndarray, image1: np.ndarray,
        depth0: Optional[np.ndarray] = None, depth1: Optional[np.ndarray] = None,
    ) -> MatchOutput:
        kp0, des0 = self.sift.detectAndCompute(_gray(image0), None)
        kp1, des1 = self.sift.detectAndCompute(_gray(image1), None)
        if des0 is None or des1 is None or len(kp0) < 2 or len(kp1) < 2:
            return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
        i0, i1, conf = [], [], []
        for pair in self.matcher.knnMatch(des0, des1, k=2):
            if len(pair) == 2 and pair[0].distance < self.ratio * pair[1].distance:
                i0.append(pair[0].queryIdx)
                i1.append(pair[0].trainIdx)
                conf.append(1.0 - pair[0].distance / max(pair[1].distance, 1e-12))
        return _points(kp0, i0), _points(kp1, i1), np.array(conf, dtype=np.float64)


class OrbCrossCheckMatcher:
    """OpenCV ORB (5000), brute-force Hamming with cross-check; confidence = 1 - distance / 256."""

    def __init__(self, num_features: int = ORB_FEATURES) -> None:
        self.orb = cv2.ORB_create(nfeatures=num_features)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)

    def __call__(
        self, image0: np.ndarray, image1: np.ndarray,
        depth0: Optional[np.ndarray] = None, depth1: Optional[np.ndarray] = None,
    ) -> MatchOutput:
        kp0, des0 = self.orb.detectAndCompute(_gray(image0), None)
        kp1, des1 = self.orb.detectAndCompute(_gray(image1), None)
        if des0 is None or des1 is None:
            return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
        matches = self.matcher.match(des0, des1)
        i0 = [m.queryIdx for m in matches]
        i1 = [m.trainIdx for m in matches]
        conf = np.array([1.0 - m.distance / 256.0 for m in matches], dtype=np.float64)
        return _points(kp0, i0), _points(kp1, i1), conf


class LearnedMatcher:
    """Adapter from ``stfm_core.Matcher`` to MatchFn; depth is passed only to a teacher."""

    def __init__(self, matcher: "Matcher") -> None:
        self.matcher = matcher
        self.needs_depth = matcher.is_teacher

    def __call__(
        self, image0: np.ndarray, image1: np.ndarray,
        depth0: Optional[np.ndarray] = None, depth1: Optional[np.ndarray] = None,
    ) -> MatchOutput:
        if self.needs_depth:
            result = self.matcher.match(image0, image1, depth0=depth0, depth1=depth1)
        else:
            result = self.matcher.match(image0, image1)
        return (
            np.asarray(result.keypoints0, np.float64).reshape(-1, 2),
            np.asarray(result.keypoints1, np.float64).reshape(-1, 2),
            np.asarray(result.confidence, np.float64).reshape(-1),
        )


def learned_method(source: Optional[str | Path], name: str, resize_long_side: Optional[int]) -> Method:
    """A Matcher from a checkpoint path, "teacher", or the embedded student (None), as method `name`."""
    from stfm_core import Matcher  # lazy: torch is only loaded for learned methods

    matcher = Matcher.from_pretrained(source) if source is not None else Matcher.from_pretrained()
    if resize_long_side is not None:
        matcher.resize_long_side = resize_long_side
    adapter = LearnedMatcher(matcher)
    return Method(name, adapter, needs_depth=adapter.needs_depth)


# name -> factory(weights, resize_long_side); the baselines ignore both.
BUILTIN_METHODS: dict[str, Callable[[Optional[Path], Optional[int]], Method]] = {
    "student": lambda weights, size: learned_method(weights, "student", size),
    "teacher": lambda weights, size: learned_method("teacher", "teacher", size),
    "sift": lambda weights, size: Method("sift", SiftRatioMatcher()),
    "orb": lambda weights, size: Method("orb", OrbCrossCheckMatcher()),
}


def make_method(name: str, weights: Optional[Path] = None, resize_long_side: Optional[int] = None) -> Method:
    """A built-in method by name. ``weights`` (a checkpoint path) replaces the embedded student;
    ``resize_long_side`` overrides the learned matchers' working resolution.

    Raises ValueError for unknown names; the learned ones raise stfm_core's MissingWeightsError /
    CheckpointError when their weights cannot be loaded.
    """
    if name not in BUILTIN_METHODS:
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(BUILTIN_METHODS)}")
    return BUILTIN_METHODS[name](weights, resize_long_side)
