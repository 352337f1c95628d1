"""`stfm-replay`: match the image pairs of a recorded rosbag2 bag offline, without ROS DDS, or
run the node's SLAM front end on one camera of it.

    IN_BAG --rosbags--> messages --ApproximateTimeSync--> PairMessages --MatchingPipeline--> PairResult
        --messages.py builders--> rclpy messages --serialize_message--> CDR --rosbags Writer--> OUT_BAG
    (--frontend: --FrameAssembler--> FrameMessages --FrontEndPipeline--> FrameRecord --> the same way out)

Everything between reading and writing is the node's own code (the same synchroniser class and
stream order, the same pipelines, the same parameter table and the same message builders), so the
messages in OUT_BAG are byte for byte what ``matcher_node`` publishes for the same input, once
the CDR alignment padding (uninitialised in rclpy's serialisation, zeroed here) is zeroed on both
sides: see canonical_cdr. Two differences, both because a bag is not a live stream: every
synchronised pair (frame) is processed (the node drops inputs while it is busy), and each output
is stamped in the bag with the receive time of the message that completed its pair (frame).

Pairs: by default image0/image1 (+ depth0/depth1 in teacher mode) synchronised as in the node,
with the latest camera_info of each camera. With ``--sequence``, consecutive frames of camera 0
(image0, + depth0 in teacher mode): frame i is image0 and frame i+1 is image1 of a pair.

Front end (``--frontend --image T --camera-info T [--depth T]``): the node's frontend mode. Frames
of one camera (image, + depth synchronised with it, + the latest camera_info) go through the same
FrameAssembler and FrontEndPipeline as in the node, and OUT_BAG gets its ``tracks``, ``odometry``
and ``keyframe_pose`` messages; with ground truth (``--gt-pose0`` or ``--gt-tf FRAME``) the
summary reports the trajectory error (evo APE and RPE, drift) of the first tracking segment.

Ground truth (optional): PoseStamped topics with the pose of each camera in a common frame
(``--gt-pose0/1``), or /tf (+ /tf_static) with the camera frames (``--gt-tf``); the sample
nearest to an image's header stamp within ``sync_slop`` is used. For pairs the summary then
reports pose AUC@5/10/20 deg of max(rotation error, translation angle) and the median errors
(LoFTR protocol).

Bad input: a missing topic, an unreadable or truncated bag, or an existing output path (unless
--overwrite) stops the replay with one message and exit code 2. The output is written under a
temporary name next to OUT_BAG and moved into place only when complete. A message that cannot be
deserialised, or a pair (frame) the pipeline rejects (wrong encoding, truncated data, no K for the
front end, ...), is skipped and counted in the summary.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
import time
import warnings
from bisect import bisect_left
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Protocol, Sequence, Union

import cv2
import numpy as np
import torch
import yaml
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection, Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from tqdm import tqdm

from stfm_core.errors import CheckpointError, InputError, StfmError
from stfm_core.frontend import TrackingStatus
from stfm_core.geometry import (make_se3, pose_auc, quaternion_to_rotation, relative_pose_error, rotation_to_quaternion,
                                se3_inverse)

from .conversions import stamp_to_ns
from .frontend_pipeline import FrameAssembler, FrameMessages, FrameRecord, FrontEndPipeline, TrackingState
from .matcher_node import STUDENT_STREAMS, TEACHER_STREAMS
from .matchers import load_matcher as load_configured_matcher
from .matchers import matcher_source
from .messages import keyframe_pose_msg, matches_msg, odometry_msg, relative_pose_msg, tracks_msg
from .parameters import FRONTEND_PARAMETERS, PARAMETERS, SIFT_WEIGHTS, NodeConfig, Value, node_config
from .pipeline import AnyMatcher, MatchingPipeline, PairMessages, PairResult
from .problems import InputProblem, ProblemKind
from .sync import ApproximateTimeSync

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130

# Typestores for bags without embedded message definitions (Humble's sqlite3 bags); the output
# bag is written with Jazzy definitions (metadata version 9, what Jazzy's `ros2 bag play` reads).
DISTROS = {"humble": Stores.ROS2_HUMBLE, "iron": Stores.ROS2_IRON, "jazzy": Stores.ROS2_JAZZY}
OUTPUT_TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
OUTPUT_BAG_VERSION = 9
STORAGES = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
# The node's publishers: reliable, volatile, keep last 10 (matcher_node.OUTPUT_QOS).
_NO_TIME = QosTime(sec=0, nsec=0)
OUTPUT_QOS = Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE, _NO_TIME, _NO_TIME,
                 QosLiveliness.AUTOMATIC, _NO_TIME, False)

# Node parameters that mean something offline (the rest are about DDS and diagnostics, or, like
# mode, weights and frontend_depth, set by the replay's own flags).
REPLAY_PARAMETERS = ("match_threshold", "window_size", "border_rm", "max_matches", "resize_long_side",
                     "ransac_threshold_px", "ransac_confidence", "min_inliers", "sync_slop", "sync_queue_size",
                     "threads", "odom_frame", *(spec.name for spec in FRONTEND_PARAMETERS))

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
TF_TOPICS = ("/tf", "/tf_static")
AUC_THRESHOLDS_DEG = (5.0, 10.0, 20.0)
POSE_PROBLEMS = frozenset({ProblemKind.CAMERA_INFO_MISSING, ProblemKind.POSE_FAILED})  # matched, no pose
PAIR_OUTPUTS = {"matches": "sensor_msgs/msg/PointCloud2",
                "relative_pose": "geometry_msgs/msg/PoseWithCovarianceStamped"}
FRONTEND_OUTPUTS = {"tracks": "sensor_msgs/msg/PointCloud2", "odometry": "nav_msgs/msg/Odometry",
                    "keyframe_pose": "geometry_msgs/msg/PoseWithCovarianceStamped"}


class ReplayError(StfmError):
    """Input the replay cannot work with (a bag, a topic, an output path, a setting); exit code 2."""


# ----------------------------------------------------------------------------------------- options


@dataclass(frozen=True)
class Topics:
    """Input topic of each role (None: not read). Pairs: image0 ... depth1; the front end: image,
    camera_info, depth (its ground truth is camera 0's: gt_pose0 or one frame in gt_tf).
    gt_tf: the frames of camera 0 (and camera 1) in /tf."""

    image0: Optional[str] = None
    image1: Optional[str] = None
    camera_info0: Optional[str] = None
    camera_info1: Optional[str] = None
    depth0: Optional[str] = None
    depth1: Optional[str] = None
    gt_pose0: Optional[str] = None
    gt_pose1: Optional[str] = None
    gt_tf: Optional[tuple[str, ...]] = None
    image: Optional[str] = None
    camera_info: Optional[str] = None
    depth: Optional[str] = None

    def roles(self) -> dict[str, tuple[str, str]]:
        """role -> (topic, expected message type) of every topic given."""
        expected = {"image0": IMAGE, "image1": IMAGE, "depth0": IMAGE, "depth1": IMAGE,
                    "camera_info0": CAMERA_INFO, "camera_info1": CAMERA_INFO,
                    "gt_pose0": POSE_STAMPED, "gt_pose1": POSE_STAMPED,
                    "image": IMAGE, "camera_info": CAMERA_INFO, "depth": IMAGE}
        return {role: (getattr(self, role), msgtype) for role, msgtype in expected.items()
                if getattr(self, role) is not None}


@dataclass(frozen=True)
class ReplayOptions:
    in_bag: Path
    out_bag: Path
    topics: Topics
    config: NodeConfig
    sequence: bool = False
    frontend: bool = False  # config.mode is then "frontend"
    copy_inputs: bool = False
    overwrite: bool = False
    storage: Optional[str] = None  # None: the input bag's
    namespace: str = "/"
    distro: str = "jazzy"
    progress: bool = True


def replay_config(mode: str = "student", weights: str = "", device: str = "cpu",
                  overrides: Mapping[str, Value] = {}, frontend_depth: bool = False) -> NodeConfig:
    """The node's defaults with ``overrides`` (names of REPLAY_PARAMETERS; strings are parsed as
    ``-p NAME:=VALUE`` would be), each checked by its ParamSpec as in the node; raises ReplayError."""
    values: dict[str, Any] = {spec.name: spec.default for spec in PARAMETERS}
    for name in overrides:
        if name not in REPLAY_PARAMETERS:
            raise ReplayError(f"parameter {name!r} does not apply to a replay; these do: {', '.join(REPLAY_PARAMETERS)}")
    values.update(overrides)
    values.update(mode=mode, weights=weights, device=device, frontend_depth=frontend_depth)
    try:
        return node_config(values)
    except InputError as exc:
        raise ReplayError(str(exc)) from exc


def read_params_file(path: Path) -> dict[str, Any]:
    """The ``ros__parameters`` of matcher_node (or ``/**``) in a ROS 2 parameter file such as
    config/matcher.yaml, restricted to REPLAY_PARAMETERS."""
    try:
        document = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ReplayError(f"cannot read parameter file {path}: {exc}") from exc
    found: dict[str, Any] = {}
    for node_name, section in (document or {}).items() if isinstance(document, dict) else ():
        if (str(node_name) == "/**" or str(node_name).rstrip("/").endswith("matcher_node")) and \
                isinstance(section, dict) and isinstance(section.get("ros__parameters"), dict):
            found.update(section["ros__parameters"])
    if not found:
        raise ReplayError(f"{path} has no ros__parameters for /** or matcher_node")
    return {name: value for name, value in found.items() if name in REPLAY_PARAMETERS}


# ------------------------------------------------------------------------------------------- input


def open_bag(path: Path, distro: str = "jazzy") -> AnyReader:
    """An open AnyReader on a rosbag2 bag (directory, .db3 or .mcap); raises ReplayError."""
    if not path.exists():
        raise ReplayError(f"input bag not found: {path}")
    try:
        reader = AnyReader([path], default_typestore=get_typestore(DISTROS[distro]))
        reader.open()
    except Exception as exc:  # rosbags raises several types for unreadable files; all mean the same here
        raise ReplayError(f"cannot read {path} as a rosbag2 bag (unreadable, truncated or not a bag): {exc}") from exc
    return reader


def bag_storage(path: Path) -> str:
    """'mcap' or 'sqlite3': the storage of an existing bag (directory or file)."""
    names = [path.name] if path.is_file() else [p.name for p in path.iterdir()]
    return "mcap" if any(".mcap" in name for name in names) else "sqlite3"


def select_connections(reader: AnyReader, topics: Topics, ground_truth_only: bool = False) -> dict[int, str]:
    """connection id -> role for every requested topic (or only the ground-truth ones); raises
    ReplayError naming what is missing or of the wrong type."""
    by_topic: dict[str, list[Connection]] = {}
    for conn in reader.connections:
        by_topic.setdefault(conn.topic, []).append(conn)

    def available() -> str:
        return ", ".join(f"{t} ({c[0].msgtype})" for t, c in sorted(by_topic.items())) or "no topics at all"

    roles: dict[int, str] = {}
    wanted = {role: v for role, v in topics.roles().items() if role.startswith("gt_") or not ground_truth_only}
    seen: dict[str, str] = {}
    for role, (topic, msgtype) in wanted.items():
        if topic in seen:
            raise ReplayError(f"topic {topic} is given for both {_flag(seen[topic])} and {_flag(role)}"
                              + ("; for consecutive frames of one camera use --sequence" if "image" in role else ""))
        seen[topic] = role
        conns = by_topic.get(topic)
        if not conns:
            raise ReplayError(f"topic {topic} ({_flag(role)}) is not in the bag; it has: {available()}")
        for conn in conns:
            if conn.msgtype != msgtype:
                raise ReplayError(f"topic {topic} ({_flag(role)}) carries {conn.msgtype}, expected {msgtype}")
            roles[conn.id] = role
    if topics.gt_tf is not None:
        tf_conns = [c for t in TF_TOPICS for c in by_topic.get(t, [])]
        if not any(c.topic == "/tf" for c in tf_conns):
            raise ReplayError(f"--gt-tf needs a /tf topic, the bag has: {available()}")
        for conn in tf_conns:
            if conn.msgtype != TF_MESSAGE:
                raise ReplayError(f"topic {conn.topic} carries {conn.msgtype}, expected {TF_MESSAGE}")
            roles[conn.id] = "tf_static" if conn.topic == "/tf_static" else "tf"
    return roles


def _flag(role: str) -> str:
    return "--" + role.replace("_", "-")


def read_messages(reader: AnyReader, connection_ids: Sequence[int]) -> Iterator[tuple[Connection, int, bytes]]:
    """(connection, receive time ns, CDR bytes) in receive order; a read failure (a bag corrupt in
    the middle) raises ReplayError."""
    conns = [c for c in reader.connections if c.id in connection_ids]
    messages = reader.messages(connections=conns)
    count = 0
    while True:
        try:
            item = next(messages)
        except StopIteration:
            return
        except Exception as exc:
            raise ReplayError(f"the bag cannot be read past message {count} (corrupt or truncated): {exc}") from exc
        count += 1
        yield item


# ------------------------------------------------------------------------------------ ground truth


def pose_matrix(position: Any, orientation: Any) -> np.ndarray:
    """geometry_msgs Point/Vector3 + Quaternion -> (4, 4) transform (maps child to parent coordinates)."""
    R = quaternion_to_rotation([orientation.x, orientation.y, orientation.z, orientation.w])
    return make_se3(R, [position.x, position.y, position.z])


@dataclass
class PoseTrack:
    """Stamped (4, 4) poses of one frame; looked up by nearest stamp within a tolerance."""

    stamps: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)

    def add(self, stamp_ns: int, T: np.ndarray) -> None:
        i = bisect_left(self.stamps, stamp_ns)
        self.stamps.insert(i, stamp_ns)
        self.poses.insert(i, T)

    def at(self, stamp_ns: int, tolerance_ns: int) -> Optional[np.ndarray]:
        i = bisect_left(self.stamps, stamp_ns)
        near = [j for j in (i - 1, i) if 0 <= j < len(self.stamps)]
        if not near:
            return None
        best = min(near, key=lambda j: abs(self.stamps[j] - stamp_ns))
        return self.poses[best] if abs(self.stamps[best] - stamp_ns) <= tolerance_ns else None


class GroundTruth(Protocol):
    """Camera poses over time. camera_pose -> (name of the reference frame, T_ref_camera (4, 4)) or None."""

    def add(self, role: str, msg: Any) -> None: ...

    def camera_pose(self, camera: int, stamp_ns: int) -> Optional[tuple[str, np.ndarray]]: ...


@dataclass
class PoseTopics:
    """Ground truth from geometry_msgs/PoseStamped topics, one per camera (roles gt_pose0/1)."""

    tolerance_ns: int
    tracks: tuple[PoseTrack, PoseTrack] = field(default_factory=lambda: (PoseTrack(), PoseTrack()))
    frames: list[Optional[str]] = field(default_factory=lambda: [None, None])

    def add(self, role: str, msg: Any) -> None:
        camera = int(role[-1])
        self.tracks[camera].add(stamp_to_ns(msg.header.stamp), pose_matrix(msg.pose.position, msg.pose.orientation))
        self.frames[camera] = str(msg.header.frame_id)

    def camera_pose(self, camera: int, stamp_ns: int) -> Optional[tuple[str, np.ndarray]]:
        T = self.tracks[camera].at(stamp_ns, self.tolerance_ns)
        return None if T is None else (str(self.frames[camera]), T)


@dataclass
class TransformTree:
    """Ground truth from tf2_msgs/TFMessage on /tf and /tf_static: each camera frame is chained
    up to the root of its tree (dynamic links at the nearest stamp within the tolerance)."""

    camera_frames: tuple[str, ...]
    tolerance_ns: int
    parents: dict[str, str] = field(default_factory=dict)
    dynamic: dict[str, PoseTrack] = field(default_factory=dict)
    static: dict[str, np.ndarray] = field(default_factory=dict)

    def add(self, role: str, msg: Any) -> None:
        for tf in msg.transforms:
            child, parent = str(tf.child_frame_id).lstrip("/"), str(tf.header.frame_id).lstrip("/")
            self.parents[child] = parent
            T = pose_matrix(tf.transform.translation, tf.transform.rotation)
            if role == "tf_static":
                self.static[child] = T
            else:
                self.dynamic.setdefault(child, PoseTrack()).add(stamp_to_ns(tf.header.stamp), T)

    def camera_pose(self, camera: int, stamp_ns: int) -> Optional[tuple[str, np.ndarray]]:
        frame = self.camera_frames[camera].lstrip("/")
        T = np.eye(4)
        visited = {frame}
        while frame in self.parents:
            link = self.static.get(frame)
            if link is None:
                link = self.dynamic[frame].at(stamp_ns, self.tolerance_ns)
                if link is None:
                    return None
            T = link @ T
            frame = self.parents[frame]
            if frame in visited:  # a loop in the tree: no answer rather than a wrong one
                return None
            visited.add(frame)
        return frame, T


def ground_truth_T_0to1(gt: GroundTruth, cameras: tuple[int, int], stamps_ns: tuple[int, int]) -> Optional[np.ndarray]:
    """T_0to1 (X1 = R X0 + t) of a pair from the two camera poses, or None when either is unknown
    or they are not in one reference frame."""
    pose0, pose1 = gt.camera_pose(cameras[0], stamps_ns[0]), gt.camera_pose(cameras[1], stamps_ns[1])
    if pose0 is None or pose1 is None or pose0[0] != pose1[0]:
        return None
    return se3_inverse(pose1[1]) @ pose0[1]


def pose_error_deg(T_0to1: Optional[np.ndarray], T_0to1_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error, translation-direction error) in degrees; (inf, inf) when no pose was found."""
    if T_0to1 is None:
        return float("inf"), float("inf")
    return relative_pose_error(T_0to1[:3, :3], T_0to1[:3, 3], T_0to1_gt[:3, :3], T_0to1_gt[:3, 3])


@dataclass(frozen=True)
class PoseAccuracy:
    """Pose errors over the pairs with ground truth. auc: threshold (deg) -> area in [0, 1] of the
    recall curve of max(R, t) error; medians over all those pairs (inf when most failed)."""

    pairs: int
    failures: int
    auc: dict[float, float]
    median_R_deg: float
    median_t_deg: float

    @classmethod
    def from_errors(cls, errors: Sequence[tuple[float, float]]) -> "PoseAccuracy":
        e = np.asarray(errors, np.float64).reshape(-1, 2)
        return cls(pairs=len(e), failures=int(np.sum(~np.isfinite(e[:, 0]))),
                   auc=pose_auc(e.max(axis=1) if len(e) else [], AUC_THRESHOLDS_DEG),
                   median_R_deg=float(np.median(e[:, 0])) if len(e) else float("nan"),
                   median_t_deg=float(np.median(e[:, 1])) if len(e) else float("nan"))

    def line(self) -> str:
        auc = " / ".join(f"{100 * self.auc[t]:.1f}" for t in AUC_THRESHOLDS_DEG)
        return (f"pose AUC@5/10/20 = {auc} % over {self.pairs} pairs ({self.failures} without a pose); "
                f"median error R {self.median_R_deg:.2f} deg, t {self.median_t_deg:.2f} deg")


@dataclass(frozen=True)
class PairEstimate:
    """The pose estimated for one pair (T_0to1, None: no pose) and where to look up its ground truth."""

    cameras: tuple[int, int]
    stamps_ns: tuple[int, int]
    T_0to1: Optional[np.ndarray]


def score(estimates: Sequence[PairEstimate], gt: GroundTruth) -> tuple[Optional[PoseAccuracy], int]:
    """Accuracy over the pairs that have ground truth (None if none has), and how many have none."""
    errors, missing = [], 0
    for estimate in estimates:
        T_gt = ground_truth_T_0to1(gt, estimate.cameras, estimate.stamps_ns)
        if T_gt is None:
            missing += 1
        else:
            errors.append(pose_error_deg(estimate.T_0to1, T_gt))
    return (PoseAccuracy.from_errors(errors) if errors else None), missing


@dataclass(frozen=True)
class TrajectoryError:
    """Front-end odometry against ground truth over ``frames`` frames of the first tracking segment,
    both taken relative to the first of them. Metric runs are compared as they are; scale-free ones
    after aligning the estimate to the ground truth (``alignment``: "sim3" (Umeyama), "scale" where
    the positions are too few or collinear for Sim(3), "failed" where nothing moved), ``scale``
    applied. ape_rmse: position RMSE; rpe_*: RMSE of the consecutive-frame motions (evo APE / RPE,
    metres or ground-truth units, degrees); drift_pct: end-point error over the ground-truth path
    length, the two trajectories sharing their first pose."""

    frames: int
    metric: bool
    alignment: str
    scale: float
    ape_rmse: float
    rpe_translation_rmse: float
    rpe_rotation_rmse_deg: float
    path_length: float
    drift_pct: float

    def line(self) -> str:
        how = "metric, not aligned" if self.metric else f"scale-free, {self.alignment}-aligned (scale {self.scale:.3g})"
        return (f"trajectory of {self.frames} frames ({how}): APE RMSE {self.ape_rmse:.4f} m, RPE per frame "
                f"{self.rpe_translation_rmse:.4f} m / {self.rpe_rotation_rmse_deg:.3f} deg, drift "
                f"{self.drift_pct:.2f} % of a {self.path_length:.3f} m path")


def trajectory_error(stamps_s: np.ndarray, poses: np.ndarray, gt: np.ndarray, metric: bool) -> TrajectoryError:
    """Errors of camera-to-world poses (N, 4, 4) against gt (N, 4, 4), N >= 2, both starting at the
    identity; stamps_s (N,) increasing seconds. See TrajectoryError."""
    from evo.core import metrics
    from evo.core.geometry import GeometryException
    from evo.core.trajectory import PoseTrajectory3D

    def trajectory(T: np.ndarray) -> PoseTrajectory3D:
        quat_xyzw = np.stack([rotation_to_quaternion(m[:3, :3]) for m in T])
        return PoseTrajectory3D(positions_xyz=T[:, :3, 3], orientations_quat_wxyz=quat_xyzw[:, [3, 0, 1, 2]],
                                timestamps=stamps_s)

    est, ref = trajectory(poses), trajectory(gt)
    alignment, scale = "none", 1.0
    if not metric:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # evo warns about the degenerate cases it then raises for
                _, _, scale = est.align(ref, correct_scale=True)
            alignment = "sim3"
        except GeometryException:
            p_est, p_ref = poses[:, :3, 3], gt[:, :3, 3]
            norm = float(np.sum(p_est * p_est))
            alignment, scale = ("scale", float(np.sum(p_est * p_ref)) / norm) if norm > 0 else ("failed", 1.0)
            est.scale(scale)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    rpe = {}
    for relation in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_deg):
        metric_rpe = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        metric_rpe.process_data((ref, est))
        rpe[relation] = float(metric_rpe.get_statistic(metrics.StatisticsType.rmse))
    path = float(np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)))
    end = float(np.linalg.norm(scale * poses[-1, :3, 3] - gt[-1, :3, 3]))
    return TrajectoryError(frames=len(poses), metric=metric, alignment=alignment, scale=float(scale),
                           ape_rmse=float(ape.get_statistic(metrics.StatisticsType.rmse)),
                           rpe_translation_rmse=rpe[metrics.PoseRelation.translation_part],
                           rpe_rotation_rmse_deg=rpe[metrics.PoseRelation.rotation_angle_deg],
                           path_length=path, drift_pct=100.0 * end / path if path > 0 else math.nan)


def score_trajectory(poses: Sequence[tuple[int, np.ndarray]], gt: GroundTruth,
                     metric: bool) -> tuple[Optional[TrajectoryError], int]:
    """The error of (stamp ns, T_world_camera) against camera 0's ground truth (None when fewer than
    two frames have it), and how many frames have none (or one in another reference frame)."""
    found: list[tuple[int, np.ndarray, np.ndarray]] = []
    reference: Optional[str] = None
    missing = 0
    for stamp_ns, T in poses:
        sample = gt.camera_pose(0, stamp_ns)
        if sample is None or (reference is not None and sample[0] != reference):
            missing += 1
            continue
        reference = sample[0]
        found.append((stamp_ns, T, sample[1]))
    if len(found) < 2:
        return None, missing
    stamps_s = np.array([(stamp - found[0][0]) * 1e-9 for stamp, _, _ in found])
    est = np.stack([T for _, T, _ in found])
    ref = np.stack([T for _, _, T in found])
    return trajectory_error(stamps_s, se3_inverse(est[0]) @ est, se3_inverse(ref[0]) @ ref, metric), missing


def read_ground_truth(path: Path, topics: Topics, tolerance_ns: int, distro: str = "jazzy") -> Optional[GroundTruth]:
    """The ground truth of a bag named by topics.gt_pose0/1 or topics.gt_tf (None when neither is given)."""
    gt = make_ground_truth(topics, tolerance_ns)
    if gt is None:
        return None
    reader = open_bag(path, distro)
    try:
        roles = select_connections(reader, topics, ground_truth_only=True)
        for conn, _, raw in read_messages(reader, list(roles)):
            gt.add(roles[conn.id], reader.deserialize(raw, conn.msgtype))
    finally:
        reader.close()
    return gt


def make_ground_truth(topics: Topics, tolerance_ns: int) -> Optional[GroundTruth]:
    if topics.gt_tf is not None:
        return TransformTree(camera_frames=topics.gt_tf, tolerance_ns=tolerance_ns)
    if topics.gt_pose0 is not None:
        return PoseTopics(tolerance_ns=tolerance_ns)
    return None


# ---------------------------------------------------------------------------------------- pairing


@dataclass(frozen=True)
class Pair:
    """Synchronised messages of one pair, and which cameras they come from (ground truth lookup)."""

    messages: PairMessages
    cameras: tuple[int, int]

    @property
    def stamps_ns(self) -> tuple[int, int]:
        return stamp_to_ns(self.messages.image0.header.stamp), stamp_to_ns(self.messages.image1.header.stamp)


class StereoPairing:
    """The node's pairing: image0, image1 (+ depth0, depth1 for the teacher) by ApproximateTimeSync
    in the node's stream order, with the latest camera_info of each camera at that moment."""

    def __init__(self, teacher: bool, slop_s: float, queue_size: int) -> None:
        self.streams = TEACHER_STREAMS if teacher else STUDENT_STREAMS
        self.sync = ApproximateTimeSync(len(self.streams), slop_s, queue_size)
        self.teacher = teacher
        self._camera_info: list[Optional[Any]] = [None, None]

    def add(self, role: str, msg: Any) -> Optional[Pair]:
        if role.startswith("camera_info"):
            self._camera_info[int(role[-1])] = msg
            return None
        synced = self.sync.add(self.streams.index(role), stamp_to_ns(msg.header.stamp), msg)
        if synced is None:
            return None
        depth0, depth1 = synced[2:] if self.teacher else (None, None)
        return Pair(PairMessages(image0=synced[0], image1=synced[1], camera_info0=self._camera_info[0],
                                 camera_info1=self._camera_info[1], depth0=depth0, depth1=depth1), cameras=(0, 1))

    def unmatched(self) -> dict[str, int]:
        return dict(zip(self.streams, self.sync.stats.unmatched))


class SequencePairing:
    """Consecutive frames of camera 0: a frame is image0 (+ depth0 synchronised with it for the
    teacher) with the latest camera_info0, formed as the node's front end forms frames
    (FrameAssembler); each frame makes a pair with the one before it."""

    ROLES = {"image0": "image", "depth0": "depth", "camera_info0": "camera_info"}  # bag role -> frame role

    def __init__(self, teacher: bool, slop_s: float, queue_size: int) -> None:
        self.frames = FrameAssembler(teacher, slop_s, queue_size)
        self._previous: Optional[FrameMessages] = None

    def add(self, role: str, msg: Any) -> Optional[Pair]:
        frame = self.frames.add(self.ROLES[role], msg)
        if frame is None:
            return None
        previous, self._previous = self._previous, frame
        if previous is None:
            return None
        return Pair(PairMessages(image0=previous.image, image1=frame.image, camera_info0=previous.camera_info,
                                 camera_info1=frame.camera_info, depth0=previous.depth, depth1=frame.depth),
                    cameras=(0, 0))

    def unmatched(self) -> dict[str, int]:
        return {f"{stream}0": count for stream, count in self.frames.unmatched().items()}


# ------------------------------------------------------------------------------------------ output


def check_output_path(out_bag: Path, overwrite: bool, in_bag: Optional[Path] = None) -> None:
    """Raise ReplayError unless OUT_BAG may be written: it must not exist (or, with overwrite, be
    a rosbag2 directory, which is then replaced), and must not be or hold the input bag."""
    if in_bag is not None:
        out, inp = out_bag.resolve(), in_bag.resolve()
        if out == inp or out in inp.parents:
            raise ReplayError(f"output {out_bag} would replace the input bag {in_bag}")
    if not out_bag.exists() and not out_bag.is_symlink():
        return
    if not overwrite:
        raise ReplayError(f"output {out_bag} exists already; pass --overwrite to replace it")
    if not out_bag.is_dir() or not (out_bag / "metadata.yaml").is_file():
        raise ReplayError(f"output {out_bag} exists and is not a rosbag2 directory (no metadata.yaml); "
                          "refusing to replace it even with --overwrite")


@contextmanager
def atomic_output(out_bag: Path) -> Iterator[Path]:
    """Yield a path to write a bag to, in a hidden staging folder next to ``out_bag``; when the
    block completes the bag is renamed to ``out_bag`` (replacing an existing one), otherwise the
    staging folder is removed and ``out_bag`` is untouched."""
    out_bag.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_bag.name}.partial-", dir=out_bag.parent))
    try:
        written = staging / out_bag.name  # same name inside: the bag's file names stay right
        yield written
        replaced = staging / "replaced"
        if out_bag.exists():
            out_bag.rename(replaced)
        try:
            written.rename(out_bag)
        except BaseException:
            if replaced.exists():
                replaced.rename(out_bag)
            raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def canonical_cdr(raw: bytes, msgtype: str) -> bytes:
    """CDR bytes with zeroed alignment padding: rclpy's serialize_message (Fast-CDR) leaves the
    padding bytes uninitialised (osrf/ros2_serial_example#53), so two serialisations of one
    message differ there. A round trip through rosbags' Jazzy typestore, which zeroes them, makes
    equal messages equal bytes; every value byte stays as rclpy wrote it."""
    return bytes(OUTPUT_TYPESTORE.serialize_cdr(OUTPUT_TYPESTORE.deserialize_cdr(raw, msgtype), msgtype))


class OutputBag:
    """The output topics of a bag being written: the node's messages of one mode (``outputs``:
    PAIR_OUTPUTS or FRONTEND_OUTPUTS, name -> type; canonical CDR, see canonical_cdr), and copies
    of input messages (as recorded, with their QoS) on demand."""

    def __init__(self, writer: Writer, namespace: str, input_typestore: Any, outputs: Mapping[str, str]) -> None:
        ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
        self._writer = writer
        self._input_typestore = input_typestore
        self._outputs = {name: writer.add_connection(f"{ns}/{name}", msgtype, typestore=OUTPUT_TYPESTORE,
                                                     offered_qos_profiles=[OUTPUT_QOS])
                         for name, msgtype in outputs.items()}
        self._copies: dict[int, Connection] = {}
        self.counts: Counter[str] = Counter()

    def write(self, name: str, timestamp_ns: int, msg: Any) -> None:
        """An rclpy message of output ``name``, serialised by rclpy as the node's publisher does."""
        conn = self._outputs[name]
        self._write(conn, timestamp_ns, canonical_cdr(serialize_message(msg), conn.msgtype))

    def copy(self, conn: Connection, timestamp_ns: int, raw: bytes) -> None:
        out = self._copies.get(conn.id)
        if out is None:
            qos = list(getattr(conn.ext, "offered_qos_profiles", []) or [])
            out = self._writer.add_connection(conn.topic, conn.msgtype, typestore=self._input_typestore,
                                              offered_qos_profiles=qos)
            self._copies[conn.id] = out
        self._write(out, timestamp_ns, raw)

    def _write(self, conn: Connection, timestamp_ns: int, data: bytes) -> None:
        self._writer.write(conn, timestamp_ns, data)
        self.counts[conn.topic] += 1


# ----------------------------------------------------------------------------------------- summary


@dataclass(kw_only=True)
class BagSummary:
    """What every replay reports. bad_messages: topic -> messages that could not be deserialised;
    unmatched: stream -> messages that found no partner within sync_slop; written: topic ->
    messages in the output bag."""

    in_bag: Path
    out_bag: Path
    storage: str
    messages_read: int = 0
    bad_messages: Counter[str] = field(default_factory=Counter)
    unmatched: dict[str, int] = field(default_factory=dict)
    written: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0

    def _first_line(self, done: str) -> str:
        return (f"replayed {self.in_bag} -> {self.out_bag} ({self.storage}): {done}, "
                f"{self.messages_read} messages read in {self.wall_s:.1f} s")

    def _last_lines(self, unit: str, notices: Counter[str], skipped: Counter[str], processed: int) -> list[str]:
        """The lines every replay ends with; ``unit`` names what is processed ("pair", "frame")."""
        out = []
        if any(self.unmatched.values()):
            out.append(f"  unsynchronised messages (no partner within sync_slop): {_counts(self.unmatched)}")
        if notices:
            out.append(f"  notices ({unit}s processed anyway): {_counts(notices)}")
        if skipped:
            out.append(f"  skipped {unit}s: {_counts(skipped)}")
        if self.bad_messages:
            out.append(f"  skipped messages (could not be deserialised): {_counts(self.bad_messages)}")
        if processed == 0:
            out.append(f"  WARNING: no {unit} was processed; check the topics, their stamps and sync_slop")
        out.append(f"  wrote {_counts(self.written) or 'nothing'}")
        return out


@dataclass(kw_only=True)
class ReplaySummary(BagSummary):
    """What a pair replay did. skipped_pairs: problem kind -> pairs the pipeline rejected;
    pose_skipped: problem kind -> pairs matched without a pose; notices: other problems of matched
    pairs (e.g. NaN depth)."""

    sequence: bool
    metric: bool
    pairs: int = 0
    num_matches: list[int] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)  # per matched pair: pipeline + serialise + write
    stage_seconds: dict[str, list[float]] = field(default_factory=lambda: {"decode": [], "model": [], "pose": []})
    poses: int = 0
    skipped_pairs: Counter[str] = field(default_factory=Counter)
    pose_skipped: Counter[str] = field(default_factory=Counter)
    notices: Counter[str] = field(default_factory=Counter)
    accuracy: Optional[PoseAccuracy] = None
    gt_missing: int = 0

    def add(self, result: PairResult, seconds: float) -> None:
        self.pairs += 1
        self.num_matches.append(len(result.matches))
        self.seconds.append(seconds)
        for stage, value in zip(("decode", "model", "pose"),
                                (result.timings.decode_s, result.timings.match_s, result.timings.pose_s)):
            self.stage_seconds[stage].append(value)
        if result.pose is not None:
            self.poses += 1
        for problem in result.problems:
            counts = self.pose_skipped if problem.kind in POSE_PROBLEMS else self.notices
            counts[problem.kind.value] += 1

    def lines(self) -> list[str]:
        kind = "consecutive frames of image0" if self.sequence else "image0/image1 pairs"
        out = [self._first_line(f"{self.pairs} {kind} matched")]
        if self.pairs:
            m = np.asarray(self.num_matches)
            ms = {stage: 1e3 * float(np.mean(v)) for stage, v in self.stage_seconds.items()}
            out.append(f"  matches per pair: mean {m.mean():.0f}, median {np.median(m):.0f}, min {m.min()}, max {m.max()}")
            out.append(f"  time per pair: mean {1e3 * np.mean(self.seconds):.0f} ms, median "
                       f"{1e3 * np.median(self.seconds):.0f} ms (decode {ms['decode']:.1f}, model {ms['model']:.0f}, "
                       f"pose {ms['pose']:.1f} ms)")
            unit = "metric translation (PnP on depth)" if self.metric else "unit translation (essential matrix)"
            out.append(f"  poses: {self.poses} of {self.pairs}, {unit}"
                       + (f"; skipped: {_counts(self.pose_skipped)}" if self.pose_skipped else ""))
        if self.accuracy is not None:
            out.append("  ground truth: " + self.accuracy.line()
                       + (f"; {self.gt_missing} pairs had no ground truth sample" if self.gt_missing else ""))
        elif self.gt_missing:
            out.append(f"  ground truth: none of the {self.gt_missing} pairs had a ground-truth sample within sync_slop")
        return out + self._last_lines("pair", self.notices, self.skipped_pairs, self.pairs)


@dataclass(kw_only=True)
class FrontEndSummary(BagSummary):
    """What a front-end replay did. skipped_frames: problem kind -> frames the pipeline rejected;
    notices: problems of tracked frames (e.g. NaN depth); tracking: the pipeline's TrackingState at
    the end; trajectory: the error against ground truth (None without it)."""

    matcher: str
    frames: int = 0
    track_counts: list[int] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)  # per tracked frame: pipeline + serialise + write
    stage_seconds: dict[str, list[float]] = field(default_factory=lambda: {"decode": [], "match": [], "geometry": []})
    tracking: TrackingState = field(default_factory=TrackingState)
    skipped_frames: Counter[str] = field(default_factory=Counter)
    notices: Counter[str] = field(default_factory=Counter)
    trajectory: Optional[TrajectoryError] = None
    gt_missing: int = 0

    def add(self, record: FrameRecord, seconds: float) -> None:
        self.frames += 1
        self.track_counts.append(len(record.result.tracks))
        self.seconds.append(seconds)
        t = record.timings
        for stage, value in zip(("decode", "match", "geometry"), (t.decode_s, t.match_s, t.geometry_s)):
            self.stage_seconds[stage].append(value)
        for problem in record.problems:
            self.notices[problem.kind.value] += 1

    def lines(self) -> list[str]:
        out = [self._first_line(f"{self.frames} frames tracked by the front end ({self.matcher})")]
        state = self.tracking
        if self.frames:
            statuses = ", ".join(f"{s.name} {state.count(s)}" for s in TrackingStatus)
            scale = "metric" if state.metric_scale else "scale-free"
            out.append(f"  tracking: {statuses}; {state.keyframes} keyframes, {state.segment + 1} segment(s), "
                       f"{scale} at the end" + (f", {state.resets} reset(s) (time went back)" if state.resets else ""))
            n = np.asarray(self.track_counts)
            ms = {stage: 1e3 * float(np.mean(v)) for stage, v in self.stage_seconds.items()}
            out.append(f"  tracks per frame: mean {n.mean():.0f}, median {np.median(n):.0f}, min {n.min()}, "
                       f"max {n.max()}")
            out.append(f"  time per frame: mean {1e3 * np.mean(self.seconds):.0f} ms, median "
                       f"{1e3 * np.median(self.seconds):.0f} ms (decode {ms['decode']:.1f}, match {ms['match']:.0f}, "
                       f"geometry {ms['geometry']:.1f} ms)")
        if self.trajectory is not None:
            out.append("  ground truth: " + self.trajectory.line()
                       + (f"; {self.gt_missing} frames had no ground truth sample" if self.gt_missing else ""))
        elif self.gt_missing:
            out.append(f"  ground truth: fewer than 2 of the first segment's frames had a ground-truth sample within "
                       f"sync_slop ({self.gt_missing} had none)")
        return out + self._last_lines("frame", self.notices, self.skipped_frames, self.frames)


def _counts(counts: Mapping[str, int]) -> str:
    return ", ".join(f"{key} x{n}" for key, n in counts.items() if n)


# ---------------------------------------------------------------------------------------- replay


def load_matcher(config: NodeConfig) -> AnyMatcher:
    """The matcher the node would load for this config; raises ReplayError."""
    try:
        return load_configured_matcher(config, mode_name="mode" if config.is_frontend else "--mode")
    except CheckpointError as exc:
        raise ReplayError(f"cannot load {matcher_source(config)}: {exc}") from exc


class _Run(Protocol):
    """One kind of replay: what it writes (``outputs``), how it turns input messages into them."""

    outputs: Mapping[str, str]
    summary: Union[ReplaySummary, FrontEndSummary]

    def add(self, role: str, msg: Any, timestamp_ns: int, output: OutputBag) -> Optional[dict[str, int]]:
        """Take one input message; write what it completes; return figures for the progress bar."""

    def finish(self, gt: Optional[GroundTruth]) -> None:
        """Complete the summary (ground truth, if any, has been read by now)."""


class _PairRun:
    """Pairs (stereo, or consecutive frames with --sequence) -> MatchingPipeline -> matches, relative_pose."""

    outputs = PAIR_OUTPUTS

    def __init__(self, options: ReplayOptions, matcher: AnyMatcher, storage: str) -> None:
        config = options.config
        pairing_type = SequencePairing if options.sequence else StereoPairing
        self.pairing = pairing_type(config.is_teacher, config.sync_slop, config.sync_queue_size)
        self.pipeline = MatchingPipeline(matcher, config.pipeline)
        self.summary = ReplaySummary(in_bag=options.in_bag, out_bag=options.out_bag, storage=storage,
                                     sequence=options.sequence, metric=config.is_teacher)
        self.estimates: list[PairEstimate] = []

    def add(self, role: str, msg: Any, timestamp_ns: int, output: OutputBag) -> Optional[dict[str, int]]:
        pair = self.pairing.add(role, msg)
        if pair is None:
            return None
        start = time.perf_counter()
        try:
            result = self.pipeline.process(pair.messages)
        except InputProblem as exc:
            self.summary.skipped_pairs[exc.kind.value] += 1
            return None
        output.write("matches", timestamp_ns, matches_msg(result))
        pose = relative_pose_msg(result)
        if pose is not None:
            output.write("relative_pose", timestamp_ns, pose)
        self.summary.add(result, time.perf_counter() - start)
        self.estimates.append(PairEstimate(pair.cameras, pair.stamps_ns,
                                           None if result.pose is None else result.pose.relative.T_0to1))
        return {"pairs": self.summary.pairs, "matches": len(result.matches)}

    def finish(self, gt: Optional[GroundTruth]) -> None:
        self.summary.unmatched = self.pairing.unmatched()
        if gt is not None:
            self.summary.accuracy, self.summary.gt_missing = score(self.estimates, gt)


class _FrontEndRun:
    """Frames of one camera -> FrameAssembler -> FrontEndPipeline -> tracks, odometry, keyframe_pose,
    as in the node's frontend mode; the first segment's poses are kept for the trajectory error."""

    outputs = FRONTEND_OUTPUTS

    def __init__(self, options: ReplayOptions, matcher: AnyMatcher, storage: str) -> None:
        config = options.config
        self.assembler = FrameAssembler(config.frontend_depth, config.sync_slop, config.sync_queue_size)
        self.pipeline = FrontEndPipeline(matcher, config.frontend, config.pipeline)
        self.odom_frame = config.odom_frame
        self.summary = FrontEndSummary(in_bag=options.in_bag, out_bag=options.out_bag, storage=storage,
                                       matcher=matcher_source(config))
        self._poses: list[tuple[int, np.ndarray]] = []  # (stamp ns, T_world_camera) of the first segment
        self._first_segment = True
        self._metric = False

    def add(self, role: str, msg: Any, timestamp_ns: int, output: OutputBag) -> Optional[dict[str, int]]:
        frame = self.assembler.add(role, msg)
        if frame is None:
            return None
        start = time.perf_counter()
        try:
            record = self.pipeline.process(frame)
        except InputProblem as exc:
            self.summary.skipped_frames[exc.kind.value] += 1
            return None
        output.write("tracks", timestamp_ns, tracks_msg(record))
        output.write("odometry", timestamp_ns, odometry_msg(record, self.odom_frame))
        output.write("keyframe_pose", timestamp_ns, keyframe_pose_msg(record))
        self.summary.add(record, time.perf_counter() - start)
        result = record.result
        if not self._poses:
            self._metric = result.metric_scale
        self._first_segment = self._first_segment and not record.reset and result.segment == 0
        if self._first_segment:
            self._poses.append((record.stamp_ns, result.T_world_camera))
        return {"frames": self.summary.frames, "tracks": len(result.tracks)}

    def finish(self, gt: Optional[GroundTruth]) -> None:
        self.summary.unmatched = self.assembler.unmatched()
        self.summary.tracking = self.pipeline.state
        if gt is not None:
            self.summary.trajectory, self.summary.gt_missing = score_trajectory(self._poses, gt, self._metric)


@contextmanager
def cpu_threads(threads: int) -> Iterator[None]:
    """The CPU threads of torch and OpenCV set to ``threads`` inside the block, as the node's
    ``threads`` parameter sets them (0: left as they are)."""
    previous = torch.get_num_threads(), cv2.getNumThreads()
    if threads > 0:
        torch.set_num_threads(threads)
        cv2.setNumThreads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous[0])
        cv2.setNumThreads(previous[1])


def replay(options: ReplayOptions) -> Union[ReplaySummary, FrontEndSummary]:
    """Run the replay described by ``options`` (see the module docstring); raises ReplayError."""
    start = time.perf_counter()
    config, topics = options.config, options.topics
    check_output_path(options.out_bag, options.overwrite, options.in_bag)
    gt = make_ground_truth(topics, int(round(config.sync_slop * 1e9)))
    reader = open_bag(options.in_bag, options.distro)
    storage = options.storage or bag_storage(options.in_bag)
    try:
        roles = select_connections(reader, topics)  # bag and topic errors before the model loads
        total = sum(c.msgcount for c in reader.connections if c.id in roles)
        with cpu_threads(config.threads):
            run_type = _FrontEndRun if options.frontend else _PairRun
            run: _Run = run_type(options, load_matcher(config), storage)
            summary = run.summary
            with atomic_output(options.out_bag) as staging, \
                    Writer(staging, version=OUTPUT_BAG_VERSION, storage_plugin=STORAGES[storage]) as writer:
                output = OutputBag(writer, options.namespace, reader.typestore, run.outputs)
                progress = tqdm(total=total, unit="msg", desc="replay", disable=not options.progress,
                                mininterval=0.5, dynamic_ncols=True, file=sys.stderr)
                with progress:
                    for conn, timestamp_ns, raw in read_messages(reader, list(roles)):
                        progress.update()
                        summary.messages_read += 1
                        role = roles[conn.id]
                        try:
                            msg = reader.deserialize(raw, conn.msgtype)
                        except Exception:  # a truncated or foreign message: skipped and counted
                            summary.bad_messages[conn.topic] += 1
                            continue
                        if options.copy_inputs:
                            output.copy(conn, timestamp_ns, raw)
                        if role.startswith(("gt_pose", "tf")):
                            assert gt is not None
                            gt.add(role, msg)
                            continue
                        figures = run.add(role, msg, timestamp_ns, output)
                        if figures is not None:
                            progress.set_postfix(figures, refresh=False)
                summary.written = dict(output.counts)
    finally:
        reader.close()
    run.finish(gt)
    summary.wall_s = time.perf_counter() - start
    return summary


# -------------------------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="stfm-replay",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Match the image pairs of a rosbag2 bag (sqlite3 or mcap) offline, without ROS DDS, and "
                    "write the node's matches (PointCloud2) and relative_pose (PoseWithCovarianceStamped) "
                    "messages to a new bag; or, with --frontend, run the node's SLAM front end on one camera "
                    "and write its tracks (PointCloud2), odometry (Odometry) and keyframe_pose messages.",
        epilog="examples:\n  stfm-replay sample_bag out_bag --image0 /stereo/left/image_raw --image1 "
               "/stereo/right/image_raw \\\n    --camera-info0 /stereo/left/camera_info --camera-info1 "
               "/stereo/right/camera_info \\\n    --gt-pose0 /gt/left_pose --gt-pose1 /gt/right_pose\n"
               "  stfm-replay sample_bag vo_bag --frontend --weights sift --image /stereo/left/image_raw \\\n"
               "    --camera-info /stereo/left/camera_info --depth /stereo/left/depth --gt-tf stereo_left_optical_frame"
               "\n\nexit codes: 0 done, 2 bad input (bag, topic, output path, setting), 130 interrupted",
    )
    parser.add_argument("in_bag", type=Path, metavar="IN_BAG", help="rosbag2 directory, .db3 or .mcap file")
    parser.add_argument("out_bag", type=Path, metavar="OUT_BAG", help="output bag directory (must not exist)")
    topics = parser.add_argument_group("input topics of pairs")
    topics.add_argument("--image0", metavar="TOPIC", help="sensor_msgs/Image of camera 0")
    topics.add_argument("--image1", metavar="TOPIC", help="sensor_msgs/Image of camera 1 (not with --sequence)")
    for i in (0, 1):
        topics.add_argument(f"--camera-info{i}", metavar="TOPIC", help=f"sensor_msgs/CameraInfo of camera {i} "
                            "(without it: matches, no pose)")
    for i in (0, 1):
        topics.add_argument(f"--depth{i}", metavar="TOPIC", help=f"depth of camera {i}, 16UC1 mm or 32FC1 m "
                            "(teacher mode)")
    front = parser.add_argument_group("front end (the node's mode frontend: one camera)")
    front.add_argument("--frontend", action="store_true",
                       help="track --image with the SLAM front end: tracks, odometry, keyframe_pose")
    front.add_argument("--image", metavar="TOPIC", help="sensor_msgs/Image of the camera")
    front.add_argument("--camera-info", metavar="TOPIC", help="its sensor_msgs/CameraInfo (required: K)")
    front.add_argument("--depth", metavar="TOPIC", help="its depth, 16UC1 mm or 32FC1 m: metric poses "
                       "(without: scale-free)")
    gt = parser.add_argument_group("ground truth (optional; the summary then reports pose AUC, or with --frontend "
                                   "the trajectory error)")
    gt.add_argument("--gt-pose0", metavar="TOPIC", help="geometry_msgs/PoseStamped: pose of camera 0 (with "
                    "--frontend: of the camera)")
    gt.add_argument("--gt-pose1", metavar="TOPIC", help="geometry_msgs/PoseStamped: pose of camera 1")
    gt.add_argument("--gt-tf", nargs="+", metavar="FRAME", help="camera frame(s) in /tf (+ /tf_static): "
                    "FRAME0 FRAME1, or FRAME0 with --sequence or --frontend")
    model = parser.add_argument_group("model and pairing")
    model.add_argument("--mode", choices=("student", "teacher"), help="student (default): RGB, unit-translation "
                       "pose; teacher: RGB-D, metric pose (needs depth)")
    model.add_argument("--weights", default="", metavar="PATH", help="checkpoint, or `sift` for OpenCV SIFT "
                       "(default: the embedded weights)")
    model.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    model.add_argument("--threads", type=int, metavar="N", help="CPU threads of torch and OpenCV (the node's "
                       "`threads`; 0 = their defaults); on shared cores 1 is often fastest")
    model.add_argument("--sequence", action="store_true",
                       help="pair consecutive frames of image0 instead of image0 with image1")
    model.add_argument("-p", "--param", action="append", default=[], metavar="NAME=VALUE",
                       help=f"a node parameter, as `-p NAME:=VALUE` for the node: {', '.join(REPLAY_PARAMETERS)}")
    model.add_argument("--params-file", type=Path, metavar="YAML", help="node parameter file (config/matcher.yaml)")
    output = parser.add_argument_group("output")
    output.add_argument("--copy-inputs", action="store_true", help="also write the input messages that were read")
    output.add_argument("--overwrite", action="store_true", help="replace OUT_BAG if it is an existing bag")
    output.add_argument("--storage", choices=tuple(STORAGES), help="output storage (default: the input's)")
    output.add_argument("--namespace", default="/", help="namespace of the output topics (default: /)")
    output.add_argument("--distro", choices=tuple(DISTROS), default="jazzy",
                        help="message definitions for bags that embed none (Humble sqlite3 bags)")
    output.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    return parser


PAIR_FLAGS = ("image0", "image1", "camera_info0", "camera_info1", "depth0", "depth1")
FRONTEND_FLAGS = ("image", "camera_info", "depth")


def _check_frontend_args(args: argparse.Namespace) -> None:
    used = [f for f in (*PAIR_FLAGS, "gt_pose1") if getattr(args, f)]
    if used:
        raise ReplayError(f"--frontend reads one camera (--image, --camera-info, --depth); "
                          f"{', '.join(map(_flag, used))} does not apply")
    if args.sequence:
        raise ReplayError("--frontend tracks consecutive frames itself; --sequence does not apply")
    if args.mode is not None:
        raise ReplayError("--mode does not apply with --frontend (it tracks with the student, a checkpoint or sift)")
    if not (args.image and args.camera_info):
        raise ReplayError("--frontend needs --image and --camera-info (the front end needs K)")


def _check_pair_args(args: argparse.Namespace) -> None:
    used = [f for f in FRONTEND_FLAGS if getattr(args, f)]
    if used:
        raise ReplayError(f"{', '.join(map(_flag, used))} go with --frontend; pairs take --image0/--image1 ...")
    if not args.image0:
        raise ReplayError("--image0 is required (or --frontend with --image)")
    if args.sequence:
        used = [f for f in ("image1", "camera_info1", "depth1", "gt_pose1") if getattr(args, f)]
        if used:
            raise ReplayError(f"--sequence pairs consecutive frames of camera 0; {', '.join(map(_flag, used))} "
                              "does not apply")
    elif not args.image1:
        raise ReplayError("--image1 is required (or --sequence for consecutive frames of --image0)")
    if args.mode == "teacher" and not (args.depth0 and (args.sequence or args.depth1)):
        raise ReplayError("--mode teacher needs " + ("--depth0" if args.sequence else "--depth0 and --depth1"))
    if args.mode != "teacher" and (args.depth0 or args.depth1):
        raise ReplayError("depth topics are used in --mode teacher only")
    if not args.sequence and bool(args.gt_pose0) != bool(args.gt_pose1):
        raise ReplayError("--gt-pose0 and --gt-pose1 go together")
    if args.sequence and args.gt_pose1:
        raise ReplayError("--gt-pose1 does not apply with --sequence")


def options_from_args(args: argparse.Namespace) -> ReplayOptions:
    """Check the combination of arguments; raises ReplayError."""
    if args.frontend:
        _check_frontend_args(args)
    else:
        _check_pair_args(args)
    cameras = 1 if args.sequence or args.frontend else 2
    if args.gt_tf is not None and len(args.gt_tf) != cameras:
        raise ReplayError(f"--gt-tf takes {cameras} frame name(s) here, got {len(args.gt_tf)}")
    if args.gt_tf is not None and (args.gt_pose0 or args.gt_pose1):
        raise ReplayError("give ground truth either as --gt-pose0/--gt-pose1 or as --gt-tf, not both")
    overrides: dict[str, Any] = read_params_file(args.params_file) if args.params_file else {}
    for item in args.param:
        name, sep, value = item.replace(":=", "=", 1).partition("=")
        if not sep:
            raise ReplayError(f"-p takes NAME=VALUE, got {item!r}")
        overrides[name.strip()] = value
    if args.threads is not None:
        overrides["threads"] = args.threads
    if args.weights and args.weights != SIFT_WEIGHTS and not Path(args.weights).expanduser().is_file():
        raise ReplayError(f"weights file not found: {args.weights}")
    topics = Topics(image0=args.image0, image1=args.image1, camera_info0=args.camera_info0,
                    camera_info1=args.camera_info1, depth0=args.depth0, depth1=args.depth1,
                    gt_pose0=args.gt_pose0, gt_pose1=args.gt_pose1,
                    gt_tf=tuple(args.gt_tf) if args.gt_tf else None,
                    image=args.image, camera_info=args.camera_info, depth=args.depth)
    mode = "frontend" if args.frontend else (args.mode or "student")
    config = replay_config(mode, args.weights, args.device, overrides,
                           frontend_depth=bool(args.frontend and args.depth))
    return ReplayOptions(in_bag=args.in_bag, out_bag=args.out_bag, topics=topics, config=config,
                         sequence=args.sequence, frontend=args.frontend, copy_inputs=args.copy_inputs,
                         overwrite=args.overwrite, storage=args.storage, namespace=args.namespace,
                         distro=args.distro, progress=not args.quiet)


def main(argv: Optional[list[str]] = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        summary = replay(options_from_args(args))
    except ReplayError as exc:
        print(f"stfm-replay: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"stfm-replay: interrupted; {args.out_bag} was not written", file=sys.stderr)
        return EXIT_INTERRUPTED
    print("\n".join(summary.lines()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
