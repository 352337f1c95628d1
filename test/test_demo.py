"""The main job's parts: the bag player over DDS, the choice of weights, and a small end-to-end run.

`make demo` itself (20 frames at 320x240) takes about a minute; here it runs on 3 frames at 96x72.
"""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Writer

from stfm_core.data.sequence import render_sequence
from stfm_ros.bag_io import canonical_cdr
from stfm_ros.bag_render import SAMPLE, write_frames
from stfm_ros.demo import WeightsChoice, choose_weights

REPO = Path(__file__).resolve().parents[1]
FPS = 4.0


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("demo") / "sample"
    with Writer(path, version=9) as writer:
        write_frames(writer, render_sequence(seed=5, n_frames=3, size=(96, 72), fps=FPS), "32FC1")
    return path


def recorded(bag: Path, topic: str) -> list[bytes]:
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [bytes(raw) for _, _, raw in reader.messages(connections=conns)]


def test_player_publishes_the_recorded_messages_at_the_recorded_rate(bag, rclpy_context, spawn):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile
    from sensor_msgs.msg import CameraInfo, Image

    node = rclpy.create_node("stfm_test_player_listener", context=rclpy_context)
    received: dict[str, list[tuple[float, bytes]]] = {SAMPLE.image[0]: [], SAMPLE.camera_info[0]: []}
    for topic, cls in ((SAMPLE.image[0], Image), (SAMPLE.camera_info[0], CameraInfo)):
        node.create_subscription(cls, topic, lambda raw, t=topic: received[t].append((time.monotonic(), raw)),
                                 QoSProfile(depth=50), raw=True)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        player = spawn([sys.executable, "-m", "stfm_ros.demo", "play", str(bag), "--topic", SAMPLE.image[0],
                        "--topic", SAMPLE.camera_info[0]])
        assert player.popen.wait(timeout=90) == 0, player.log()
        deadline = time.monotonic() + 10
        while len(received[SAMPLE.image[0]]) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        executor.shutdown(timeout_sec=5)
        node.destroy_node()
    for topic, cls in ((SAMPLE.image[0], "sensor_msgs/msg/Image"),
                       (SAMPLE.camera_info[0], "sensor_msgs/msg/CameraInfo")):
        # the recorded bytes, in order (DDS pads a payload to a multiple of 4 bytes: canonical_cdr drops that)
        assert [canonical_cdr(raw, cls) for _, raw in received[topic]] == recorded(bag, topic), topic
    # Paced by the player's own clock: 3 frames at 4 fps are 0.5 s apart end to end. (The listener's
    # arrival times are not the measure: on a loaded machine its executor can take two callbacks at once.)
    paced = re.search(r"published 6 messages on 2 topics in ([0-9.]+) s", player.log())
    assert paced is not None, player.log()
    assert float(paced.group(1)) >= 0.8 * 2 / FPS


def test_player_refuses_a_missing_topic(bag):
    result = subprocess.run([sys.executable, "-m", "stfm_ros.demo", "play", str(bag), "--topic", "/nope"],
                            capture_output=True, text=True, timeout=60, cwd=REPO)
    assert result.returncode == 2 and "/nope" in result.stderr


def test_explicit_weights_decide_the_mode(lite_teacher_checkpoint, lite_checkpoint):
    def mode_and_weights(explicit):
        choice = choose_weights(explicit)
        return choice.mode, choice.weights

    assert mode_and_weights(str(lite_teacher_checkpoint)) == ("teacher", str(lite_teacher_checkpoint))
    assert mode_and_weights(str(lite_checkpoint)) == ("student", str(lite_checkpoint))
    assert mode_and_weights("sift") == ("student", "sift")
    assert choose_weights(None) == WeightsChoice("student", "", "embedded student (RGB)")


def test_demo_end_to_end_on_a_small_sequence(lite_checkpoint, tmp_path):
    """The main job, small: render, node + player over DDS, replay, agreement, pictures."""
    out = tmp_path / "demo"
    result = subprocess.run(
        [sys.executable, "-m", "stfm_ros.demo", "--out", str(out), "--frames", "3", "--size", "96x72",
         "--fps", str(FPS), "--weights", str(lite_checkpoint), "-p", "match_threshold=0.0", "-p", "min_inliers=5",
         "-p", "resize_long_side=96", "--timeout", "60"],
        capture_output=True, text=True, timeout=300, cwd=REPO)  # it picks its own ROS_DOMAIN_ID
    assert result.returncode == 0, result.stdout + result.stderr
    text = result.stdout
    assert "[4/4]" in text and "the two agree" in text and "3 image0/image1 pairs matched" in text
    assert (out / "matches.png").stat().st_size > 10_000 and (out / "pairs.png").stat().st_size > 10_000
