"""stfm-replay: real rosbags bags (sqlite3 and mcap) in, the node's messages out.

Untrained lite checkpoints (real loading path, matches without meaning) on a 4-frame 160x120
rendered sequence; match_threshold 0 so that random weights still give matches. The live-node
comparison runs matcher_node in its own process over DDS.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import sys
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import pytest
import torch
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag2 import Writer

from stfm_core import Matcher
from stfm_core.data.sequence import StereoFrame, render_sequence
from stfm_core.evaluation.trajectory import PoseAccuracy
from stfm_core.geometry import se3_inverse
from stfm_core.matcher import WEIGHTS_DIR
from stfm_core.pose import UNOBSERVED_VARIANCE, magnitude_unknown
from stfm_ros.bag_io import OUTPUT_BAG_VERSION, STORAGES, Topics, atomic_output, canonical_cdr
from stfm_ros.bag_render import SAMPLE, START_S, camera_info_msg, write_frames
from stfm_ros.conversions import msg_to_pose, numpy_to_image, pointcloud2_to_structured, stamp_to_ns
from stfm_ros.ground_truth import ground_truth_T_0to1, read_ground_truth
from stfm_ros.messages import match_points
from stfm_ros.pipeline import MatchingPipeline, PairMessages
from stfm_ros.replay import ReplayOptions, main, replay, replay_config

FRAMES, SIZE, FPS = 4, (160, 120), 2.0
PARAMS = {"match_threshold": "0.0", "min_inliers": "5", "resize_long_side": "160"}
STEREO_ARGS = ["--image0", SAMPLE.image[0], "--image1", SAMPLE.image[1],
               "--camera-info0", SAMPLE.camera_info[0], "--camera-info1", SAMPLE.camera_info[1]]
PARAM_ARGS = [a for name, value in PARAMS.items() for a in ("-p", f"{name}={value}")]


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # two shared cores; also what the node process gets (OMP_NUM_THREADS=1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def frames() -> list[StereoFrame]:
    return render_sequence(seed=3, n_frames=FRAMES, size=SIZE, fps=FPS)


def write_bag(path: Path, frames: list[StereoFrame], storage: str = "sqlite3", depth_encoding: str = "32FC1",
              version: int = OUTPUT_BAG_VERSION) -> Path:
    with Writer(path, version=version, storage_plugin=STORAGES[storage]) as writer:
        write_frames(writer, frames, depth_encoding)
    return path


def rewrite_bag(src: Path, dst: Path, alter: Callable[[str, int, bytes], Optional[bytes]]) -> Path:
    """Copy a bag message by message; alter(topic, index within topic, raw) -> new raw (None: drop)."""
    seen: dict[str, int] = {}
    with AnyReader([src]) as reader, Writer(dst, version=OUTPUT_BAG_VERSION) as writer:
        out = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=reader.typestore) for c in reader.connections}
        for conn, timestamp, raw in reader.messages():
            index = seen[conn.topic] = seen.get(conn.topic, -1) + 1
            new = alter(conn.topic, index, bytes(raw))
            if new is not None:
                writer.write(out[conn.id], timestamp, new)
    return dst


@pytest.fixture(scope="module")
def sqlite_bag(frames, tmp_path_factory) -> Path:
    return write_bag(tmp_path_factory.mktemp("bags") / "sample", frames)


def read_topics(bag: Path) -> dict[str, list[tuple[int, bytes, object]]]:
    """topic -> [(bag timestamp, raw, deserialised message)] of a bag."""
    found: dict[str, list[tuple[int, bytes, object]]] = {}
    with AnyReader([bag]) as reader:
        for conn, timestamp, raw in reader.messages():
            found.setdefault(conn.topic, []).append((timestamp, bytes(raw), reader.deserialize(raw, conn.msgtype)))
    return found


def stamp_of(i: int) -> int:
    return START_S * 1_000_000_000 + int(round(i / FPS * 1e9))


def direct_results(frames: list[StereoFrame], checkpoint: Path) -> list:
    """The pipeline on rclpy messages built from the frames, without any bag."""
    pipeline = MatchingPipeline(Matcher.from_pretrained(checkpoint), replay_config(overrides=PARAMS).pipeline)
    results = []
    for i, f in enumerate(frames):
        h, w = f.left.shape[:2]
        results.append(pipeline.process(PairMessages(
            image0=numpy_to_image(f.left, "rgb8", stamp_of(i), SAMPLE.frame_id[0]),
            image1=numpy_to_image(f.right, "rgb8", stamp_of(i), SAMPLE.frame_id[1]),
            camera_info0=camera_info_msg(f.K, w, h, stamp_of(i), SAMPLE.frame_id[0], 0.0),
            camera_info1=camera_info_msg(f.K, w, h, stamp_of(i), SAMPLE.frame_id[1],
                                         -f.K[0, 0] * f.T_left_right[0, 3]))))
    return results


# --------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_round_trip_gives_the_pipelines_matches_and_poses(storage, frames, lite_checkpoint, tmp_path, capsys):
    bag = write_bag(tmp_path / "in", frames, storage)
    out = tmp_path / "out"
    assert main([str(bag), str(out), *STEREO_ARGS, "--weights", str(lite_checkpoint), *PARAM_ARGS,
                 "--copy-inputs", "-q"]) == 0
    assert f"{FRAMES} image0/image1 pairs matched" in capsys.readouterr().out
    assert any(p.suffix == (".mcap" if storage == "mcap" else ".db3") for p in out.iterdir())

    written, given = read_topics(out), read_topics(bag)
    expected = direct_results(frames, lite_checkpoint)
    assert [stamp_to_ns(m.header.stamp) for _, _, m in written["/matches"]] == [stamp_of(i) for i in range(FRAMES)]
    for (_, _, cloud), result in zip(written["/matches"], expected):
        assert cloud.header.frame_id == SAMPLE.frame_id[0]
        got = pointcloud2_to_structured(cloud)
        assert len(got) > 0 and got.dtype.names == ("x0", "y0", "x1", "y1", "confidence")
        np.testing.assert_array_equal(got, match_points(result))
    with_pose = [r for r in expected if r.pose is not None]
    assert len(with_pose) > 0 and len(written["/relative_pose"]) == len(with_pose)
    for (_, _, pose), result in zip(written["/relative_pose"], with_pose):
        R, t, covariance = msg_to_pose(pose)
        np.testing.assert_allclose(R, result.pose.T_1in0[:3, :3], atol=1e-12)
        np.testing.assert_allclose(t, result.pose.T_1in0[:3, 3], atol=1e-12)
        assert magnitude_unknown(covariance, t)  # student: unit translation, magnitude unknown
    for topic in (*SAMPLE.image, *SAMPLE.camera_info):  # --copy-inputs: as recorded, at the same times
        assert [(ts, raw) for ts, raw, _ in written[topic]] == [(ts, raw) for ts, raw, _ in given[topic]]
    assert SAMPLE.depth[0] not in written  # not an input of a student replay


def test_teacher_replay_reads_16uc1_depth_and_gives_metric_poses(frames, lite_teacher_checkpoint, tmp_path, capsys):
    bag = write_bag(tmp_path / "in", frames[:2], depth_encoding="16UC1")
    out = tmp_path / "out"
    assert main([str(bag), str(out), *STEREO_ARGS, "--depth0", SAMPLE.depth[0], "--depth1", SAMPLE.depth[1],
                 "--mode", "teacher", "--weights", str(lite_teacher_checkpoint), *PARAM_ARGS, "-q"]) == 0
    assert "metric translation" in capsys.readouterr().out
    written = read_topics(out)
    cloud = pointcloud2_to_structured(written["/matches"][0][2])
    assert cloud.dtype.names[-1] == "depth0"
    depth_mm = np.round(frames[0].left_depth * 1000) / 1000  # what 16UC1 keeps
    x, y = np.round(cloud["x0"]).astype(int), np.round(cloud["y0"]).astype(int)
    np.testing.assert_allclose(cloud["depth0"], depth_mm[y, x], atol=1e-6)
    poses = written["/relative_pose"]
    assert len(poses) >= 1
    for _, _, pose in poses:
        assert msg_to_pose(pose)[2][0, 0] < UNOBSERVED_VARIANCE  # metres, not a unit direction


def test_sequence_mode_pairs_consecutive_frames_and_reports_auc(sqlite_bag, lite_checkpoint, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([str(sqlite_bag), str(out), "--sequence", "--image0", SAMPLE.image[0], "--camera-info0",
                 SAMPLE.camera_info[0], "--gt-tf", SAMPLE.frame_id[0], "--weights", str(lite_checkpoint),
                 *PARAM_ARGS, "-q"]) == 0
    summary = capsys.readouterr().out
    assert f"{FRAMES - 1} consecutive frames of image0 matched" in summary
    assert "pose AUC@5/10/20 = " in summary and f"over {FRAMES - 1} pairs" in summary
    written = read_topics(out)
    # A pair is stamped with its first frame (image0) and written when its second frame arrives.
    assert [stamp_to_ns(m.header.stamp) for _, _, m in written["/matches"]] == [stamp_of(i) for i in range(FRAMES - 1)]
    assert [ts for ts, _, _ in written["/matches"]] == [stamp_of(i) for i in range(1, FRAMES)]


def test_ground_truth_from_pose_topics_and_from_tf_is_the_renderers(frames, sqlite_bag):
    by_pose = read_ground_truth(sqlite_bag, Topics(image0=SAMPLE.image[0], gt_pose0=SAMPLE.gt_pose[0],
                                                   gt_pose1=SAMPLE.gt_pose[1]), tolerance_ns=1_000_000)
    by_tf = read_ground_truth(sqlite_bag, Topics(image0=SAMPLE.image[0], gt_tf=SAMPLE.frame_id),
                              tolerance_ns=1_000_000)
    for gt in (by_pose, by_tf):
        stereo = ground_truth_T_0to1(gt, (0, 1), (stamp_of(1), stamp_of(1)))
        np.testing.assert_allclose(stereo, se3_inverse(frames[1].T_left_right), atol=1e-9)
        motion = ground_truth_T_0to1(gt, (0, 0), (stamp_of(0), stamp_of(2)))
        np.testing.assert_allclose(motion, se3_inverse(frames[2].T_world_left) @ frames[0].T_world_left, atol=1e-9)
        assert ground_truth_T_0to1(gt, (0, 1), (stamp_of(0) + 5_000_000, stamp_of(0))) is None  # beyond tolerance


def test_pose_accuracy_uses_the_larger_error_and_counts_failures():
    inf = float("inf")
    accuracy = PoseAccuracy.from_errors([(1.0, 2.0), (30.0, 1.0), (inf, inf)])
    assert (accuracy.pairs, accuracy.failures) == (3, 1)
    # max errors 2, 30, inf: recall 1/3 from 2 deg on -> AUC@5 = (2 * 1/3 / 2 + 3 * 1/3) / 5
    assert accuracy.auc[5.0] == pytest.approx((1 / 3 + 1) / 5)
    assert accuracy.auc[20.0] == pytest.approx((1 / 3 + 18 / 3) / 20)
    assert (accuracy.median_R_deg, accuracy.median_t_deg) == (30.0, 2.0)


def test_humble_bag_without_message_definitions_reads_with_the_distro_typestore(frames, lite_checkpoint, tmp_path,
                                                                                capsys):
    """Humble's sqlite3 bags (schema 3, metadata version 5) embed no message definitions."""
    bag = write_bag(tmp_path / "humble", frames[:2], version=8)
    with sqlite3.connect(bag / "humble.db3") as db:
        db.execute("DROP TABLE message_definitions")
        db.execute("UPDATE schema SET schema_version = 3")
    metadata = (bag / "metadata.yaml").read_text()
    (bag / "metadata.yaml").write_text(metadata.replace("version: 8", "version: 5"))
    with pytest.raises(AnyReaderError, match="no type definitions"):  # really none embedded
        AnyReader([bag]).open()
    assert main([str(bag), str(tmp_path / "out"), *STEREO_ARGS, "--weights", str(lite_checkpoint), *PARAM_ARGS,
                 "--distro", "humble", "--copy-inputs", "-q"]) == 0
    assert "2 image0/image1 pairs matched" in capsys.readouterr().out


# ------------------------------------------------------------------------- the live node agrees


@pytest.mark.skipif(not (WEIGHTS_DIR / "student_lite.pt").exists(), reason="embedded weights not trained yet")
def test_replay_equals_what_the_node_publishes_over_dds(spawn, rclpy_context, sqlite_bag, tmp_path):
    """Every pair's matches and pose, from the node over DDS and from the replay, byte for byte. With the
    embedded weights: an untrained model's few meaningless matches give a pose on one CPU and none on
    another (its floating-point results differ with the CPU's kernels), and the comparison needs poses."""
    from stfm_ros.demo import compare_outputs, message_class, output_recorder, read_outputs

    weights = WEIGHTS_DIR / "student_lite.pt"

    namespace = f"/stfm_replay_test_{os.getpid()}"
    remaps = [a for role, topic in (("image0", SAMPLE.image[0]), ("image1", SAMPLE.image[1]),
                                    ("camera_info0", SAMPLE.camera_info[0]), ("camera_info1", SAMPLE.camera_info[1]))
              for a in ("-r", f"{role}:={topic}")]
    node = spawn([sys.executable, "-m", "stfm_ros.matcher_node", "--ros-args", "-r", f"__ns:={namespace}", *remaps,
                  "-p", f"weights:={weights}", "-p", "qos:=reliable", "-p", "diagnostics_period:=0.2",
                  *(a for name, value in PARAMS.items() for a in ("-p", f"{name}:={value}"))],
                 env={**os.environ, "OMP_NUM_THREADS": "1"})
    recorder = output_recorder(rclpy_context, namespace)
    matches, poses = recorder.outputs["matches"], recorder.outputs["relative_pose"]
    try:
        try:
            recorder.wait(lambda: recorder.diagnostics, "the node's first /diagnostics", 30)
            inputs = read_topics(sqlite_bag)
            topics = (*SAMPLE.camera_info, *SAMPLE.image)
            publishers = {t: recorder.publisher(message_class(m.__msgtype__), t) for t in topics
                          for m in [inputs[t][0][2]]}
            recorder.wait(lambda: all(p.get_subscription_count() for p in publishers.values()), "the node's inputs", 30)
            for i in range(FRAMES):  # lock step: the node never has to drop a pair
                for topic in SAMPLE.camera_info:
                    publishers[topic].publish(inputs[topic][i][1])
                time.sleep(0.1)  # recorded 20 ms before the images; give the node's executor that head start
                for topic in SAMPLE.image:
                    publishers[topic].publish(inputs[topic][i][1])
                recorder.wait(lambda i=i: stamp_of(i) in matches and stamp_of(i) in poses, f"the outputs of pair {i}",
                              30)
        except AssertionError as exc:
            raise AssertionError(f"{exc}; the node's log:\n{node.log()}") from None
        node_outputs = (dict(matches), dict(poses))
    finally:
        recorder.close()
    assert node.stop() == 0, node.log()

    out = tmp_path / "replayed"
    replay(ReplayOptions(sqlite_bag, out, Topics(SAMPLE.image[0], SAMPLE.image[1], SAMPLE.camera_info[0],
                                                 SAMPLE.camera_info[1]),
                         replay_config(weights=str(weights), overrides=PARAMS), progress=False))
    agreement = compare_outputs(node_outputs, read_outputs(out))
    assert agreement.agree, agreement.differences
    assert (agreement.compared, agreement.identical_matches, agreement.identical_poses) == (FRAMES, FRAMES, FRAMES)
    assert all(len(pointcloud2_to_structured(m)) > 0 for m in [read_topics(out)["/matches"][0][2]])


def test_canonical_cdr_only_zeroes_padding(sqlite_bag):
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import PointCloud2, PointField

    cloud = PointCloud2(fields=[PointField(name="x0", offset=0, datatype=PointField.FLOAT32, count=1)],
                        point_step=4, width=1, height=1, data=b"\x01\x02\x03\x04")
    cloud.header.frame_id = "abcde"  # 5 + NUL + length: the next field needs padding
    raw = serialize_message(cloud)
    canonical = canonical_cdr(raw, "sensor_msgs/msg/PointCloud2")
    assert len(canonical) == len(raw)
    differs = np.flatnonzero(np.frombuffer(raw, np.uint8) != np.frombuffer(canonical, np.uint8))
    assert np.all(np.frombuffer(canonical, np.uint8)[differs] == 0)
    assert canonical_cdr(canonical, "sensor_msgs/msg/PointCloud2") == canonical


# --------------------------------------------------------------------------------- bad input


def run(argv: list[str], capsys) -> tuple[int, str]:
    code = main(argv)
    return code, capsys.readouterr().err


def no_staging_left(folder: Path) -> bool:
    return not any(".partial-" in p.name for p in folder.iterdir())


@pytest.mark.parametrize("args, words", [
    (["--image0", "/nope", "--image1", SAMPLE.image[1]], ["/nope", "not in the bag", SAMPLE.image[0]]),
    (["--image0", SAMPLE.camera_info[0], "--image1", SAMPLE.image[1]], ["carries sensor_msgs/msg/CameraInfo"]),
    (["--image0", SAMPLE.image[0], "--image1", SAMPLE.image[0]], ["both --image0 and --image1", "--sequence"]),
    (["--image0", SAMPLE.image[0]], ["--image1 is required"]),
    ([*STEREO_ARGS, "--mode", "teacher"], ["needs --depth0 and --depth1"]),
    ([*STEREO_ARGS, "--gt-pose0", SAMPLE.gt_pose[0]], ["go together"]),
    ([*STEREO_ARGS, "--gt-tf", "a"], ["--gt-tf takes 2"]),
    ([*STEREO_ARGS, "-p", "window_size=4"], ["window_size must be in 3..9 in steps of 2"]),
    ([*STEREO_ARGS, "-p", "qos=reliable"], ["does not apply to a replay"]),
    ([*STEREO_ARGS, "-p", "match_threshold=high"], ["takes a float"]),
    ([*STEREO_ARGS, "--weights", "/nonexistent/model.pt"], ["weights file not found"]),
])
def test_bad_arguments_and_topics_give_one_error_and_exit_2(args, words, sqlite_bag, tmp_path, capsys):
    out = tmp_path / "out"
    code, err = run([str(sqlite_bag), str(out), *args], capsys)
    assert code == 2 and err.startswith("stfm-replay: error:") and len(err.strip().splitlines()) == 1, err
    assert all(w in err for w in words), err
    assert not out.exists() and no_staging_left(tmp_path)


def test_a_checkpoint_of_the_other_mode_is_an_error(sqlite_bag, lite_teacher_checkpoint, tmp_path, capsys):
    code, err = run([str(sqlite_bag), str(tmp_path / "out"), *STEREO_ARGS, "--weights", str(lite_teacher_checkpoint)],
                    capsys)
    assert code == 2 and "holds a teacher (RGB-D) model but --mode is student" in err


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_truncated_bag_is_an_error(storage, frames, tmp_path, capsys):
    bag = write_bag(tmp_path / "in", frames[:2], storage)
    data_file = next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))
    data_file.write_bytes(data_file.read_bytes()[: data_file.stat().st_size // 2])
    code, err = run([str(bag), str(tmp_path / "out"), *STEREO_ARGS], capsys)
    assert code == 2 and "cannot read" in err and "truncated" in err, err
    assert not (tmp_path / "out").exists() and no_staging_left(tmp_path)


@pytest.mark.parametrize("make", ["missing", "empty_dir", "text_file"])
def test_a_path_that_is_no_bag_is_an_error(make, tmp_path, capsys):
    bag = tmp_path / "in"
    if make == "empty_dir":
        bag.mkdir()
    elif make == "text_file":
        bag = tmp_path / "in.db3"
        bag.write_text("not a database")
    code, err = run([str(bag), str(tmp_path / "out"), *STEREO_ARGS], capsys)
    assert code == 2 and ("not found" in err if make == "missing" else "cannot read" in err), err


def test_existing_output_is_kept_unless_overwrite(sqlite_bag, lite_checkpoint, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(sqlite_bag, out)  # an existing bag
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    code, err = run([str(sqlite_bag), str(out), *STEREO_ARGS], capsys)
    assert code == 2 and "exists already; pass --overwrite" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before

    argv = [str(sqlite_bag), str(out), *STEREO_ARGS, "--weights", str(lite_checkpoint), *PARAM_ARGS, "-q",
            "--overwrite"]
    assert main(argv) == 0
    assert set(read_topics(out)) == {"/matches", "/relative_pose"}  # replaced by the replay's output
    assert sorted(p.name for p in out.iterdir()) == ["metadata.yaml", "out.db3"] and no_staging_left(tmp_path)


def test_overwrite_refuses_what_is_not_a_bag_and_the_input(sqlite_bag, tmp_path, capsys):
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "notes.txt").write_text("keep me")
    code, err = run([str(sqlite_bag), str(precious), *STEREO_ARGS, "--overwrite"], capsys)
    assert code == 2 and "not a rosbag2 directory" in err and (precious / "notes.txt").read_text() == "keep me"
    code, err = run([str(sqlite_bag), str(sqlite_bag), *STEREO_ARGS, "--overwrite"], capsys)
    assert code == 2 and "would replace the input bag" in err and (sqlite_bag / "metadata.yaml").is_file()


def test_a_failure_while_writing_leaves_nothing_behind(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="midway"):
        with atomic_output(out) as staging:
            with Writer(staging, version=OUTPUT_BAG_VERSION):
                raise RuntimeError("midway")
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_bad_messages_inside_a_bag_are_skipped_and_counted(frames, sqlite_bag, lite_checkpoint, tmp_path):
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import Image

    def alter(topic: str, index: int, raw: bytes) -> Optional[bytes]:
        if topic == SAMPLE.image[0] and index == 1:
            return raw[: len(raw) // 3]  # truncated CDR: cannot be deserialised
        if topic == SAMPLE.image[0] and index == 2:
            image = deserialize_message(raw, Image)
            image.encoding = "yuv422"  # deserialises, but the pipeline rejects it
            return serialize_message(image)
        return raw

    bag = rewrite_bag(sqlite_bag, tmp_path / "damaged", alter)
    out = tmp_path / "out"
    summary = replay(ReplayOptions(bag, out, Topics(SAMPLE.image[0], SAMPLE.image[1], SAMPLE.camera_info[0],
                                                    SAMPLE.camera_info[1]),
                                   replay_config(weights=str(lite_checkpoint), overrides=PARAMS), progress=False))
    assert summary.bad_messages == {SAMPLE.image[0]: 1}
    assert summary.skipped_pairs == {"unsupported_encoding": 1}
    assert summary.unmatched["image1"] == 1  # the partner of the undecodable image
    assert summary.pairs == FRAMES - 2
    lines = "\n".join(summary.lines())
    assert "skipped pairs: unsupported_encoding x1" in lines and f"{SAMPLE.image[0]} x1" in lines
    stamps = [stamp_to_ns(m.header.stamp) for _, _, m in read_topics(out)["/matches"]]
    assert stamps == [stamp_of(0), stamp_of(3)]
