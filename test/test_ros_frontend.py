"""matcher_node in frontend mode over real DDS: the node in its own process, a peer in this one.

A rendered RGB-D sequence with two blank frames in it goes through the node with SIFT matches
(`weights:=sift`, no trained weights needed): tracks with stable ids, metric odometry and
keyframe poses come out, /diagnostics says LOST for the blank frames, and `stfm-replay --frontend`
on a bag of the same messages writes the same bytes. Then run-time parameters and bad inputs.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from typing import Any, Callable, Iterator, Optional, TypeVar

import numpy as np
import pytest
from conftest import matcher_node_process
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from test_replay_frontend import (
    FRAME_ID,
    FRONTEND_PARAMS,
    TOPICS,
    FrameInput,
    frame_messages,
    read_topics,
    render_frames,
    sequence_inputs,
    track_id_errors,
    write_bag,
)
from tf2_msgs.msg import TFMessage

from stfm_core.geometry import quaternion_to_rotation
from stfm_ros.bag_io import Topics, canonical_cdr
from stfm_ros.bag_render import depth_image
from stfm_ros.conversions import ns_to_stamp, pointcloud2_to_structured, stamp_to_ns
from stfm_ros.frontend_node import TF_QOS
from stfm_ros.peer import NodePeer
from stfm_ros.problems import ProblemKind
from stfm_ros.replay import ReplayOptions, replay, replay_config

T = TypeVar("T")
TIMEOUT = 30.0  # generous: two shared cores, a background training run
OUTPUTS = {"tracks": PointCloud2, "odometry": Odometry, "keyframe_pose": PoseWithCovarianceStamped}
OUTPUT_TYPES = {"tracks": "sensor_msgs/msg/PointCloud2", "odometry": "nav_msgs/msg/Odometry",
                "keyframe_pose": "geometry_msgs/msg/PoseWithCovarianceStamped"}
INPUTS = {"image": Image, "depth": Image, "camera_info": CameraInfo}
NODE_ARGS = ["-p", "mode:=frontend", "-p", "weights:=sift", "-p", "frontend_depth:=true", "-p", "threads:=1",
             "-p", "qos:=reliable", "-p", "diagnostics_period:=0.2", "-p", "odom_frame:=test_odom",
             *(a for name, value in FRONTEND_PARAMS.items() for a in ("-p", f"{name}:={value}")),
             # relative remaps: the inputs stay inside the test's namespace
             "-r", "image:=cam/image_raw", "-r", "camera_info:=cam/camera_info", "-r", "depth:=cam/depth"]


class FrontEndPeer(NodePeer):
    """The other end of the node (stfm_ros.peer.NodePeer): publishes frames, records its outputs
    (CDR bytes by stamp), /tf and /diagnostics, sets parameters; every wait times out after TIMEOUT."""

    def __init__(self, context: Any, namespace: str) -> None:
        super().__init__(context, namespace, OUTPUTS, node_name="stfm_frontend_peer")
        self.pubs = {key: self.publisher(cls, f"cam/{TOPICS[key].split('/')[-1]}") for key, cls in INPUTS.items()}
        self.tf: dict[tuple[int, str], Any] = {}  # (stamp, child frame) -> TransformStamped on /tf
        self.node.create_subscription(TFMessage, "/tf", self._on_tf, TF_QOS)

    def _on_tf(self, msg: TFMessage) -> None:
        with self.cond:
            for transform in msg.transforms:
                if transform.header.frame_id == "test_odom":  # this node's (other tests may run beside)
                    self.tf[(stamp_to_ns(transform.header.stamp), transform.child_frame_id)] = transform
            self.cond.notify_all()

    def wait(self, predicate: Callable[[], Optional[T]], what: str, timeout: float = TIMEOUT) -> T:
        return super().wait(predicate, what, timeout)

    def fresh_diagnostics(self) -> dict[str, str]:  # type: ignore[override]
        return super().fresh_diagnostics(TIMEOUT)

    def wait_count_above(self, key: str, before: int) -> int:  # type: ignore[override]
        return super().wait_count_above(key, before, TIMEOUT)

    def publish(self, messages: dict[str, Any]) -> int:
        """camera_info first (its own topic: give it a head start, as bag_render records it), then
        depth and image; returns the image stamp."""
        self.pubs["camera_info"].publish(messages["camera_info"])
        time.sleep(0.05)
        self.pubs["depth"].publish(messages["depth"])
        self.pubs["image"].publish(messages["image"])
        return stamp_to_ns(messages["image"].header.stamp)

    def wait_outputs(self, stamp: int) -> dict[str, bytes]:
        return self.wait(lambda: {n: self.outputs[n][stamp] for n in OUTPUTS}
                         if all(stamp in self.outputs[n] for n in OUTPUTS) else None, f"the outputs of {stamp}")

    def set(self, **values: Any) -> list[Any]:  # type: ignore[override]
        return super().set(TIMEOUT, **values)


@pytest.fixture(scope="module")
def inputs() -> list[FrameInput]:
    return sequence_inputs(render_frames())


@pytest.fixture(scope="module")
def frontend_node(spawn, rclpy_context) -> Iterator[tuple[FrontEndPeer, Any]]:
    namespace = f"/stfm_frontend_test_{os.getpid()}"
    peer = FrontEndPeer(rclpy_context, namespace)
    with matcher_node_process(spawn, namespace, NODE_ARGS, peer, lambda: peer.wait(
            lambda: all(p.get_subscription_count() for p in peer.pubs.values())
            and peer.diagnostics is not None and peer.params.wait_for_services(timeout_sec=0.0),
            "the node's subscriptions, /diagnostics and parameter services")) as process:
        yield peer, process


class Stamps:
    """Fresh stamps after the sequence, 100 ms apart, for frames made up by the later tests."""

    def __init__(self, after_ns: int) -> None:
        self.last = after_ns + 1_000_000_000

    def next(self) -> int:
        self.last += 100_000_000
        return self.last


@pytest.fixture(scope="module")
def stamps(inputs) -> Stamps:
    return Stamps(inputs[-1].stamp_ns)


def restamped(f: FrameInput, stamp_ns: int) -> dict[str, Any]:
    messages = frame_messages(f)
    for key in INPUTS:
        messages[key].header.stamp = ns_to_stamp(stamp_ns)
    return messages


def test_sequence_gives_tracks_odometry_and_lost_then_equals_the_replay(frontend_node, inputs, tmp_path):
    peer, process = frontend_node
    received: list[dict[str, bytes]] = []
    for index, f in enumerate(inputs):  # lock step: the node never has to drop a frame
        stamp = peer.publish(frame_messages(f))
        try:
            received.append(peer.wait_outputs(stamp))
        except AssertionError as exc:
            raise AssertionError(f"{exc}; the node's log:\n{process.log()}") from None
        if f.T_world_camera is None and inputs[index + 1].T_world_camera is not None:  # the last blank frame
            lost = peer.fresh_diagnostics()
            assert lost["tracking_status"] == "LOST" and int(lost["frames_lost_total"]) == 2, lost
            assert peer.fresh_diagnostics()["tracking_status"] == "LOST"  # held until a frame tracks again
    diagnostics = peer.fresh_diagnostics()
    assert diagnostics["tracking_status"] == "VALID" and diagnostics["scale"] == "metric", diagnostics
    assert int(diagnostics["frames_tracked_total"]) == len(inputs) and int(diagnostics["keyframes_total"]) >= 2
    assert int(diagnostics["track_count"]) > 50 and diagnostics["segment"] == "0" and process.alive()

    clouds = [pointcloud2_to_structured(deserialize_message(r["tracks"], PointCloud2)) for r in received]
    seen = [i for i, f in enumerate(inputs) if f.T_world_camera is not None]
    errors = track_id_errors([inputs[i] for i in seen], [clouds[i] for i in seen])
    assert len(errors) > 500 and np.median(errors) < 1.0, "track ids stay on their world points"
    gap = [i for i, f in enumerate(inputs) if f.T_world_camera is None]
    assert all(len(clouds[i]) == 0 for i in gap)
    assert len(set(clouds[gap[0] - 1]["id"]) & set(clouds[gap[-1] + 1]["id"])) > 50, "the same ids after LOST"
    odometry = [deserialize_message(r["odometry"], Odometry) for r in received]
    assert {(m.header.frame_id, m.child_frame_id) for m in odometry} == {("test_odom", FRAME_ID)}
    keyframe_pose = deserialize_message(received[1]["keyframe_pose"], PoseWithCovarianceStamped)
    assert keyframe_pose.header.frame_id == "stfm_keyframe"
    check_tf(peer, odometry, [deserialize_message(r["keyframe_pose"], PoseWithCovarianceStamped) for r in received])

    # The replay of a bag of the same messages writes the same bytes (CDR padding zeroed).
    bag = write_bag(tmp_path / "bag", inputs)
    out = tmp_path / "replayed"
    replay(ReplayOptions(bag, out, Topics(image=TOPICS["image"], camera_info=TOPICS["camera_info"],
                                          depth=TOPICS["depth"]),
                         replay_config("frontend", "sift", overrides={**FRONTEND_PARAMS, "odom_frame": "test_odom",
                                                                      "threads": 1}, frontend_depth=True),
                         frontend=True, progress=False))
    written = read_topics(out)
    for name in OUTPUTS:
        replayed = [raw for raw, _ in written[f"/{name}"]]
        live = [canonical_cdr(r[name], OUTPUT_TYPES[name]) for r in received]
        assert len(replayed) == len(live) == len(inputs)
        different = [i for i, (a, b) in enumerate(zip(live, replayed)) if a != b]
        assert not different, f"{name} differs at frames {different}"


def pose_matrix(translation: Any, rotation: Any) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quaternion_to_rotation([rotation.x, rotation.y, rotation.z, rotation.w])
    T[:3, 3] = [translation.x, translation.y, translation.z]
    return T


def check_tf(peer: FrontEndPeer, odometry: list[Odometry], keyframe_poses: list[PoseWithCovarianceStamped]) -> None:
    """/tf holds, per frame, odom -> camera equal to odometry and odom -> keyframe, consistent with
    keyframe_pose (T_odom_camera = T_odom_keyframe T_keyframe_camera); odom has REP-103 axes: the
    camera's optical z (forward) starts along odom's x."""
    for odom, keyframe_pose in zip(odometry, keyframe_poses):
        stamp = stamp_to_ns(odom.header.stamp)
        to_camera = peer.wait(lambda s=stamp: peer.tf.get((s, FRAME_ID)), f"/tf test_odom -> {FRAME_ID} at {stamp}")
        to_keyframe = peer.wait(lambda s=stamp: peer.tf.get((s, "stfm_keyframe")), f"/tf -> stfm_keyframe at {stamp}")
        T_odom_camera = pose_matrix(to_camera.transform.translation, to_camera.transform.rotation)
        pose = odom.pose.pose
        assert np.allclose(T_odom_camera, pose_matrix(pose.position, pose.orientation), atol=1e-9)
        T_odom_keyframe = pose_matrix(to_keyframe.transform.translation, to_keyframe.transform.rotation)
        kf = keyframe_pose.pose.pose
        assert np.allclose(T_odom_keyframe @ pose_matrix(kf.position, kf.orientation), T_odom_camera, atol=1e-6)
    first = pose_matrix(odometry[0].pose.pose.position, odometry[0].pose.pose.orientation)
    assert np.allclose(first[:3, :3] @ [0, 0, 1], [1, 0, 0]) and np.allclose(first[:3, :3] @ [0, 1, 0], [0, 0, -1])


def test_parameters_change_at_run_time_and_invalid_ones_are_rejected(frontend_node, inputs, stamps):
    peer, _ = frontend_node
    frame = inputs[-1]
    (result,) = peer.set(frontend_min_matches=100_000)  # no frame has that many matches: LOST
    assert result.successful, result.reason
    peer.wait_outputs(peer.publish(restamped(frame, stamps.next())))
    assert peer.fresh_diagnostics()["tracking_status"] == "LOST"
    (result,) = peer.set(frontend_min_matches=15)
    assert result.successful
    peer.wait_outputs(peer.publish(restamped(frame, stamps.next())))
    assert peer.fresh_diagnostics()["tracking_status"] == "VALID"
    for name, value, words in (("frontend_same_point_px", 10.0, "same_point_px must not exceed carry_radius_px"),
                               ("frontend_min_matches", 2, "frontend_min_matches"),
                               ("threads", 2, "read-only"), ("odom_frame", "", "odom_frame")):
        (result,) = peer.set(**{name: value})
        assert not result.successful and words in result.reason, (name, result.reason)


def bad_frame(case: str, f: FrameInput, stamp_ns: int) -> dict[str, Any]:
    messages = restamped(f, stamp_ns)
    if case == "unsupported_encoding":
        messages["image"].encoding = "yuv422"
    elif case == "camera_info_missing":
        messages["camera_info"].k = [0.0] * 9
    elif case == "depth_size_mismatch":
        messages["depth"] = depth_image(np.ones((12, 16), np.float32), "32FC1", stamp_ns, FRAME_ID)
    return messages


@pytest.mark.parametrize("kind", [ProblemKind.UNSUPPORTED_ENCODING, ProblemKind.CAMERA_INFO_MISSING,
                                  ProblemKind.DEPTH_SIZE_MISMATCH])
def test_bad_frames_are_survived_and_counted(frontend_node, inputs, stamps, kind):
    peer, process = frontend_node
    key = f"problem.{kind.value}"
    before = peer.count(key)
    stamp = peer.publish(bad_frame(kind.value, inputs[-1], stamps.next()))
    peer.wait_count_above(key, before)
    assert stamp not in peer.outputs["tracks"]
    good = peer.publish(restamped(inputs[-1], stamps.next()))  # a good K again, and a frame that tracks
    peer.wait_outputs(good)
    assert process.alive()


def test_flood_is_dropped_and_counted(frontend_node, inputs, stamps):
    peer, process = frontend_node
    dropped = int(peer.fresh_diagnostics()["dropped_total"])
    frame = restamped(inputs[-1], stamps.next())
    peer.publish(frame)
    for _ in range(20):  # ~1 ms apart; a frame takes tens of ms
        stamp = ns_to_stamp(stamps.next())
        for key in ("depth", "image"):
            frame[key].header.stamp = stamp
            peer.pubs[key].publish(frame[key])
    peer.wait_count_above("dropped_total", dropped)
    peer.wait_outputs(peer.publish(restamped(inputs[-1], stamps.next())))
    assert process.alive()


def test_time_going_back_restarts_the_front_end(frontend_node, inputs):
    peer, process = frontend_node
    resets = peer.count("resets_total")
    peer.forget_outputs()  # the first test saw outputs with these stamps
    stamp = peer.publish(frame_messages(inputs[0]))  # the sequence from the start: a bag played again
    odometry = deserialize_message(peer.wait_outputs(stamp)["odometry"], Odometry)
    p = odometry.pose.pose.position
    assert (p.x, p.y, p.z) == (0.0, 0.0, 0.0), "a new start at the identity"
    peer.wait_count_above("resets_total", resets)
    stamp = peer.publish(frame_messages(inputs[1]))
    assert len(pointcloud2_to_structured(deserialize_message(peer.wait_outputs(stamp)["tracks"], PointCloud2))) > 50
    assert process.alive()


@pytest.mark.parametrize("param, words", [
    ("frontend_min_matches:=2", "frontend_min_matches"),  # out of the declared range: ROS refuses it
    ("frontend_same_point_px:=9.0", "same_point_px must not exceed carry_radius_px"),  # FrontEndConfig's rule
    ("weights:=superglue", "nor is it a matcher name: student, teacher, sift, orb"),  # the later -p wins
])
def test_a_bad_frontend_parameter_at_start_exits_with_a_message(param, words):
    result = subprocess.run([sys.executable, "-m", "stfm_ros.matcher_node", "--ros-args", "-p", "mode:=frontend",
                             "-p", "weights:=sift", "-p", param], capture_output=True, text=True, timeout=120,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert result.returncode == 2 and words in result.stderr, result.stderr
