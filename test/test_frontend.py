"""SLAM front end: track identity, tracking status, recovery and metric scale on rendered sequences.

The geometry is checked with an exact "oracle" matcher built from the sequence's depth and poses
(shaped like the stfm matcher: image-0 keypoints on an 8-px grid), so that no learned weights are
needed; the same checks run once on real SIFT matches, and once through the stfm Matcher itself.
"""
from __future__ import annotations

import doctest
import hashlib
from dataclasses import replace
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np
import pytest
import torch
from sensor_msgs.msg import CameraInfo

import stfm_core.frontend
import stfm_core.pose
from stfm_core import InputError, Matcher, MatchResult
from stfm_core.camera import CameraModel
from stfm_core.data.sequence import StereoFrame, render_sequence
from stfm_core.data.synthetic_scene import SyntheticConfig
from stfm_core.frontend import (
    UNOBSERVED_VARIANCE,
    FrameResult,
    FrontEnd,
    FrontEndConfig,
    SiftMatcher,
    TrackingStatus,
    covariance_in_parent_axes,
)
from stfm_core.frontend.motion import MotionEstimate, backproject, estimate_motion, project, triangulate
from stfm_core.frontend.uncertainty import (
    DepthErrors,
    chain_covariance,
    keyframe_depth_errors,
    transferred_depths,
    triangulated_depths,
)
from stfm_core.geometry import rotation_angle_deg, se3_inverse
from stfm_core.matchers import matcher_pixel_scale
from stfm_core.settings import MatchSettings
from stfm_ros.conversions import numpy_to_image
from stfm_ros.frontend_pipeline import FrameMessages, FrontEndPipeline, _TimedMatcher
from stfm_ros.problems import InputProblem, ProblemKind

EXACT = SyntheticConfig(photometric=False, sensor_noise=False, depth_noise=False)
# Small images: parallax thresholds scaled down, and a keyframe switch every few frames so that
# track identity is tested across switches.
SMALL = FrontEndConfig(min_parallax_px=4.0, keyframe_max_parallax_px=10.0, min_inliers=30, keyframe_min_inliers=60)


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def _image_key(image: np.ndarray) -> bytes:
    return hashlib.blake2b(np.ascontiguousarray(image).tobytes(), digest_size=16).digest() + repr(image.shape).encode()


class OracleMatcher:
    """Exact matches from ground truth for frames of known sequences (frames are recognised by
    their pixels): keypoints0 on an 8-px grid of image 0 with valid depth, keypoints1 their
    projections into image 1 where visible (in front, inside, not occluded per image-1 depth).
    Images it does not know, or from different sequences, get no matches."""

    def __init__(self, *sequences: Sequence[StereoFrame], grid_px: int = 8, border_px: int = 8) -> None:
        self.frames = {_image_key(f.left): (s, f) for s, frames in enumerate(sequences) for f in frames}
        self.grid_px, self.border_px = grid_px, border_px

    def match(self, image0: np.ndarray, image1: np.ndarray, depth0: Optional[np.ndarray] = None,
              depth1: Optional[np.ndarray] = None) -> MatchResult:
        a, b = self.frames.get(_image_key(image0)), self.frames.get(_image_key(image1))
        if a is None or b is None or a[0] != b[0]:
            return self._result(np.zeros((0, 2)), np.zeros((0, 2)))
        f0, f1 = a[1], b[1]
        h, w = f0.left_depth.shape
        xs, ys = np.meshgrid(np.arange(self.border_px, w - self.border_px, self.grid_px),
                             np.arange(self.border_px, h - self.border_px, self.grid_px))
        k0 = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
        z0 = f0.left_depth[ys.ravel(), xs.ravel()].astype(np.float64)
        k0, z0 = k0[z0 > 0], z0[z0 > 0]
        T_0to1 = se3_inverse(f1.T_world_left) @ f0.T_world_left
        X1 = backproject(k0, z0, f0.K) @ T_0to1[:3, :3].T + T_0to1[:3, 3]
        k1 = project(X1, f1.K)
        xi, yi = np.round(k1[:, 0]).astype(np.int64), np.round(k1[:, 1]).astype(np.int64)
        inside = (X1[:, 2] > 0) & (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        z1 = np.zeros(len(k1))
        z1[inside] = f1.left_depth[yi[inside], xi[inside]]
        visible = inside & (np.abs(z1 - X1[:, 2]) < 0.02 * X1[:, 2])
        return self._result(k0[visible], k1[visible])

    @staticmethod
    def _result(k0: np.ndarray, k1: np.ndarray) -> MatchResult:
        k0, k1 = k0.astype(np.float32), k1.astype(np.float32)
        return MatchResult(k0, k1, np.ones(len(k0), np.float32), k0.copy(), k1.copy(), np.zeros(len(k0), np.float32))


@pytest.fixture(scope="module")
def small_sequence() -> list[StereoFrame]:
    return render_sequence(3, 16, size=(160, 120), config=EXACT)


@pytest.fixture(scope="module")
def textured_sequence() -> list[StereoFrame]:
    """Seed 7 has texture enough for SIFT (procedural textures are often smooth)."""
    return render_sequence(7, 12, size=(320, 240), config=EXACT)


def run(frontend: FrontEnd, frames: Sequence[StereoFrame], depth: bool = True) -> list[FrameResult]:
    return [frontend.process(f.left, f.stamp_s, f.K, depth=f.left_depth if depth else None) for f in frames]


def gt_pose(frames: Sequence[StereoFrame], i: int) -> np.ndarray:
    """Pose of frame i in the first frame's camera (the front end's world)."""
    return se3_inverse(frames[0].T_world_left) @ frames[i].T_world_left


def track_reprojection_errors(frames: Sequence[StereoFrame], results: Sequence[FrameResult]) -> np.ndarray:
    """Pixel distance between each reported track observation and the projection of the world
    point the track started on (its keyframe pixel and that keyframe's true depth)."""
    world: dict[int, np.ndarray] = {}
    errors = []
    for r in results:
        frame = frames[r.frame_index]
        for track_id, kf_px, px in zip(r.tracks.ids.tolist(), r.tracks.keyframe_pixels, r.tracks.pixels):
            if track_id not in world:
                kf = frames[r.keyframe_index]
                z = kf.left_depth[int(round(kf_px[1])), int(round(kf_px[0]))]
                X = backproject(kf_px[None].astype(np.float64), np.array([z]), kf.K)[0]
                world[track_id] = kf.T_world_left[:3, :3] @ X + kf.T_world_left[:3, 3]
            T_c_w = se3_inverse(frame.T_world_left)
            X_c = T_c_w[:3, :3] @ world[track_id] + T_c_w[:3, 3]
            errors.append(np.linalg.norm(project(X_c[None], frame.K)[0] - px))
    return np.array(errors)


def keyframes_per_track(results: Sequence[FrameResult]) -> dict[int, set[int]]:
    spans: dict[int, set[int]] = {}
    for r in results:
        for track_id in r.tracks.ids.tolist():
            spans.setdefault(track_id, set()).add(r.keyframe_index)
    return spans


# ---------------------------------------------------------------------------------------------
# Track identity


def test_track_ids_stay_on_one_world_point_across_keyframe_switches(small_sequence: list[StereoFrame]) -> None:
    results = run(FrontEnd(OracleMatcher(small_sequence), SMALL), small_sequence)
    assert all(r.status is TrackingStatus.VALID for r in results)
    assert sum(r.is_keyframe for r in results) >= 4, "the test needs several keyframe switches"
    for r in results:
        assert len(np.unique(r.tracks.ids)) == len(r.tracks), "one observation per track and frame"
    errors = track_reprojection_errors(small_sequence, results)
    assert len(errors) > 2000
    assert np.percentile(errors, 99) < 1.0, "a track id must keep pointing at the same world point"
    spans = keyframes_per_track(results)
    assert sum(len(s) >= 3 for s in spans.values()) >= 50, "ids must survive keyframe switches"
    survivors = set.intersection(*(set(r.tracks.ids.tolist()) for r in results[1:]))
    assert len(survivors) >= 20, "some tracks are seen in every frame"
    ages = {i: a for r in results for i, a in zip(r.tracks.ids.tolist(), r.tracks.age.tolist())}
    assert all(ages[i] == len(results) - 1 for i in survivors)


def test_track_coordinates_velocity_and_depth_agree(small_sequence: list[StereoFrame]) -> None:
    results = run(FrontEnd(OracleMatcher(small_sequence), SMALL), small_sequence)
    K = small_sequence[0].K
    for previous, r in zip(results[1:], results[2:]):
        t = r.tracks
        np.testing.assert_allclose(t.normalized * K[[0, 1], [0, 1]] + K[[0, 1], [2, 2]], t.pixels, atol=1e-3)
        common, i_prev, i_now = np.intersect1d(previous.tracks.ids, t.ids, return_indices=True)
        assert len(common) > 50
        dt = r.stamp - previous.stamp
        np.testing.assert_allclose(t.velocity[i_now] * dt, t.pixels[i_now] - previous.tracks.pixels[i_prev], atol=1e-3)
        # Depth of each track in this camera from the ground truth depth map, where the point is not occluded.
        depth_map = small_sequence[r.frame_index].left_depth
        px = np.round(t.pixels).astype(int)
        gt = depth_map[np.clip(px[:, 1], 0, 119), np.clip(px[:, 0], 0, 159)]
        assert np.median(np.abs(t.depth - gt) / gt) < 0.01


def test_sift_tracks_are_consistent_with_ground_truth(textured_sequence: list[StereoFrame]) -> None:
    config = FrontEndConfig(min_parallax_px=4.0, keyframe_max_parallax_px=10.0)
    results = run(FrontEnd(SiftMatcher(), config), textured_sequence)
    assert all(r.status is TrackingStatus.VALID for r in results)
    assert sum(r.is_keyframe for r in results) >= 3
    errors = track_reprojection_errors(textured_sequence, results)
    assert np.median(errors) < 1.0 and np.percentile(errors, 90) < 2.0
    spans = keyframes_per_track(results)
    assert sum(len(s) >= 2 for s in spans.values()) >= 50


# ---------------------------------------------------------------------------------------------
# Lost tracking and recovery


def blank(frame: StereoFrame, value: int) -> np.ndarray:
    return np.full_like(frame.left, value)


def test_blank_frames_are_lost_and_tracking_resumes_with_the_same_ids(small_sequence: list[StereoFrame]) -> None:
    frontend = FrontEnd(OracleMatcher(small_sequence), SMALL)
    before = run(frontend, small_sequence[:6])
    stamps = np.linspace(small_sequence[5].stamp_s, small_sequence[6].stamp_s, 5)[1:-1]
    lost = [frontend.process(blank(small_sequence[0], 128 + i), s, small_sequence[0].K) for i, s in enumerate(stamps)]
    after = run(frontend, small_sequence[6:])
    for r in lost:
        assert r.status is TrackingStatus.LOST and len(r.tracks) == 0 and not r.is_keyframe
        np.testing.assert_array_equal(r.T_world_camera, before[-1].T_world_camera)
        np.testing.assert_array_equal(np.diag(r.covariance), np.full(6, UNOBSERVED_VARIANCE))
    assert all(r.status is TrackingStatus.VALID for r in after)
    assert {r.segment for r in before + lost + after} == {0}, "the keyframe matched again: no re-initialisation"
    assert len(set(before[-1].tracks.ids.tolist()) & set(after[0].tracks.ids.tolist())) > 50
    for i, r in enumerate(after, start=6):
        assert np.linalg.norm(r.T_world_camera[:3, 3] - gt_pose(small_sequence, i)[:3, 3]) < 1e-3


def test_lost_in_a_new_place_reinitialises_with_a_new_keyframe(small_sequence: list[StereoFrame]) -> None:
    elsewhere = render_sequence(1, 6, size=(160, 120), config=EXACT)  # another room
    frontend = FrontEnd(OracleMatcher(small_sequence, elsewhere), SMALL)
    before = run(frontend, small_sequence[:5])
    t0 = small_sequence[4].stamp_s + 1.0
    lost = frontend.process(blank(small_sequence[0], 0), t0, small_sequence[0].K)
    after = [frontend.process(f.left, t0 + 1.0 + f.stamp_s, f.K, depth=f.left_depth) for f in elsewhere]
    assert lost.status is TrackingStatus.LOST
    assert after[0].status is TrackingStatus.LOST, "the old keyframe and the blank frame cannot match it"
    assert all(r.status is TrackingStatus.VALID for r in after[1:])
    assert [r.segment for r in after[1:]] == [1] * 5
    assert after[1].keyframe_index == after[0].frame_index, "the last lost frame becomes the keyframe"
    old_ids = {i for r in before for i in r.tracks.ids.tolist()}
    assert min(after[1].tracks.ids) > max(old_ids), "ids are never reused"
    # The new segment starts from the held pose; within it the poses are metric and right.
    held = before[-1].T_world_camera
    for i, r in enumerate(after[1:], start=1):
        T_gt = se3_inverse(elsewhere[0].T_world_left) @ elsewhere[i].T_world_left
        T_est = se3_inverse(held) @ r.T_world_camera
        assert np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]) < 1e-3
        assert r.metric_scale
        # Where the new segment lies is unknown; its relative poses are known.
        np.testing.assert_array_equal(np.diag(r.world_covariance), UNOBSERVED_VARIANCE)
        assert np.all(np.diag(r.covariance) < 1e-3)


# ---------------------------------------------------------------------------------------------
# Scale and pose


@pytest.mark.parametrize("matcher", ["oracle", "sift"])
def test_metric_scale_with_depth(matcher: str, small_sequence: list[StereoFrame],
                                 textured_sequence: list[StereoFrame]) -> None:
    frames = small_sequence if matcher == "oracle" else textured_sequence
    frontend = FrontEnd(OracleMatcher(frames) if matcher == "oracle" else SiftMatcher(), SMALL)
    results = run(frontend, frames)
    tolerance = 1e-3 if matcher == "oracle" else 0.01  # metres, over a path of 0.3-0.5 m
    for i, r in enumerate(results):
        assert r.metric_scale and r.status is TrackingStatus.VALID
        T_gt = gt_pose(frames, i)
        assert np.linalg.norm(r.T_world_camera[:3, 3] - T_gt[:3, 3]) < tolerance
        assert rotation_angle_deg(r.T_world_camera[:3, :3].T @ T_gt[:3, :3]) < 0.5
        assert np.linalg.norm(gt_pose(frames, len(frames) - 1)[:3, 3]) > 0.25, "the camera must move"
        cov = r.covariance
        np.testing.assert_allclose(cov, cov.T)
        if i > 0:
            # Exact matches still get the matcher's shared-error floor (stfm_core.pose
            # SYSTEMATIC_PIXEL_STD): a few cm at 160x120 pixels, metres would be a broken model.
            assert np.all(np.linalg.eigvalsh(cov) > 0) and np.all(np.sqrt(np.diag(cov)[:3]) < 0.05)
            # Odometry uncertainty includes this frame's and accumulates over keyframes.
            assert np.all(np.linalg.eigvalsh(r.world_covariance - cov) > -1e-12)
    first, last = results[1].world_covariance, results[-1].world_covariance
    assert np.trace(last[:3, :3]) > 2 * np.trace(first[:3, :3])


def test_without_depth_poses_are_scale_free_and_consistent(small_sequence: list[StereoFrame]) -> None:
    results = run(FrontEnd(OracleMatcher(small_sequence), SMALL), small_sequence, depth=False)
    assert not any(r.metric_scale for r in results)
    statuses = [r.status for r in results]
    assert TrackingStatus.LOW_PARALLAX in statuses and TrackingStatus.LOST not in statuses
    start = next(i for i, r in enumerate(results) if i > 0 and r.status is TrackingStatus.VALID)
    for r in results[1:start]:
        assert r.status is TrackingStatus.LOW_PARALLAX
        np.testing.assert_array_equal(r.T_keyframe_camera[:3, 3], 0.0)
        assert np.all(np.diag(r.covariance)[:3] == UNOBSERVED_VARIANCE) and np.all(np.diag(r.covariance)[3:] < 1e-3)
    assert results[start].is_keyframe, "the first baseline initialises the segment"
    np.testing.assert_allclose(np.linalg.norm(results[start].T_keyframe_camera[:3, 3]), 1.0)
    # From there on the trajectory is the true one up to a single scale factor.
    est = np.array([r.T_world_camera[:3, 3] for r in results[start:]])
    gt = np.array([gt_pose(small_sequence, i)[:3, 3] for i in range(start, len(results))])
    scale = float(np.sum(est * gt) / np.sum(est * est))
    path = np.sum(np.linalg.norm(np.diff(gt, axis=0), axis=1))
    assert np.max(np.linalg.norm(scale * est - gt, axis=1)) < 0.02 * path
    for i, r in enumerate(results):
        assert rotation_angle_deg(r.T_world_camera[:3, :3].T @ gt_pose(small_sequence, i)[:3, :3]) < 0.5


# ---------------------------------------------------------------------------------------------
# API


def test_covariance_in_parent_axes_moves_position_and_rotation_like_a_right_perturbation() -> None:
    rng = np.random.default_rng(0)
    R, _ = cv2.Rodrigues(rng.normal(0, 0.5, 3))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.normal(0, 1, 3)
    xi = rng.normal(0, 1e-5, 6)
    dR, _ = cv2.Rodrigues(xi[3:])
    exp_xi = np.eye(4)
    exp_xi[:3, :3], exp_xi[:3, 3] = dR, xi[:3]  # exp(xi) to first order
    perturbed = T @ exp_xi
    rotation_about_parent, _ = cv2.Rodrigues(perturbed[:3, :3] @ R.T)
    change = np.concatenate([perturbed[:3, 3] - T[:3, 3], rotation_about_parent.ravel()])
    # A covariance of a single direction xi maps to one of the single direction `change`.
    np.testing.assert_allclose(covariance_in_parent_axes(T, np.outer(xi, xi)), np.outer(change, change), atol=1e-15)


def test_docstring_example_runs() -> None:
    outcome = doctest.testmod(stfm_core.frontend, optionflags=doctest.ELLIPSIS)
    assert outcome.attempted >= 5 and outcome.failed == 0


def test_bad_input_raises_and_changes_nothing(small_sequence: list[StereoFrame]) -> None:
    f = small_sequence
    reference = run(FrontEnd(OracleMatcher(f), SMALL), f[:3])
    frontend = FrontEnd(OracleMatcher(f), SMALL)
    run(frontend, f[:2])
    bad_calls = [
        dict(image=f[2].left.astype(np.float32)),
        dict(image=f[2].left[:, :, :2]),
        dict(K=np.eye(3)[:2]),
        dict(K=np.diag([-1.0, 1.0, 1.0])),
        dict(depth=f[2].left_depth[:-1]),
        dict(stamp=f[1].stamp_s),  # not after the previous frame
        dict(stamp=float("nan")),
    ]
    for bad in bad_calls:
        args = dict(image=f[2].left, stamp=f[2].stamp_s, K=f[2].K, depth=f[2].left_depth) | bad
        with pytest.raises(InputError):
            frontend.process(**args)
    result = frontend.process(f[2].left, f[2].stamp_s, f[2].K, depth=f[2].left_depth)
    assert result.frame_index == 2
    np.testing.assert_array_equal(result.tracks.ids, reference[2].tracks.ids)
    np.testing.assert_allclose(result.T_world_camera, reference[2].T_world_camera)


def test_config_rejects_bad_values() -> None:
    for bad in (dict(min_matches=3), dict(min_inliers=-1), dict(keyframe_min_overlap=1.5),
                dict(ransac_confidence=1.0), dict(same_point_px=5.0, carry_radius_px=2.0), dict(min_parallax_px=None)):
        with pytest.raises(InputError):
            FrontEndConfig(**bad)


def test_runs_on_the_stfm_matcher(lite_checkpoint: Path, small_sequence: list[StereoFrame]) -> None:
    """The real Matcher plugs in unchanged (untrained weights: the matches mean nothing, the
    plumbing is what is tested)."""
    matcher = Matcher.from_pretrained(lite_checkpoint)
    matcher.resize_long_side = None
    matcher.match_threshold = 0.0  # an untrained model is unsure of everything; keep its matches
    frontend = FrontEnd(matcher, SMALL)
    results = run(frontend, small_sequence[:3])
    assert results[1].num_matches > 0
    for r in results:
        assert isinstance(r.status, TrackingStatus)
        n = len(r.tracks)
        assert r.tracks.pixels.shape == (n, 2) and r.tracks.normalized.shape == (n, 2)
        assert r.tracks.confidence.shape == (n,) and r.T_world_camera.shape == (4, 4) and r.covariance.shape == (6, 6)


def test_matcher_must_have_match() -> None:
    with pytest.raises(TypeError):
        FrontEnd(object())  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# Pixel thresholds in the matcher's working pixels


def test_pixel_scale_follows_the_matchers_working_resolution(lite_checkpoint: Path) -> None:
    """A 1241x376 KITTI frame is matched at 1006x305 (the default pixel cap, a 640x480 frame's
    pixels): 1.23 image pixels per matcher pixel; 1.94 at resize_long_side 640; an image at or below
    640x480, SIFT (full resolution) and no caps: 1. The replay's timing wrapper passes the settings
    on, so the node and stfm-replay scale as eval_vo does."""
    matcher = Matcher.from_pretrained(lite_checkpoint)
    assert matcher.resize_long_side is None and matcher.max_pixels == 640 * 480
    kitti, vga, small = (376, 1241, 3), (480, 640, 3), (120, 160)
    assert matcher_pixel_scale(matcher, kitti) == pytest.approx(1241 / 1006)
    matcher.resize_long_side = 640
    assert matcher_pixel_scale(matcher, kitti) == pytest.approx(1241 / 640)
    assert matcher_pixel_scale(matcher, vga, kitti) == matcher_pixel_scale(matcher, kitti)  # a pair: the coarser
    assert matcher_pixel_scale(_TimedMatcher(matcher), kitti) == matcher_pixel_scale(matcher, kitti)
    assert matcher_pixel_scale(matcher, vga) == matcher_pixel_scale(matcher, small) == 1.0
    assert matcher_pixel_scale(SiftMatcher(), kitti) == matcher_pixel_scale(_TimedMatcher(SiftMatcher()), kitti) == 1.0
    matcher.resize_long_side = matcher.max_pixels = None
    assert matcher_pixel_scale(matcher, kitti) == 1.0

    config = FrontEndConfig()
    assert config.in_image_pixels(1.0) is config
    wide = config.in_image_pixels(2.0)
    assert (wide.ransac_px, wide.pnp_ransac_px, wide.carry_radius_px, wide.same_point_px) == (2.0, 4.0, 8.0, 1.0)
    assert (wide.min_parallax_px, wide.keyframe_max_parallax_px) == (16.0, 80.0)
    assert (wide.min_inliers, wide.keyframe_min_inliers, wide.min_matches) == (40, 80, 15)  # counts stay
    with pytest.raises(InputError):
        config.in_image_pixels(0.5)


class DownscalingMatcher:
    """The oracle's matches with the error of a matcher that localises at ``resize_long_side``:
    image-1 keypoints off by 1.5 px per axis (Gaussian, seeded), which is 0.75 matcher pixels when
    it works at half the image's size. Settings as `stfm_core.Matcher` has them."""

    def __init__(self, inner: OracleMatcher, resize_long_side: Optional[int]) -> None:
        self.inner = inner
        self.settings = MatchSettings(resize_long_side=resize_long_side)
        self.rng = np.random.default_rng(0)

    def match(self, image0: np.ndarray, image1: np.ndarray, depth0: Optional[np.ndarray] = None,
              depth1: Optional[np.ndarray] = None) -> MatchResult:
        r = self.inner.match(image0, image1)
        return OracleMatcher._result(r.keypoints0, r.keypoints1 + self.rng.normal(0.0, 1.5, r.keypoints1.shape))


def test_thresholds_scale_for_an_image_larger_than_the_working_resolution(small_sequence: list[StereoFrame]) -> None:
    """The same matches (1.5 px noise): a matcher working at half the 160x120 size (80 px) has them
    checked at 2x the pixel thresholds and keeps nearly all; at the image's own size the same
    thresholds reject many. Counts, poses and statuses otherwise come from the same geometry."""
    def inlier_fraction(resize_long_side: Optional[int]) -> float:
        frontend = FrontEnd(DownscalingMatcher(OracleMatcher(small_sequence), resize_long_side), SMALL)
        results = run(frontend, small_sequence[:6])[1:]
        assert all(r.status is TrackingStatus.VALID for r in results)
        return sum(r.num_inliers for r in results) / sum(r.num_matches for r in results)

    downscaled, own_size = inlier_fraction(80), inlier_fraction(160)
    assert downscaled > 0.9 and own_size < 0.75, (downscaled, own_size)


class ExactDownscalingMatcher:
    """The oracle's exact matches, from a matcher whose settings say it works at ``resize_long_side``."""

    def __init__(self, inner: OracleMatcher, resize_long_side: Optional[int]) -> None:
        self.inner = inner
        self.settings = MatchSettings(resize_long_side=resize_long_side)

    def match(self, image0: np.ndarray, image1: np.ndarray, depth0: Optional[np.ndarray] = None,
              depth1: Optional[np.ndarray] = None) -> MatchResult:
        return self.inner.match(image0, image1)


def test_covariances_are_of_errors_in_the_matchers_pixels(small_sequence: list[StereoFrame]) -> None:
    """The same exact matches and depths (RGB-D), from a matcher working at half the 160x120 size
    (2 image pixels per matcher pixel) and at its own size: every tracked frame's covariance is
    that of errors 2 ** 0.5 larger (`stfm_core.pose.pixel_error_scale`): twice the variances. The
    keyframe rules are off so that both runs keep one keyframe."""
    config = replace(SMALL, keyframe_min_overlap=0.0, keyframe_min_inliers=0, keyframe_max_parallax_px=1000.0)

    def covariances(resize_long_side: Optional[int]) -> list[np.ndarray]:
        frontend = FrontEnd(ExactDownscalingMatcher(OracleMatcher(small_sequence), resize_long_side), config)
        results = run(frontend, small_sequence[:4])[1:]
        assert all(r.status is TrackingStatus.VALID and r.keyframe_index == 0 for r in results)
        return [r.covariance for r in results]

    for downscaled, own_size in zip(covariances(80), covariances(160)):
        np.testing.assert_allclose(downscaled, 2.0 * own_size, rtol=1e-4, atol=1e-15)


# ---------------------------------------------------------------------------------------------
# Camera models and stamps


class DistortingMatcher:
    """The oracle's exact matches as a camera with lens distortion would see them (raw pixels)."""

    def __init__(self, inner: OracleMatcher, camera: CameraModel) -> None:
        self.inner, self.camera = inner, camera

    def match(self, image0: np.ndarray, image1: np.ndarray, depth0: Optional[np.ndarray] = None,
              depth1: Optional[np.ndarray] = None) -> MatchResult:
        r = self.inner.match(image0, image1)
        return OracleMatcher._result(self.camera.distort(r.keypoints0), self.camera.distort(r.keypoints1))


def test_distortion_is_honoured_and_tracks_stay_raw_pixels(small_sequence: list[StereoFrame]) -> None:
    frames = small_sequence
    K = frames[0].K
    camera = CameraModel.from_fields(160, 120, K.ravel(), [-0.25, 0.08, 0.001, -0.001, 0.0], "plumb_bob", None)
    matcher = DistortingMatcher(OracleMatcher(frames), camera)
    frontend = FrontEnd(matcher, SMALL)
    honoured = [frontend.process(f.left, f.stamp_s, camera, depth=f.left_depth) for f in frames]
    frontend = FrontEnd(matcher, SMALL)
    ignored = [frontend.process(f.left, f.stamp_s, f.K, depth=f.left_depth) for f in frames]

    def worst_error(results: list[FrameResult]) -> float:
        return max(np.linalg.norm(r.T_world_camera[:3, 3] - gt_pose(frames, i)[:3, 3]) for i, r in enumerate(results))

    # Honoured: 3.7 mm (depth is looked up at the nearest raw pixel, no longer the oracle's exact
    # grid pixel); ignored: 48 mm.
    assert worst_error(honoured) < 5e-3 and worst_error(ignored) > 5 * worst_error(honoured)
    r = honoured[-1]
    assert len(r.tracks) > 20
    # pixels are raw (distorted), normalized are the undistorted rays
    np.testing.assert_allclose(camera.undistort(r.tracks.pixels), r.tracks.normalized * K[[0, 1], [0, 1]] + K[:2, 2],
                               atol=1e-3)
    assert np.abs(camera.undistort(r.tracks.pixels) - r.tracks.pixels).max() > 0.5


def _frame_messages(frame: StereoFrame, stamp_ns: int, info_size: tuple[int, int], K: np.ndarray) -> FrameMessages:
    image = numpy_to_image(frame.left, "rgb8", stamp_ns, "cam")
    info = CameraInfo(width=info_size[0], height=info_size[1], distortion_model="plumb_bob")
    info.k = np.asarray(K, np.float64).ravel()
    info.header = image.header
    return FrameMessages(image=image, camera_info=info)


def test_pipeline_refuses_zero_stamps_and_foreign_camera_info(small_sequence: list[StereoFrame]) -> None:
    frames = small_sequence
    pipeline = FrontEndPipeline(OracleMatcher(frames), SMALL)
    for f in frames[:3]:  # a driver without a clock: every stamp 0
        with pytest.raises(InputProblem) as info:
            pipeline.process(_frame_messages(f, 0, (160, 120), f.K))
        assert info.value.kind is ProblemKind.ZERO_STAMP and "stamp is 0" in str(info.value)
    assert pipeline.state.frames == 0 and pipeline.state.resets == 0
    with pytest.raises(InputProblem) as info:  # camera_info of a 4:3 camera on 16:9-shaped data
        pipeline.process(_frame_messages(frames[0], 10**9, (160, 90), frames[0].K))
    assert info.value.kind is ProblemKind.CAMERA_INFO_SIZE_MISMATCH and "160x90" in str(info.value)
    # camera_info for 320x240 on 160x120 images: K scaled, said once, tracking as with the right K
    K_big = np.array([[2.0, 0.0, 0.5], [0.0, 2.0, 0.5], [0.0, 0.0, 1.0]]) @ frames[0].K
    records = [pipeline.process(_frame_messages(f, 10**9 + i * 10**8, (320, 240), K_big))
               for i, f in enumerate(frames[:4])]
    said = [p for r in records for p in r.problems if p.kind is ProblemKind.CAMERA_INFO_SCALED]
    assert len(said) == 1 and "320x240" in said[0].message
    assert all(r.result.status is not TrackingStatus.LOST for r in records)  # no depth: LOW_PARALLAX first
    assert rotation_angle_deg(records[-1].result.T_world_camera[:3, :3].T @ gt_pose(frames, 3)[:3, :3]) < 0.5


def test_published_covariance_says_scale_free(small_sequence: list[StereoFrame]) -> None:
    """Scale-free odometry is not "metres, uncertain": its published covariance marks the
    position's magnitude unknown (stfm_core.pose.magnitude_unknown); metric odometry does not."""
    from stfm_core.frontend import published_covariance
    from stfm_core.pose import magnitude_unknown

    frames = small_sequence[:8]
    for depth in (False, True):
        results = run(FrontEnd(OracleMatcher(frames), SMALL), frames, depth=depth)
        moved = [r for r in results if np.linalg.norm(r.T_world_camera[:3, 3]) > 0]
        assert moved and all(r.metric_scale is depth for r in results)
        for r in moved:
            published = published_covariance(r.T_world_camera, r.world_covariance, r.metric_scale)
            assert magnitude_unknown(published, r.T_world_camera[:3, 3]) is (not depth)
            np.testing.assert_allclose(published, published.T)



# ---------------------------------------------------------------------------------------------
# Covariances of PnP on triangulated depths (stfm_core.frontend.uncertainty)

FOCAL_PX = 500.0
K_VGA = np.array([[FOCAL_PX, 0.0, 320.0], [0.0, FOCAL_PX, 240.0], [0.0, 0.0, 1.0]])
# The pair's (keyframe in previous keyframe) error: 2 mm, 1 mrad per axis, some correlation.
PAIR_COVARIANCE = np.diag([2e-3, 2e-3, 2e-3, 1e-3, 1e-3, 1e-3]) ** 2
PAIR_COVARIANCE[0, 4] = PAIR_COVARIANCE[4, 0] = 0.5 * 2e-3 * 1e-3


def _pose(rotation: Sequence[float] | np.ndarray, translation: Sequence[float] | np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rotation, np.float64))[0]
    T[:3, 3] = translation
    return T


def _exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) exp of (translation, rotation), to first order in the translation (errors are small)."""
    return _pose(xi[3:], xi[:3])


def _scene(rng: np.random.Generator, n: int = 300) -> np.ndarray:
    """(n, 3) points in front of the first camera, 2-5 m deep, filling a 640x480 view."""
    z = rng.uniform(2.0, 5.0, n)
    uv = rng.uniform([20, 20], [620, 460], (n, 2))
    return backproject(uv, z, K_VGA)


def _draw(points_w: np.ndarray, cameras: Sequence[np.ndarray], pixel_std: float,
          rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One noisy draw of scale-free tracking, as `FrontEnd` does it, along camera poses
    (T_world_camera, the world = camera 0 at the identity): the pair (0, cameras[0]) with a pose
    error drawn from PAIR_COVARIANCE; depths triangulated in cameras[0] from noisy pixels with
    that pose; every further camera tracked by PnP on the current keyframe's depths, all but the
    last becoming the next keyframe (their depths carried over). Returns the errors of the last
    camera's relative and world poses with their predicted covariances, the world covariance had
    the chain taken its links as independent, and the relative covariance of depths taken as exact."""
    def pixels(T_w_cam: np.ndarray) -> np.ndarray:
        T = se3_inverse(T_w_cam)
        return project(points_w @ T[:3, :3].T + T[:3, 3], K_VGA) + rng.normal(0.0, pixel_std, (len(points_w), 2))

    u0, u_key = pixels(np.eye(4)), pixels(cameras[0])
    T_wk_hat = cameras[0] @ _exp(-rng.multivariate_normal(np.zeros(6), PAIR_COVARIANCE))  # truth = estimate exp(delta)
    T_0k_hat = se3_inverse(T_wk_hat)
    X0 = triangulate(u0, u_key, T_0k_hat, K_VGA, K_VGA, 0.5)
    depth = X0 @ T_0k_hat[2, :3] + T_0k_hat[2, 3]
    var_z, G = triangulated_depths(u0, u_key, T_0k_hat, K_VGA, K_VGA, pixel_std**2)
    none = DepthErrors(np.zeros(len(u0)), np.zeros((len(u0), 0)))
    errors, cross = keyframe_depth_errors(np.zeros(len(u0)), none, G, np.zeros((6, 0)), PAIR_COVARIANCE,
                                          np.zeros((6, 0)), var_z)
    world_k, independent_k = PAIR_COVARIANCE, PAIR_COVARIANCE
    out: dict[str, np.ndarray] = {}
    for n, T_w_cam in enumerate(cameras[1:], start=2):
        u = pixels(T_w_cam)
        motion = estimate_motion(u_key, u, depth, K_VGA, K_VGA, (480, 640), True, FrontEndConfig(), errors)
        exact = estimate_motion(u_key, u, depth, K_VGA, K_VGA, (480, 640), True, FrontEndConfig())
        assert motion is not None and exact is not None and motion.sensitivity is not None
        T_kc = se3_inverse(motion.T_0to1)
        world, frame_cross = chain_covariance(T_kc, world_k, cross, motion.covariance, motion.sensitivity)
        independent, _ = chain_covariance(T_kc, independent_k, np.zeros_like(cross), motion.covariance,
                                          motion.sensitivity)
        out = {"relative error": right_error(T_kc, se3_inverse(cameras[n - 2]) @ T_w_cam),
               "relative covariance": motion.covariance, "exact-depth covariance": exact.covariance,
               "world error": right_error(T_wk_hat @ T_kc, T_w_cam), "world covariance": world,
               "independent world covariance": independent,
               "inlier fraction": np.array(motion.num_inliers / len(u0))}
        if n < len(cameras):  # the frame becomes the keyframe: FrontEnd._promote
            depth, along_ray, G = transferred_depths(backproject(u_key, depth, K_VGA), motion.T_0to1)
            errors, cross = keyframe_depth_errors(along_ray, errors, G, motion.sensitivity, motion.covariance,
                                                  frame_cross, np.zeros(len(depth)))
            u_key, T_wk_hat, world_k, independent_k = u, T_wk_hat @ T_kc, world, independent
    return out


def right_error(T_est: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """(6,) xi with T_gt = T_est exp(xi) to first order (translation, rotation), the covariances' convention."""
    R = T_est[:3, :3]
    return np.concatenate([R.T @ (T_gt[:3, 3] - T_est[:3, 3]), cv2.Rodrigues(R.T @ T_gt[:3, :3])[0].ravel()])


KEYFRAME_1 = _pose([0.0, -0.02, 0.0], [0.1, 0.0, 0.0])
BEYOND = _pose([0.01, -0.04, 0.0], [0.2, 0.02, 0.05])  # two baselines on
BACK = _pose([0.0, 0.01, 0.0], [-0.02, 0.01, 0.0])  # back past the first camera
FURTHER = _pose([0.01, -0.07, 0.0], [0.3, 0.03, 0.08])


@pytest.mark.parametrize("path", ["beyond", "back", "two keyframes on"])
def test_pnp_on_triangulated_depths_covariance_matches_monte_carlo(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Known answer: pixel noise of known std on all matches and a pair pose error drawn from its
    covariance; the spread of the PnP pose of a frame tracked on the triangulated depths (and of
    its world pose, the keyframes' errors included) matches the predicted covariance per axis
    within a factor 1.5 -- for a frame beyond the keyframe, one that went back past the first
    camera (where the errors of keyframe and frame cancel), and one tracked on depths carried on
    to a second keyframe. The matcher's shared error is switched off (SYSTEMATIC_PIXEL_STD 0):
    this noise has none."""
    monkeypatch.setattr(stfm_core.pose, "SYSTEMATIC_PIXEL_STD", 0.0)
    rng = np.random.default_rng(0)
    points_w = _scene(rng)
    cameras = {"beyond": [KEYFRAME_1, BEYOND], "back": [KEYFRAME_1, BACK],
               "two keyframes on": [KEYFRAME_1, BEYOND, FURTHER]}[path]
    draws = [_draw(points_w, cameras, 0.3, rng) for _ in range(200)]
    assert min(d["inlier fraction"] for d in draws) > 0.8, "RANSAC outliers would trim the error distribution"

    def ratio(error: str, covariance: str) -> np.ndarray:
        """Empirical / predicted sigma per axis."""
        empirical = np.array([d[error] for d in draws]).std(axis=0)
        return empirical / np.sqrt(np.mean([np.diag(d[covariance]) for d in draws], axis=0))

    for kind in ("relative", "world"):
        r = ratio(f"{kind} error", f"{kind} covariance")
        assert np.all((r > 1 / 1.5) & (r < 1.5)), f"{kind}: empirical / predicted sigma {r.round(2)}"
    # The test has teeth: depths taken as exact (the old model) are too confident.
    too_confident = ratio("relative error", "exact-depth covariance")
    assert np.sum(too_confident > 1.5) >= 2 and np.max(too_confident) > 2.5, too_confident.round(2)
    if path == "back":  # and the chain's links are not independent
        assert np.min(ratio("world error", "independent world covariance")) < 0.5


def test_narrow_baseline_gives_a_larger_covariance_than_a_wide_one() -> None:
    """The same frame tracked on depths triangulated over a 3 cm and over a 15 cm baseline (same
    pair error, same pixel noise): the narrow baseline's depths are worse, so is the pose -- in
    every axis, and most along the motion (x), whose length the depths alone fix (its direction
    and the rotation also come from the epipolar geometry, which a poor depth does not spoil)."""
    rng = np.random.default_rng(1)
    points_w = _scene(rng)
    sigma = {}
    for baseline in (0.03, 0.15):
        draw = _draw(points_w, [_pose([0.0, -0.01, 0.0], [baseline, 0.0, 0.0]), BEYOND], 0.3, np.random.default_rng(2))
        sigma[baseline] = np.sqrt(np.diag(draw["relative covariance"]))
    ratio = sigma[0.03] / sigma[0.15]
    assert np.all(ratio > 1.0) and ratio[0] > 4.0 and ratio[0] == ratio.max(), ratio.round(2)


def test_pnp_inlier_without_its_own_depth_gives_a_finite_covariance() -> None:
    """Two matches rounding to one keyframe pixel, one of them without depth: PnP samples the other's
    depth for both and may keep both as inliers; the covariance must come from the one with depth
    only (a NaN here once crashed the keyframe switch of a KITTI clip)."""
    rng = np.random.default_rng(3)
    K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    kpts0 = np.stack([rng.uniform(40, 600, 80), rng.uniform(40, 440, 80)], axis=1).round()
    depth0 = rng.uniform(3.0, 8.0, 80)
    kpts0 = np.concatenate([kpts0, kpts0[:10] + 0.2])  # same rounded pixels as the first ten
    depth0 = np.concatenate([depth0, np.full(10, np.nan)])
    T = _pose([0.0, 0.02, 0.0], [0.3, 0.0, 0.05])
    points1 = backproject(kpts0, np.concatenate([depth0[:80], depth0[:10]]), K) @ T[:3, :3].T + T[:3, 3]
    kpts1 = project(points1, K)
    errors = DepthErrors(np.full(90, 0.01), np.zeros((90, 6)))
    motion = estimate_motion(kpts0, kpts1, depth0, K, K, (480, 640), True, FrontEndConfig(), depth_errors=errors)
    assert motion is not None and motion.translation_observed
    assert np.all(np.isfinite(motion.covariance)) and np.all(np.isfinite(motion.sensitivity))
    np.testing.assert_allclose(motion.T_0to1, T, atol=1e-3)


def test_too_few_depths_for_pnp_still_give_a_scaled_pose_and_a_new_keyframe() -> None:
    """A keyframe with depth on only 8 of its 200 matched points (fewer than min_pnp_points, as when its
    tracks run out): the two-view pose is scaled by those 8 depths instead of falling back to rotation
    only, asks for a keyframe switch, and the spread of its baseline length over 100 draws (pixel noise
    0.3 px, 3 % depth noise) matches the predicted standard deviation within a factor 1.5."""
    rng = np.random.default_rng(5)
    points0 = _scene(rng, 200)
    T = _pose([0.0, 0.03, 0.0], [0.25, 0.0, 0.1])
    config = FrontEndConfig()
    lengths, predicted = [], []
    for _ in range(100):
        kpts0 = project(points0, K_VGA) + rng.normal(0, 0.3, (200, 2))
        kpts1 = project(points0 @ T[:3, :3].T + T[:3, 3], K_VGA) + rng.normal(0, 0.3, (200, 2))
        depth0 = np.full(200, np.nan)
        depth0[:8] = points0[:8, 2] * (1 + rng.normal(0, 0.03, 8))
        assert 8 < config.min_pnp_points
        motion = estimate_motion(kpts0, kpts1, depth0, K_VGA, K_VGA, (480, 640), True, config)
        assert motion is not None and motion.status is TrackingStatus.VALID
        assert motion.translation_observed and motion.needs_keyframe
        assert rotation_angle_deg(motion.T_0to1[:3, :3].T @ T[:3, :3]) < 0.5
        t_kc = se3_inverse(motion.T_0to1)[:3, 3]
        direction = t_kc / np.linalg.norm(t_kc)
        lengths.append(np.linalg.norm(t_kc))
        predicted.append(np.sqrt(direction @ motion.covariance[:3, :3] @ direction))
    truth = np.linalg.norm(se3_inverse(T)[:3, 3])
    assert abs(np.median(lengths) / truth - 1) < 0.03
    ratio = np.std(lengths) / np.sqrt(np.mean(np.square(predicted)))
    assert 1 / 1.5 < ratio < 1.5, f"empirical / predicted sigma {ratio:.2f} (measured 1.29)"


def test_pnp_on_few_depths_asks_for_a_keyframe_before_they_run_out() -> None:
    """PnP on a keyframe whose tracks carry depths (a scale-free segment): with 40 of its 300 verified
    matches backed by a depth (more than min_pnp_points, fewer than keyframe_min_inliers) the pose is
    VALID and asks for a keyframe switch, so the tracks get new depths while PnP still works; with 200
    it does not."""
    rng = np.random.default_rng(11)
    points0 = _scene(rng, 300)
    T = _pose([0.0, 0.02, 0.0], [0.1, 0.0, -0.2])
    kpts0 = project(points0, K_VGA) + rng.normal(0, 0.3, (300, 2))
    kpts1 = project(points0 @ T[:3, :3].T + T[:3, 3], K_VGA) + rng.normal(0, 0.3, (300, 2))
    config = FrontEndConfig()
    for num_depths, switch in ((40, True), (200, False)):
        assert config.min_pnp_points < num_depths
        depth0 = np.full(300, np.nan)
        depth0[:num_depths] = points0[:num_depths, 2]
        errors = DepthErrors(np.where(np.isfinite(depth0), 1e-4, 0.0), np.zeros((300, 0)))
        motion = estimate_motion(kpts0, kpts1, depth0, K_VGA, K_VGA, (480, 640), True, config, errors)
        assert motion is not None and motion.status is TrackingStatus.VALID and motion.num_inliers > 250
        assert motion.needs_keyframe is switch, num_depths


def test_forward_motion_below_the_parallax_gate_initialises_when_its_direction_is_known() -> None:
    """A keyframe without depth and 1000 matches (0.3 px noise): 30 cm forward gives a median parallax
    of 20 px, below a 40 px gate, but an expansion no rotation mimics (direction std 0.8 deg): with
    max_direction_std_deg 1 the unit translation is taken (VALID, within 3 deg of the truth); with 0 the
    gate alone decides (LOW_PARALLAX). A 2 cm sideways step (1-3 px), which a rotation nearly mimics
    (direction std 6-12 deg), stays LOW_PARALLAX."""
    rng = np.random.default_rng(3)
    points0 = _scene(rng, 1000)
    no_depth = np.full(1000, np.nan)

    def motion(T: np.ndarray, max_direction_std_deg: float) -> MotionEstimate:
        kpts0 = project(points0, K_VGA) + rng.normal(0, 0.3, (1000, 2))
        kpts1 = project(points0 @ T[:3, :3].T + T[:3, 3], K_VGA) + rng.normal(0, 0.3, (1000, 2))
        config = FrontEndConfig(min_parallax_px=40.0, max_direction_std_deg=max_direction_std_deg)
        estimate = estimate_motion(kpts0, kpts1, no_depth, K_VGA, K_VGA, (480, 640), False, config)
        assert estimate is not None
        return estimate

    forward, sideways = _pose([0, 0, 0], [0, 0, -0.3]), _pose([0, 0, 0], [-0.02, 0, 0])
    taken = motion(forward, 1.0)
    assert taken.status is TrackingStatus.VALID and taken.translation_observed and taken.parallax_px < 40.0
    t = se3_inverse(taken.T_0to1)[:3, 3]
    assert np.degrees(np.arccos(t @ [0, 0, 1.0] / np.linalg.norm(t))) < 3.0
    assert motion(forward, 0.0).status is TrackingStatus.LOW_PARALLAX
    for max_direction_std_deg in (0.0, 1.0, 2.0):
        assert motion(sideways, max_direction_std_deg).status is TrackingStatus.LOW_PARALLAX


class HalfRefinedMatcher:
    """The oracle's matches, every other one marked refined (exact) and the rest 2 px off per axis
    (seeded), as `stfm_core.Matcher` reports them with `MatchResult.refined`."""

    def __init__(self, inner: OracleMatcher) -> None:
        self.inner = inner
        self.rng = np.random.default_rng(0)

    def match(self, image0: np.ndarray, image1: np.ndarray, depth0: Optional[np.ndarray] = None,
              depth1: Optional[np.ndarray] = None) -> MatchResult:
        r = self.inner.match(image0, image1)
        refined = np.arange(len(r)) % 2 == 0
        noise = np.where(refined[:, None], 0.0, self.rng.normal(0.0, 2.0, r.keypoints1.shape))
        noisy = OracleMatcher._result(r.keypoints0, r.keypoints1 + noise)
        return MatchResult(noisy.keypoints0, noisy.keypoints1, noisy.confidence, noisy.coarse_keypoints0,
                           noisy.coarse_keypoints1, noisy.fine_std, refined=refined)


def test_tracking_uses_the_refined_matches_alone_when_there_are_enough(small_sequence: list[StereoFrame]) -> None:
    """Half the matches refined (exact), half 2 px off: by default only the refined half is tracked
    and the poses are exact; with refined_only_share 1 every match is used and the poses are not."""
    def run_with(share: float) -> tuple[float, float]:
        frontend = FrontEnd(HalfRefinedMatcher(OracleMatcher(small_sequence)), replace(SMALL, refined_only_share=share))
        results = run(frontend, small_sequence[:6])[1:]
        assert all(r.status is TrackingStatus.VALID for r in results)
        error = max(np.linalg.norm(r.T_world_camera[:3, 3] - gt_pose(small_sequence, i + 1)[:3, 3])
                    for i, r in enumerate(results))
        return sum(r.num_matches for r in results) / len(results), error

    (refined_matches, refined_error), (all_matches, all_error) = run_with(0.3), run_with(1.0)
    assert 0.45 < refined_matches / all_matches < 0.55
    assert refined_error < 1e-3 < all_error, (refined_error, all_error)
    with pytest.raises(InputError):
        FrontEndConfig(refined_only_share=1.5)
