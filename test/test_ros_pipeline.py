"""stfm_ros.pipeline + messages + monitor in-process: messages in, records and ROS messages out."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticStatus
from sensor_msgs.msg import CameraInfo

from stfm_core import Matcher
from stfm_core.errors import InputError
from stfm_core.geometry import angle_between_deg, relative_pose_error, rotation_angle_deg, se3_inverse
from stfm_core.pose import magnitude_unknown
from stfm_core.settings import DEFAULTS, SETTINGS, MatchSettings
from stfm_ros.conversions import msg_to_pose, numpy_to_image, pointcloud2_to_structured, stamp_to_ns
from stfm_ros.messages import (
    debug_image_msg,
    diagnostic_values,
    diagnostics_msg,
    match_points,
    matches_msg,
    relative_pose_msg,
)
from stfm_ros.monitor import Monitor, PairStats
from stfm_ros.parameters import PARAMETERS, SPECS, node_config, params_yaml
from stfm_ros.pipeline import (
    DecodedPair,
    MatchingPipeline,
    PairMatches,
    PairMessages,
    PairResult,
    PipelineSettings,
    Timings,
    estimate_pose,
)
from stfm_ros.problems import InputProblem, ProblemKind, ProblemLog

STAMP = 1_700_000_000_123_456_789
SMALL = PipelineSettings(MatchSettings(match_threshold=0.0, resize_long_side=160), min_inliers=5)


def untrained(**overrides) -> Matcher:
    torch.manual_seed(0)
    torch.set_num_threads(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return Matcher("lite", **overrides)


@pytest.fixture(scope="module")
def student() -> MatchingPipeline:
    return MatchingPipeline(untrained(), SMALL)


@pytest.fixture(scope="module")
def teacher() -> MatchingPipeline:
    return MatchingPipeline(untrained(in_channels=4), SMALL)


def info(K: np.ndarray) -> CameraInfo:
    return CameraInfo(k=np.asarray(K, np.float64).reshape(9).tolist())


def messages(pair, depth: bool = False, K: bool = True, **replace) -> PairMessages:
    images = [numpy_to_image(pair.image0, "rgb8", STAMP, "cam0"), numpy_to_image(pair.image1, "rgb8")]
    fields = dict(
        image0=images[0], image1=images[1],
        camera_info0=info(pair.K0) if K else None, camera_info1=info(pair.K1) if K else None,
        depth0=numpy_to_image(pair.depth0, "32FC1") if depth else None,
        depth1=numpy_to_image((pair.depth1 * 1000).astype(np.uint16), "16UC1") if depth else None,
    )
    fields.update(replace)
    return PairMessages(**fields)


def test_student_pair_to_records_and_messages(student, rendered_pair):
    result = student.process(messages(rendered_pair))
    assert result.stamp_ns == STAMP and result.frame_id == "cam0"
    assert result.num_matches > 0 and result.keypoints0.shape == result.keypoints1.shape == (result.num_matches, 2)
    assert result.timings.match_s > 0 and result.timings.total_s >= result.timings.match_s
    points = match_points(result)
    assert points.dtype.names == ("x0", "y0", "x1", "y1", "confidence")
    np.testing.assert_array_equal(np.stack([points["x1"], points["y1"]], 1), result.keypoints1)
    np.testing.assert_array_equal(points["confidence"], result.confidence)
    cloud = matches_msg(result)
    assert stamp_to_ns(cloud.header.stamp) == STAMP and cloud.header.frame_id == "cam0"
    decoded = pointcloud2_to_structured(cloud)
    for name in points.dtype.names:
        np.testing.assert_array_equal(decoded[name], points[name])
    debug = debug_image_msg(result)
    assert (debug.height, debug.width, debug.encoding) == (240, 640, "rgb8")
    if result.pose is None:  # random weights: a pose is luck; the reason must then be said
        assert result.pose_skipped_reason and relative_pose_msg(result) is None
        assert any(p.kind is ProblemKind.POSE_FAILED for p in result.problems)


def test_settings_reach_the_matcher_on_the_next_pair(rendered_pair):
    pipeline = MatchingPipeline(untrained(), SMALL)
    inputs = messages(rendered_pair)
    loose = pipeline.process(inputs).num_matches
    pipeline.settings = PipelineSettings(MatchSettings(match_threshold=0.0, resize_long_side=160, max_matches=3))
    assert pipeline.process(inputs).num_matches == min(3, loose)
    assert pipeline.matcher.max_matches == 3


def test_without_camera_info_matches_come_without_pose(student, rendered_pair):
    result = student.process(messages(rendered_pair, K=False))
    assert result.num_matches > 0 and result.pose is None
    assert "camera_info0 and camera_info1" in result.pose_skipped_reason
    assert [p.kind for p in result.problems] == [ProblemKind.CAMERA_INFO_MISSING]


def test_images_of_different_sizes_are_matched(student, rendered_pair):
    half = numpy_to_image(np.ascontiguousarray(rendered_pair.image1[::2, ::2]), "rgb8")
    result = student.process(messages(rendered_pair, image1=half))
    assert ProblemKind.IMAGE_SIZE_MISMATCH in [p.kind for p in result.problems]
    assert np.all(result.keypoints1[:, 0] < 160) and np.all(result.keypoints1[:, 1] < 120)


def test_teacher_needs_depth_of_the_right_size(teacher, rendered_pair):
    result = teacher.process(messages(rendered_pair, depth=True))
    assert match_points(result).dtype.names[-1] == "depth0" and np.all(result.depth0 > 0)
    with pytest.raises(InputProblem) as missing:
        teacher.process(messages(rendered_pair))
    assert missing.value.kind is ProblemKind.DEPTH_MISSING
    small = numpy_to_image(np.ascontiguousarray(rendered_pair.depth1[::2, ::2]), "32FC1")
    with pytest.raises(InputProblem) as mismatch:
        teacher.process(messages(rendered_pair, depth=True, depth1=small))
    assert mismatch.value.kind is ProblemKind.DEPTH_SIZE_MISMATCH and "depth1 is 160x120" in str(mismatch.value)


def test_nonfinite_depth_is_a_notice(teacher, rendered_pair):
    depth = rendered_pair.depth0.copy()
    depth[:50] = np.nan
    result = teacher.process(messages(rendered_pair, depth=True, depth0=numpy_to_image(depth, "32FC1")))
    assert ProblemKind.DEPTH_NONFINITE in [p.kind for p in result.problems]
    assert np.all(result.depth0[result.keypoints0[:, 1] < 49.5] == 0)


def test_bad_image_raises_with_its_name(student, rendered_pair):
    bad = numpy_to_image(rendered_pair.image1, "rgb8")
    bad.encoding = "nv21"
    with pytest.raises(InputProblem, match="image1: unsupported encoding 'nv21'") as info_:
        student.process(messages(rendered_pair, image1=bad))
    assert info_.value.kind is ProblemKind.UNSUPPORTED_ENCODING


def true_matches(pair, count: int = 400, seed: int = 0, noise_px: float = 0.3):
    """Ground-truth correspondences image0 -> image1 from depth0 and T_0to1 (+ pixel noise)."""
    rng = np.random.default_rng(seed)
    h, w = pair.depth0.shape
    u, v = rng.integers(0, w, count), rng.integers(0, h, count)
    z = pair.depth0[v, u]
    K0, K1 = pair.K0, pair.K1
    X0 = np.stack([(u - K0[0, 2]) / K0[0, 0] * z, (v - K0[1, 2]) / K0[1, 1] * z, z], 1)
    X1 = X0 @ pair.T_0to1[:3, :3].T + pair.T_0to1[:3, 3]
    uv1 = X1[:, :2] / X1[:, 2:] * K1[[0, 1], [0, 1]] + K1[:2, 2]
    keep = (z > 0) & (uv1[:, 0] >= 0) & (uv1[:, 0] < w - 1) & (uv1[:, 1] >= 0) & (uv1[:, 1] < h - 1)
    k0 = np.stack([u, v], 1)[keep].astype(np.float64)
    return k0, uv1[keep] + rng.normal(0, noise_px, (keep.sum(), 2))


@pytest.mark.parametrize("metric", [False, True])
def test_pose_stage_and_published_convention(rendered_pair, metric):
    """Pose from exact matches: unit translation (student) or metres (teacher), published as the
    pose of camera 1 in camera 0's frame."""
    k0, k1 = true_matches(rendered_pair)
    decoded = DecodedPair(STAMP, "cam0", rendered_pair.image0, rendered_pair.image1,
                          rendered_pair.depth0 if metric else None, None, rendered_pair.K0, rendered_pair.K1)
    pose, problem = estimate_pose(k0, k1, decoded, PipelineSettings())
    assert problem is None and pose is not None and pose.metric is metric
    R_gt, t_gt = rendered_pair.T_0to1[:3, :3], rendered_pair.T_0to1[:3, 3]
    err_R, err_t = relative_pose_error(pose.relative.R, pose.relative.t, R_gt, t_gt)
    assert err_R < 2.0 and err_t < 10.0  # a wrong convention would be off by 23 deg (2 x 11.5)
    if metric:
        np.testing.assert_allclose(pose.relative.t, t_gt, atol=0.02)
        assert pose.covariance[0, 0] < 1e-3
    else:
        assert np.isclose(np.linalg.norm(pose.relative.t), 1.0)
        assert magnitude_unknown(pose.covariance, pose.T_1in0[:3, 3])  # magnitude unknown, direction known
    assert 0 < pose.covariance[3, 3] < 1e-3  # < 1.8 deg: the student's calibrated error (stfm_core.pose)

    none = np.zeros((0, 2), np.float32)
    result = PairResult(STAMP, "cam0", decoded, none, none, np.zeros(0, np.float32), None, Timings(), pose=pose,
                        inliers=pose.relative.inliers)
    R_1in0, t_1in0, covariance = msg_to_pose(relative_pose_msg(result))
    T_1in0 = se3_inverse(rendered_pair.T_0to1)
    assert rotation_angle_deg(R_1in0.T @ T_1in0[:3, :3]) < 2.0
    assert angle_between_deg(t_1in0, T_1in0[:3, 3]) < 10.0
    np.testing.assert_array_equal(covariance, pose.covariance)


def test_the_covariance_is_of_errors_in_the_matchers_pixels(student, rendered_pair):
    """The pipeline's matcher works at 160x120 on the 320x240 pair: 2 image pixels per matcher pixel,
    so the pose covariance is the one of keypoint errors 2 ** 0.5 times their calibration
    (`stfm_core.pose.pixel_error_scale`), on the same matches."""
    k0, k1 = (k.astype(np.float32) for k in true_matches(rendered_pair, noise_px=0.0))
    decoded = DecodedPair(STAMP, "cam0", rendered_pair.image0, rendered_pair.image1, None, None,
                          rendered_pair.K0, rendered_pair.K1)
    matches = PairMatches(STAMP, "cam0", decoded, k0, k1, np.ones(len(k0), np.float32), None, Timings())
    pose = student.estimate(matches).pose
    scaled, _ = estimate_pose(k0.astype(np.float64), k1.astype(np.float64), decoded, student.settings,
                              error_scale=2**0.5)
    as_calibrated, _ = estimate_pose(k0.astype(np.float64), k1.astype(np.float64), decoded, student.settings)
    assert pose is not None and scaled is not None and as_calibrated is not None
    np.testing.assert_allclose(pose.covariance, scaled.covariance)
    # exact matches: the noise floor and the shared error both grow 2 ** 0.5, the variances 2x
    np.testing.assert_allclose(pose.covariance[3:, 3:], 2.0 * as_calibrated.covariance[3:, 3:], rtol=1e-6)


def test_pose_stage_reports_too_few_inliers(rendered_pair):
    k0, k1 = true_matches(rendered_pair, count=12)
    decoded = DecodedPair(STAMP, "cam0", rendered_pair.image0, rendered_pair.image1, None, None,
                          rendered_pair.K0, rendered_pair.K1)
    pose, problem = estimate_pose(k0, k1, decoded, PipelineSettings(min_inliers=50))
    assert pose is None and problem.kind is ProblemKind.POSE_FAILED and "< min_inliers 50" in problem.message


def test_problem_log_reports_each_kind_once_then_throttles():
    now = [0.0]
    log = ProblemLog(throttle_s=10.0, clock=lambda: now[0])
    assert log.record(ProblemKind.ZERO_SIZE, "a") == "[zero_size] a"
    assert log.record(ProblemKind.ZERO_SIZE, "b") is None
    assert log.record(ProblemKind.STEP_TOO_SMALL, "c") is not None  # another kind is not throttled
    now[0] = 11.0
    assert log.record(ProblemKind.ZERO_SIZE, "d") == "[zero_size] d (2 times since the last report)"
    assert log.snapshot()[ProblemKind.ZERO_SIZE] == 3 and log.last_message == "zero_size: d"


def test_diagnostics_message_carries_figures_and_level():
    now = [100.0]
    monitor = Monitor(streams=("image0", "image1"), clock=lambda: now[0], model="student test", model_loaded=True)
    for _ in range(4):
        monitor.on_input("image0")
    monitor.on_lost("image1", 2)
    monitor.on_processed(PairStats(latency_s=0.05, wait_s=0.01, decode_s=0.001, model_s=0.03, pose_s=0.004,
                                   publish_s=0.002, num_matches=120, num_inliers=80))
    monitor.on_processed(PairStats(latency_s=0.05, wait_s=0.01, decode_s=0.001, model_s=0.03, pose_s=0.004,
                                   publish_s=0.002, num_matches=90, num_inliers=80, searched=True))
    now[0] = 102.0
    snap = monitor.snapshot(dropped_total=3, unmatched_total={"image0": 1, "image1": 0})
    values = diagnostic_values(diagnostics_msg(snap, "n: matching", 5), "n: matching")
    assert values["input_rate_hz.image0"] == "2.00" and values["processed_rate_hz"] == "1.00"
    assert values["processed_total"] == "2" and values["searched_total"] == "1"
    assert values["received_total.image0"] == "4" and values["received_total.image1"] == "0"
    assert values["lost_total.image0"] == "0" and values["lost_total.image1"] == "2"
    assert values["latency_ms_max"] == "50.0" and values["model_ms_mean"] == "30.00"
    assert values["wait_ms_mean"] == "10.00" and values["publish_ms_mean"] == "2.00"
    assert values["dropped_total"] == "3" and values["unmatched_total.image0"] == "1"
    assert values["last_num_inliers"] == "80" and values["model"] == "student test"
    assert all(f"problem.{k.value}" in values for k in ProblemKind)
    assert diagnostics_msg(snap, "n", 5).status[0].level == DiagnosticStatus.OK

    monitor.problems.record(ProblemKind.STEP_TOO_SMALL, "image0: step 3 ...")
    now[0] = 103.0
    status = diagnostics_msg(monitor.snapshot(3, {}), "n", 6).status[0]
    assert status.level == DiagnosticStatus.WARN and "step_too_small x1" in status.message
    values = {kv.key: kv.value for kv in status.values}
    assert values["problem.step_too_small"] == "1" and values["last_error"].startswith("step_too_small")
    assert values["latency_ms_p50"] == "n/a"  # nothing processed in that period
    monitor.model_loaded = False
    status = diagnostics_msg(monitor.snapshot(3, {}), "n", 7).status[0]
    assert status.level == DiagnosticStatus.ERROR and status.message == "no model loaded: student test"


def test_parameter_table_validation():
    defaults = {name: spec.default for name, spec in SPECS.items()}
    config = node_config(defaults)
    assert config.pipeline == PipelineSettings(DEFAULTS, ransac_threshold_px=1.0, ransac_confidence=0.99999,
                                               min_inliers=15)
    for name, value, words in (("window_size", 4, "odd"), ("qos", "fast", "qos must be one of"),
                               ("resize_long_side", 40, "resize_long_side must be in 64..2048"),
                               ("precision", "fp16", "precision must be one of")):
        with pytest.raises(InputError, match=words):
            node_config({**defaults, name: value})
    # One rule for an int given for a float parameter, wherever it comes from: taken as that float.
    ints = node_config({**defaults, "match_threshold": 1, "ransac_threshold_px": 2}).pipeline
    assert ints.match.match_threshold == 1.0 and ints.ransac_threshold_px == 2.0
    assert SPECS["match_threshold"].check("1") == 1.0 and SPECS["ransac_threshold_px"].check(2) == 2.0
    assert SPECS["match_threshold"].descriptor().dynamic_typing and not SPECS["window_size"].descriptor().dynamic_typing
    # 0 stands for None where a ROS parameter cannot be None
    zero = node_config({**defaults, "max_matches": 0, "resize_long_side": 0}).pipeline.match
    assert zero.max_matches is None and zero.resize_long_side is None


def test_match_parameters_are_made_from_the_settings():
    for name, setting in SETTINGS.items():
        spec, default = SPECS[name], getattr(DEFAULTS, name)
        assert spec.default == (setting.none_as if default is None else default), name
        assert spec.description.startswith(setting.doc), name
        if spec.int_range is not None:
            assert spec.int_range == (setting.none_as if setting.optional else setting.low, setting.high, setting.step)
        elif spec.float_range is not None:
            assert spec.float_range == (setting.low, setting.high)
        else:
            assert spec.choices == setting.choices
    assert [s.name for s in PARAMETERS if s.name in SETTINGS] == list(SETTINGS)


def test_config_file_is_what_the_table_writes():
    """config/matcher.yaml is generated: `python -m stfm_ros.parameters > config/matcher.yaml`."""
    from pathlib import Path

    assert (Path(__file__).resolve().parents[1] / "config" / "matcher.yaml").read_text() == params_yaml()


def test_embedded_student_recovers_the_rendered_pose(rendered_pair, embedded_student, stated_pose_error):
    result = MatchingPipeline(embedded_student, PipelineSettings()).process(messages(rendered_pair))
    assert result.pose is not None, result.pose_skipped_reason
    err_R, err_t = relative_pose_error(result.pose.relative.R, result.pose.relative.t,
                                       rendered_pair.T_0to1[:3, :3], rendered_pair.T_0to1[:3, 3])
    assert err_R <= stated_pose_error.rotation_deg and err_t <= stated_pose_error.translation_direction_deg


@pytest.mark.parametrize("share", [0.3, 1.0])
def test_the_pose_rests_on_the_refined_matches(rendered_pair, share):
    """Half the matches refined (exact), half 3 px off: by default the pose uses the refined half
    alone (the others are never inliers) and is closer to the truth; refined_only_share 1 uses all."""
    k0, k1 = true_matches(rendered_pair, count=600, noise_px=0.0)
    refined = np.arange(len(k0)) % 2 == 0
    k1 = k1 + np.where(refined[:, None], 0.0, np.random.default_rng(1).normal(0, 3.0, k1.shape))
    decoded = DecodedPair(STAMP, "cam0", rendered_pair.image0, rendered_pair.image1, None, None,
                          rendered_pair.K0, rendered_pair.K1)
    matches = PairMatches(STAMP, "cam0", decoded, k0.astype(np.float32), k1.astype(np.float32),
                          np.ones(len(k0), np.float32), None, Timings(), refined=refined)
    result = MatchingPipeline(untrained(), PipelineSettings(refined_only_share=share)).estimate(matches)
    assert result.pose is not None and result.inliers is not None and result.inliers.shape == (len(k0),)
    np.testing.assert_array_equal(result.inliers, result.pose.relative.inliers)
    err_R, err_t = relative_pose_error(result.pose.relative.R, result.pose.relative.t,
                                       rendered_pair.T_0to1[:3, :3], rendered_pair.T_0to1[:3, 3])
    if share < 1:
        assert not result.inliers[~refined].any() and result.inliers[refined].mean() > 0.9
        assert err_R < 0.05 and err_t < 0.5, (err_R, err_t)
    else:
        assert result.inliers[~refined].any()
