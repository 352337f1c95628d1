"""camera_info paired with the image of its own stamp (stfm_ros.pairing), offline and live.

A rendered stereo sequence (320x240, SIFT matches: no trained weights needed) whose camera_info
comes after its images: written after them in a real rosbags bag, or published 300 ms late over
real DDS. Every pair must still have its pose, with its own camera_info, and no fallback.
"""

from __future__ import annotations

import os
import time
from typing import Any, Iterator

import pytest
from conftest import matcher_node_process
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Writer
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from stfm_core.data.sequence import StereoFrame, render_sequence
from stfm_ros.bag_io import OUTPUT_BAG_VERSION, OUTPUT_TYPESTORE, canonical_cdr
from stfm_ros.bag_render import SAMPLE, START_S, camera_info_msg
from stfm_ros.conversions import numpy_to_image, stamp_to_ns
from stfm_ros.peer import NodePeer
from stfm_ros.problems import ProblemKind
from stfm_ros.replay import main

FRAMES, SIZE, FPS = 5, (320, 240), 5.0
TIMEOUT = 60.0  # two shared cores, a background training run
STEREO_ARGS = ["--image0", SAMPLE.image[0], "--image1", SAMPLE.image[1],
               "--camera-info0", SAMPLE.camera_info[0], "--camera-info1", SAMPLE.camera_info[1]]
LATE_NS = 300_000_000


@pytest.fixture(scope="module")
def frames() -> list[StereoFrame]:
    return render_sequence(seed=5, n_frames=FRAMES, size=SIZE, fps=FPS)


def stamp_of(i: int) -> int:
    return START_S * 1_000_000_000 + int(round(i / FPS * 1e9))


def frame_messages(frames: list[StereoFrame], i: int, stamp_ns: int) -> dict[str, Any]:
    """image0, image1, camera_info0, camera_info1 of frame ``i``, stamped ``stamp_ns``."""
    f = frames[i]
    h, w = f.left.shape[:2]
    return {"image0": numpy_to_image(f.left, "rgb8", stamp_ns, SAMPLE.frame_id[0]),
            "image1": numpy_to_image(f.right, "rgb8", stamp_ns, SAMPLE.frame_id[1]),
            "camera_info0": camera_info_msg(f.K, w, h, stamp_ns, SAMPLE.frame_id[0], 0.0),
            "camera_info1": camera_info_msg(f.K, w, h, stamp_ns, SAMPLE.frame_id[1],
                                            -f.K[0, 0] * f.T_left_right[0, 3])}


TOPIC_OF = {"image0": SAMPLE.image[0], "image1": SAMPLE.image[1],
            "camera_info0": SAMPLE.camera_info[0], "camera_info1": SAMPLE.camera_info[1]}


def test_a_bag_with_images_before_their_camera_info_gives_every_pair_a_pose(frames, tmp_path, capsys):
    bag = tmp_path / "images_first"
    with Writer(bag, version=OUTPUT_BAG_VERSION) as writer:
        conns = {role: writer.add_connection(topic, "sensor_msgs/msg/CameraInfo" if "info" in role
                                             else "sensor_msgs/msg/Image", typestore=OUTPUT_TYPESTORE)
                 for role, topic in TOPIC_OF.items()}
        for i in range(FRAMES):
            messages = frame_messages(frames, i, stamp_of(i))
            for offset, role in enumerate(("image0", "image1", "camera_info0", "camera_info1")):  # images first
                writer.write(conns[role], stamp_of(i) + offset * 1_000_000,
                             canonical_cdr(serialize_message(messages[role]), conns[role].msgtype))
    out = tmp_path / "out"
    assert main([str(bag), str(out), *STEREO_ARGS, "--weights", "sift", "-p", "min_inliers=8", "-q"]) == 0
    printed = capsys.readouterr().out
    assert f"{FRAMES} image0/image1 pairs matched" in printed, printed
    with AnyReader([out]) as reader:
        poses = [stamp_to_ns(reader.deserialize(raw, c.msgtype).header.stamp)
                 for c, _, raw in reader.messages() if c.topic == "/relative_pose"]
    assert poses == [stamp_of(i) for i in range(FRAMES)], printed


class LatePeer(NodePeer):
    def __init__(self, context: Any, namespace: str) -> None:
        super().__init__(context, namespace, {"matches": PointCloud2, "relative_pose": PoseWithCovarianceStamped})
        self.pubs = {role: self.publisher(CameraInfo if "info" in role else Image, role) for role in TOPIC_OF}


@pytest.fixture(scope="module")
def node(spawn, rclpy_context) -> Iterator[LatePeer]:
    namespace = f"/stfm_late_info_{os.getpid()}"
    peer = LatePeer(rclpy_context, namespace)
    args = ["-p", "weights:=sift", "-p", "threads:=1", "-p", "min_inliers:=8", "-p", "diagnostics_period:=0.2"]
    with matcher_node_process(spawn, namespace, args, peer, lambda: peer.wait(
            lambda: all(p.get_subscription_count() for p in peer.pubs.values()) and peer.diagnostics is not None,
            "the node's subscriptions and /diagnostics", TIMEOUT)):
        yield peer


def test_camera_info_300_ms_late_still_gives_every_pair_its_pose(node, frames):
    peer = node
    start = peer.node.get_clock().now().nanoseconds
    stamps = [start + int(i / FPS * 1e9) for i in range(FRAMES)]
    sent = [frame_messages(frames, i, stamp) for i, stamp in enumerate(stamps)]
    # Images at FPS; the camera_info of each stamp follows 300 ms later (a slow driver).
    events = sorted([(stamp - start, i, "image") for i, stamp in enumerate(stamps)]
                    + [(stamp - start + LATE_NS, i, "camera_info") for i, stamp in enumerate(stamps)])
    t0 = time.monotonic()
    for offset_ns, i, kind in events:
        time.sleep(max(0.0, t0 + offset_ns * 1e-9 - time.monotonic()))
        for cam in (0, 1):
            peer.pubs[f"{kind}{cam}"].publish(sent[i][f"{kind}{cam}"])
    peer.wait(lambda: all(s in peer.outputs["relative_pose"] for s in stamps), "a pose for every pair", TIMEOUT)
    diagnostics = peer.fresh_diagnostics(TIMEOUT)
    assert diagnostics[f"problem.{ProblemKind.CAMERA_INFO_UNMATCHED.value}"] == "0", diagnostics
    assert diagnostics[f"problem.{ProblemKind.CAMERA_INFO_MISSING.value}"] == "0", diagnostics
    assert int(diagnostics["received_total.image0"]) == FRAMES


def test_without_the_camera_info_of_its_stamp_a_pair_gets_the_latest_after_the_wait(node, frames):
    peer = node
    before = peer.count(f"problem.{ProblemKind.CAMERA_INFO_UNMATCHED.value}")
    stamp = peer.node.get_clock().now().nanoseconds
    messages = frame_messages(frames, 0, stamp)
    for cam in (0, 1):
        messages[f"camera_info{cam}"].header.stamp.sec -= 10  # another clock: never the image's stamp
        peer.pubs[f"camera_info{cam}"].publish(messages[f"camera_info{cam}"])
    time.sleep(0.1)
    for cam in (0, 1):
        peer.pubs[f"image{cam}"].publish(messages[f"image{cam}"])
    peer.wait(lambda: stamp in peer.outputs["relative_pose"], "a pose with the latest camera_info", TIMEOUT)
    peer.wait_count_above(f"problem.{ProblemKind.CAMERA_INFO_UNMATCHED.value}", before, TIMEOUT)
    assert peer.status is not None and "camera_info" in peer.diagnostics["last_error"]
