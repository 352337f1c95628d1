"""Track identity on a keyframe: which keyframe keypoint is which persistent track.

The stfm matcher returns image-0 keypoints on the coarse grid of image 0, or with `refine`
"corners" at the corner of each cell that image 0 alone determines (SIFT re-detects the same
positions), so frames matched against one keyframe hit the same keyframe positions again:
within a keyframe, a track is a keyframe keypoint. When a frame becomes the keyframe, its tracks
lie at refined positions between the new keyframe's grid points. The nearest grid keypoint within
a radius claims such a carried track, once; from then on its matches observe the track, shifted
by the offset from the grid point to the track's own position (so that the track stays on its
physical point instead of jumping to the grid point).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass(frozen=True)
class Observations:
    """Which tracks N keyframe keypoints observed: ids (N,) int64; offset (N, 2) from each
    keypoint to its track's point in the keyframe; age (N,) int32 after this observation; depth
    (N,) of the track's point in the keyframe (NaN unknown), with its depth_variance (N,) and
    depth_factor (N, r) (`AnchorSet`); num_new: tracks that started here."""

    ids: np.ndarray
    offset: np.ndarray
    age: np.ndarray
    depth: np.ndarray
    depth_variance: np.ndarray
    depth_factor: np.ndarray
    num_new: int


@dataclass
class AnchorSet:
    """The tracks of one keyframe (M of them), as parallel arrays.

    key: (M, 2) keyframe pixel whose matches observe the track (the claiming keypoint);
    offset: (M, 2) from the key to the track's point in the keyframe (0 unless carried);
    ids: (M,) int64; depth: (M,) depth of the track's point in the keyframe camera, NaN unknown;
    depth_variance: (M,) its independent variance and depth_factor: (M, r) its shared error per
    unit source (`stfm_core.frontend.uncertainty.DepthErrors`; zero for sensor depth);
    age: (M,) int32 frames that observed the track; claimed: (M,) bool, True once a keyframe
    keypoint owns the anchor (then only that same keypoint continues it).
    """

    key: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    offset: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    depth: np.ndarray = field(default_factory=lambda: np.zeros(0))
    depth_variance: np.ndarray = field(default_factory=lambda: np.zeros(0))
    depth_factor: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    age: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    claimed: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @staticmethod
    def carried(points: np.ndarray, ids: np.ndarray, depth: np.ndarray, depth_variance: np.ndarray,
                depth_factor: np.ndarray, age: np.ndarray) -> "AnchorSet":
        """Unclaimed anchors of a new keyframe from the tracks it observed: points (M, 2)
        keyframe pixels, ids (M,), depth (M,) NaN unknown, depth_variance (M,), depth_factor
        (M, r), age (M,)."""
        points = np.asarray(points, np.float64).reshape(-1, 2)
        return AnchorSet(points.copy(), np.zeros_like(points), np.asarray(ids, np.int64),
                         np.asarray(depth, np.float64), np.asarray(depth_variance, np.float64),
                         np.asarray(depth_factor, np.float64).reshape(len(points), -1), np.asarray(age, np.int32),
                         np.zeros(len(points), bool))

    def lookup(self, keypoints: np.ndarray, same_point_px: float, carry_radius_px: float) -> np.ndarray:
        """(N,) index of the anchor each keyframe keypoint (N, 2) observes, -1 for none.

        One-to-one: keypoints and anchor keys are paired as mutual nearest neighbours, then kept
        if within ``same_point_px`` of a claimed anchor or ``carry_radius_px`` of an unclaimed one.
        Does not change the set (the frame may still turn out LOST).
        """
        found = np.full(len(keypoints), -1, np.int64)
        if len(keypoints) == 0 or len(self) == 0:
            return found
        # Brute-force 2-D nearest neighbours in C++: thousands of points in a few milliseconds.
        pairs = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(
            np.ascontiguousarray(keypoints, np.float32), np.ascontiguousarray(self.key, np.float32))
        if not pairs:
            return found
        query = np.array([p.queryIdx for p in pairs])
        anchor = np.array([p.trainIdx for p in pairs])
        distance = np.array([p.distance for p in pairs])
        keep = distance <= np.where(self.claimed[anchor], same_point_px, carry_radius_px)
        found[query[keep]] = anchor[keep]
        return found

    def commit(self, keypoints: np.ndarray, found: np.ndarray, depth: np.ndarray, next_id: int) -> Observations:
        """Record one frame's verified observations through keyframe keypoints (N, 2).

        found: (N,) from `lookup` (-1 = a new track starting at the keypoint, numbered from
        ``next_id`` on); depth: (N,) keyframe depth at the keypoints (NaN unknown), kept for new
        tracks (as exact: sensor depth).
        """
        keypoints = np.asarray(keypoints, np.float64).reshape(-1, 2)
        found = np.asarray(found, np.int64)
        old, new = found >= 0, found < 0
        at = found[old]
        # The claiming keypoint becomes the key; the track's point stays where it was.
        point = self.key[at] + self.offset[at]
        self.key[at] = keypoints[old]
        self.offset[at] = point - keypoints[old]
        self.claimed[at] = True
        self.age[at] += 1
        num_new = int(new.sum())
        new_ids = np.arange(next_id, next_id + num_new, dtype=np.int64)
        self.key = np.concatenate([self.key, keypoints[new]])
        self.offset = np.concatenate([self.offset, np.zeros((num_new, 2))])
        self.ids = np.concatenate([self.ids, new_ids])
        self.depth = np.concatenate([self.depth, np.asarray(depth, np.float64)[new]])
        self.depth_variance = np.concatenate([self.depth_variance, np.zeros(num_new)])
        self.depth_factor = np.concatenate([self.depth_factor, np.zeros((num_new, self.depth_factor.shape[1]))])
        self.age = np.concatenate([self.age, np.ones(num_new, np.int32)])
        self.claimed = np.concatenate([self.claimed, np.ones(num_new, bool)])
        index = np.empty(len(found), np.int64)
        index[old] = at
        index[new] = np.arange(len(self) - num_new, len(self))
        return Observations(ids=self.ids[index], offset=self.offset[index], age=self.age[index],
                            depth=self.depth[index], depth_variance=self.depth_variance[index],
                            depth_factor=self.depth_factor[index], num_new=num_new)
