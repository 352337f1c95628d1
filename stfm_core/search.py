"""Rotation and scale search: the views `Matcher` tries for a pair it cannot match as the images are.

The network was trained on relative in-plane rotations up to +-30 degrees and scale changes of 0.5-2x.
Beyond that (a camera turned on its side, a strong zoom) a pair gets few matches and most are wrong. With
the `search_below` setting, a pass with fewer consistent matches (`consistent_matches`: agreeing on one
epipolar geometry) than that share of image 0's coarse cells makes the matcher try the hypotheses below at
half the working resolution (cheap; in two stages, FIRST_STAGE and `second_stage`), match the one with
most consistent matches there again at the working resolution, and keep it if it has more than
SEARCH_MARGIN times the first pass's consistent matches (so a search only replaces a clearly weaker
pass). Counting consistent matches rather than matches is what keeps a wrong view out: on wide-baseline
pairs a turned view can find a few more matches than the upright one, all wrong.

A hypothesis turns image 1 by a multiple of 45 degrees (at most 22.5 degrees from any rotation: inside
the training range) and shrinks image 0 or image 1 to half, or neither (with training's 0.5-2x, zooms
of 0.25-4x). Each view is a similarity transform of an image onto a canvas that holds all of it; points
found in a view go back to the image as given by the inverse transform (`View.to_image`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from .geometry import find_fundamental
from .preprocess import resize_image

TURNS_DEG = tuple(range(0, 360, 45))
SHRINK = 0.5  # a zoom hypothesis shows one image at half its size
SEARCH_RESOLUTION = 0.5  # the hypotheses are compared at this share of the working resolution (per side)
# A searched view replaces the first pass only with more than this many times its consistent matches: on
# the held-out synthetic planes every view that rescued a pair had 4-60x, and the first pass of a
# wide-baseline pair can be right with few matches (set before the shared sets were matched with it).
SEARCH_MARGIN = 2.0


@dataclass(frozen=True)
class Hypothesis:
    """Image 1 turned by `turn_deg` (counter-clockwise on screen), then image 0 (`shrink` "image0") or
    image 1 ("image1") shown at SHRINK of its size, or neither (None)."""

    turn_deg: int
    shrink: Optional[str]

    def scales(self) -> tuple[float, float]:
        """(scale of image 0, scale of image 1) relative to the working resolution."""
        return (SHRINK if self.shrink == "image0" else 1.0, SHRINK if self.shrink == "image1" else 1.0)


# the first pass is the identity; these are the other views
HYPOTHESES: tuple[Hypothesis, ...] = tuple(
    Hypothesis(turn, shrink) for shrink in (None, "image1", "image0") for turn in TURNS_DEG
    if (turn, shrink) != (0, None))
# Tried first: every turn alone and every zoom alone (9 views). A turn that wins them is then tried with
# each zoom (2 more), so 9-11 of the 23 views are matched, not all: a view turned the right way finds
# more consistent matches than the others even at the wrong zoom, as on the held-out turned planes.
FIRST_STAGE: tuple[Hypothesis, ...] = tuple(h for h in HYPOTHESES if h.shrink is None or h.turn_deg == 0)


def second_stage(best: Hypothesis) -> tuple[Hypothesis, ...]:
    """The views tried after FIRST_STAGE's `best`: its turn with each zoom (none after a zoom alone)."""
    if best.turn_deg == 0:
        return ()
    return tuple(h for h in HYPOTHESES if h.turn_deg == best.turn_deg and h.shrink is not None)


@dataclass(frozen=True)
class View:
    """One image (and its depth map) resized and turned onto a canvas that holds all of it: what the
    network sees of it.

    image (H', W', 3) uint8; depth (H', W') float32 metres (0 outside the image) or None;
    affine (2, 3) float64: image px (x right, y down) -> view px.
    """

    image: np.ndarray
    depth: Optional[np.ndarray]
    affine: np.ndarray

    def to_image(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) view px -> (N, 2) float32 px of the image as given."""
        if not self.affine[:, 2].any() and not self.affine[0, 1] and not self.affine[1, 0]:
            # a resize only: in float32, as the matcher always scaled its points (the same floats)
            return points.astype(np.float32) * (1.0 / self.affine.diagonal()).astype(np.float32)
        inverse = cv2.invertAffineTransform(self.affine)
        return (points.astype(np.float64) @ inverse[:, :2].T + inverse[:, 2]).astype(np.float32)


def make_view(image: np.ndarray, size: tuple[int, int], turn_deg: int = 0,
              depth: Optional[np.ndarray] = None) -> View:
    """`image` resized to `size` (W, H; `preprocess.resize_image`, as `preprocess.prepare` does), then
    turned by `turn_deg` counter-clockwise on screen about its centre onto the canvas that holds it all
    (0 outside the image); `depth` (the image's HxW metres) the same way with nearest neighbours."""
    h, w = image.shape[:2]
    rw, rh = size
    to_resized = np.array([[rw / w, 0.0, 0.0], [0.0, rh / h, 0.0]])  # the pixel convention of prepare
    image, depth = resize_image(image, depth, (rw, rh))
    if turn_deg % 360 == 0:
        return View(image, depth, to_resized)
    c, s = (round(math.cos(math.radians(turn_deg)), 12), round(math.sin(math.radians(turn_deg)), 12))
    # counter-clockwise on screen with y down: (x, y) -> (c x + s y, -s x + c y)
    rotation = np.array([[c, s], [-s, c]])
    # pixel centres at whole coordinates (cv2's and np.rot90's convention): the canvas holds every centre
    corners = np.array([[0, 0], [rw - 1, 0], [0, rh - 1], [rw - 1, rh - 1]], dtype=np.float64) @ rotation.T
    low = corners.min(axis=0)
    width, height = (int(v) for v in np.ceil(corners.max(axis=0) - low - 1e-9) + 1)
    turn = np.column_stack([rotation, -low])
    affine = turn @ np.vstack([to_resized, [0.0, 0.0, 1.0]])

    def turned(a: np.ndarray, nearest: bool) -> np.ndarray:
        if turn_deg % 90 == 0:  # exact, without interpolation
            return np.ascontiguousarray(np.rot90(a, k=turn_deg // 90 % 4))
        return cv2.warpAffine(a, turn, (width, height), flags=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    return View(turned(image, False), None if depth is None else turned(depth, True), affine)


def consistent_matches(kpts0: np.ndarray, kpts1: np.ndarray, pixel: float) -> int:
    """How many of the matches (N, 2) + (N, 2) agree on one epipolar geometry: the inliers of a fundamental
    matrix within `pixel` (one network pixel, in the points' units) by OpenCV's USAC, whose random
    generator is seeded, so the same matches always give the same count. The search's measure of a pass:
    a wrong view's matches are many but scattered; a matchable view's agree."""
    if len(kpts0) < 8:
        return 0
    _, mask = find_fundamental(kpts0.astype(np.float64), kpts1.astype(np.float64), cv2.USAC_DEFAULT, pixel, 0.999,
                               1000)
    return 0 if mask is None else int(mask.sum())


def search_size(size: tuple[int, int], scale: float) -> tuple[int, int]:
    """A working size (W, H) scaled by `scale` (at least 8 px a side, as `preprocess.network_size` keeps)."""
    return max(8, round(size[0] * scale)), max(8, round(size[1] * scale))


__all__ = ["FIRST_STAGE", "HYPOTHESES", "SEARCH_MARGIN", "SEARCH_RESOLUTION", "Hypothesis", "View",
           "consistent_matches", "make_view", "search_size", "second_stage"]
