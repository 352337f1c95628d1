"""Ground truth of a bag and the replay's scores against it: camera poses from PoseStamped topics
(one per camera) or from the /tf (+ /tf_static) tree, looked up at the sample nearest to an image
stamp within a tolerance; the pose accuracy of pairs and the trajectory error of the front end
(the metrics themselves are stfm_core.evaluation.trajectory's)."""

from __future__ import annotations

from bisect import bisect_left
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Protocol, Sequence

import numpy as np

from stfm_core.evaluation.trajectory import PoseAccuracy, TrajectoryError, pose_error_deg, trajectory_error
from stfm_core.geometry import make_se3, quaternion_to_rotation, se3_inverse

from .bag_io import Topics, open_bag, read_messages, select_connections
from .conversions import stamp_to_ns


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


def make_ground_truth(topics: Topics, tolerance_ns: int) -> Optional[GroundTruth]:
    if topics.gt_tf is not None:
        return TransformTree(camera_frames=topics.gt_tf, tolerance_ns=tolerance_ns)
    if topics.gt_pose0 is not None:
        return PoseTopics(tolerance_ns=tolerance_ns)
    return None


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
