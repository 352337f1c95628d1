"""stfm-replay --frontend: a rendered RGB-D sequence in a real rosbags bag, the node's front end
(SIFT matches: no trained weights needed) on it, tracks / odometry / keyframe_pose out, and the
trajectory error against the bag's ground truth. Also the parameter checks the replay shares
with the node. test_ros_frontend.py reuses the sequence helpers for the live node.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Optional, Sequence

import cv2
import numpy as np
import pytest
import torch
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Writer
from sensor_msgs.msg import PointField

from stfm_core.data.sequence import StereoFrame, render_sequence
from stfm_core.errors import InputError
from stfm_core.frontend import FrontEndConfig
from stfm_core.frontend.motion import backproject, project
from stfm_core.geometry import se3_inverse
from stfm_core.matchers import MATCHER_NAMES
from stfm_ros.bag_io import OUTPUT_BAG_VERSION, OUTPUT_TYPESTORE, ReplayError, Topics, canonical_cdr
from stfm_ros.bag_render import camera_info_msg, depth_image, pose_stamped_msg
from stfm_ros.conversions import msg_to_pose, numpy_to_image, pointcloud2_to_structured, stamp_to_ns
from stfm_ros.frames import R_BODY_OPTICAL
from stfm_ros.parameters import FRONTEND_PARAMETERS, FRONTEND_PREFIX, RGB_MATCHER_NAMES, SPECS
from stfm_ros.replay import ReplayOptions, main, replay, replay_config

SEED, FRAMES, SIZE, FPS = 7, 8, (320, 240), 10.0  # seed 7: texture enough for SIFT at 320x240
BLANK_AFTER, BLANKS = 4, 2  # uniform frames after frame 4: nothing to match, tracking is LOST
START_NS = 1_700_000_000 * 1_000_000_000
FRAME_ID = "cam_optical_frame"
TOPICS = {"image": "/cam/image_raw", "camera_info": "/cam/camera_info", "depth": "/cam/depth", "gt": "/gt/cam_pose"}
# 320x240 images move few pixels per frame: parallax thresholds scaled down (FrontEndConfig is tuned for 640x480).
FRONTEND_PARAMS = {"frontend_min_parallax_px": 4.0, "frontend_keyframe_max_parallax_px": 10.0}
REPLAY_ARGS = ["--frontend", "--weights", "sift", "--threads", "1", "--image", TOPICS["image"],
               "--camera-info", TOPICS["camera_info"], "-q",
               *(a for name, value in FRONTEND_PARAMS.items() for a in ("-p", f"{name}={value}"))]


@dataclass(frozen=True)
class FrameInput:
    """One frame as published: image (H, W, 3) uint8, depth (H, W) float32 m, K, and the ground
    truth camera-to-world pose (None for a blank frame)."""

    stamp_ns: int
    image: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_world_camera: Optional[np.ndarray]


def render_frames() -> list[StereoFrame]:
    return render_sequence(SEED, FRAMES, size=SIZE, fps=FPS)


def sequence_inputs(frames: Sequence[StereoFrame]) -> list[FrameInput]:
    """The rendered left camera, with BLANKS uniform frames between frame BLANK_AFTER and the next."""
    def stamp(t: float) -> int:
        return START_NS + int(round(t * 1e9))

    inputs = []
    for i, f in enumerate(frames):
        inputs.append(FrameInput(stamp(f.stamp_s), f.left, f.left_depth, f.K, f.T_world_left))
        if i == BLANK_AFTER:
            for j in range(1, BLANKS + 1):
                t = f.stamp_s + j / (FPS * (BLANKS + 1))
                inputs.append(FrameInput(stamp(t), np.full_like(f.left, 120 + j), np.zeros_like(f.left_depth), f.K,
                                         None))
    return inputs


def frame_messages(f: FrameInput) -> dict[str, Any]:
    """The rclpy messages of one frame by TOPICS key (gt only where the frame has ground truth)."""
    h, w = f.image.shape[:2]
    messages = {"camera_info": camera_info_msg(f.K, w, h, f.stamp_ns, FRAME_ID, 0.0),
                "depth": depth_image(f.depth, "32FC1", f.stamp_ns, FRAME_ID),
                "image": numpy_to_image(f.image, "rgb8", f.stamp_ns, FRAME_ID)}
    if f.T_world_camera is not None:
        messages["gt"] = pose_stamped_msg(f.T_world_camera, f.stamp_ns)
    return messages


def write_bag(path: Path, inputs: Sequence[FrameInput], edit: Optional[Any] = None) -> Path:
    """A bag of the frames, recorded 100 ms apart whatever their stamps: camera_info and ground
    truth 20 ms before each frame's depth and image (as bag_render records them).
    edit(index, messages) may alter a frame's messages first."""
    with Writer(path, version=OUTPUT_BAG_VERSION) as writer:
        types = {"image": "sensor_msgs/msg/Image", "depth": "sensor_msgs/msg/Image",
                 "camera_info": "sensor_msgs/msg/CameraInfo", "gt": "geometry_msgs/msg/PoseStamped"}
        conns = {key: writer.add_connection(TOPICS[key], msgtype, typestore=OUTPUT_TYPESTORE)
                 for key, msgtype in types.items()}
        for index, f in enumerate(inputs):
            messages = frame_messages(f)
            if edit is not None:
                edit(index, messages)
            for key in ("camera_info", "gt", "depth", "image"):
                if key in messages:
                    timestamp = START_NS + index * 100_000_000 - (20_000_000 if key in ("camera_info", "gt") else 0)
                    writer.write(conns[key], timestamp, canonical_cdr(serialize_message(messages[key]), types[key]))
    return path


def read_topics(bag: Path) -> dict[str, list[tuple[bytes, Any]]]:
    """topic -> [(raw, deserialised)] in bag order."""
    found: dict[str, list[tuple[bytes, Any]]] = {}
    with AnyReader([bag]) as reader:
        for conn, _, raw in reader.messages():
            found.setdefault(conn.topic, []).append((bytes(raw), reader.deserialize(raw, conn.msgtype)))
    return found


def track_id_errors(inputs: Sequence[FrameInput], clouds: Sequence[np.ndarray]) -> np.ndarray:
    """Pixel distance between each track observation and where the ground truth puts the point of
    the track's first observation (that frame's depth and pose). A track id that jumped to another
    point has a large error."""
    first: dict[int, np.ndarray] = {}
    errors = []
    for f, cloud in zip(inputs, clouds):
        for track_id, u, v in zip(cloud["id"].tolist(), cloud["u"], cloud["v"]):
            if track_id not in first:
                xi, yi = int(round(u)), int(round(v))
                X = backproject(np.array([[u, v]], np.float64), np.array([float(f.depth[yi, xi])]), f.K)[0]
                first[track_id] = f.T_world_camera[:3, :3] @ X + f.T_world_camera[:3, 3]
                continue
            T_c_w = se3_inverse(f.T_world_camera)
            X_c = T_c_w[:3, :3] @ first[track_id] + T_c_w[:3, 3]
            errors.append(np.linalg.norm(project(X_c[None], f.K)[0] - [u, v]))
    return np.asarray(errors)


@pytest.fixture(scope="module")
def inputs() -> list[FrameInput]:
    return sequence_inputs(render_frames())


@pytest.fixture(scope="module")
def bag(inputs, tmp_path_factory) -> Path:
    return write_bag(tmp_path_factory.mktemp("frontend") / "sequence", inputs)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    threads = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(1)  # two shared cores; what the node process gets too (threads:=1)
    cv2.setNumThreads(1)
    yield
    torch.set_num_threads(threads[0])
    cv2.setNumThreads(threads[1])


def trajectory_figures(summary: str) -> tuple[float, float]:
    """(APE RMSE in m, ground-truth path length in m) from the summary line."""
    match = re.search(r"APE RMSE ([0-9.]+) m.* of a ([0-9.]+) m path", summary)
    assert match, summary
    return float(match[1]), float(match[2])


# ------------------------------------------------------------------------------------------- output


def test_metric_replay_writes_tracks_odometry_and_keyframe_poses(inputs, bag, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([str(bag), str(out), *REPLAY_ARGS, "--depth", TOPICS["depth"], "--gt-pose0", TOPICS["gt"]]) == 0
    summary = capsys.readouterr().out
    assert f"{len(inputs)} frames tracked by the front end (SIFT (OpenCV))" in summary
    assert f"LOST {BLANKS}" in summary and "metric, not aligned" in summary, summary
    assert f"{BLANKS} frames had no ground truth sample" in summary  # the blank frames have none
    ape, path = trajectory_figures(summary)
    assert path > 0.1 and ape < 0.01, summary  # metres, SIFT on noisy renders with depth

    written = read_topics(out)
    assert set(written) == {"/tracks", "/odometry", "/keyframe_pose"}
    assert all(len(written[t]) == len(inputs) for t in written)
    clouds = [pointcloud2_to_structured(m) for _, m in written["/tracks"]]
    assert clouds[0].dtype.names == ("id", "u", "v", "x", "y", "confidence") and clouds[0]["id"].dtype == np.uint32
    assert written["/tracks"][0][1].fields[0].datatype == PointField.UINT32
    lost = [i for i, f in enumerate(inputs) if f.T_world_camera is None]
    assert all(len(clouds[i]) == 0 for i in lost)
    assert all(len(c) > 50 for i, c in enumerate(clouds) if i > 0 and i not in lost)
    # The same track ids before and after the gap, each still on its world point.
    assert len(set(clouds[lost[0] - 1]["id"]) & set(clouds[lost[-1] + 1]["id"])) > 50
    seen = [i for i, f in enumerate(inputs) if f.T_world_camera is not None]
    errors = track_id_errors([inputs[i] for i in seen], [clouds[i] for i in seen])
    assert len(errors) > 500 and np.median(errors) < 1.0 and np.percentile(errors, 95) < 3.0

    odometry = [m for _, m in written["/odometry"]]
    assert all(m.header.frame_id == "stfm_odom" and m.child_frame_id == FRAME_ID for m in odometry)
    assert [stamp_to_ns(m.header.stamp) for m in odometry] == [f.stamp_ns for f in inputs]
    first = inputs[0].T_world_camera
    for f, m in zip(inputs, odometry):
        p = m.pose.pose.position
        covariance = np.asarray(m.pose.covariance).reshape(6, 6)
        if f.T_world_camera is None:
            # LOST: the pose is held and unknown (1e6, rotated into the parent's axes: up to rounding)
            assert np.all(np.diag(covariance) >= 1e6 * (1 - 1e-12)), np.diag(covariance) - 1e6
            continue
        gt = R_BODY_OPTICAL @ (se3_inverse(first) @ f.T_world_camera)[:3, 3]  # odom: REP 103 axes
        assert np.linalg.norm([p.x - gt[0], p.y - gt[1], p.z - gt[2]]) < 0.01
        assert np.all(np.diag(covariance)[:3] < 1e-3)
    keyframe_poses = [m for _, m in written["/keyframe_pose"]]
    assert all(m.header.frame_id == "stfm_keyframe" for m in keyframe_poses)
    # Frame 1 is tracked against frame 0, the first keyframe and the world: both poses agree.
    R, t, _ = msg_to_pose(keyframe_poses[1])
    p = odometry[1].pose.pose.position
    np.testing.assert_allclose(R_BODY_OPTICAL @ t, [p.x, p.y, p.z], atol=1e-12)


def test_without_depth_the_trajectory_is_scale_free_and_sim3_aligned(bag, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([str(bag), str(out), *REPLAY_ARGS, "--gt-pose0", TOPICS["gt"]]) == 0
    summary = capsys.readouterr().out
    assert "scale-free, sim3-aligned" in summary and "scale-free at the end" in summary, summary
    ape, path = trajectory_figures(summary)
    assert ape < 0.1 * path, summary


def test_time_going_back_restarts_the_front_end_and_only_the_first_run_is_scored(inputs, tmp_path, capsys):
    good = [f for f in inputs if f.T_world_camera is not None][:4]
    bag = write_bag(tmp_path / "looped", good + good)  # a bag recorded twice in a row (e.g. `--loop`)
    assert main([str(bag), str(tmp_path / "out"), *REPLAY_ARGS, "--gt-pose0", TOPICS["gt"]]) == 0
    summary = capsys.readouterr().out
    assert "8 frames tracked" in summary and "1 reset(s) (time went back)" in summary, summary
    assert "trajectory of 4 frames" in summary
    odometry = [m for _, m in read_topics(tmp_path / "out")["/odometry"]]
    np.testing.assert_array_equal([odometry[4].pose.pose.position.x, odometry[4].pose.pose.position.y], 0.0)


def test_bad_frames_in_a_bag_are_skipped_and_counted(inputs, tmp_path):
    def edit(index: int, messages: dict[str, Any]) -> None:
        if index == 1:
            messages["image"].encoding = "yuv422"
        if index == 2:
            messages["camera_info"].k = [0.0] * 9
        if index == 3:
            messages["depth"] = depth_image(np.ones((12, 16), np.float32), "32FC1", inputs[3].stamp_ns, FRAME_ID)

    bag = write_bag(tmp_path / "damaged", inputs[:6], edit)
    summary = replay(ReplayOptions(
        bag, tmp_path / "out",
        Topics(image=TOPICS["image"], camera_info=TOPICS["camera_info"], depth=TOPICS["depth"]),
        replay_config("frontend", "sift", overrides=FRONTEND_PARAMS, frontend_depth=True), frontend=True,
        progress=False))
    assert summary.skipped_frames == {"unsupported_encoding": 1, "camera_info_missing": 1, "depth_size_mismatch": 1}
    assert summary.frames == 3
    assert "skipped frames: unsupported_encoding x1, camera_info_missing x1, depth_size_mismatch x1" in \
        "\n".join(summary.lines())


@pytest.mark.parametrize("weights, median_matches", [("sift", 100), ("orb", 50)])  # ORB finds 85 here
def test_classical_weights_match_pairs_too(weights, median_matches, bag, tmp_path, capsys):
    """weights `sift` / `orb` (names of stfm_core.matchers) outside the front end: consecutive
    frames through the pair pipeline."""
    out = tmp_path / "out"
    assert main([str(bag), str(out), "--sequence", "--weights", weights, "--image0", TOPICS["image"],
                 "--camera-info0", TOPICS["camera_info"], "-q"]) == 0
    assert "consecutive frames of image0 matched" in capsys.readouterr().out
    clouds = [pointcloud2_to_structured(m) for _, m in read_topics(out)["/matches"]]
    assert len(clouds) == FRAMES + BLANKS - 1 and np.median([len(c) for c in clouds]) > median_matches


# ---------------------------------------------------------------------------------------- arguments


def run(argv: list[str], capsys) -> tuple[int, str]:
    code = main(argv)
    return code, capsys.readouterr().err


@pytest.mark.parametrize("args, words", [
    (["--frontend", "--image", TOPICS["image"]], ["--frontend needs --image and --camera-info"]),
    ([*REPLAY_ARGS, "--image0", TOPICS["image"]], ["--image0 does not apply"]),
    ([*REPLAY_ARGS, "--sequence"], ["--sequence does not apply"]),
    ([*REPLAY_ARGS, "--mode", "student"], ["--mode does not apply with --frontend"]),
    (["--image", TOPICS["image"], "--camera-info", TOPICS["camera_info"]],
     ["--image, --camera-info go with --frontend"]),
    ([*REPLAY_ARGS, "--gt-tf", "a", "b"], ["--gt-tf takes 1"]),
    ([*REPLAY_ARGS, "--image", "/nope"], ["/nope", "not in the bag"]),
    ([*REPLAY_ARGS, "-p", "frontend_min_matches=3"], ["frontend_min_matches must be in 5..100000"]),
    ([*REPLAY_ARGS, "-p", "frontend_same_point_px=5.0"], ["same_point_px must not exceed carry_radius_px"]),
    ([*REPLAY_ARGS, "--threads", "-1"], ["threads must be in 0..256"]),
    ([*REPLAY_ARGS, "-p", "frontend_depth=true"], ["does not apply to a replay"]),
    ([a if a != "sift" else "superglue" for a in REPLAY_ARGS],
     ["weights file not found: superglue", "nor is it a matcher name", ", ".join(MATCHER_NAMES)]),
])
def test_bad_arguments_give_one_error_and_exit_2(args, words, bag, tmp_path, capsys):
    code, err = run([str(bag), str(tmp_path / "out"), *args], capsys)
    assert code == 2 and err.startswith("stfm-replay: error:") and len(err.strip().splitlines()) == 1, err
    assert all(w in err for w in words), err
    assert not (tmp_path / "out").exists()


def test_a_params_file_is_checked_as_the_node_checks_it(bag, tmp_path, capsys):
    params = tmp_path / "params.yaml"
    params.write_text("/**:\n  ros__parameters:\n    frontend_min_matches: 3\n    qos: reliable\n")
    code, err = run([str(bag), str(tmp_path / "out"), *REPLAY_ARGS, "--params-file", str(params)], capsys)
    assert code == 2 and "frontend_min_matches must be in 5..100000, got 3" in err, err


def test_a_teacher_checkpoint_cannot_run_the_front_end(bag, lite_teacher_checkpoint, tmp_path, capsys):
    args = [a if a != "sift" else str(lite_teacher_checkpoint) for a in REPLAY_ARGS]
    code, err = run([str(bag), str(tmp_path / "out"), *args], capsys)
    assert code == 2 and "holds a teacher (RGB-D) model but mode is frontend" in err, err


# --------------------------------------------------------------------------------------- parameters


@pytest.mark.parametrize("weights", RGB_MATCHER_NAMES)
def test_an_rgb_matcher_cannot_run_teacher_mode(weights):
    with pytest.raises(ReplayError, match=f"weights `{weights}` matches RGB images only; mode teacher"):
        replay_config("teacher", weights)


def test_frontend_parameters_mirror_frontend_config():
    defaults = FrontEndConfig()
    assert {spec.name for spec in FRONTEND_PARAMETERS} == {FRONTEND_PREFIX + f.name for f in fields(FrontEndConfig)}
    for f in fields(FrontEndConfig):
        spec = SPECS[FRONTEND_PREFIX + f.name]
        assert spec.default == getattr(defaults, f.name) and type(spec.default) is type(getattr(defaults, f.name))
        assert spec.check(spec.default) == spec.default and spec.description.startswith("frontend")
    config = replay_config("frontend", "sift", overrides={"frontend_min_inliers": "50", "threads": 1})
    assert config.frontend == FrontEndConfig(min_inliers=50) and config.threads == 1 and config.is_frontend


@pytest.mark.parametrize("name, value, expected", [
    ("match_threshold", "0.3", 0.3), ("match_threshold", 1, 1.0), ("window_size", 7, 7),
    ("publish_debug_image", "false", False), ("mode", "frontend", "frontend"), ("threads", "2", 2),
])
def test_param_spec_check_parses_and_accepts(name, value, expected):
    checked = SPECS[name].check(value)
    assert checked == expected and type(checked) is type(expected)


@pytest.mark.parametrize("name, value, words", [
    ("window_size", 4, "in 3..9 in steps of 2"), ("window_size", True, "takes a int"),
    ("match_threshold", "high", "takes a float"), ("match_threshold", 1.5, "in 0..1"),
    ("mode", "stereo", "one of student, teacher, frontend"), ("threads", 2.0, "takes a int"),
])
def test_param_spec_check_rejects_like_ros(name, value, words):
    with pytest.raises(InputError, match=words):
        SPECS[name].check(value)
