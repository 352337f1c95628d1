"""Known-answer tests for stfm_core.camera: distortion models, rectified streams, size checks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stfm_core import geometry as G
from stfm_core.camera import CameraModel, CameraModelError
from stfm_core.pose import essential_pose

K_RAW = np.array([[520.9, 0.0, 325.1], [0.0, 521.0, 249.7], [0.0, 0.0, 1.0]])
TUM_FR2_D = [0.2312, -0.7849, -0.0033, -0.0001, 0.9172]  # TUM freiburg2 plumb_bob
FISHEYE_D = [0.05, -0.02, 0.004, -0.001]


def _scene(seed: int = 0, n: int = 400) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points in camera 0 seen in both of two 640x480 views, their ideal pinhole pixels (K_RAW),
    and T_0to1 (5 deg, 20 cm)."""
    rng = np.random.default_rng(seed)
    X0 = np.stack([rng.uniform(-2.0, 2.0, n), rng.uniform(-1.5, 1.5, n), rng.uniform(2.5, 6.0, n)], axis=1)
    T = G.make_se3(cv2.Rodrigues(np.deg2rad(5.0) * np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3]))[0],
                   np.array([0.2, -0.03, 0.05]))
    X1 = X0 @ T[:3, :3].T + T[:3, 3]
    ideal0 = X0[:, :2] / X0[:, 2:] * K_RAW[[0, 1], [0, 1]] + K_RAW[:2, 2]
    ideal1 = X1[:, :2] / X1[:, 2:] * K_RAW[[0, 1], [0, 1]] + K_RAW[:2, 2]
    inside = np.all((ideal0 > [5, 5]) & (ideal0 < [635, 475]) & (ideal1 > [5, 5]) & (ideal1 < [635, 475]), axis=1)
    return ideal0[inside], ideal1[inside], T


def _pose_error_deg(camera: CameraModel, raw0: np.ndarray, raw1: np.ndarray, T: np.ndarray) -> float:
    """max(rotation, translation-direction) error of the essential-matrix pose from raw pixels."""
    u0, u1 = camera.undistort(raw0), camera.undistort(raw1)
    pose = essential_pose(u0, u1, camera.K, camera.K, thresh_px=1.0)
    assert pose is not None
    return max(G.relative_pose_error(pose.relative.R, pose.relative.t, T[:3, :3], T[:3, 3]))


@pytest.mark.parametrize("model, D", [("plumb_bob", TUM_FR2_D), ("equidistant", FISHEYE_D),
                                      ("rational_polynomial", TUM_FR2_D[:5] + [0.01, -0.02, 0.03])])
def test_distortion_honoured_gives_the_pose_ignored_does_not(model, D):
    camera = CameraModel.from_fields(640, 480, K_RAW.ravel(), D, model, None)
    ideal0, ideal1, T = _scene()
    raw0, raw1 = camera.distort(ideal0), camera.distort(ideal1)
    assert np.abs(raw0 - ideal0).max() > 3.0  # the distortion is real: several pixels at the edges
    np.testing.assert_allclose(camera.undistort(raw0), ideal0, atol=1e-3)
    assert _pose_error_deg(camera, raw0, raw1, T) <= 0.1
    ignored = CameraModel.pinhole(K_RAW, 640, 480)
    assert _pose_error_deg(ignored, raw0, raw1, T) > 0.5  # visibly worse


def test_rectified_stream_uses_P():
    P = [500.0, 0.0, 330.0, -40.0, 0.0, 500.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    camera = CameraModel.from_fields(640, 480, K_RAW.ravel(), [0.0] * 5, "plumb_bob", P)
    assert camera.rectified
    np.testing.assert_array_equal(camera.K, np.reshape(P, (3, 4))[:, :3])
    pts = np.array([[10.0, 20.0], [600.0, 400.0]])
    np.testing.assert_array_equal(camera.undistort(pts), pts)
    # no P (all zero, as a default message): K
    assert np.array_equal(CameraModel.from_fields(640, 480, K_RAW.ravel(), [], "", [0.0] * 12).K, K_RAW)


@pytest.mark.parametrize("model, D, reason", [
    ("kannala_brandt", [0.1, 0.0, 0.0, 0.0], "unsupported_distortion"),
    ("plumb_bob", [0.1, 0.2, 0.3], "unsupported_distortion"),  # 3 coefficients: no OpenCV model
    ("plumb_bob", [np.nan, 0, 0, 0, 0], "invalid"),
])
def test_unusable_distortion_is_refused_with_a_reason(model, D, reason):
    with pytest.raises(CameraModelError) as info:
        CameraModel.from_fields(640, 480, K_RAW.ravel(), D, model, None)
    assert info.value.reason == reason and str(info.value)


def test_zero_K_is_refused():
    with pytest.raises(CameraModelError) as info:
        CameraModel.from_fields(640, 480, [0.0] * 9, [], "plumb_bob", None)
    assert info.value.reason == "invalid"


def test_size_mismatch_is_refused_and_matching_aspect_is_scaled():
    camera = CameraModel.from_fields(320, 240, (K_RAW * [[0.5], [0.5], [1]]).ravel(), TUM_FR2_D, "plumb_bob", None)
    assert camera.for_image(320, 240) == (camera, None)
    with pytest.raises(CameraModelError) as info:
        camera.for_image(640, 360)
    assert info.value.reason == "size_mismatch" and "320x240" in str(info.value) and "640x360" in str(info.value)
    scaled, note = camera.for_image(640, 480)
    assert note is not None and "scaled" in note
    # pixel centres: u + 0.5 scales, so the 320x240 centre (159.5, 119.5) goes to (319.5, 239.5)
    np.testing.assert_allclose(scaled.K[0], [2 * camera.K[0, 0], 0.0, 2 * camera.K[0, 2] + 0.5])
    np.testing.assert_allclose(scaled.K[1], [0.0, 2 * camera.K[1, 1], 2 * camera.K[1, 2] + 0.5])
    np.testing.assert_array_equal(scaled.D, camera.D)
    # the scaled model undistorts the 640x480 image the way the small one does the 320x240 one
    small = np.array([[20.0, 30.0], [300.0, 200.0]])
    np.testing.assert_allclose(scaled.undistort(2 * small + 0.5), 2 * camera.undistort(small) + 0.5, atol=1e-6)


def test_from_camera_info_reads_message_fields():
    class Info:  # the field names of sensor_msgs/CameraInfo
        width, height, distortion_model = 640, 480, "plumb_bob"
        k = K_RAW.ravel()
        d = TUM_FR2_D
        p = [0.0] * 12

    camera = CameraModel.from_camera_info(Info())
    assert not camera.rectified and camera.D.tolist() == TUM_FR2_D and (camera.width, camera.height) == (640, 480)


# ---------------------------------------------------------------------------------------------
# camera_info in the pair pipeline (stfm_ros.pipeline): raw-pixel matches in, pose from undistorted


def _camera_info(width: int, height: int, K: np.ndarray, D: list, model: str = "plumb_bob"):
    from sensor_msgs.msg import CameraInfo

    info = CameraInfo(width=width, height=height, distortion_model=model)
    info.k = np.asarray(K, np.float64).ravel()
    info.d = [float(v) for v in D]
    return info


def _decoded(info0, info1, size=(640, 480)):
    from stfm_ros.pipeline import DecodedPair, decode_camera

    image = np.zeros((size[1], size[0], 3), np.uint8)
    problems: list = []
    camera0, problem0 = decode_camera(info0, image, "camera_info0", problems)
    camera1, problem1 = decode_camera(info1, image, "camera_info1", problems)
    return DecodedPair(1, "cam", image, image, None, None, None if camera0 is None else camera0.K,
                       None if camera1 is None else camera1.K, problems, camera0, camera1, problem0 or problem1)


def test_pair_pipeline_honours_camera_info_distortion():
    from stfm_ros.pipeline import PipelineSettings, estimate_pose

    ideal0, ideal1, T = _scene()
    camera = CameraModel.from_fields(640, 480, K_RAW.ravel(), TUM_FR2_D, "plumb_bob", None)
    raw0, raw1 = camera.distort(ideal0), camera.distort(ideal1)
    info = _camera_info(640, 480, K_RAW, TUM_FR2_D)
    pose, problem = estimate_pose(raw0, raw1, _decoded(info, info), PipelineSettings())
    assert problem is None and pose is not None
    assert max(G.relative_pose_error(pose.relative.R, pose.relative.t, T[:3, :3], T[:3, 3])) <= 0.1
    plain = _camera_info(640, 480, K_RAW, [0.0] * 5)  # the same camera_info with D = 0: visibly worse
    pose, _ = estimate_pose(raw0, raw1, _decoded(plain, plain), PipelineSettings())
    assert max(G.relative_pose_error(pose.relative.R, pose.relative.t, T[:3, :3], T[:3, 3])) > 0.5


def test_pair_pipeline_refuses_foreign_size_and_unknown_model_with_a_counted_kind():
    from stfm_ros.pipeline import PipelineSettings, estimate_pose
    from stfm_ros.problems import ProblemKind

    ideal0, ideal1, _ = _scene()
    wrong_aspect = _camera_info(320, 180, K_RAW / 2, [])
    decoded = _decoded(wrong_aspect, wrong_aspect)
    pose, problem = estimate_pose(ideal0, ideal1, decoded, PipelineSettings())
    assert pose is None and problem.kind is ProblemKind.CAMERA_INFO_SIZE_MISMATCH and "320x180" in problem.message
    unknown = _camera_info(640, 480, K_RAW, [0.1, 0.0, 0.0, 0.0], model="kannala_brandt")
    pose, problem = estimate_pose(ideal0, ideal1, _decoded(unknown, unknown), PipelineSettings())
    assert pose is None and problem.kind is ProblemKind.CAMERA_INFO_UNUSABLE and "kannala_brandt" in problem.message
    half = _camera_info(320, 240, np.diag([0.5, 0.5, 1.0]) @ K_RAW, [])  # same aspect: scaled, with a notice
    decoded = _decoded(half, half)
    assert [p.kind for p in decoded.problems] == [ProblemKind.CAMERA_INFO_SCALED] * 2
    pose, problem = estimate_pose(ideal0, ideal1, decoded, PipelineSettings())
    assert problem is None and pose is not None
