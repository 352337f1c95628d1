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
from stfm_core.frontend.motion import backproject, project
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
