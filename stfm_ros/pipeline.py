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
from dataclasses import dataclass, field
from typing import Any, Optional, Union

import numpy as np

from stfm_core import Matcher
from stfm_core.errors import InputError
from stfm_core.frontend import SiftMatcher
from stfm_core.geometry import RelativePose, estimate_pose_pnp, estimate_relative_pose, se3_inverse

from .conversions import camera_info_to_K, depth_to_metres, image_to_matcher_input, match_dtype, stamp_to_ns
from .problems import InputProblem, ProblemKind

# Translation variance (m^2) published when only the direction of the translation is known (the
# student's essential matrix has no scale): large enough that any fusion ignores the magnitude.
UNKNOWN_SCALE_VARIANCE = 1e6

# What a node runs: the stfm model, or OpenCV SIFT (``weights: sift``) as a classical baseline.
AnyMatcher = Union[Matcher, SiftMatcher]


@dataclass(frozen=True)
class PipelineSettings:
    """Matcher settings (applied to the model before each pair) and pose-estimation settings.

    ``max_matches`` / ``resize_long_side`` None: keep all matches / the input size.
    ``ransac_threshold_px``: inlier threshold in pixels (essential matrix and PnP reprojection).
    ``min_inliers``: fewer RANSAC inliers than this and no pose is reported.
    """

    match_threshold: float = 0.2
    window_size: int = 5
    border_rm: int = 2
    max_matches: Optional[int] = None
    resize_long_side: Optional[int] = 320
    ransac_threshold_px: float = 1.0
    ransac_confidence: float = 0.99999
    min_inliers: int = 15

    def apply_to(self, matcher: AnyMatcher) -> None:
        """Set the live matcher attributes (validated by the matcher; raises InputError). Other
        pair matchers (SiftMatcher) have none of these settings and are left as they are."""
        if not isinstance(matcher, Matcher):
            return
        for name in ("match_threshold", "window_size", "border_rm", "max_matches", "resize_long_side"):
            if getattr(matcher, name) != getattr(self, name):
                setattr(matcher, name, getattr(self, name))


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
    (0 = invalid) or None; K: (3, 3) float64 or None when camera_info is missing or unusable."""

    stamp_ns: int
    frame_id: str
    image0: np.ndarray
    image1: np.ndarray
    depth0: Optional[np.ndarray]
    depth1: Optional[np.ndarray]
    K0: Optional[np.ndarray]
    K1: Optional[np.ndarray]
    problems: list[Problem] = field(default_factory=list)


@dataclass
class PoseEstimate:
    """Relative pose ``X1 = R X0 + t`` (T_0to1) with its quality.

    metric: True when t is in metres (teacher/PnP), False when t is a unit direction (student).
    covariance: (6, 6) over (x, y, z, rot x, rot y, rot z) of the published pose (camera 1 in
    camera 0's frame); for a unit direction the translation block is UNKNOWN_SCALE_VARIANCE.
    """

    relative: RelativePose
    metric: bool
    covariance: np.ndarray

    @property
    def T_1in0(self) -> np.ndarray:
        """(4, 4) pose of camera 1 in camera 0's frame (maps camera-1 points to camera-0 points)."""
        return se3_inverse(self.relative.T_0to1)

    @property
    def num_inliers(self) -> int:
        return self.relative.num_inliers


@dataclass
class MatchedPair:
    """A decoded pair and its matches, before the pose.

    matches: (N,) structured array of match_dtype: float32 x0 y0 x1 y1 confidence (pixels of the
    images as given; + depth0 in metres at (x0, y0), 0 = invalid, in teacher mode), strongest first.
    """

    decoded: DecodedPair
    matches: np.ndarray
    decode_s: float
    match_s: float

    @property
    def stamp_ns(self) -> int:
        return self.decoded.stamp_ns

    @property
    def frame_id(self) -> str:
        return self.decoded.frame_id

    @property
    def keypoints(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) float64 pixels in image0 and image1."""
        m = self.matches
        return np.stack([m["x0"], m["y0"]], 1).astype(np.float64), np.stack([m["x1"], m["y1"]], 1).astype(np.float64)


@dataclass
class Timings:
    """Seconds spent in each stage of one pair."""

    decode_s: float = 0.0
    match_s: float = 0.0
    pose_s: float = 0.0

    @property
    def total_s(self) -> float:
        return self.decode_s + self.match_s + self.pose_s


@dataclass
class PairResult:
    """Everything the pipeline found for one pair: the matches and the pose.

    pose: None when skipped, and then pose_skipped_reason says why. inliers: (N,) bool over the
    matches, or None. problems: what was wrong with the pair without stopping it.
    """

    matched: MatchedPair
    pose: Optional[PoseEstimate]
    pose_skipped_reason: Optional[str]
    inliers: Optional[np.ndarray]
    problems: list[Problem]
    timings: Timings

    @property
    def stamp_ns(self) -> int:
        return self.matched.stamp_ns

    @property
    def frame_id(self) -> str:
        return self.matched.frame_id

    @property
    def matches(self) -> np.ndarray:
        return self.matched.matches

    @property
    def decoded(self) -> DecodedPair:
        return self.matched.decoded


class MatchingPipeline:
    """decode -> match -> pose for one pair at a time: ``process`` = ``estimate(match(inputs))``;
    the node calls the two halves so that it can publish the matches before the pose is done.

    ``matcher`` and ``settings`` may be replaced between calls (each call reads them once), so
    a node can swap weights or change thresholds from another thread without locks.
    """

    def __init__(self, matcher: AnyMatcher, settings: PipelineSettings = PipelineSettings()) -> None:
        self.matcher = matcher
        self.settings = settings

    def process(self, inputs: PairMessages) -> PairResult:
        """Run one pair. Raises InputProblem when the pair cannot be matched at all."""
        return self.estimate(self.match(inputs))

    def match(self, inputs: PairMessages) -> MatchedPair:
        """Decode and match. Raises InputProblem when the pair cannot be matched at all."""
        matcher = self.matcher
        t0 = time.perf_counter()
        decoded = decode_pair(inputs, need_depth=matcher.is_teacher)
        t1 = time.perf_counter()
        self.settings.apply_to(matcher)
        try:
            result = matcher.match(decoded.image0, decoded.image1, decoded.depth0, decoded.depth1)
        except InputError as exc:
            raise InputProblem(ProblemKind.MATCHER_ERROR, f"the matcher rejected the pair: {exc}") from exc
        t2 = time.perf_counter()
        matches = np.empty(len(result), dtype=match_dtype(with_depth=matcher.is_teacher))
        matches["x0"], matches["y0"] = result.keypoints0[:, 0], result.keypoints0[:, 1]
        matches["x1"], matches["y1"] = result.keypoints1[:, 0], result.keypoints1[:, 1]
        matches["confidence"] = result.confidence
        if decoded.depth0 is not None:
            matches["depth0"] = sample_depth(decoded.depth0, result.keypoints0)
        return MatchedPair(decoded=decoded, matches=matches, decode_s=t1 - t0, match_s=t2 - t1)

    def estimate(self, matched: MatchedPair) -> PairResult:
        """Add the relative pose (or the reason there is none)."""
        t0 = time.perf_counter()
        kpts0, kpts1 = matched.keypoints
        pose, pose_problem = estimate_pose(kpts0, kpts1, matched.decoded, self.settings)
        pose_s = time.perf_counter() - t0
        return PairResult(
            matched=matched,
            pose=pose,
            pose_skipped_reason=None if pose_problem is None else pose_problem.message,
            inliers=None if pose is None else pose.relative.inliers,
            problems=matched.decoded.problems + ([pose_problem] if pose_problem is not None else []),
            timings=Timings(decode_s=matched.decode_s, match_s=matched.match_s, pose_s=pose_s),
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
    K0, K1 = camera_info_to_K(inputs.camera_info0), camera_info_to_K(inputs.camera_info1)
    return DecodedPair(
        stamp_ns=stamp_to_ns(inputs.image0.header.stamp),
        frame_id=str(inputs.image0.header.frame_id),
        image0=image0, image1=image1, depth0=depth0, depth1=depth1, K0=K0, K1=K1, problems=problems,
    )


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
    kpts0: np.ndarray, kpts1: np.ndarray, decoded: DecodedPair, settings: PipelineSettings
) -> tuple[Optional[PoseEstimate], Optional[Problem]]:
    """Relative pose of the pair (metric by PnP when depth0 is there), or (None, why not)."""
    missing = [name for name, K in (("camera_info0", decoded.K0), ("camera_info1", decoded.K1)) if K is None]
    if missing:
        return None, Problem(ProblemKind.CAMERA_INFO_MISSING,
                             f"no pose: {' and '.join(missing)} missing or without a usable K (all zero?)")
    assert decoded.K0 is not None and decoded.K1 is not None
    metric = decoded.depth0 is not None
    if decoded.depth0 is not None:
        relative = estimate_pose_pnp(kpts0, kpts1, decoded.depth0, decoded.K0, decoded.K1,
                                     thresh_px=settings.ransac_threshold_px,
                                     confidence=settings.ransac_confidence)
    else:
        relative = estimate_relative_pose(kpts0, kpts1, decoded.K0, decoded.K1,
                                          thresh_px=settings.ransac_threshold_px,
                                          confidence=settings.ransac_confidence)
    method = "PnP" if metric else "essential-matrix"
    if relative is None:
        return None, Problem(ProblemKind.POSE_FAILED, f"no pose: {method} RANSAC found none from {len(kpts0)} matches")
    if relative.num_inliers < settings.min_inliers:
        return None, Problem(ProblemKind.POSE_FAILED,
                             f"no pose: {relative.num_inliers} {method} inliers < min_inliers {settings.min_inliers}")
    focal = float(np.mean([decoded.K0[0, 0], decoded.K0[1, 1], decoded.K1[0, 0], decoded.K1[1, 1]]))
    inlier_depth = None if decoded.depth0 is None else sample_depth(decoded.depth0, kpts0[relative.inliers])
    covariance = pose_covariance(relative.num_inliers, focal, settings.ransac_threshold_px, inlier_depth)
    return PoseEstimate(relative=relative, metric=metric, covariance=covariance), None


def pose_covariance(num_inliers: int, focal_px: float, noise_px: float,
                    inlier_depth: Optional[np.ndarray]) -> np.ndarray:
    """First-order (6, 6) covariance over (x, y, z, rot x, rot y, rot z).

    Why this shape: with n inliers of pixel noise ~noise_px, a direction is known to about
    noise_px / f / sqrt(n) rad. Rotation gets that variance; a metric translation gets it scaled
    by the median inlier depth (inlier_depth, metres: an angular error at the scene's distance).
    Without depth the translation is a unit direction with no scale, and its block says so with
    UNKNOWN_SCALE_VARIANCE.
    """
    angle_var = (noise_px / focal_px) ** 2 / max(num_inliers, 1)
    covariance = np.zeros((6, 6))
    covariance[3:, 3:] = np.eye(3) * angle_var
    if inlier_depth is None:
        covariance[:3, :3] = np.eye(3) * UNKNOWN_SCALE_VARIANCE
    else:
        valid = inlier_depth[inlier_depth > 0]
        scale = float(np.median(valid)) if valid.size else 1.0
        covariance[:3, :3] = np.eye(3) * angle_var * scale ** 2
    return covariance
