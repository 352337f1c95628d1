"""`FrontEnd`: frames in; tracks with persistent ids, keyframe-relative pose and odometry out."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from stfm_core.camera import CameraModel
from stfm_core.errors import InputError
from stfm_core.frontend.anchors import AnchorSet
from stfm_core.frontend.config import FrontEndConfig
from stfm_core.frontend.motion import MotionEstimate, backproject, estimate_motion, transfer_offsets, triangulate
from stfm_core.frontend.types import UNOBSERVED_VARIANCE, FrameResult, TrackingStatus, Tracks
from stfm_core.frontend.uncertainty import (
    DepthErrors,
    chain_covariance,
    keyframe_depth_errors,
    transferred_depths,
    triangulated_depths,
)
from stfm_core.geometry import first_occurrences, normalize_keypoints, se3_inverse
from stfm_core.matcher import precise_matches
from stfm_core.matchers import PairMatcher, matcher_pixel_scale
from stfm_core.pose import pixel_error_scale
from stfm_core.preprocess import check_depth, check_image


@dataclass(frozen=True)
class _Frame:
    """One input frame as checked: image (H, W, 3) uint8, K (3, 3) of the undistorted pixels,
    depth (H, W) float32 or None (registered to the raw image), camera: raw <-> undistorted."""

    index: int
    stamp: float
    image: np.ndarray
    K: np.ndarray
    depth: Optional[np.ndarray]
    camera: CameraModel


@dataclass
class _Keyframe:
    """The frame others are matched against, where it is, and the tracks it anchors.

    depth: the sensor depth of a metric segment's keyframe (None in scale-free segments, where
    only anchors carried from the previous keyframe have a triangulated depth).
    cross: (6, r) ``cov(world error, w)`` with the sources w of the shared error of the anchors'
    depths (`stfm_core.frontend.uncertainty`); r = 0 for a segment's first keyframe.
    """

    frame: _Frame
    T_world: np.ndarray
    covariance: np.ndarray  # (6, 6) of T_world, as FrameResult.world_covariance
    anchors: AnchorSet
    depth: Optional[np.ndarray]
    cross: np.ndarray = field(default_factory=lambda: np.zeros((6, 0)))
    best_inliers: int = 0

    @property
    def has_depth(self) -> bool:
        return self.depth is not None or bool(np.isfinite(self.anchors.depth).any())


@dataclass(frozen=True)
class _Matches:
    """Keyframe->frame matches without duplicates, by ascending confidence: kpts0, kpts1 (N, 2)
    undistorted pixels (all geometry uses these), confidence (N,), raw0 (N, 2) the keyframe's raw
    pixels (where its depth image is sampled)."""

    kpts0: np.ndarray
    kpts1: np.ndarray
    confidence: np.ndarray
    raw0: np.ndarray

    def __len__(self) -> int:
        return len(self.confidence)


def sample_depth(depth: Optional[np.ndarray], kpts: np.ndarray) -> np.ndarray:
    """(N,) depth at the nearest pixel of each keypoint (N, 2); NaN where invalid, outside, or no map."""
    out = np.full(len(kpts), np.nan)
    if depth is None or len(kpts) == 0:
        return out
    h, w = depth.shape
    xi, yi = np.round(kpts[:, 0]).astype(np.int64), np.round(kpts[:, 1]).astype(np.int64)
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    values = depth[yi[inside], xi[inside]].astype(np.float64)
    out[np.flatnonzero(inside)] = np.where(np.isfinite(values) & (values > 0), values, np.nan)
    return out


def _check_intrinsics(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64) if isinstance(K, (np.ndarray, list, tuple)) else None
    if K is None or K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise InputError(f"K must be a finite 3x3 matrix, got {getattr(K, 'shape', K)!r}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
        raise InputError("K must be a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                         f"got {K.tolist()}")
    return K


class FrontEnd:
    """A visual-odometry front end around any pair matcher (`stfm_core.Matcher`, `SiftMatcher`).

    Feed frames in time order with `process`; each is matched against the current keyframe
    (keyframe = image 0). Matches that pass the geometric check continue persistent tracks; a
    frame becomes the next keyframe when overlap, inlier count or parallax say so
    (`FrontEndConfig`). With depth on the first frame the poses are metric (PnP on depth-backed
    matches); without, scale-free (essential matrix, then PnP on triangulated tracks) and
    ``FrameResult.metric_scale`` is False. A LOST frame holds the pose; tracking resumes against
    the keyframe when it matches again, or, failing that, a new segment starts from the last lost
    frame as soon as a frame matches it.

    The pixel thresholds of ``config`` are in the matcher's working pixels (`FrontEndConfig`);
    each pair is checked with them scaled to image pixels by `matcher_pixel_scale`, read from the
    matcher's settings at that pair (a resolution changed between frames applies at once).

    Not thread-safe: call it from one thread (a node's worker). `reset` forgets everything.
    """

    def __init__(self, matcher: PairMatcher, config: FrontEndConfig = FrontEndConfig()) -> None:
        if not callable(getattr(matcher, "match", None)):
            raise TypeError("matcher must have a .match(image0, image1, depth0, depth1) method, "
                            f"got {type(matcher).__name__}")
        self.matcher = matcher
        self.config = config
        self.reset()

    def reset(self) -> None:
        """Start over: the next frame is the first keyframe of segment 0 at the identity pose."""
        self._keyframe: Optional[_Keyframe] = None
        self._candidate: Optional[_Frame] = None  # the last LOST frame, a keyframe for re-initialisation
        self._metric = False
        self._segment = -1
        self._next_index = 0
        self._next_id = 0
        self._last_stamp = -math.inf
        self._pose = np.eye(4)
        self._previous = Tracks.empty()
        self._previous_stamp = -math.inf

    def process(self, image: np.ndarray, stamp: float, K: np.ndarray | CameraModel,
                depth: Optional[np.ndarray] = None) -> FrameResult:
        """Track one frame.

        image: uint8 (H, W) gray or (H, W, 3) RGB; stamp: seconds, increasing; K: (3, 3) pinhole
        intrinsics of an undistorted image, or a `stfm_core.camera.CameraModel` of a distorted one
        (the matches are undistorted before any geometry; ``Tracks.pixels`` stay raw pixels,
        ``Tracks.normalized`` are undistorted); depth: optional (H, W) float metres registered
        to the image (0 / NaN = invalid). Depth decides the scale of a segment at its first
        keyframe; later frames of a scale-free segment have their depth ignored.
        Raises InputError on bad input (the state is then unchanged).
        """
        frame = self._check(image, stamp, K, depth)
        if self._keyframe is None:
            result = self._start_segment(frame, np.eye(4))
        else:
            result = self._track(frame)
        self._next_index += 1
        self._last_stamp = frame.stamp
        self._previous, self._previous_stamp = result.tracks, frame.stamp
        return result

    # -- input ---------------------------------------------------------------------------------
    def _check(self, image: np.ndarray, stamp: float, K: np.ndarray | CameraModel,
               depth: Optional[np.ndarray]) -> _Frame:
        image = check_image(image, "image")
        depth = check_depth(depth, image, "depth")
        camera = K if isinstance(K, CameraModel) else CameraModel.pinhole(_check_intrinsics(K))
        K = _check_intrinsics(camera.K)
        try:
            stamp = float(stamp)
        except (TypeError, ValueError):
            raise InputError(f"stamp must be a number of seconds, got {stamp!r}") from None
        if not math.isfinite(stamp):
            raise InputError(f"stamp must be finite, got {stamp}")
        if stamp <= self._last_stamp:
            raise InputError(f"stamp {stamp:.9f} is not after the previous frame's {self._last_stamp:.9f}; "
                             "call reset() to start a new sequence")
        return _Frame(self._next_index, stamp, image, K, depth, camera)

    def _match(self, keyframe: _Keyframe, frame: _Frame) -> _Matches:
        result = self.matcher.match(keyframe.frame.image, frame.image, keyframe.frame.depth, frame.depth)
        kpts0 = np.asarray(result.keypoints0, np.float64).reshape(-1, 2)
        kpts1 = np.asarray(result.keypoints1, np.float64).reshape(-1, 2)
        confidence = np.asarray(result.confidence, np.float64).reshape(-1)
        if not len(kpts0) == len(kpts1) == len(confidence):
            raise ValueError(f"{type(self.matcher).__name__}.match returned {len(kpts0)} keypoints0, "
                             f"{len(kpts1)} keypoints1 and {len(confidence)} confidences")
        finite = np.isfinite(kpts0).all(axis=1) & np.isfinite(kpts1).all(axis=1) & np.isfinite(confidence)
        refined = getattr(result, "refined", None)  # matchers other than stfm's say nothing
        tracked = finite & precise_matches(refined, len(finite), self.config.refined_only_share)
        kpts0, kpts1, confidence = kpts0[tracked], kpts1[tracked], confidence[tracked]
        # One observation per keyframe point and per frame pixel: the most confident match wins.
        order = np.argsort(-confidence, kind="stable")
        kpts0, kpts1, confidence = kpts0[order], kpts1[order], confidence[order]
        keep = first_occurrences(kpts0) & first_occurrences(kpts1)
        raw0, raw1 = kpts0[keep][::-1], kpts1[keep][::-1]
        return _Matches(keyframe.frame.camera.undistort(raw0), frame.camera.undistort(raw1), confidence[keep][::-1],
                        raw0)

    # -- tracking ------------------------------------------------------------------------------
    def _estimate(self, keyframe: _Keyframe, frame: _Frame,
                  matches: _Matches) -> tuple[np.ndarray, np.ndarray, Optional[MotionEstimate]]:
        """Anchor index (N,) of each match, keyframe depth (N,) at its keypoint, and the motion."""
        scale = self._pair_scale(keyframe, frame)
        cfg = self.config.in_image_pixels(scale)
        found = keyframe.anchors.lookup(matches.kpts0, cfg.same_point_px, cfg.carry_radius_px)
        depth0 = sample_depth(keyframe.depth, matches.raw0)
        carried = np.isnan(depth0) & (found >= 0)
        depth0[carried] = keyframe.anchors.depth[found[carried]]
        if len(matches) < cfg.min_matches:
            return found, depth0, None
        anchors = keyframe.anchors
        variance, factor = np.zeros(len(matches)), np.zeros((len(matches), keyframe.cross.shape[1]))
        variance[carried] = anchors.depth_variance[found[carried]]
        factor[carried] = anchors.depth_factor[found[carried]]
        # Sensor depth is taken as exact (the reprojection model); carried depths are not.
        errors = DepthErrors(variance, factor) if carried.any() else None
        motion = estimate_motion(matches.kpts0, matches.kpts1, depth0, keyframe.frame.K, frame.K,
                                 keyframe.frame.image.shape[:2], keyframe.has_depth, cfg, errors,
                                 pixel_error_scale(scale))
        return found, depth0, motion

    def _pair_scale(self, keyframe: _Keyframe, frame: _Frame) -> float:
        """Image pixels per matcher pixel of this pair (the coarser of its two images, should their
        sizes differ): the unit of the config's pixel thresholds and of the matcher's errors."""
        return matcher_pixel_scale(self.matcher, keyframe.frame.image.shape, frame.image.shape)

    def _track(self, frame: _Frame) -> FrameResult:
        keyframe = self._keyframe
        assert keyframe is not None
        matches = self._match(keyframe, frame)
        found, depth0, motion = self._estimate(keyframe, frame, matches)
        if motion is not None:
            self._candidate = None
            return self._accept(keyframe, frame, matches, found, depth0, motion)
        if self._candidate is not None:
            # How the camera moved while lost is unknown: the new segment starts from the held
            # pose with an unknown world pose.
            fresh = self._new_keyframe(self._candidate, self._pose, np.diag(np.full(6, UNOBSERVED_VARIANCE)))
            fresh_matches = self._match(fresh, frame)
            fresh_found, fresh_depth, fresh_motion = self._estimate(fresh, frame, fresh_matches)
            if fresh_motion is not None and fresh_motion.num_inliers >= self.config.min_inliers:
                self._segment += 1
                self._metric = self._candidate.depth is not None
                self._keyframe, self._candidate = fresh, None
                return self._accept(fresh, frame, fresh_matches, fresh_found, fresh_depth, fresh_motion)
        self._candidate = frame
        return self._lost(keyframe, frame, len(matches))

    def _new_keyframe(self, frame: _Frame, T_world: np.ndarray, covariance: np.ndarray) -> _Keyframe:
        """The first keyframe of a segment; its scale is metric iff it has depth."""
        return _Keyframe(frame, T_world.copy(), covariance, AnchorSet(), frame.depth)

    def _start_segment(self, frame: _Frame, T_world: np.ndarray) -> FrameResult:
        self._keyframe = self._new_keyframe(frame, T_world, np.zeros((6, 6)))
        self._metric = frame.depth is not None
        self._segment += 1
        self._pose = T_world.copy()
        return FrameResult(
            stamp=frame.stamp, frame_index=frame.index, status=TrackingStatus.VALID, tracks=Tracks.empty(),
            keyframe_index=frame.index, keyframe_stamp=frame.stamp, T_keyframe_camera=np.eye(4),
            covariance=np.zeros((6, 6)), T_world_camera=self._pose.copy(), world_covariance=np.zeros((6, 6)),
            metric_scale=self._metric, is_keyframe=True, segment=self._segment, num_matches=0, num_inliers=0,
            parallax_px=math.nan)

    def _lost(self, keyframe: _Keyframe, frame: _Frame, num_matches: int) -> FrameResult:
        return FrameResult(
            stamp=frame.stamp, frame_index=frame.index, status=TrackingStatus.LOST, tracks=Tracks.empty(),
            keyframe_index=keyframe.frame.index, keyframe_stamp=keyframe.frame.stamp,
            T_keyframe_camera=se3_inverse(keyframe.T_world) @ self._pose,
            covariance=np.diag(np.full(6, UNOBSERVED_VARIANCE)), T_world_camera=self._pose.copy(),
            world_covariance=np.diag(np.full(6, UNOBSERVED_VARIANCE)), metric_scale=self._metric, is_keyframe=False,
            segment=self._segment, num_matches=num_matches, num_inliers=0, parallax_px=math.nan)

    def _accept(self, keyframe: _Keyframe, frame: _Frame, matches: _Matches, found: np.ndarray, depth0: np.ndarray,
                motion: MotionEstimate) -> FrameResult:
        """Commit the verified matches as track observations, update odometry and keyframe."""
        inl = motion.inliers
        kpts0, kpts1 = matches.kpts0[inl], matches.kpts1[inl]
        seen = keyframe.anchors.commit(kpts0, found[inl], depth0[inl], self._next_id)
        self._next_id += seen.num_new
        keyframe.best_inliers = max(keyframe.best_inliers, motion.num_inliers)
        K0, R, t = keyframe.frame.K, motion.T_0to1[:3, :3], motion.T_0to1[:3, 3]
        # Where each track's own point lies: a carried track is observed through a nearby keypoint.
        points0 = kpts0 + seen.offset
        pixels1 = kpts1 + transfer_offsets(seen.offset, kpts0, R, K0, frame.K)
        raw_points0 = keyframe.frame.camera.distort(points0)
        raw_pixels1 = frame.camera.distort(pixels1)
        sensor_depth = sample_depth(keyframe.depth, raw_points0)
        from_sensor = np.isfinite(sensor_depth)
        depth_points0 = np.where(from_sensor, sensor_depth, seen.depth)
        errors0 = DepthErrors(np.where(from_sensor, 0.0, seen.depth_variance),
                              np.where(from_sensor[:, None], 0.0, seen.depth_factor))
        T_keyframe_camera = se3_inverse(motion.T_0to1)
        self._pose = keyframe.T_world @ T_keyframe_camera
        sensitivity = motion.sensitivity if motion.sensitivity is not None else np.zeros_like(keyframe.cross)
        world_covariance, cross = chain_covariance(T_keyframe_camera, keyframe.covariance, keyframe.cross,
                                                   motion.covariance, sensitivity)
        tracks = Tracks(
            ids=seen.ids, pixels=raw_pixels1.astype(np.float32), normalized=normalize_keypoints(pixels1, frame.K),
            confidence=matches.confidence[inl].astype(np.float32), keyframe_pixels=raw_points0.astype(np.float32),
            depth=(backproject(points0, depth_points0, K0) @ R.T + t)[:, 2].astype(np.float32),
            velocity=self._velocity(seen.ids, raw_pixels1, frame.stamp), age=seen.age)
        promote = self._should_promote(keyframe, frame, motion)
        if promote:
            self._keyframe = self._promote(frame, points0, pixels1, tracks, depth_points0, errors0, motion, K0,
                                           world_covariance, cross, sensitivity)
        return FrameResult(
            stamp=frame.stamp, frame_index=frame.index, status=motion.status, tracks=tracks,
            keyframe_index=keyframe.frame.index, keyframe_stamp=keyframe.frame.stamp,
            T_keyframe_camera=T_keyframe_camera, covariance=motion.covariance, T_world_camera=self._pose.copy(),
            world_covariance=world_covariance, metric_scale=self._metric, is_keyframe=promote, segment=self._segment,
            num_matches=len(matches), num_inliers=motion.num_inliers, parallax_px=motion.parallax_px)

    def _velocity(self, ids: np.ndarray, pixels: np.ndarray, stamp: float) -> np.ndarray:
        velocity = np.zeros((len(ids), 2), np.float32)
        previous = self._previous
        if len(previous) == 0 or len(ids) == 0:
            return velocity
        order = np.argsort(previous.ids)
        at = np.clip(np.searchsorted(previous.ids, ids, sorter=order), 0, len(order) - 1)
        match = previous.ids[order[at]] == ids
        dt = stamp - self._previous_stamp
        velocity[match] = (pixels[match] - previous.pixels[order[at[match]]]) / dt
        return velocity

    def _should_promote(self, keyframe: _Keyframe, frame: _Frame, motion: MotionEstimate) -> bool:
        cfg = self.config.in_image_pixels(self._pair_scale(keyframe, frame))
        if not motion.translation_observed or motion.status not in (TrackingStatus.VALID, TrackingStatus.FEW_MATCHES):
            return False
        if not keyframe.has_depth or motion.needs_keyframe:
            # the first baseline of a scale-free segment, or a keyframe whose depth-backed points ran out:
            # triangulate the tracks now
            return True
        n = motion.num_inliers
        return (n < cfg.keyframe_min_inliers or n < cfg.keyframe_min_overlap * keyframe.best_inliers
                or motion.parallax_px > cfg.keyframe_max_parallax_px)

    def _promote(self, frame: _Frame, points0: np.ndarray, pixels1: np.ndarray, tracks: Tracks, depth0: np.ndarray,
                 errors0: DepthErrors, motion: MotionEstimate, K0: np.ndarray, world_covariance: np.ndarray,
                 cross: np.ndarray, sensitivity: np.ndarray) -> _Keyframe:
        """The frame as the new keyframe, carrying its tracks (points0 in the old keyframe, pixels1
        here, depth0 with its errors0 in the old keyframe) with their depth in its camera:
        transformed where known, else triangulated from the two views; and how uncertain those
        depths are (`stfm_core.frontend.uncertainty`: this frame's pose error, covariance
        ``motion.covariance``, sensitivity to the old keyframe's sources, ``cross`` = cov(world
        error, those sources), moves them all)."""
        X0 = backproject(points0, depth0, K0)
        unknown = ~np.isfinite(depth0)
        X0[unknown] = triangulate(points0[unknown], pixels1[unknown], motion.T_0to1, K0, frame.K,
                                  self.config.min_triangulation_deg)
        depth1, along_ray, G = transferred_depths(X0, motion.T_0to1)
        triangulated_variance = np.zeros(len(depth1))
        triangulated_variance[unknown], G[unknown] = triangulated_depths(
            points0[unknown], pixels1[unknown], motion.T_0to1, K0, frame.K, motion.pixel_std**2)
        along_ray[unknown] = 0.0
        unusable = ~np.isfinite(depth1)  # no depth: nothing to be uncertain about
        along_ray[unusable], G[unusable], triangulated_variance[unusable] = 0.0, 0.0, 0.0
        old = DepthErrors(np.where(unusable, 0.0, errors0.variance), np.where(unusable[:, None], 0.0, errors0.factor))
        errors, keyframe_cross = keyframe_depth_errors(along_ray, old, G, sensitivity, motion.covariance, cross,
                                                       triangulated_variance)
        anchors = AnchorSet.carried(pixels1, tracks.ids, depth1, errors.variance, errors.factor, tracks.age)
        return _Keyframe(frame, self._pose.copy(), world_covariance, anchors, frame.depth if self._metric else None,
                         cross=keyframe_cross)
