"""The front end's coordinate frames as ROS names them (REP 103 / REP 105), and its /tf transforms.

The front end (stfm_core.frontend) works in camera optical axes (x right, y down, z forward) with
its world at the first frame's camera. ROS wants an odometry frame with REP-103 body axes
(x forward, y left, z up) and, for a robot, the pose of its base rather than of its camera:

    odom_frame --T_odom_child--> child          child = base_frame, or the camera frame when
    odom_frame --T_odom_keyframe--> keyframe_frame     base_frame is empty

``odom_frame`` is the first frame's base (the first camera turned to body axes when there is no
base). ``camera_extrinsic`` is T_base_camera, the camera's optical frame in the base frame
(x y z in metres, then a quaternion x y z w); its default is a camera at the base's origin looking
along the base's x axis. ``keyframe_frame`` is the optical frame of the camera at the current
keyframe: ``keyframe_pose`` is expressed in it. The defaults are prefixed ``stfm_`` so that they do
not clash with a robot's own ``odom``; the node does not publish base -> camera (the robot's
description owns that transform).

No rclpy node state: the node broadcasts `tf_message` on /tf, and the replay and the node build
their odometry with `odom_pose` so that the two agree byte for byte.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from geometry_msgs.msg import TransformStamped

from stfm_core.errors import InputError
from stfm_core.geometry import quaternion_to_rotation, rotation_to_quaternion, se3_inverse

from .conversions import make_header

# Optical axes (x right, y down, z forward) expressed in body axes (x forward, y left, z up).
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
# camera_extrinsic default: T_base_camera = that rotation, no offset (x y z, qx qy qz qw).
DEFAULT_EXTRINSIC = (0.0, 0.0, 0.0, *(float(v) for v in rotation_to_quaternion(R_BODY_OPTICAL)))
DEFAULT_CAMERA_FRAME = "stfm_camera"  # child frame for images with an empty header.frame_id


@dataclass(frozen=True, eq=False)
class OdomFrames:
    """Frame names and the camera extrinsic of the front end's outputs (see the module docstring).

    T_base_camera: (4, 4) pose of the camera's optical frame in base_frame; used only with a
    base_frame (without one the base is the camera itself, turned to body axes).
    """

    odom_frame: str = "stfm_odom"
    base_frame: str = ""
    keyframe_frame: str = "stfm_keyframe"
    T_base_camera: np.ndarray = None  # type: ignore[assignment]  # set in __post_init__
    publish_tf: bool = True

    def __post_init__(self) -> None:
        if self.T_base_camera is None:
            object.__setattr__(self, "T_base_camera", extrinsic_matrix(DEFAULT_EXTRINSIC))
        for name in ("odom_frame", "keyframe_frame"):
            if not getattr(self, name).strip("/"):
                raise InputError(f"{name} must name a frame, got an empty name")
        names = [n for n in (self.odom_frame, self.base_frame, self.keyframe_frame) if n]
        if len(set(names)) != len(names):
            raise InputError(f"odom_frame, base_frame and keyframe_frame must differ, got {names}")

    @property
    def _T_base_optical(self) -> np.ndarray:
        """(4, 4) T_base_camera, or the body <- optical rotation when the camera is the base."""
        if self.base_frame:
            return self.T_base_camera
        T = np.eye(4)
        T[:3, :3] = R_BODY_OPTICAL
        return T

    def child_frame(self, camera_frame: str) -> str:
        """The frame whose pose odometry and /tf give: base_frame, else the camera's frame."""
        return self.base_frame or camera_frame or DEFAULT_CAMERA_FRAME

    def odom_pose(self, T_world_camera: np.ndarray, covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The front end's (T_world_camera (4, 4), its right-perturbation covariance (6, 6) over
        (position, rotation)) -> (T_odom_child (4, 4), its right-perturbation covariance).

        T_odom_base = A T_world_camera A^-1 with A = T_base_camera (the first base is the odom
        origin); without a base frame T_odom_camera = R_body_optical T_world_camera. A right
        perturbation of the camera maps to the base through the adjoint of A.
        """
        A = self._T_base_optical
        if self.base_frame:
            T = A @ T_world_camera @ se3_inverse(A)
            adjoint = np.zeros((6, 6))
            R, t = A[:3, :3], A[:3, 3]
            adjoint[:3, :3] = adjoint[3:, 3:] = R
            adjoint[:3, 3:] = _skew(t) @ R
            return T, adjoint @ covariance @ adjoint.T
        return A @ T_world_camera, covariance

    def odom_T_keyframe(self, T_world_camera: np.ndarray, T_keyframe_camera: np.ndarray) -> np.ndarray:
        """(4, 4) pose of the keyframe's optical frame in odom_frame."""
        T_world_keyframe = T_world_camera @ se3_inverse(T_keyframe_camera)
        A = self._T_base_optical
        return A @ T_world_keyframe


def extrinsic_matrix(values: Sequence[float]) -> np.ndarray:
    """camera_extrinsic (x, y, z, qx, qy, qz, qw) -> (4, 4) T_base_camera; raises InputError."""
    v = np.asarray(values, dtype=np.float64)
    if v.shape != (7,) or not np.all(np.isfinite(v)):
        raise InputError(f"camera_extrinsic takes 7 finite numbers x y z qx qy qz qw, got {list(values)}")
    if abs(np.linalg.norm(v[3:]) - 1.0) > 1e-3:
        raise InputError(f"camera_extrinsic: the quaternion {v[3:].tolist()} is not of unit length")
    T = np.eye(4)
    T[:3, :3] = quaternion_to_rotation(v[3:].tolist())
    T[:3, 3] = v[:3]
    return T


def transform_msg(T_parent_child: np.ndarray, stamp_ns: int, parent: str, child: str) -> TransformStamped:
    """(4, 4) pose of ``child`` in ``parent`` -> geometry_msgs/TransformStamped."""
    msg = TransformStamped(header=make_header(stamp_ns, parent), child_frame_id=child)
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = (
        float(v) for v in T_parent_child[:3, 3])
    q = rotation_to_quaternion(T_parent_child[:3, :3])
    r = msg.transform.rotation
    r.x, r.y, r.z, r.w = (float(v) for v in q)
    return msg


def frame_transforms(frames: OdomFrames, stamp_ns: int, camera_frame: str, T_world_camera: np.ndarray,
                     T_keyframe_camera: Optional[np.ndarray]) -> list[TransformStamped]:
    """The /tf transforms of one frame: odom -> child and, when known, odom -> keyframe."""
    T_odom_child, _ = frames.odom_pose(T_world_camera, np.zeros((6, 6)))
    out = [transform_msg(T_odom_child, stamp_ns, frames.odom_frame, frames.child_frame(camera_frame))]
    if T_keyframe_camera is not None:
        out.append(transform_msg(frames.odom_T_keyframe(T_world_camera, T_keyframe_camera), stamp_ns,
                                 frames.odom_frame, frames.keyframe_frame))
    return out


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
