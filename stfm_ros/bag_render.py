"""Render a short synthetic stereo RGB-D sequence into a rosbag2 bag: the sample for replay and the demo.

    python -m stfm_ros.bag_render OUT_BAG [--frames 20] [--size 320x240] [--fps 30] [--storage sqlite3|mcap]

Topics (all stamped with the frame's time; frame ids are the camera optical frames):
    /stereo/left/image_raw, /stereo/right/image_raw      sensor_msgs/Image rgb8
    /stereo/left/camera_info, /stereo/right/camera_info  sensor_msgs/CameraInfo (rectified: P of the
                                                          right camera carries Tx = -fx * baseline)
    /stereo/left/depth, /stereo/right/depth              sensor_msgs/Image 32FC1 metres or 16UC1 mm (0 = invalid)
    /gt/left_pose, /gt/right_pose                        geometry_msgs/PoseStamped: camera pose in "world"
    /tf                                                  tf2_msgs/TFMessage world -> both optical frames

Images, camera_info and poses are the rclpy messages of conversions.py serialised by rclpy (with
the CDR padding zeroed, bag_io.canonical_cdr: the same scene gives the same bytes); /tf has no
rclpy wheel and is built with rosbags' typestore. Within one frame camera_info and ground
truth are recorded LATCH_LEAD_NS before the images: played back, a node then has the camera_info
of the first frame before its images (a subscriber handles ready callbacks in its own order, so
messages arriving together may be taken images first).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import Writer
from sensor_msgs.msg import CameraInfo

from stfm_core.data.sequence import StereoFrame, render_sequence
from stfm_core.geometry import rotation_to_quaternion

from .bag_io import (
    OUTPUT_BAG_VERSION,
    OUTPUT_TYPESTORE,
    STORAGES,
    ReplayError,
    atomic_output,
    canonical_cdr,
    check_output_path,
    write_errors,
)
from .conversions import make_header, numpy_to_image

START_S = 1_700_000_000  # stamp of frame 0 (a fixed date keeps bags reproducible)
WORLD_FRAME = "world"
CAMERAS = ("left", "right")
DEPTH_ENCODINGS = ("32FC1", "16UC1")
LATCH_LEAD_NS = 20_000_000  # camera_info / ground truth are recorded this long before the images


@dataclass(frozen=True)
class SampleTopics:
    """Topic names of the rendered bag, per camera index (0 = left, 1 = right)."""

    image: tuple[str, str] = ("/stereo/left/image_raw", "/stereo/right/image_raw")
    camera_info: tuple[str, str] = ("/stereo/left/camera_info", "/stereo/right/camera_info")
    depth: tuple[str, str] = ("/stereo/left/depth", "/stereo/right/depth")
    gt_pose: tuple[str, str] = ("/gt/left_pose", "/gt/right_pose")
    frame_id: tuple[str, str] = ("stereo_left_optical_frame", "stereo_right_optical_frame")
    tf: str = "/tf"


SAMPLE = SampleTopics()


def camera_info_msg(K: np.ndarray, width: int, height: int, stamp_ns: int, frame_id: str,
                    baseline_tx: float) -> CameraInfo:
    """Rectified pinhole CameraInfo; baseline_tx = -fx * baseline for the right camera, 0 for the left."""
    P = np.zeros((3, 4))
    P[:, :3] = K
    P[0, 3] = baseline_tx
    return CameraInfo(header=make_header(stamp_ns, frame_id), width=width, height=height,
                      distortion_model="plumb_bob", d=[0.0] * 5, k=K.reshape(9).tolist(),
                      r=np.eye(3).reshape(9).tolist(), p=P.reshape(12).tolist())


def pose_stamped_msg(T_world_camera: np.ndarray, stamp_ns: int) -> PoseStamped:
    msg = PoseStamped(header=make_header(stamp_ns, WORLD_FRAME))
    p, q = T_world_camera[:3, 3], rotation_to_quaternion(T_world_camera[:3, :3])
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in p)
    msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z, msg.pose.orientation.w = (
        float(v) for v in q)
    return msg


def tf_message_cdr(poses: dict[str, np.ndarray], stamp_ns: int) -> bytes:
    """tf2_msgs/TFMessage (child frame -> T_world_child) serialised with rosbags' Jazzy typestore."""
    types = OUTPUT_TYPESTORE.types
    stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
    transforms = []
    for child, T in poses.items():
        t, q = T[:3, 3], rotation_to_quaternion(T[:3, :3])
        transforms.append(types["geometry_msgs/msg/TransformStamped"](
            header=types["std_msgs/msg/Header"](stamp=stamp, frame_id=WORLD_FRAME),
            child_frame_id=child,
            transform=types["geometry_msgs/msg/Transform"](
                translation=types["geometry_msgs/msg/Vector3"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
                rotation=types["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                               w=float(q[3])))))
    msg = types["tf2_msgs/msg/TFMessage"](transforms=transforms)
    return bytes(OUTPUT_TYPESTORE.serialize_cdr(msg, "tf2_msgs/msg/TFMessage"))


def depth_image(depth_m: np.ndarray, encoding: str, stamp_ns: int, frame_id: str) -> Any:
    """Depth (H, W) float32 metres, 0 = invalid -> Image in ``encoding`` (16UC1: millimetres)."""
    if encoding == "16UC1":
        millimetres = np.clip(np.round(depth_m * 1000.0), 0, np.iinfo(np.uint16).max).astype(np.uint16)
        return numpy_to_image(millimetres, "16UC1", stamp_ns, frame_id)
    return numpy_to_image(depth_m.astype(np.float32), "32FC1", stamp_ns, frame_id)


def write_frames(writer: Writer, frames: list[StereoFrame], depth_encoding: str,
                 topics: SampleTopics = SAMPLE) -> None:
    """All topics of ``frames`` into an open writer."""
    def connection(topic: str, msgtype: str) -> Any:
        return writer.add_connection(topic, msgtype, typestore=OUTPUT_TYPESTORE)

    def put(conn: Any, timestamp_ns: int, msg: Any) -> None:
        writer.write(conn, timestamp_ns, canonical_cdr(serialize_message(msg), conn.msgtype))

    images = [connection(t, "sensor_msgs/msg/Image") for t in topics.image]
    infos = [connection(t, "sensor_msgs/msg/CameraInfo") for t in topics.camera_info]
    depths = [connection(t, "sensor_msgs/msg/Image") for t in topics.depth]
    gt_poses = [connection(t, "geometry_msgs/msg/PoseStamped") for t in topics.gt_pose]
    tf = connection(topics.tf, "tf2_msgs/msg/TFMessage")
    for frame in frames:
        stamp_ns = START_S * 1_000_000_000 + int(round(frame.stamp_s * 1e9))
        height, width = frame.left.shape[:2]
        fx, baseline = frame.K[0, 0], frame.T_left_right[0, 3]
        world_poses = (frame.T_world_left, frame.T_world_right)
        for cam in (0, 1):
            info = camera_info_msg(frame.K, width, height, stamp_ns, topics.frame_id[cam],
                                   baseline_tx=-fx * baseline if cam == 1 else 0.0)
            put(infos[cam], stamp_ns - LATCH_LEAD_NS, info)
            put(gt_poses[cam], stamp_ns - LATCH_LEAD_NS, pose_stamped_msg(world_poses[cam], stamp_ns))
        writer.write(tf, stamp_ns - LATCH_LEAD_NS, tf_message_cdr(dict(zip(topics.frame_id, world_poses)), stamp_ns))
        for cam, (rgb, depth) in enumerate(((frame.left, frame.left_depth), (frame.right, frame.right_depth))):
            put(depths[cam], stamp_ns, depth_image(depth, depth_encoding, stamp_ns, topics.frame_id[cam]))
            put(images[cam], stamp_ns, numpy_to_image(rgb, "rgb8", stamp_ns, topics.frame_id[cam]))


def render_bag(out_bag: Path, frames: int = 20, size: tuple[int, int] = (320, 240), fps: float = 30.0,
               seed: int = 0, storage: str = "sqlite3", depth_encoding: str = "32FC1",
               texture_dir: Optional[Path] = None, overwrite: bool = False) -> None:
    """Render ``frames`` stereo RGB-D frames (deterministic by seed) into a new bag at ``out_bag``;
    written under a temporary name and moved into place when complete. Raises ReplayError."""
    if frames < 2:
        raise ReplayError(f"--frames must be >= 2 (a pair needs two), got {frames}")
    if depth_encoding not in DEPTH_ENCODINGS:
        raise ReplayError(f"depth encoding must be one of {', '.join(DEPTH_ENCODINGS)}, got {depth_encoding!r}")
    check_output_path(out_bag, overwrite)
    sequence = render_sequence(seed, frames, size, texture_dir=texture_dir, fps=fps)
    with atomic_output(out_bag) as staging, write_errors(out_bag):
        with Writer(staging, version=OUTPUT_BAG_VERSION, storage_plugin=STORAGES[storage]) as writer:
            write_frames(writer, sequence, depth_encoding)


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, got {text!r}") from None
    if width < 64 or height < 48:
        raise argparse.ArgumentTypeError(f"size must be at least 64x48, got {text!r}")
    return width, height


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m stfm_ros.bag_render",
                                     description="Render a synthetic stereo RGB-D sequence with ground-truth "
                                                 "poses into a rosbag2 bag.")
    parser.add_argument("out_bag", type=Path, metavar="OUT_BAG")
    parser.add_argument("--frames", type=int, default=20, help="number of stereo frames (default 20)")
    parser.add_argument("--size", type=_size, default=(320, 240), metavar="WxH", help="image size (default 320x240)")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate of the stamps (default 30)")
    parser.add_argument("--seed", type=int, default=0, help="scene and trajectory seed (default 0)")
    parser.add_argument("--storage", choices=tuple(STORAGES), default="sqlite3")
    parser.add_argument("--depth-encoding", choices=DEPTH_ENCODINGS, default="32FC1",
                        help="32FC1 metres or 16UC1 millimetres (default 32FC1)")
    parser.add_argument("--texture-dir", type=Path, help="folder of photos used as extra textures")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT_BAG if it is an existing bag")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        render_bag(args.out_bag, args.frames, args.size, args.fps, args.seed, args.storage, args.depth_encoding,
                   args.texture_dir, args.overwrite)
    except ReplayError as exc:
        print(f"bag_render: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out_bag}: {args.frames} stereo RGB-D frames at {args.size[0]}x{args.size[1]}, {args.fps:g} fps "
          f"({args.storage}, depth {args.depth_encoding})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
