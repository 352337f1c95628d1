"""ROS messages built from pipeline records: matches, relative pose, debug image, tracks,
odometry, keyframe pose, diagnostics.

No node state: the node and the bag replay (which serialises these with
``rclpy.serialization.serialize_message``) call the same builders.

Topic contract, student / teacher mode:
    matches (sensor_msgs/PointCloud2): one point per match, float32 fields x0 y0 x1 y1 confidence
        (+ depth0 in metres in teacher mode), pixels of the images as received, strongest first;
        header = image0's stamp and frame.
    relative_pose (geometry_msgs/PoseWithCovarianceStamped): pose of camera 1 in camera 0's frame
        (inverse of T_0to1), header = image0's stamp and frame. Student: the translation is a unit
        vector and its covariance block is UNKNOWN_SCALE_VARIANCE; teacher: metres.

Frontend mode (one message of each per tracked frame, LOST frames included; header stamp = the
image's):
    tracks (sensor_msgs/PointCloud2): one point per track seen in the frame, fields ``id`` uint32
        (persistent track id; it would wrap after 2^32 ids), ``u v`` float32 pixels, ``x y``
        float32 normalised coordinates (K^-1 [u v 1], undistorted image), ``confidence`` float32;
        header frame = the camera frame. Empty while LOST.
    odometry (nav_msgs/Odometry): pose T_world_camera, frame_id = odom_frame (the first frame's
        camera, optical axes), child_frame_id = the camera frame; pose covariance about the parent's
        axes (ROS convention; UNOBSERVED_VARIANCE where unknown, e.g. while LOST); the twist is not
        estimated: zero with UNOBSERVED_VARIANCE.
    keyframe_pose (geometry_msgs/PoseWithCovarianceStamped): the pose of the camera relative to
        the keyframe it was tracked against, covariance about the keyframe's axes; header frame =
        the camera frame. Metres when metric, else the segment's scale-free unit.
"""

from __future__ import annotations

from typing import Optional, Union

import cv2
import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Image, PointCloud2

from stfm_core.frontend import UNOBSERVED_VARIANCE, Tracks, TrackingStatus, covariance_in_parent_axes

from .conversions import make_header, numpy_to_image, pose_to_msg, structured_to_pointcloud2
from .frontend_pipeline import FrameRecord, TrackingState
from .monitor import STAGES, MonitorSnapshot
from .pipeline import MatchedPair, PairResult
from .problems import ProblemKind

# Problems that describe the input but leave the output complete; they do not raise the level.
NOTICE_KINDS = frozenset({ProblemKind.IMAGE_SIZE_MISMATCH, ProblemKind.DEPTH_NONFINITE, ProblemKind.DROPPED})
MAX_DRAWN_MATCHES = 300
TRACK_DTYPE = np.dtype([("id", np.uint32), ("u", np.float32), ("v", np.float32), ("x", np.float32),
                        ("y", np.float32), ("confidence", np.float32)])


def matches_msg(matched: Union[MatchedPair, PairResult]) -> PointCloud2:
    return structured_to_pointcloud2(matched.matches, make_header(matched.stamp_ns, matched.frame_id))


def relative_pose_msg(result: PairResult) -> Optional[PoseWithCovarianceStamped]:
    """None when the pipeline skipped the pose (result.pose_skipped_reason says why)."""
    if result.pose is None:
        return None
    T = result.pose.T_1in0
    return pose_to_msg(T[:3, :3], T[:3, 3], result.pose.covariance, result.stamp_ns, result.frame_id)


def debug_image_msg(result: PairResult) -> Image:
    """image0 | image1 side by side (rgb8) with the strongest matches drawn: green = pose inlier,
    red = outlier, yellow = no pose estimated."""
    image0, image1 = (_as_rgb(im) for im in (result.decoded.image0, result.decoded.image1))
    height = max(image0.shape[0], image1.shape[0])
    canvas = np.zeros((height, image0.shape[1] + image1.shape[1], 3), np.uint8)
    canvas[: image0.shape[0], : image0.shape[1]] = image0
    canvas[: image1.shape[0], image0.shape[1]:] = image1
    m = result.matches[:MAX_DRAWN_MATCHES]
    inliers = None if result.inliers is None else result.inliers[:MAX_DRAWN_MATCHES]
    for i in range(len(m)):
        colour = (255, 220, 0) if inliers is None else ((0, 220, 0) if inliers[i] else (230, 0, 0))
        p0 = (int(round(m["x0"][i])), int(round(m["y0"][i])))
        p1 = (int(round(m["x1"][i])) + image0.shape[1], int(round(m["y1"][i])))
        cv2.line(canvas, p0, p1, colour, 1, cv2.LINE_AA)
    return numpy_to_image(canvas, "rgb8", result.stamp_ns, result.frame_id)


def _as_rgb(image: np.ndarray) -> np.ndarray:
    return np.repeat(image[..., None], 3, axis=2) if image.ndim == 2 else image


def track_points(tracks: Tracks) -> np.ndarray:
    """(N,) structured array of TRACK_DTYPE, one row per track, in the front end's order."""
    points = np.empty(len(tracks), TRACK_DTYPE)
    points["id"] = tracks.ids % (1 << 32)
    points["u"], points["v"] = tracks.pixels[:, 0], tracks.pixels[:, 1]
    points["x"], points["y"] = tracks.normalized[:, 0], tracks.normalized[:, 1]
    points["confidence"] = tracks.confidence
    return points


def tracks_msg(record: FrameRecord) -> PointCloud2:
    return structured_to_pointcloud2(track_points(record.result.tracks), make_header(record.stamp_ns, record.frame_id))


def odometry_msg(record: FrameRecord, odom_frame: str) -> Odometry:
    """The frame's accumulated pose in ``odom_frame`` (see the module docstring)."""
    result = record.result
    T = result.T_world_camera
    pose = pose_to_msg(T[:3, :3], T[:3, 3], covariance_in_parent_axes(T, result.world_covariance),
                       record.stamp_ns, odom_frame)
    msg = Odometry(header=pose.header, child_frame_id=record.frame_id, pose=pose.pose)
    msg.twist.covariance = np.diag(np.full(6, UNOBSERVED_VARIANCE)).reshape(36)
    return msg


def keyframe_pose_msg(record: FrameRecord) -> PoseWithCovarianceStamped:
    """The frame's pose relative to its keyframe (see the module docstring)."""
    result = record.result
    T = result.T_keyframe_camera
    return pose_to_msg(T[:3, :3], T[:3, 3], covariance_in_parent_axes(T, result.covariance),
                       record.stamp_ns, record.frame_id)


def diagnostics_msg(snapshot: MonitorSnapshot, name: str, stamp_ns: int,
                    tracking: Optional[TrackingState] = None) -> DiagnosticArray:
    """One DiagnosticStatus: level, a one-line summary and every figure as a key/value; with
    ``tracking`` (frontend mode) also the front end's figures, and WARN while tracking is LOST."""
    serious = {k: n for k, n in snapshot.problems_in_period.items() if n and k not in NOTICE_KINDS}
    warnings = ["problems: " + ", ".join(f"{k.value} x{n}" for k, n in serious.items())] if serious else []
    if tracking is not None and tracking.status is TrackingStatus.LOST:
        warnings.append("tracking LOST")
    if not snapshot.model_loaded:
        level, summary = DiagnosticStatus.ERROR, f"no model loaded: {snapshot.model}"
    elif warnings:
        level, summary = DiagnosticStatus.WARN, "; ".join(warnings)
    elif tracking is not None and tracking.status is not None:
        level = DiagnosticStatus.OK
        summary = (f"tracking {tracking.status.name} at {snapshot.processed_rate_hz:.1f} Hz, "
                   f"{tracking.track_count} tracks, {_scale(tracking)}")
    else:
        level, summary = DiagnosticStatus.OK, f"matching at {snapshot.processed_rate_hz:.1f} Hz"

    def fmt(value: Optional[float], digits: int = 2) -> str:
        return "n/a" if value is None else f"{value:.{digits}f}"

    values = [
        ("model", snapshot.model),
        ("period_s", fmt(snapshot.period_s, 3)),
        ("processed_rate_hz", fmt(snapshot.processed_rate_hz)),
        ("processed_total", str(snapshot.processed_total)),
        *((f"input_rate_hz.{s}", fmt(rate)) for s, rate in snapshot.input_rate_hz.items()),
        *((f"received_total.{s}", str(n)) for s, n in snapshot.received_total.items()),
        ("latency_ms_p50", fmt(snapshot.latency_ms_p50, 1)),
        ("latency_ms_max", fmt(snapshot.latency_ms_max, 1)),
        ("last_latency_ms", fmt(snapshot.last_latency_ms, 1)),
        *((f"{stage}_ms_mean", fmt(snapshot.stage_ms_mean.get(stage), 2)) for stage in STAGES),
        ("dropped_total", str(snapshot.dropped_total)),
        *((f"unmatched_total.{s}", str(n)) for s, n in snapshot.unmatched_total.items()),
        ("last_num_matches", "n/a" if snapshot.last_num_matches is None else str(snapshot.last_num_matches)),
        ("last_num_inliers", "n/a" if snapshot.last_num_inliers is None else str(snapshot.last_num_inliers)),
        ("mean_num_inliers", fmt(snapshot.mean_num_inliers, 1)),
        *((f"problem.{k.value}", str(n)) for k, n in snapshot.problems_total.items()),
        ("last_error", snapshot.last_error or ""),
        *(_tracking_values(tracking) if tracking is not None else []),
    ]
    status = DiagnosticStatus(
        level=level,
        name=name,
        message=summary,
        hardware_id="stfm",
        values=[KeyValue(key=k, value=v) for k, v in values],
    )
    return DiagnosticArray(header=make_header(stamp_ns, ""), status=[status])


def _scale(tracking: TrackingState) -> str:
    return "n/a" if tracking.metric_scale is None else ("metric" if tracking.metric_scale else "scale-free")


def _tracking_values(tracking: TrackingState) -> list[tuple[str, str]]:
    return [
        ("tracking_status", "n/a" if tracking.status is None else tracking.status.name),
        ("segment", str(tracking.segment)),
        ("scale", _scale(tracking)),
        ("track_count", str(tracking.track_count)),
        ("frames_tracked_total", str(tracking.frames)),
        ("keyframes_total", str(tracking.keyframes)),
        *((f"frames_{status.name.lower()}_total", str(tracking.count(status))) for status in TrackingStatus),
        ("resets_total", str(tracking.resets)),
    ]


def diagnostic_values(array: DiagnosticArray, name: str) -> Optional[dict[str, str]]:
    """The key/values of the status called ``name`` (for tests and tools), or None if absent."""
    for status in array.status:
        if status.name == name:
            return {kv.key: kv.value for kv in status.values}
    return None
