"""What the front end returns per frame. What it consumes is any `stfm_core.matchers.PairMatcher`."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

# The variance of pose components the measurements do not determine (the translation of a
# rotation-only pose, everything of a LOST frame); re-exported from the covariance constants.
from stfm_core.pose import UNOBSERVED_VARIANCE

__all__ = ["UNOBSERVED_VARIANCE", "TrackingStatus", "Tracks", "FrameResult"]


class TrackingStatus(enum.IntEnum):
    """How far the pose of a frame relative to its keyframe can be trusted (Kimera-VIO's
    TrackingStatus). Integer values so that a node can publish them as uint8."""

    VALID = 0  # enough geometric inliers, translation determined
    FEW_MATCHES = 1  # pose estimated from few inliers, or its translation is not determined
    LOW_PARALLAX = 2  # views without known depth and too little parallax: rotation only
    LOST = 3  # no usable matches; the pose is held and the front end tries to re-initialise


@dataclass(frozen=True)
class Tracks:
    """The keypoints of one frame that continue persistent tracks, one row per track.

    ids: (N,) int64, unique in a frame, never reused for another point.
    pixels: (N, 2) float32 (u, v) raw pixels of the image as given (distorted, if it is).
    normalized: (N, 2) float64 undistorted normalised coordinates (x, y at z = 1): ``K^-1 [u, v, 1]``
        of the undistorted pixel (the camera model given to ``FrontEnd.process`` undistorts).
    confidence: (N,) float32 matcher score of the match that observed the track.
    keyframe_pixels: (N, 2) float32 where the track lies in the keyframe (raw pixels).
    depth: (N,) float32 depth of the point in this camera (metres if metric_scale, else the
        segment's unit), NaN where not known.
    velocity: (N, 2) float32 pixels per second since the previous frame, 0 where the track was not
        in the previous frame.
    age: (N,) int32 frames that observed the track, this one included (1 = new).
    """

    ids: np.ndarray
    pixels: np.ndarray
    normalized: np.ndarray
    confidence: np.ndarray
    keyframe_pixels: np.ndarray
    depth: np.ndarray
    velocity: np.ndarray
    age: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @staticmethod
    def empty() -> "Tracks":
        return Tracks(ids=np.zeros(0, np.int64), pixels=np.zeros((0, 2), np.float32),
                      normalized=np.zeros((0, 2)), confidence=np.zeros(0, np.float32),
                      keyframe_pixels=np.zeros((0, 2), np.float32), depth=np.zeros(0, np.float32),
                      velocity=np.zeros((0, 2), np.float32), age=np.zeros(0, np.int32))


@dataclass(frozen=True)
class FrameResult:
    """Everything the front end knows about one frame.

    Poses are 4x4 camera-to-parent transforms ("pose of the camera in the parent frame"), OpenCV
    camera axes. ``T_keyframe_camera`` is the pose relative to the keyframe the frame was matched
    against (``keyframe_index``); when this frame itself became a keyframe (``is_keyframe``), that
    is still the previous keyframe, so ``T_keyframe_camera`` links the two keyframes. After a
    re-initialisation the keyframe is the last LOST frame (reported then with is_keyframe False);
    the new ``segment`` number marks the change.

    covariance: (6, 6) of ``T_keyframe_camera`` under a right perturbation
        ``T = T_hat @ exp(xi)``, ``xi = (tx, ty, tz, rx, ry, rz)`` in this camera's axes
        (translation first, as ROS's PoseWithCovariance; GTSAM's Pose3 puts rotation first).
        Units: squared metres (or squared segment units) and squared radians. Components the
        measurements do not fix carry ``UNOBSERVED_VARIANCE``; zeros for a segment's first frame
        (which is its own keyframe). Matching noise plus the matcher's shared error
        (stfm_core.pose); a scale-free segment's first baseline also counts its unknown depths.
        PnP on sensor depth takes the depths as exact; PnP on triangulated (carried) depths adds
        their errors: each depth's own (pixel noise over its triangulation geometry) and the
        error of the keyframe poses they were triangulated and carried with, which all depths
        share (`stfm_core.frontend.uncertainty`).
    T_world_camera: accumulated odometry; the world is the first frame's camera. A LOST frame
        holds the last pose.
    world_covariance: (6, 6) of ``T_world_camera``, same convention: the keyframe's world
        covariance carried through the relative pose plus ``covariance``, first order, with
        their correlation where the relative pose was tracked on triangulated depths (the
        keyframe's pose error also distorted those depths). ``UNOBSERVED_VARIANCE`` while LOST and
        for all later frames of a segment that started after LOST (where the segment lies is unknown).
    metric_scale: True when translations are in metres (the segment started with depth);
        False: scale-free, in units of the segment's first baseline.
    segment: 0, plus one at each re-initialisation after LOST. Poses of different segments are
        chained by assuming no motion while lost, and scale-free segments each have their own unit.
    parallax_px: median rotation-compensated parallax against the keyframe (NaN if not computed).
    """

    stamp: float
    frame_index: int
    status: TrackingStatus
    tracks: Tracks
    keyframe_index: int
    keyframe_stamp: float
    T_keyframe_camera: np.ndarray
    covariance: np.ndarray
    T_world_camera: np.ndarray
    world_covariance: np.ndarray
    metric_scale: bool
    is_keyframe: bool
    segment: int
    num_matches: int
    num_inliers: int
    parallax_px: float
