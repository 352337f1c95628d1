"""stfm_ros.frames: the front end's poses as REP 103 / REP 105 frames, and their /tf transforms."""

from __future__ import annotations

import numpy as np
import pytest

from stfm_core.errors import InputError
from stfm_core.geometry import quaternion_to_rotation
from stfm_ros.frames import DEFAULT_EXTRINSIC, OdomFrames, extrinsic_matrix, frame_transforms


def camera_moved(forward_m: float, yaw_right_deg: float = 0.0) -> np.ndarray:
    """T_world_camera (world = the first camera, optical axes) of a camera moved ``forward_m``
    along its optical z and turned right (about its optical y, which points down) by ``yaw_right_deg``."""
    a = np.radians(yaw_right_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]  # about optical y (down)
    T[:3, 3] = [0, 0, forward_m]
    return T


def test_without_a_base_the_camera_moves_in_rep103_axes():
    frames = OdomFrames()
    T, covariance = frames.odom_pose(camera_moved(2.0, yaw_right_deg=30.0), np.eye(6))
    assert np.allclose(T[:3, 3], [2.0, 0.0, 0.0])  # forward = odom x
    # The camera still looks along its optical z: after turning right it looks along -y of odom.
    assert np.allclose(T[:3, :3] @ [0, 0, 1], [np.cos(np.radians(30)), -np.sin(np.radians(30)), 0])
    assert np.allclose(covariance, np.eye(6))  # a right perturbation of the camera frame itself
    assert frames.child_frame("cam_optical") == "cam_optical" and frames.child_frame("") == "stfm_camera"


def test_a_base_frame_carries_the_camera_extrinsic():
    # A camera 0.5 m in front of and 0.2 m above the base, looking forward.
    extrinsic = extrinsic_matrix([0.5, 0.0, 0.2, *DEFAULT_EXTRINSIC[3:]])
    frames = OdomFrames(base_frame="base_link", T_base_camera=extrinsic)
    T, covariance = frames.odom_pose(camera_moved(1.0), np.diag([1.0, 1, 1, 0, 0, 0]))
    assert np.allclose(T, np.block([[np.eye(3), np.array([[1.0], [0], [0]])], [np.zeros((1, 3)), np.ones((1, 1))]]))
    assert np.allclose(np.diag(covariance)[:3], 1.0) and np.allclose(covariance[3:, 3:], 0.0)
    # Turning the camera in place swings the base around the camera: the base moves.
    T_turned, _ = frames.odom_pose(camera_moved(0.0, yaw_right_deg=90.0), np.zeros((6, 6)))
    assert np.allclose(T_turned[:3, 3], [0.5, 0.5, 0.0], atol=1e-9)
    assert frames.child_frame("cam_optical") == "base_link"


def test_transforms_chain_keyframe_and_camera():
    frames = OdomFrames(odom_frame="o", keyframe_frame="k")
    T_world_camera, T_keyframe_camera = camera_moved(3.0, 10.0), camera_moved(1.0, 5.0)
    to_child, to_keyframe = frame_transforms(frames, 123, "cam", T_world_camera, T_keyframe_camera)
    assert (to_child.header.frame_id, to_child.child_frame_id) == ("o", "cam")
    assert (to_keyframe.header.frame_id, to_keyframe.child_frame_id) == ("o", "k")
    assert to_keyframe.header.stamp.nanosec == 123

    def matrix(t):
        T = np.eye(4)
        r = t.transform.rotation
        T[:3, :3] = quaternion_to_rotation([r.x, r.y, r.z, r.w])
        T[:3, 3] = [t.transform.translation.x, t.transform.translation.y, t.transform.translation.z]
        return T

    assert np.allclose(matrix(to_keyframe) @ T_keyframe_camera, matrix(to_child))


@pytest.mark.parametrize("kwargs, words", [
    ({"odom_frame": ""}, "odom_frame must name a frame"),
    ({"base_frame": "stfm_odom"}, "must differ"),
])
def test_bad_frame_names_are_refused(kwargs, words):
    with pytest.raises(InputError, match=words):
        OdomFrames(**kwargs)


@pytest.mark.parametrize("values, words", [([0, 0, 0, 0, 0, 0], "7 finite numbers"), ([0, 0, 0, 0, 0, 0, 2], "unit")])
def test_bad_extrinsics_are_refused(values, words):
    with pytest.raises(InputError, match=words):
        extrinsic_matrix(values)
