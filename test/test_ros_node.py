"""matcher_node over real DDS: the node in its own process, publishers/subscribers in this one.

The node runs untrained lite checkpoints (real loading path; matches without meaning), small
images and a fast diagnostics period. The accuracy test needs the embedded weights.
"""

from __future__ import annotations

import contextlib
import os
from typing import Any, Callable, Iterator, Optional, TypeVar

import numpy as np
import pytest
from conftest import matcher_node_process
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from stfm_core.geometry import angle_between_deg, rotation_angle_deg, se3_inverse
from stfm_core.pose import magnitude_unknown
from stfm_ros.conversions import msg_to_pose, ns_to_stamp, numpy_to_image, pointcloud2_to_structured
from stfm_ros.peer import NodePeer
from stfm_ros.problems import ProblemKind

T = TypeVar("T")
WIDTH, HEIGHT = 160, 120
K = np.array([[130.0, 0, 79.5], [0, 130.0, 59.5], [0, 0, 1]])
TIMEOUT = 30.0  # generous: two shared cores, a background training run
QUEUE = 3  # sync_queue_size of the test nodes


class Peer(NodePeer):
    """The other end of the node (stfm_ros.peer.NodePeer): publishes inputs, collects outputs
    (decoded on access), sets parameters; every wait times out after TIMEOUT."""

    def __init__(self, context: Any, namespace: str) -> None:
        super().__init__(context, namespace, {"matches": PointCloud2, "relative_pose": PoseWithCovarianceStamped},
                         node_name="stfm_test_peer")
        self.image_pubs = {name: self.publisher(Image, name) for name in ("image0", "image1", "depth0", "depth1")}
        self.info_pubs = [self.publisher(CameraInfo, f"camera_info{i}") for i in (0, 1)]

    # -- collecting ----------------------------------------------------------------------------------
    @property
    def matches(self) -> dict[int, np.ndarray]:
        """stamp -> the matches cloud as a structured array."""
        return {stamp: pointcloud2_to_structured(deserialize_message(raw, PointCloud2))
                for stamp, raw in list(self.outputs["matches"].items())}

    @property
    def match_frames(self) -> dict[int, str]:
        return {stamp: deserialize_message(raw, PointCloud2).header.frame_id
                for stamp, raw in list(self.outputs["matches"].items())}

    @property
    def poses(self) -> dict[int, PoseWithCovarianceStamped]:
        return {stamp: deserialize_message(raw, PoseWithCovarianceStamped)
                for stamp, raw in list(self.outputs["relative_pose"].items())}

    @property
    def level(self) -> bytes:
        return b"" if self.status is None else self.status.level

    @property
    def summary(self) -> str:
        return "" if self.status is None else self.status.message

    def wait(self, predicate: Callable[[], Optional[T]], what: str, timeout: float = TIMEOUT) -> T:
        return super().wait(predicate, what, timeout)

    def count(self, key: ProblemKind | str) -> int:  # type: ignore[override]
        """A figure of the latest diagnostics; a ProblemKind: its problem.<kind> count."""
        return super().count(f"problem.{key.value}" if isinstance(key, ProblemKind) else key)

    def wait_count_above(self, key: str, before: int) -> int:  # type: ignore[override]
        return super().wait_count_above(key, before, TIMEOUT)

    def next_diagnostics(self) -> dict[str, str]:
        """A diagnostics message published after this call (so it reflects what happened before it)."""
        return self.fresh_diagnostics(TIMEOUT)

    # -- publishing ----------------------------------------------------------------------------------
    def wait_connected(self, streams: tuple[str, ...]) -> None:
        self.wait(lambda: all(self.image_pubs[s].get_subscription_count() for s in streams)
                  and all(p.get_subscription_count() for p in self.info_pubs)
                  and self.node.count_publishers(f"{self.namespace}/matches") > 0
                  and self.diagnostics is not None, "the node's topics and first /diagnostics")
        self.wait(lambda: self.params.wait_for_services(timeout_sec=0.0), "the node's parameter services")

    def now(self) -> int:
        return self.node.get_clock().now().nanoseconds

    def publish(self, images: dict[str, Image], K0: Optional[np.ndarray] = K, K1: Optional[np.ndarray] = K,
                stamp_ns: Optional[int] = None) -> int:
        """Publish camera_info (K None: not published; zeros allowed) and the given images, one stamp."""
        stamp_ns = self.now() if stamp_ns is None else stamp_ns
        stamp = ns_to_stamp(stamp_ns)
        for pub, k in zip(self.info_pubs, (K0, K1)):
            if k is not None:
                info = CameraInfo(k=np.asarray(k, np.float64).reshape(9).tolist())
                info.header.stamp = stamp
                pub.publish(info)
        for name, msg in images.items():
            msg.header.stamp = stamp
            msg.header.frame_id = f"camera{name[-1]}"
            self.image_pubs[name].publish(msg)
        return stamp_ns

    def set(self, **values: Any) -> list[Any]:  # type: ignore[override]
        return super().set(TIMEOUT, **values)

    def get(self, name: str) -> Any:  # type: ignore[override]
        return super().get(name, TIMEOUT)


def textured_pair(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Two overlapping crops of one noise texture (a 6 px shift)."""
    rng = np.random.default_rng(seed)
    big = rng.integers(0, 256, (HEIGHT // 4 + 4, WIDTH // 4 + 4, 3), dtype=np.uint8).repeat(4, 0).repeat(4, 1)
    return np.ascontiguousarray(big[:HEIGHT, :WIDTH]), np.ascontiguousarray(big[6:HEIGHT + 6, 6:WIDTH + 6])


def rgb_images(image0: np.ndarray, image1: np.ndarray) -> dict[str, Image]:
    return {"image0": numpy_to_image(image0, "rgb8"), "image1": numpy_to_image(image1, "rgb8")}


# Test nodes see small images and report often; QUEUE keeps the depth-missing test short.
SMALL_NODE = ("-p", f"sync_queue_size:={QUEUE}", "-p", "resize_long_side:=160")


@contextlib.contextmanager
def running_node(spawn: Callable[..., Any], context: Any, name: str, streams: tuple[str, ...],
                 *params: str) -> Iterator[tuple[Peer, Any]]:
    """matcher_node in its own process (namespace unique to this run) and a Peer connected to it;
    on leaving, the node must stop cleanly on SIGINT."""
    namespace = f"/stfm_test_{os.getpid()}_{name}"
    peer = Peer(context, namespace)
    with matcher_node_process(spawn, namespace, ("-p", "diagnostics_period:=0.2", *params), peer,
                              lambda: peer.wait_connected(streams)) as process:
        yield peer, process


@pytest.fixture(scope="module")
def student(spawn, rclpy_context, lite_checkpoint):
    with running_node(spawn, rclpy_context, "student", ("image0", "image1"), *SMALL_NODE,
                      "-p", f"weights:={lite_checkpoint}", "-p", "match_threshold:=0.0",
                      "-p", "min_inliers:=5") as node:
        yield node


@pytest.fixture(scope="module")
def teacher(spawn, rclpy_context, lite_teacher_checkpoint):
    with running_node(spawn, rclpy_context, "teacher", ("image0", "image1", "depth0", "depth1"), *SMALL_NODE,
                      "-p", "mode:=teacher", "-p", f"weights:={lite_teacher_checkpoint}",
                      "-p", "match_threshold:=0.0") as node:
        yield node


def test_pair_gives_matches(student):
    peer, process = student
    image0, image1 = textured_pair()
    stamp = peer.publish(rgb_images(image0, image1))
    matches = peer.wait(lambda: peer.matches.get(stamp), "matches of the pair")
    assert matches.dtype.names == ("x0", "y0", "x1", "y1", "confidence")
    assert len(matches) > 0
    assert peer.match_frames[stamp] == "camera0"
    for name, size in (("x0", WIDTH), ("y0", HEIGHT), ("x1", WIDTH), ("y1", HEIGHT)):
        assert np.all((matches[name] >= 0) & (matches[name] < size)), name
    assert np.all(np.diff(matches["confidence"]) <= 0)  # strongest first
    # the pair counts as processed once its pose is done, which comes after its matches are published
    peer.wait_count_above("processed_total", 0)
    diagnostics = peer.next_diagnostics()
    assert int(diagnostics["processed_total"]) >= 1 and "lite_student.pt" in diagnostics["model"]
    assert float(diagnostics["last_latency_ms"]) > 0


def test_higher_threshold_gives_fewer_matches_on_the_next_pair(student):
    peer, _ = student
    image0, _ = textured_pair(seed=1)
    image1 = image0.copy()  # identical views: many mutual nearest neighbours even with random weights
    counts = []
    for threshold in (0.0, 0.3):
        assert peer.set(match_threshold=threshold)[0].successful
        stamp = peer.publish(rgb_images(image0, image1))
        counts.append(len(peer.wait(lambda s=stamp: peer.matches.get(s), f"matches at threshold {threshold}")))
    assert counts[1] < counts[0], counts
    assert peer.set(match_threshold=0.0)[0].successful


@pytest.mark.parametrize("name, value, words", [
    ("window_size", 4, "window_size"),
    ("match_threshold", 1.5, "match_threshold"),
    ("resize_long_side", 32, "resize_long_side"),
    ("mode", "teacher", "read-only"),
    ("device", "tpu", "device"),
    ("weights", "/nonexistent/model.pt", "not found"),
])
def test_invalid_parameters_are_rejected_with_a_reason(student, name, value, words):
    peer, _ = student
    before = peer.get(name)
    (result,) = peer.set(**{name: value})
    assert not result.successful and words in result.reason, result.reason
    assert peer.get(name) == before


def test_valid_window_size_is_accepted(student):
    peer, _ = student
    assert peer.set(window_size=7)[0].successful and peer.get("window_size") == 7
    stamp = peer.publish(rgb_images(*textured_pair(seed=2)))
    assert len(peer.wait(lambda: peer.matches.get(stamp), "matches with window 7")) > 0
    assert peer.set(window_size=5)[0].successful


def test_weights_reload_in_the_background(student, lite_checkpoint, tmp_path):
    peer, _ = student
    copy = tmp_path / "reloaded.pt"
    copy.write_bytes(lite_checkpoint.read_bytes())
    assert peer.set(weights=str(copy))[0].successful
    peer.wait(lambda: peer.diagnostics and "reloaded.pt" in peer.diagnostics["model"], "the reloaded model")
    stamp = peer.publish(rgb_images(*textured_pair()))
    peer.wait(lambda: peer.matches.get(stamp) is not None, "matches from the reloaded model")


def test_debug_image_is_drawn_while_subscribed(student):
    peer, _ = student
    drawn: list[Image] = []
    subscription = peer.node.create_subscription(Image, "debug_image", drawn.append, QoSProfile(depth=5))
    try:
        def published_and_drawn() -> bool:  # the node draws once it has seen our subscription
            if not drawn:
                peer.publish(rgb_images(*textured_pair()))
            return bool(drawn)

        peer.wait(published_and_drawn, "a debug image")
    finally:
        peer.node.destroy_subscription(subscription)
    assert (drawn[0].width, drawn[0].height, drawn[0].encoding) == (2 * WIDTH, HEIGHT, "rgb8")


def test_failed_reload_keeps_the_model_and_is_counted(student, tmp_path):
    peer, process = student
    garbage = tmp_path / "not_a_checkpoint.pt"
    garbage.write_bytes(b"this is not a checkpoint")
    model = peer.next_diagnostics()["model"]
    before = peer.count(ProblemKind.MODEL_LOAD_FAILED)
    assert peer.set(weights=str(garbage))[0].successful  # the file exists; reading it happens later
    peer.wait_count_above(f"problem.{ProblemKind.MODEL_LOAD_FAILED.value}", before)
    assert peer.diagnostics["model"] == model
    # Said in the log (last_error on /diagnostics may already hold a later pair's problem).
    peer.wait(lambda: "not_a_checkpoint.pt" in process.log(), "the failed reload in the node's log")
    stamp = peer.publish(rgb_images(*textured_pair()))
    peer.wait(lambda: peer.matches.get(stamp) is not None, "matches from the kept model")


def test_node_without_a_model_stays_up_and_says_so(spawn, rclpy_context, tmp_path):
    garbage = tmp_path / "broken.pt"
    garbage.write_bytes(b"\x00" * 64)
    with running_node(spawn, rclpy_context, "nomodel", ("image0", "image1"), *SMALL_NODE,
                      "-p", f"weights:={garbage}") as (peer, process):
        assert peer.level == DiagnosticStatus.ERROR and peer.summary.startswith("no model loaded")
        peer.publish(rgb_images(*textured_pair()))
        peer.wait_count_above(f"problem.{ProblemKind.MODEL_UNAVAILABLE.value}", 0)
        assert process.alive()


def modified(case: str) -> tuple[dict[str, Image], Optional[np.ndarray]]:
    """A pair with one bad input, and the K to publish with it."""
    images = rgb_images(*textured_pair(seed=3))
    bad = images["image0"]
    if case == "unsupported_encoding":
        bad.encoding = "yuv422"
    elif case == "step_too_small":
        bad.step = WIDTH * 3 - 2
    elif case == "data_too_short":
        bad.data = bytes(bad.data)[: len(bad.data) // 2]
    elif case == "zero_size":
        bad.height, bad.width, bad.step, bad.data = 0, 0, 0, b""
    elif case == "image_size_mismatch":
        images["image1"] = numpy_to_image(np.zeros((96, 128, 3), np.uint8) + 90, "rgb8")
    return images, np.zeros((3, 3)) if case == "camera_info_missing" else K


@pytest.mark.parametrize("kind, still_matches", [
    (ProblemKind.UNSUPPORTED_ENCODING, False),
    (ProblemKind.STEP_TOO_SMALL, False),
    (ProblemKind.DATA_TOO_SHORT, False),
    (ProblemKind.ZERO_SIZE, False),
    (ProblemKind.IMAGE_SIZE_MISMATCH, True),  # allowed: matched anyway
    (ProblemKind.CAMERA_INFO_MISSING, True),  # all-zero K: matches, but no pose
])
def test_bad_input_is_survived_and_counted(student, kind, still_matches):
    peer, process = student
    before = peer.count(kind)
    images, k = modified(kind.value)
    stamps: list[int] = []

    def published_and_counted() -> Optional[bool]:
        # Re-published until counted: camera_info has its own topic, so a pair may still meet the
        # previous (good) K if the zero one is not there yet.
        if peer.count(kind) > before:
            return True
        if not stamps or kind is ProblemKind.CAMERA_INFO_MISSING:
            stamps.append(peer.publish(images, K0=k, K1=k))
        return None

    peer.wait(published_and_counted, f"problem.{kind.value} > {before} on /diagnostics")
    if still_matches:
        peer.wait(lambda: any(s in peer.matches for s in stamps), "matches of the pair")
    if kind is ProblemKind.CAMERA_INFO_MISSING:
        assert not any(s in peer.poses for s in stamps)
    # Alive and well: the next good pair is matched.
    good = peer.publish(rgb_images(*textured_pair()))
    peer.wait(lambda: peer.matches.get(good) is not None, "matches of a good pair after the bad one")
    assert process.alive()


def test_flood_is_dropped_and_counted(student):
    peer, process = student
    dropped = int(peer.next_diagnostics()["dropped_total"])
    image0, image1 = textured_pair()
    start = peer.now()
    for i in range(60):  # far faster than it matches: ~1 ms apart, a pair takes tens of ms
        peer.publish(rgb_images(image0, image1), stamp_ns=start + i * 1_000_000)
    peer.wait_count_above("dropped_total", dropped)
    assert peer.next_diagnostics()["problem.dropped"] != "0"
    good = peer.publish(rgb_images(image0, image1))
    peer.wait(lambda: peer.matches.get(good) is not None, "matches after the flood")
    assert process.alive()


def teacher_images(depth0: Image, depth1: Image) -> dict[str, Image]:
    return {**rgb_images(*textured_pair(seed=4)), "depth0": depth0, "depth1": depth1}


def depth_msg(values: np.ndarray, encoding: str = "32FC1") -> Image:
    return numpy_to_image(values, encoding)


def test_teacher_matches_carry_depth_and_nonfinite_depth_is_counted(teacher):
    peer, process = teacher
    depth = np.full((HEIGHT, WIDTH), 2.0, np.float32)
    depth[:, :40] = np.nan
    depth[:10] = np.inf
    before = peer.count(ProblemKind.DEPTH_NONFINITE)
    mm = depth_msg(np.full((HEIGHT, WIDTH), 1500, np.uint16), "16UC1")
    stamp = peer.publish(teacher_images(depth_msg(depth), mm), K0=None, K1=None)
    matches = peer.wait(lambda: peer.matches.get(stamp), "teacher matches")
    assert matches.dtype.names[-1] == "depth0"
    x0, y0 = np.round(matches["x0"]).astype(int), np.round(matches["y0"]).astype(int)
    inside = (x0 >= 0) & (x0 < WIDTH) & (y0 >= 0) & (y0 < HEIGHT)
    expected = depth[y0[inside], x0[inside]]
    np.testing.assert_array_equal(matches["depth0"][inside], np.where(np.isfinite(expected), expected, 0))
    peer.wait_count_above(f"problem.{ProblemKind.DEPTH_NONFINITE.value}", before)
    # camera_info was never published to this node: matches came, the pose was skipped and counted.
    assert peer.next_diagnostics()[f"problem.{ProblemKind.CAMERA_INFO_MISSING.value}"] != "0"
    assert stamp not in peer.poses and process.alive()


def test_teacher_depth_size_mismatch_is_counted(teacher):
    peer, process = teacher
    before = peer.count(ProblemKind.DEPTH_SIZE_MISMATCH)
    small = depth_msg(np.full((HEIGHT // 2, WIDTH // 2), 2.0, np.float32))
    stamp = peer.publish(teacher_images(small, depth_msg(np.full((HEIGHT, WIDTH), 2.0, np.float32))))
    peer.wait_count_above(f"problem.{ProblemKind.DEPTH_SIZE_MISMATCH.value}", before)
    assert stamp not in peer.matches and process.alive()


def test_teacher_without_depth_is_counted(teacher):
    peer, process = teacher
    before = peer.count(ProblemKind.DEPTH_MISSING)
    for _ in range(QUEUE + 2):  # images only: they leave the sync queue without depth partners
        peer.publish(rgb_images(*textured_pair(seed=5)))
    peer.wait_count_above(f"problem.{ProblemKind.DEPTH_MISSING.value}", before)
    depth = depth_msg(np.full((HEIGHT, WIDTH), 2.0, np.float32))
    stamp = peer.publish(teacher_images(depth, depth_msg(np.full((HEIGHT, WIDTH), 2.0, np.float32))))
    peer.wait(lambda: peer.matches.get(stamp) is not None, "matches once depth is back")
    assert process.alive()


def test_rendered_pair_with_known_pose(spawn, rclpy_context, rendered_pair, embedded_student, stated_pose_error):
    """Through the node with its default (embedded) weights: matches and a pose within the stated error."""
    pair = rendered_pair
    # reliable inputs: best-effort Fast DDS drops fragmented 320x240 images under load (see README)
    with running_node(spawn, rclpy_context, "accuracy", ("image0", "image1"), "-p", "qos:=reliable") as (peer, _):
        images = {"image0": numpy_to_image(pair.image0, "rgb8"), "image1": numpy_to_image(pair.image1, "rgb8")}
        # A first pair makes sure camera_info (its own topic, no ordering with the images) has arrived.
        first = peer.publish(images, K0=pair.K0, K1=pair.K1)
        peer.wait(lambda: peer.matches.get(first), "matches of the first rendered pair")
        stamp = peer.publish(images, K0=pair.K0, K1=pair.K1)
        matches = peer.wait(lambda: peer.matches.get(stamp), "matches of the rendered pair")
        pose = peer.wait(lambda: peer.poses.get(stamp), "relative_pose of the rendered pair")
    assert len(matches) >= 50
    R_1in0, t_1in0, covariance = msg_to_pose(pose)
    T_1in0 = se3_inverse(pair.T_0to1)
    assert rotation_angle_deg(R_1in0.T @ T_1in0[:3, :3]) <= stated_pose_error.rotation_deg
    assert angle_between_deg(t_1in0, T_1in0[:3, 3]) <= stated_pose_error.translation_direction_deg
    assert np.isclose(np.linalg.norm(t_1in0), 1.0) and magnitude_unknown(covariance, t_1in0)
