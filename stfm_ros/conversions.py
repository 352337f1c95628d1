"""ROS messages <-> numpy: Image, depth, CameraInfo, PointCloud2 of matches, relative poses.

Readers are duck-typed: they only touch field names, which rclpy messages and rosbags message
dataclasses share, so the node and the bag replay decode with the same code. Writers build rclpy
messages (the replay serialises them with ``rclpy.serialization.serialize_message``).

Image decoding honours ``step`` (row padding), ``is_bigendian`` and these encodings:
rgb8, bgr8, rgba8, bgra8, mono8, mono16 (images) and 16UC1 (millimetres), 32FC1 (metres) (depth).
Every problem raises :class:`InputProblem` (an ``InputError``) whose ``kind`` names it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseWithCovarianceStamped
from sensor_msgs.msg import Image, PointCloud2, PointField
from std_msgs.msg import Header

from stfm_core.geometry import quaternion_to_rotation, rotation_to_quaternion

from .problems import InputProblem, ProblemKind

# encoding -> (element type, channels)
IMAGE_ENCODINGS: dict[str, tuple[type, int]] = {
    "rgb8": (np.uint8, 3),
    "bgr8": (np.uint8, 3),
    "rgba8": (np.uint8, 4),
    "bgra8": (np.uint8, 4),
    "mono8": (np.uint8, 1),
    "mono16": (np.uint16, 1),
}
DEPTH_ENCODINGS: dict[str, tuple[type, int]] = {
    "16UC1": (np.uint16, 1),  # millimetres, 0 = invalid (OpenNI raw)
    "32FC1": (np.float32, 1),  # metres, NaN/inf = invalid (REP 118)
}
PIXEL_ENCODINGS = {**IMAGE_ENCODINGS, **DEPTH_ENCODINGS}

_NANOSECONDS = 1_000_000_000


# --------------------------------------------------------------------------------------- stamps


def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` (rclpy or rosbags) -> integer nanoseconds."""
    return int(stamp.sec) * _NANOSECONDS + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds -> rclpy ``builtin_interfaces/Time``."""
    return Time(sec=int(ns // _NANOSECONDS), nanosec=int(ns % _NANOSECONDS))


def make_header(stamp_ns: int, frame_id: str) -> Header:
    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)


# --------------------------------------------------------------------------------------- images


def image_to_numpy(msg: Any, encodings: dict[str, tuple[type, int]] = PIXEL_ENCODINGS) -> np.ndarray:
    """Image message -> its pixels (H, W) or (H, W, C), native byte order, a copy owning its memory.

    Raises InputProblem for an encoding not in ``encodings``, a zero-size image, ``step`` smaller
    than one row, or ``data`` shorter than ``height * step``.
    """
    encoding = str(msg.encoding)
    if encoding not in encodings:
        raise InputProblem(
            ProblemKind.UNSUPPORTED_ENCODING,
            f"unsupported encoding {encoding!r}; supported: {', '.join(encodings)}",
        )
    element, channels = encodings[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height == 0 or width == 0:
        raise InputProblem(ProblemKind.ZERO_SIZE, f"zero-size image ({width}x{height})")
    dtype = np.dtype(element).newbyteorder(">" if msg.is_bigendian else "<")
    row_bytes = width * channels * dtype.itemsize
    if step < row_bytes:
        raise InputProblem(
            ProblemKind.STEP_TOO_SMALL,
            f"step {step} is smaller than one row ({width} px x {channels * dtype.itemsize} B = "
            f"{row_bytes} B) of a {width}x{height} {encoding} image",
        )
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if data.size < height * step:
        raise InputProblem(
            ProblemKind.DATA_TOO_SHORT,
            f"data has {data.size} B, fewer than height x step = {height} x {step} = "
            f"{height * step} B",
        )
    rows = data[: height * step].reshape(height, step)[:, :row_bytes]
    pixels = rows.view(dtype).reshape((height, width, channels) if channels > 1 else (height, width))
    return pixels.astype(dtype.newbyteorder("="), copy=True)


def image_to_matcher_input(msg: Any) -> np.ndarray:
    """Image message -> what ``Matcher.match`` takes: uint8 (H, W) grey or (H, W, 3) RGB.

    mono16 is scaled to 8 bits by keeping the high byte (cv_bridge's 255/65535 convention).
    """
    pixels = image_to_numpy(msg, IMAGE_ENCODINGS)
    encoding = str(msg.encoding)
    if encoding == "mono16":
        return (pixels >> 8).astype(np.uint8)
    if encoding == "mono8":
        return pixels
    if encoding.startswith("bgr"):
        return np.ascontiguousarray(pixels[..., 2::-1])
    return np.ascontiguousarray(pixels[..., :3])


@dataclass
class DepthImage:
    """metres: (H, W) float32, 0 where invalid. nonfinite: how many pixels were NaN or +-inf."""

    metres: np.ndarray
    nonfinite: int


def depth_to_metres(msg: Any) -> DepthImage:
    """Depth message (16UC1 mm or 32FC1 m) -> metres, with 0/NaN/inf/negative mapped to 0 (invalid)."""
    raw = image_to_numpy(msg, DEPTH_ENCODINGS)
    if raw.dtype == np.uint16:
        return DepthImage(metres=raw.astype(np.float32) * np.float32(0.001), nonfinite=0)
    finite = np.isfinite(raw)
    metres = np.where(finite & (raw > 0), raw, np.float32(0)).astype(np.float32)
    return DepthImage(metres=metres, nonfinite=int(raw.size - np.count_nonzero(finite)))


def numpy_to_image(pixels: np.ndarray, encoding: str, stamp_ns: int = 0, frame_id: str = "") -> Image:
    """Pixels (H, W) or (H, W, C) -> rclpy Image with ``step = W * C * itemsize``, little-endian."""
    if encoding not in PIXEL_ENCODINGS:
        raise InputProblem(ProblemKind.UNSUPPORTED_ENCODING, f"unsupported encoding {encoding!r}")
    element, channels = PIXEL_ENCODINGS[encoding]
    expected_ndim = 2 if channels == 1 else 3
    if pixels.ndim != expected_ndim or (channels > 1 and pixels.shape[2] != channels):
        raise InputProblem(
            ProblemKind.UNSUPPORTED_ENCODING,
            f"array of shape {pixels.shape} does not fit encoding {encoding!r} ({channels} channel(s))",
        )
    little = np.ascontiguousarray(pixels, dtype=np.dtype(element).newbyteorder("<"))
    height, width = little.shape[:2]
    return Image(
        header=make_header(stamp_ns, frame_id),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=width * channels * little.itemsize,
        data=little.tobytes(),  # bytes: assigning an ndarray to rclpy's data is ~100x slower
    )


# --------------------------------------------------------------------------------- camera info


def camera_info_to_K(msg: Optional[Any]) -> Optional[np.ndarray]:
    """CameraInfo -> K (3, 3) float64, or None when missing, all zero, non-finite or without focal length.

    K describes the raw image; for rectified input publish the rectified intrinsics in K too.
    """
    if msg is None:
        return None
    K = np.asarray(msg.k, dtype=np.float64)
    if K.size != 9 or not np.all(np.isfinite(K)):
        return None
    K = K.reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        return None
    return K


# ------------------------------------------------------------------------------ point clouds

_POINTFIELD_TYPES: dict[int, np.dtype] = {
    PointField.INT8: np.dtype(np.int8),
    PointField.UINT8: np.dtype(np.uint8),
    PointField.INT16: np.dtype(np.int16),
    PointField.UINT16: np.dtype(np.uint16),
    PointField.INT32: np.dtype(np.int32),
    PointField.UINT32: np.dtype(np.uint32),
    PointField.FLOAT32: np.dtype(np.float32),
    PointField.FLOAT64: np.dtype(np.float64),
}
_NUMPY_TO_POINTFIELD = {dtype: code for code, dtype in _POINTFIELD_TYPES.items()}

MATCH_FIELDS = ("x0", "y0", "x1", "y1", "confidence")


def match_dtype(with_depth: bool) -> np.dtype:
    """Structured dtype of one match: float32 ``x0 y0 x1 y1 confidence`` (+ ``depth0`` in metres)."""
    names = MATCH_FIELDS + (("depth0",) if with_depth else ())
    return np.dtype([(name, np.float32) for name in names])


def structured_to_pointcloud2(points: np.ndarray, header: Header) -> PointCloud2:
    """Structured array (N,) of scalar numeric fields -> unordered PointCloud2 (height 1, width N)."""
    if points.dtype.names is None:
        raise InputProblem(ProblemKind.UNSUPPORTED_ENCODING, "points must be a structured array")
    points = np.ascontiguousarray(points.reshape(-1))
    fields = []
    for name in points.dtype.names:
        field_dtype, offset = points.dtype.fields[name][:2]
        code = _NUMPY_TO_POINTFIELD.get(field_dtype.newbyteorder("="))
        if code is None or field_dtype.shape:
            raise InputProblem(
                ProblemKind.UNSUPPORTED_ENCODING, f"field {name!r} of type {field_dtype} has no PointField type"
            )
        fields.append(PointField(name=name, offset=offset, datatype=code, count=1))
    little = points.astype(points.dtype.newbyteorder("<"), copy=False)
    return PointCloud2(
        header=header,
        height=1,
        width=len(points),
        fields=fields,
        is_bigendian=False,
        point_step=points.dtype.itemsize,
        row_step=points.dtype.itemsize * len(points),
        data=little.tobytes(),
        is_dense=True,
    )


def pointcloud2_to_structured(msg: Any) -> np.ndarray:
    """PointCloud2 (rclpy or rosbags) of scalar fields -> structured array (height * width,), native order."""
    order = ">" if msg.is_bigendian else "<"
    for f in msg.fields:
        if int(f.datatype) not in _POINTFIELD_TYPES or int(f.count) != 1:
            raise InputProblem(
                ProblemKind.UNSUPPORTED_ENCODING,
                f"field {f.name!r}: datatype {f.datatype} x {f.count} is not one scalar",
            )
    packed = np.dtype({
        "names": [str(f.name) for f in msg.fields],
        "formats": [_POINTFIELD_TYPES[int(f.datatype)].newbyteorder(order) for f in msg.fields],
        "offsets": [int(f.offset) for f in msg.fields],
        "itemsize": int(msg.point_step),
    })
    count = int(msg.height) * int(msg.width)
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if data.size < count * packed.itemsize:
        raise InputProblem(
            ProblemKind.DATA_TOO_SHORT,
            f"point cloud data has {data.size} B, fewer than {count} points x {packed.itemsize} B",
        )
    points = data[: count * packed.itemsize].view(packed)
    out = np.empty(count, dtype=[(str(f.name), _POINTFIELD_TYPES[int(f.datatype)]) for f in msg.fields])
    for name in out.dtype.names:
        out[name] = points[name]
    return out


# ------------------------------------------------------------------------------------- poses


def pose_to_msg(
    R: np.ndarray, t: np.ndarray, covariance: np.ndarray, stamp_ns: int, frame_id: str
) -> PoseWithCovarianceStamped:
    """Rotation (3, 3), translation (3,) and covariance (6, 6) of (x y z, rot x y z) -> message."""
    msg = PoseWithCovarianceStamped()
    msg.header = make_header(stamp_ns, frame_id)
    position = msg.pose.pose.position
    position.x, position.y, position.z = (float(v) for v in np.ravel(t))
    q = rotation_to_quaternion(R)
    orientation = msg.pose.pose.orientation
    orientation.x, orientation.y, orientation.z, orientation.w = (float(v) for v in q)
    msg.pose.covariance = np.asarray(covariance, dtype=np.float64).reshape(36)
    return msg


def msg_to_pose(msg: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PoseWithCovarianceStamped (rclpy or rosbags) -> (R (3, 3), t (3,), covariance (6, 6))."""
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    R = quaternion_to_rotation([o.x, o.y, o.z, o.w])
    t = np.array([p.x, p.y, p.z], dtype=np.float64)
    return R, t, np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)
