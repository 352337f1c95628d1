"""stfm_ros.conversions: Image/depth/CameraInfo/PointCloud2/pose <-> numpy, for rclpy and rosbags messages."""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import CameraInfo, Image

from stfm_core.errors import InputError
from stfm_core.geometry import rotation_angle_deg
from stfm_ros.conversions import (
    IMAGE_ENCODINGS,
    PIXEL_ENCODINGS,
    camera_info_to_K,
    depth_to_metres,
    image_to_matcher_input,
    image_to_numpy,
    make_header,
    match_dtype,
    msg_to_pose,
    numpy_to_image,
    pointcloud2_to_structured,
    pose_to_msg,
    stamp_to_ns,
    structured_to_pointcloud2,
)
from stfm_ros.problems import InputProblem, ProblemKind

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
RNG = np.random.default_rng(7)


def as_rosbags(msg, typename: str):
    """The same message as the bag replay sees it: rclpy CDR bytes deserialised by rosbags."""
    return TYPESTORE.deserialize_cdr(serialize_message(msg), typename)


def random_pixels(encoding: str, height: int = 5, width: int = 7) -> np.ndarray:
    element, channels = PIXEL_ENCODINGS[encoding]
    shape = (height, width) if channels == 1 else (height, width, channels)
    if np.issubdtype(element, np.floating):
        return RNG.uniform(0.1, 10.0, shape).astype(element)
    return RNG.integers(0, np.iinfo(element).max, shape, endpoint=True).astype(element)


def padded_image(pixels: np.ndarray, encoding: str, pad: int, bigendian: bool) -> Image:
    """An Image whose rows carry `pad` junk bytes, optionally big-endian: what odd drivers send."""
    order = ">" if bigendian else "<"
    raw = np.ascontiguousarray(pixels, dtype=pixels.dtype.newbyteorder(order))
    rows = raw.reshape(raw.shape[0], -1).view(np.uint8)
    junk = np.full((rows.shape[0], pad), 0xAB, np.uint8)
    data = np.concatenate([rows, junk], axis=1)
    return Image(header=make_header(5, "cam"), height=pixels.shape[0], width=pixels.shape[1],
                 encoding=encoding, is_bigendian=int(bigendian), step=data.shape[1], data=data.tobytes())


@pytest.mark.parametrize("encoding", list(PIXEL_ENCODINGS))
@pytest.mark.parametrize("pad", [0, 3])
@pytest.mark.parametrize("bigendian", [False, True])
@pytest.mark.parametrize("via_rosbags", [False, True])
def test_image_round_trip_honours_step_and_endianness(encoding, pad, bigendian, via_rosbags):
    pixels = random_pixels(encoding)
    msg = padded_image(pixels, encoding, pad, bigendian)
    if via_rosbags:
        msg = as_rosbags(msg, "sensor_msgs/msg/Image")
    decoded = image_to_numpy(msg)
    assert decoded.dtype == pixels.dtype and decoded.dtype.isnative
    np.testing.assert_array_equal(decoded, pixels)


@pytest.mark.parametrize("encoding", list(PIXEL_ENCODINGS))
def test_numpy_to_image_is_inverse(encoding):
    pixels = random_pixels(encoding)
    msg = numpy_to_image(pixels, encoding, stamp_ns=3_000_000_007, frame_id="cam0")
    assert msg.step == pixels[0].nbytes and stamp_to_ns(msg.header.stamp) == 3_000_000_007
    np.testing.assert_array_equal(image_to_numpy(msg), pixels)


def test_matcher_input_is_rgb_or_grey_uint8():
    rgb = random_pixels("rgb8")
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    alpha = np.full(rgb.shape[:2] + (1,), 9, np.uint8)
    for encoding, pixels in [("rgb8", rgb), ("bgr8", bgr), ("rgba8", np.concatenate([rgb, alpha], 2)),
                             ("bgra8", np.concatenate([bgr, alpha], 2))]:
        np.testing.assert_array_equal(image_to_matcher_input(numpy_to_image(pixels, encoding)), rgb)
    mono16 = np.array([[0, 255, 256, 65535]], np.uint16)
    np.testing.assert_array_equal(image_to_matcher_input(numpy_to_image(mono16, "mono16")), [[0, 0, 1, 255]])
    grey = random_pixels("mono8")
    out = image_to_matcher_input(numpy_to_image(grey, "mono8"))
    assert out.dtype == np.uint8 and out.shape == grey.shape


def test_depth_encodings_are_images_not_matcher_inputs():
    with pytest.raises(InputProblem) as info:
        image_to_matcher_input(numpy_to_image(random_pixels("16UC1"), "16UC1"))
    assert info.value.kind is ProblemKind.UNSUPPORTED_ENCODING and "16UC1" in str(info.value)


def bad_image(case: str) -> Image:
    good = numpy_to_image(random_pixels("rgb8", 4, 6), "rgb8")
    if case == "encoding":
        good.encoding = "yuv422"
    elif case == "step":
        good.step = 6 * 3 - 1
    elif case == "short":
        good.data = bytes(good.data)[:-1]
    elif case == "zero":
        good.height, good.width, good.step, good.data = 0, 6, 18, b""
    return good


@pytest.mark.parametrize("case, kind, words", [
    ("encoding", ProblemKind.UNSUPPORTED_ENCODING, "yuv422"),
    ("step", ProblemKind.STEP_TOO_SMALL, "step 17"),
    ("short", ProblemKind.DATA_TOO_SHORT, "71 B"),
    ("zero", ProblemKind.ZERO_SIZE, "6x0"),
])
def test_bad_images_raise_input_problems(case, kind, words):
    with pytest.raises(InputError) as info:  # InputProblem is the contract's InputError
        image_to_matcher_input(bad_image(case))
    assert isinstance(info.value, InputProblem) and info.value.kind is kind
    assert words in str(info.value)


def test_depth_to_metres_marks_invalid_pixels_zero():
    mm = np.array([[0, 1500], [65535, 1]], np.uint16)
    depth = depth_to_metres(numpy_to_image(mm, "16UC1"))
    np.testing.assert_allclose(depth.metres, [[0, 1.5], [65.535, 0.001]], rtol=1e-6)
    assert depth.nonfinite == 0
    m = np.array([[np.nan, 2.0, np.inf], [-np.inf, -1.0, 0.5]], np.float32)
    depth = depth_to_metres(as_rosbags(numpy_to_image(m, "32FC1"), "sensor_msgs/msg/Image"))
    np.testing.assert_array_equal(depth.metres, [[0, 2.0, 0], [0, 0, 0.5]])
    assert depth.metres.dtype == np.float32 and depth.nonfinite == 3
    with pytest.raises(InputProblem, match="unsupported encoding 'rgb8'"):
        depth_to_metres(numpy_to_image(random_pixels("rgb8"), "rgb8"))


def test_camera_info_to_K():
    info = CameraInfo()
    assert camera_info_to_K(None) is None
    assert camera_info_to_K(info) is None  # all zero, as a default-constructed message
    info.k = [500.0, 0.0, 80.0, 0.0, 510.0, 60.0, 0.0, 0.0, 1.0]
    for msg in (info, as_rosbags(info, "sensor_msgs/msg/CameraInfo")):
        np.testing.assert_array_equal(camera_info_to_K(msg), np.reshape(info.k, (3, 3)))
    info.k[4] = float("nan")
    assert camera_info_to_K(info) is None


@pytest.mark.parametrize("with_depth", [False, True])
def test_pointcloud2_round_trip(with_depth):
    points = np.zeros(17, dtype=match_dtype(with_depth))
    for name in points.dtype.names:
        points[name] = RNG.uniform(-5, 500, len(points))
    msg = structured_to_pointcloud2(points, make_header(42, "cam0"))
    assert (msg.height, msg.width, msg.point_step) == (1, 17, 4 * len(points.dtype.names))
    assert [f.name for f in msg.fields] == list(points.dtype.names)
    for decoded_msg in (msg, as_rosbags(msg, "sensor_msgs/msg/PointCloud2")):
        decoded = pointcloud2_to_structured(decoded_msg)
        assert decoded.dtype.names == points.dtype.names
        for name in points.dtype.names:
            np.testing.assert_array_equal(decoded[name], points[name])


def test_pointcloud2_empty_and_short():
    empty = structured_to_pointcloud2(np.zeros(0, dtype=match_dtype(False)), make_header(0, ""))
    assert len(pointcloud2_to_structured(empty)) == 0
    msg = structured_to_pointcloud2(np.zeros(3, dtype=match_dtype(False)), make_header(0, ""))
    msg.data = bytes(msg.data)[:-1]
    with pytest.raises(InputProblem) as info:
        pointcloud2_to_structured(msg)
    assert info.value.kind is ProblemKind.DATA_TOO_SHORT


def test_pose_round_trip():
    angle = np.deg2rad(30)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    t = np.array([0.1, -0.2, 0.9])
    cov = np.diag(np.arange(1.0, 7.0))
    msg = pose_to_msg(R, t, cov, stamp_ns=11, frame_id="cam0")
    for decoded_msg in (msg, as_rosbags(msg, "geometry_msgs/msg/PoseWithCovarianceStamped")):
        R2, t2, cov2 = msg_to_pose(decoded_msg)
        assert rotation_angle_deg(R2.T @ R) < 1e-6
        np.testing.assert_allclose(t2, t)
        np.testing.assert_array_equal(cov2, cov)
    assert msg.header.frame_id == "cam0" and stamp_to_ns(msg.header.stamp) == 11


def test_every_image_encoding_is_listed_once():
    assert set(IMAGE_ENCODINGS) == {"rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16"}
    assert set(PIXEL_ENCODINGS) - set(IMAGE_ENCODINGS) == {"16UC1", "32FC1"}
