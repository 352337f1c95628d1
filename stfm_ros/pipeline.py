"""The one matching pipeline shared by the node, the bag replay and Python users.

    messages (Image, CameraInfo, depth) -> decode -> Matcher.match -> relative pose -> PairResult

No rclpy and no node state here: inputs are duck-typed messages (rclpy or rosbags), outputs are
plain dataclasses; ``messages.py`` turns a PairResult into ROS messages.

Pose: the student (RGB) gives a relative pose from the essential matrix, so its translation is a
unit vector; the teacher (RGB-D) solves PnP on the depth-backed matches, so its translation is in
metres. Both need K of both cameras; without them the matches are still returned and the reason
the pose was skipped is said.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields, replace
from typing import Any, Optional

import numpy as np

from stfm_core import Matcher
from stfm_core.camera import CameraModel, CameraModelError
from stfm_core.errors import InputError
from stfm_core.matcher import REFINED_ONLY_SHARE, precise_matches
from stfm_core.matchers import PairMatcher, matcher_pixel_scale
from stfm_core.pose import EstimatedPose, essential_pose, pixel_error_scale, pnp_pose
from stfm_core.settings import MatchSettings

from .conversions import depth_to_metres, image_to_matcher_input, stamp_to_ns
from .problems import InputProblem, ProblemKind


@dataclass(frozen=True)
class PipelineSettings:
    """Matcher settings (applied to the model before each pair) and pose-estimation settings.

    ``match``: the stfm matcher's live settings (stfm_core.settings.MatchSettings, checked there).
    ``ransac_threshold_px``: inlier threshold in pixels (essential matrix and PnP reprojection).
    ``min_inliers``: fewer RANSAC inliers than this and no pose is reported.
    ``refined_only_share``: the pose rests on the matches refined at full resolution alone when they
    are at least this share of all (`stfm_core.matcher.precise_matches`; 1 = all).
    """

    match: MatchSettings = MatchSettings()
    ransac_threshold_px: float = 1.0
    ransac_confidence: float = 0.99999
    min_inliers: int = 15
    refined_only_share: float = REFINED_ONLY_SHARE

    def apply_to(self, matcher: PairMatcher) -> None:
        """Give the stfm matcher these match settings. Other pair matchers (SiftMatcher) have none
        of these settings and are left as they are."""
        if isinstance(matcher, Matcher) and matcher.settings != self.match:
            matcher.settings = self.match


@dataclass
class PairMessages:
    """One synchronised set of input messages. Depth is used (and required) by the teacher only."""

    image0: Any
    image1: Any
    camera_info0: Optional[Any] = None
    camera_info1: Optional[Any] = None
    depth0: Optional[Any] = None
    depth1: Optional[Any] = None


@dataclass(frozen=True)
class Problem:
    """A problem with one pair that did not stop it (e.g. no K: matches without a pose)."""

    kind: ProblemKind
    message: str


@dataclass
class DecodedPair:
    """Numpy inputs of one pair. image: uint8 (H, W) or (H, W, 3) RGB; depth: (H, W) float32 metres
    (0 = invalid) or None; K: (3, 3) float64 intrinsics of the undistorted coordinates (camera.K),
    or None when camera_info is missing or unusable; camera: the model that undistorts the raw
    keypoints (None: K is a distortion-free pinhole)."""

    stamp_ns: int
    frame_id: str
    image0: np.ndarray
    image1: np.ndarray
    depth0: Optional[np.ndarray]
    depth1: Optional[np.ndarray]
    K0: Optional[np.ndarray]
    K1: Optional[np.ndarray]
    problems: list[Problem] = field(default_factory=list)
    camera0: Optional[CameraModel] = None
    camera1: Optional[CameraModel] = None
    camera_problem: Optional[Problem] = None  # why a camera_info cannot give a pose (then its K is None)


# The pose of a pair with its covariance: stfm_core.pose.EstimatedPose (relative = T_0to1, metric,
# covariance of the published pose of camera 1 in camera 0's frame, T_1in0, num_inliers).
PoseEstimate = EstimatedPose


@dataclass
class Timings:
    """Seconds spent in each stage of one pair (pose_s: 0 until the pose is estimated)."""

    decode_s: float = 0.0
    match_s: float = 0.0
    pose_s: float = 0.0

    @property
    def total_s(self) -> float:
        return self.decode_s + self.match_s + self.pose_s


@dataclass
class PairMatches:
    """A decoded pair and its matches, before the pose: the matcher's MatchResult arrays as it
    gave them, strongest first, in pixels of the images as given (x right, y down).

    keypoints0, keypoints1: (N, 2) float32; confidence: (N,) float32; depth0: (N,) float32 metres
    of depth0 at keypoints0 (nearest pixel, 0 = invalid) in teacher mode, else None. stamp_ns and
    frame_id are image0's (the header of every output). messages.py lays them out as messages.
    """

    stamp_ns: int
    frame_id: str
    decoded: DecodedPair
    keypoints0: np.ndarray
    keypoints1: np.ndarray
    confidence: np.ndarray
    depth0: Optional[np.ndarray]
    timings: Timings
    # found by the matcher's rotation / scale search in a turned or zoomed view (MatchResult.searched)
    searched: bool = False
    # (N,) bool: placed by the full-resolution refinement (MatchResult.refined); None: not said
    refined: Optional[np.ndarray] = None

    @property
    def num_matches(self) -> int:
        return len(self.confidence)


@dataclass
class PairResult(PairMatches):
    """Everything the pipeline found for one pair: the matches and the pose.

    pose: None when skipped, and then pose_skipped_reason says why. inliers: (N,) bool over the
    matches, or None. problems: what was wrong with the pair without stopping it.
    """

    pose: Optional[PoseEstimate] = None
    pose_skipped_reason: Optional[str] = None
    inliers: Optional[np.ndarray] = None
    problems: list[Problem] = field(default_factory=list)


class MatchingPipeline:
    """decode -> match -> pose for one pair at a time: ``process`` = ``estimate(match(inputs))``;
    the node calls the two halves so that it can publish the matches before the pose is done.

    ``matcher`` and ``settings`` may be replaced between calls (each call reads them once), so
    a node can swap weights or change thresholds from another thread without locks.
    """

    def __init__(self, matcher: PairMatcher, settings: PipelineSettings = PipelineSettings()) -> None:
        self.matcher = matcher
        self.settings = settings
        self._said: set[str] = set()  # CAMERA_INFO_SCALED notices already reported

    def process(self, inputs: PairMessages) -> PairResult:
        """Run one pair. Raises InputProblem when the pair cannot be matched at all."""
        return self.estimate(self.match(inputs))

    def match(self, inputs: PairMessages) -> PairMatches:
        """Decode and match. Raises InputProblem when the pair cannot be matched at all."""
        matcher = self.matcher
        t0 = time.perf_counter()
        decoded = decode_pair(inputs, need_depth=matcher.is_teacher)
        # A scaled camera_info is said once per size change, not on every pair.
        decoded.problems = [p for p in decoded.problems
                            if p.kind is not ProblemKind.CAMERA_INFO_SCALED or p.message not in self._said]
        self._said.update(p.message for p in decoded.problems if p.kind is ProblemKind.CAMERA_INFO_SCALED)
        t1 = time.perf_counter()
        self.settings.apply_to(matcher)
        try:
            result = matcher.match(decoded.image0, decoded.image1, decoded.depth0, decoded.depth1)
        except InputError as exc:
            raise InputProblem(ProblemKind.MATCHER_ERROR, f"the matcher rejected the pair: {exc}") from exc
        t2 = time.perf_counter()
        return PairMatches(
            stamp_ns=decoded.stamp_ns, frame_id=decoded.frame_id, decoded=decoded,
            keypoints0=np.asarray(result.keypoints0, np.float32).reshape(-1, 2),
            keypoints1=np.asarray(result.keypoints1, np.float32).reshape(-1, 2),
            confidence=np.asarray(result.confidence, np.float32).reshape(-1),
            depth0=None if decoded.depth0 is None else sample_depth(decoded.depth0, result.keypoints0),
            timings=Timings(decode_s=t1 - t0, match_s=t2 - t1),
            searched=result.searched is not None,
            refined=None if getattr(result, "refined", None) is None else np.asarray(result.refined, bool).reshape(-1))

    def estimate(self, matches: PairMatches) -> PairResult:
        """Add the relative pose (or the reason there is none)."""
        t0 = time.perf_counter()
        kpts0, kpts1 = matches.keypoints0.astype(np.float64), matches.keypoints1.astype(np.float64)
        precise = precise_matches(matches.refined, matches.num_matches, self.settings.refined_only_share)
        decoded = matches.decoded
        error_scale = pixel_error_scale(matcher_pixel_scale(self.matcher, decoded.image0.shape, decoded.image1.shape))
        pose, pose_problem = estimate_pose(kpts0[precise], kpts1[precise], decoded, self.settings,
                                           depth_at_kpts0=None if matches.depth0 is None else matches.depth0[precise],
                                           error_scale=error_scale)
        if pose is not None:  # inliers over every match: the imprecise ones are not
            inliers = np.zeros(matches.num_matches, bool)
            inliers[precise] = pose.relative.inliers
            pose = replace(pose, relative=replace(pose.relative, inliers=inliers))
        timings = replace(matches.timings, pose_s=time.perf_counter() - t0)
        return PairResult(
            **{f.name: getattr(matches, f.name) for f in fields(PairMatches)} | {"timings": timings},
            pose=pose,
            pose_skipped_reason=None if pose_problem is None else pose_problem.message,
            inliers=None if pose is None else pose.relative.inliers,
            problems=matches.decoded.problems + ([pose_problem] if pose_problem is not None else []),
        )


def decode_pair(inputs: PairMessages, need_depth: bool) -> DecodedPair:
    """Messages -> numpy. Raises InputProblem for an image or depth that cannot be used."""
    image0 = decode_message(image_to_matcher_input, inputs.image0, "image0")
    image1 = decode_message(image_to_matcher_input, inputs.image1, "image1")
    problems: list[Problem] = []
    if image0.shape[:2] != image1.shape[:2]:
        problems.append(Problem(
            ProblemKind.IMAGE_SIZE_MISMATCH,
            f"image0 is {image0.shape[1]}x{image0.shape[0]}, image1 {image1.shape[1]}x{image1.shape[0]}; "
            "matched anyway",
        ))
    depth0 = depth1 = None
    if need_depth:
        depth0 = decode_depth(inputs.depth0, image0, "depth0", problems)
        depth1 = decode_depth(inputs.depth1, image1, "depth1", problems)
    camera0, camera_problem0 = decode_camera(inputs.camera_info0, image0, "camera_info0", problems)
    camera1, camera_problem1 = decode_camera(inputs.camera_info1, image1, "camera_info1", problems)
    return DecodedPair(
        stamp_ns=stamp_to_ns(inputs.image0.header.stamp),
        frame_id=str(inputs.image0.header.frame_id),
        image0=image0, image1=image1, depth0=depth0, depth1=depth1,
        K0=None if camera0 is None else camera0.K, K1=None if camera1 is None else camera1.K, problems=problems,
        camera0=camera0, camera1=camera1, camera_problem=camera_problem0 or camera_problem1,
    )


def decode_camera(msg: Optional[Any], image: np.ndarray, name: str,
                  problems: list[Problem]) -> tuple[Optional[CameraModel], Optional[Problem]]:
    """camera_info -> the camera model for ``image`` (H, W[, 3]), or (None, why not).

    Missing or without a usable K: (None, None) (estimate_pose says camera_info_missing).
    An unsupported distortion, or a size of another aspect ratio than the image: (None, the
    problem). A size of the same aspect ratio: the model with K scaled, and a
    CAMERA_INFO_SCALED notice appended to ``problems``.
    """
    if msg is None:
        return None, None
    try:
        camera = CameraModel.from_camera_info(msg)
        camera, note = camera.for_image(image.shape[1], image.shape[0])
    except CameraModelError as exc:
        if exc.reason == "invalid":
            return None, None
        kind = (ProblemKind.CAMERA_INFO_SIZE_MISMATCH if exc.reason == "size_mismatch"
                else ProblemKind.CAMERA_INFO_UNUSABLE)
        return None, Problem(kind, f"no pose: {name}: {exc}")
    if note is not None:
        problems.append(Problem(ProblemKind.CAMERA_INFO_SCALED, f"{name}: {note}"))
    return camera, None


def decode_message(decoder: Any, msg: Any, name: str) -> Any:
    """decoder(msg), an InputProblem from it prefixed with the input's name."""
    try:
        return decoder(msg)
    except InputProblem as exc:
        raise InputProblem(exc.kind, f"{name}: {exc}") from exc


def decode_depth(msg: Optional[Any], image: np.ndarray, name: str, problems: list[Problem]) -> np.ndarray:
    """Depth message -> (H, W) float32 metres registered to ``image`` (0 = invalid); NaN/inf pixels
    are appended to ``problems`` as a notice. Raises InputProblem when missing or of another size."""
    if msg is None:
        raise InputProblem(ProblemKind.DEPTH_MISSING, f"teacher mode needs {name}, none was given")
    depth = decode_message(depth_to_metres, msg, name)
    if depth.metres.shape != image.shape[:2]:
        raise InputProblem(
            ProblemKind.DEPTH_SIZE_MISMATCH,
            f"{name} is {depth.metres.shape[1]}x{depth.metres.shape[0]} but its image is "
            f"{image.shape[1]}x{image.shape[0]}",
        )
    if depth.nonfinite:
        problems.append(Problem(ProblemKind.DEPTH_NONFINITE,
                                f"{name}: {depth.nonfinite} NaN/inf pixels treated as invalid"))
    return depth.metres


def sample_depth(depth: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """Depth (H, W) at keypoints (N, 2) (nearest pixel) -> (N,) float32, 0 outside the image."""
    h, w = depth.shape
    x = np.round(keypoints[:, 0]).astype(np.int64)
    y = np.round(keypoints[:, 1]).astype(np.int64)
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    out = np.zeros(len(keypoints), dtype=np.float32)
    out[inside] = depth[y[inside], x[inside]]
    return out


def estimate_pose(
    kpts0: np.ndarray, kpts1: np.ndarray, decoded: DecodedPair, settings: PipelineSettings,
    depth_at_kpts0: Optional[np.ndarray] = None, error_scale: float = 1.0,
) -> tuple[Optional[PoseEstimate], Optional[Problem]]:
    """Relative pose of the pair from raw-pixel matches (N, 2), (N, 2): undistorted with the
    pair's camera models, then metric by PnP when depth0 is there, else the essential matrix
    (stfm_core.pose, which also gives the covariance); or (None, why not). ``depth_at_kpts0``
    (N,): depth0 already sampled at kpts0 (the pipeline has it from matching); sampled here if None.
    ``error_scale``: the matcher's keypoint errors relative to their calibration, for the covariance
    (`stfm_core.pose.pixel_error_scale` of `stfm_core.matchers.matcher_pixel_scale`)."""
    if decoded.camera_problem is not None:
        return None, decoded.camera_problem
    missing = [name for name, K in (("camera_info0", decoded.K0), ("camera_info1", decoded.K1)) if K is None]
    if missing:
        return None, Problem(ProblemKind.CAMERA_INFO_MISSING,
                             f"no pose: {' and '.join(missing)} missing or without a usable K (all zero?)")
    assert decoded.K0 is not None and decoded.K1 is not None
    camera0 = decoded.camera0 or CameraModel.pinhole(decoded.K0)
    camera1 = decoded.camera1 or CameraModel.pinhole(decoded.K1)
    undistorted0, undistorted1 = camera0.undistort(kpts0), camera1.undistort(kpts1)
    metric = decoded.depth0 is not None
    if decoded.depth0 is not None:
        # Depth is registered to the raw image: looked up at the raw keypoints.
        if depth_at_kpts0 is None:
            depth_at_kpts0 = sample_depth(decoded.depth0, kpts0)
        pose = pnp_pose(undistorted0, undistorted1, depth_at_kpts0, camera0.K, camera1.K,
                        thresh_px=settings.ransac_threshold_px, confidence=settings.ransac_confidence,
                        error_scale=error_scale)
    else:
        pose = essential_pose(undistorted0, undistorted1, camera0.K, camera1.K,
                              thresh_px=settings.ransac_threshold_px, confidence=settings.ransac_confidence,
                              error_scale=error_scale)
    method = "PnP" if metric else "essential-matrix"
    if pose is None:
        return None, Problem(ProblemKind.POSE_FAILED, f"no pose: {method} RANSAC found none from {len(kpts0)} matches")
    if pose.num_inliers < settings.min_inliers:
        return None, Problem(ProblemKind.POSE_FAILED,
                             f"no pose: {pose.num_inliers} {method} inliers < min_inliers {settings.min_inliers}")
    return pose, None
