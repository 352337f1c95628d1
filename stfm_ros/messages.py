"""ROS messages built from pipeline records: matches, relative pose, debug image, tracks,
odometry, keyframe pose, diagnostics.

No node state: the node and the bag replay (which serialises these with
``rclpy.serialization.serialize_message``) call the same builders.

Topic contract, student / teacher mode:
    matches (sensor_msgs/PointCloud2): one point per match, float32 fields x0 y0 x1 y1 confidence
        (+ depth0 in metres in teacher mode), raw pixels of the images as received (distorted, if
        the camera is; the pose is estimated from them undistorted with camera_info, see
        stfm_core.camera), strongest first; header = image0's stamp and frame.
    relative_pose (geometry_msgs/PoseWithCovarianceStamped): pose of camera 1 in camera 0's frame
        (inverse of T_0to1), header = image0's stamp and frame; covariance from the inlier residuals
        (stfm_core.pose). Student: the translation is a unit vector; its covariance block is the
        direction's uncertainty across it plus UNOBSERVED_VARIANCE along it (magnitude unknown,
        test with stfm_core.pose.magnitude_unknown); teacher: metres.

Frontend mode (one message of each per tracked frame, LOST frames included; header stamp = the
image's):
    tracks (sensor_msgs/PointCloud2): one point per track seen in the frame, fields ``id`` uint32
        (persistent track id; it would wrap after 2^32 ids), ``u v`` float32 raw pixels, ``x y``
        float32 undistorted normalised coordinates (x, y at z = 1), ``confidence`` float32;
        header frame = the camera frame. Empty while LOST.
    odometry (nav_msgs/Odometry): pose of child_frame_id (base_frame, or the camera frame without
        one) in odom_frame (REP 103 axes: the first frame's base; see frames.py), the same
        transform as /tf; pose covariance about the parent's axes (ROS convention;
        UNOBSERVED_VARIANCE where unknown, e.g. while LOST; scale-free segments add
        UNOBSERVED_VARIANCE along the position: stfm_core.pose.magnitude_unknown says True); the
        twist is not estimated: zero with UNOBSERVED_VARIANCE.
    keyframe_pose (geometry_msgs/PoseWithCovarianceStamped): the pose of the camera relative to
        the keyframe it was tracked against, covariance about the keyframe's axes; header frame =
        keyframe_frame (the keyframe camera's optical frame, on /tf as odom_frame -> keyframe_frame).
        Metres when metric, else the segment's scale-free unit (and UNOBSERVED_VARIANCE along the
        translation, as odometry).
"""

from __future__ import annotations

from typing import Optional

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Image, PointCloud2

from stfm_core.drawing import match_canvas
from stfm_core.frontend import UNOBSERVED_VARIANCE, TrackingStatus, Tracks, published_covariance

from .conversions import make_header, match_dtype, numpy_to_image, pose_to_msg, structured_to_pointcloud2
from .frames import OdomFrames
from .frontend_pipeline import FrameRecord, TrackingState
from .monitor import STAGES, MonitorSnapshot
from .pipeline import PairMatches, PairResult
from .problems import ProblemKind

# Problems that describe the input but leave the output complete; they do not raise the level.
NOTICE_KINDS = frozenset({ProblemKind.IMAGE_SIZE_MISMATCH, ProblemKind.DEPTH_NONFINITE, ProblemKind.DROPPED,
                          ProblemKind.CAMERA_INFO_UNMATCHED, ProblemKind.CAMERA_INFO_SCALED})
MAX_DRAWN_MATCHES = 300
INLIER_COLOR, OUTLIER_COLOR, NO_POSE_COLOR = (0, 220, 0), (230, 0, 0), (255, 220, 0)  # RGB
TRACK_DTYPE = np.dtype([("id", np.uint32), ("u", np.float32), ("v", np.float32), ("x", np.float32),
                        ("y", np.float32), ("confidence", np.float32)])


def match_points(matches: PairMatches) -> np.ndarray:
    """(N,) structured array of match_dtype, the layout of the matches topic: float32 x0 y0 x1 y1
    confidence (+ depth0 in teacher mode), one row per match, strongest first."""
    points = np.empty(matches.num_matches, dtype=match_dtype(with_depth=matches.depth0 is not None))
    points["x0"], points["y0"] = matches.keypoints0[:, 0], matches.keypoints0[:, 1]
    points["x1"], points["y1"] = matches.keypoints1[:, 0], matches.keypoints1[:, 1]
    points["confidence"] = matches.confidence
    if matches.depth0 is not None:
        points["depth0"] = matches.depth0
    return points


def matches_msg(matches: PairMatches) -> PointCloud2:
    """The matches of a pair (a PairResult too) as the matches topic's PointCloud2."""
    return structured_to_pointcloud2(match_points(matches), make_header(matches.stamp_ns, matches.frame_id))


def relative_pose_msg(result: PairResult) -> Optional[PoseWithCovarianceStamped]:
    """None when the pipeline skipped the pose (result.pose_skipped_reason says why)."""
    if result.pose is None:
        return None
    T = result.pose.T_1in0
    return pose_to_msg(T[:3, :3], T[:3, 3], result.pose.covariance, result.stamp_ns, result.frame_id)


def debug_image_msg(result: PairResult) -> Image:
    """image0 | image1 side by side (rgb8) with the strongest matches drawn: green = pose inlier,
    red = outlier, yellow = no pose estimated."""
    shown = min(result.num_matches, MAX_DRAWN_MATCHES)
    if result.inliers is None:
        colors = np.tile(np.array(NO_POSE_COLOR, np.uint8), (shown, 1))
    else:
        colors = np.where(result.inliers[:shown, None], INLIER_COLOR, OUTLIER_COLOR).astype(np.uint8)
    canvas = match_canvas(result.decoded.image0, result.decoded.image1, result.keypoints0[:shown],
                          result.keypoints1[:shown], colors)
    return numpy_to_image(canvas, "rgb8", result.stamp_ns, result.frame_id)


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


def odometry_msg(record: FrameRecord, frames: OdomFrames) -> Odometry:
    """The frame's accumulated pose in ``frames.odom_frame`` (see the module docstring)."""
    result = record.result
    T, covariance = frames.odom_pose(result.T_world_camera, result.world_covariance)
    pose = pose_to_msg(T[:3, :3], T[:3, 3], published_covariance(T, covariance, result.metric_scale),
                       record.stamp_ns, frames.odom_frame)
    msg = Odometry(header=pose.header, child_frame_id=frames.child_frame(record.frame_id), pose=pose.pose)
    msg.twist.covariance = np.diag(np.full(6, UNOBSERVED_VARIANCE)).reshape(36)
    return msg


def keyframe_pose_msg(record: FrameRecord, frames: OdomFrames) -> PoseWithCovarianceStamped:
    """The frame's pose relative to its keyframe, in ``frames.keyframe_frame`` (see the module docstring)."""
    result = record.result
    T = result.T_keyframe_camera
    return pose_to_msg(T[:3, :3], T[:3, 3], published_covariance(T, result.covariance, result.metric_scale),
                       record.stamp_ns, frames.keyframe_frame)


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
        ("searched_total", str(snapshot.searched_total)),
        *((f"input_rate_hz.{s}", fmt(rate)) for s, rate in snapshot.input_rate_hz.items()),
        *((f"received_total.{s}", str(n)) for s, n in snapshot.received_total.items()),
        *((f"lost_total.{s}", str(n)) for s, n in snapshot.lost_total.items()),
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


def diagnostics_name(node: str) -> str:
    """The name of the DiagnosticStatus a matcher node publishes on /diagnostics, from the node's
    fully qualified name: ``/robot/matcher_node`` -> ``/robot/matcher_node: matching``."""
    return f"{node}: matching"


def diagnostic_values(array: DiagnosticArray, name: str) -> Optional[dict[str, str]]:
    """The key/values of the status called ``name`` (for tests and tools), or None if absent."""
    for status in array.status:
        if status.name == name:
            return {kv.key: kv.value for kv in status.values}
    return None
