"""The front-end pipeline shared by the node's frontend mode and the bag replay.

    image (+ depth) + camera_info of its stamp (pairing.FrameAssembler) -> FrameMessages
        -> decode -> stfm_core.frontend.FrontEnd.process -> FrameRecord

No rclpy and no node state: inputs are duck-typed messages (rclpy or rosbags), outputs are plain
dataclasses; ``messages.py`` turns a FrameRecord into the ``tracks``, ``odometry`` and
``keyframe_pose`` messages.

Time: a frame whose stamp is not after the previous frame's (a bag played again, a simulator
restarted) starts the front end over (``FrameRecord.reset``) instead of being refused forever. A
frame stamped 0 (an unset header) is refused (``zero_stamp``): it cannot be ordered.

Camera: camera_info becomes a `stfm_core.camera.CameraModel` (distortion honoured, P for rectified
streams, size checked against the image as in the pair pipeline); tracks keep raw pixels (u, v)
and undistorted normalised coordinates (x, y).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any, Optional

import numpy as np

from stfm_core.errors import InputError
from stfm_core.frontend import FrameResult, FrontEnd, FrontEndConfig, TrackingStatus
from stfm_core.matcher import MatchResult
from stfm_core.matchers import PairMatcher
from stfm_core.settings import MatchSettings

from .conversions import image_to_matcher_input, stamp_to_ns
from .pipeline import PipelineSettings, Problem, decode_camera, decode_depth, decode_message
from .problems import InputProblem, ProblemKind


@dataclass
class FrameMessages:
    """The input messages of one frame; depth only when the front end is given depth."""

    image: Any
    camera_info: Optional[Any] = None
    depth: Optional[Any] = None


@dataclass(frozen=True)
class FrameTimings:
    """Seconds spent on one frame: decoding the messages, in the matcher (once per match the front
    end asked for) and in the front end's own geometry (RANSAC, PnP, track bookkeeping)."""

    decode_s: float
    match_s: float
    geometry_s: float

    @property
    def total_s(self) -> float:
        return self.decode_s + self.match_s + self.geometry_s


@dataclass(frozen=True)
class FrameRecord:
    """What the pipeline found for one frame. stamp_ns / frame_id: the image header's (the camera
    frame). reset: the front end started over before this frame (its stamp was not after the
    previous frame's). problems: notices that did not stop the frame (NaN depth pixels)."""

    stamp_ns: int
    frame_id: str
    result: FrameResult
    reset: bool
    problems: tuple[Problem, ...]
    timings: FrameTimings
    searched: bool = False  # a match of this frame came from the rotation / scale search (stfm_core.search)


@dataclass(frozen=True)
class TrackingState:
    """What a FrontEndPipeline has done since it was made, for /diagnostics and the replay summary.
    Replaced whole after every frame, so another thread may read it without a lock.

    status_counts: frames per TrackingStatus (index = its value); keyframes: frames reported as
    keyframes (each segment's first frame included); status, segment, track_count, metric_scale:
    of the last frame (None / 0 before the first)."""

    frames: int = 0
    keyframes: int = 0
    resets: int = 0
    status_counts: tuple[int, ...] = (0,) * len(TrackingStatus)
    status: Optional[TrackingStatus] = None
    segment: int = 0
    track_count: int = 0
    metric_scale: Optional[bool] = None

    def count(self, status: TrackingStatus) -> int:
        return self.status_counts[status]

    def after(self, result: FrameResult) -> "TrackingState":
        counts = list(self.status_counts)
        counts[result.status] += 1
        return replace(self, frames=self.frames + 1, keyframes=self.keyframes + int(result.is_keyframe),
                       status_counts=tuple(counts), status=result.status, segment=result.segment,
                       track_count=len(result.tracks), metric_scale=result.metric_scale)


class _TimedMatcher:
    """Forwards ``match`` to ``inner`` and adds up the seconds it took (the front end may match a
    frame twice: against its keyframe, then against the last lost frame), and whether the rotation /
    scale search found any of them in another view (``searched``). Forwards ``settings``
    too, so that the front end scales its pixel thresholds to the matcher's working resolution
    (`stfm_core.matchers.matcher_pixel_scale`) as it would for ``inner`` itself."""

    def __init__(self, inner: PairMatcher) -> None:
        self.inner = inner
        self.seconds = 0.0
        self.searched = False

    @property
    def settings(self) -> Optional[MatchSettings]:
        """The inner matcher's match settings; None for one without (SIFT, the peers)."""
        settings = getattr(self.inner, "settings", None)
        return settings if isinstance(settings, MatchSettings) else None

    def match(self, image0: np.ndarray, image1: np.ndarray, depth0: Optional[np.ndarray] = None,
              depth1: Optional[np.ndarray] = None) -> MatchResult:
        start = time.perf_counter()
        try:
            result = self.inner.match(image0, image1, depth0, depth1)
        finally:
            self.seconds += time.perf_counter() - start
        self.searched |= result.searched is not None
        return result


class FrontEndPipeline:
    """decode -> FrontEnd.process, one frame at a time, in time order.

    ``matcher``, ``config`` (FrontEndConfig) and ``match_settings`` (the stfm matcher's live
    settings; its pose settings do not apply) may be replaced between calls from another thread:
    each call applies them once, before its frame, so a node can swap weights or change
    thresholds without locks and without losing the tracks. Not for concurrent ``process`` calls.
    """

    def __init__(self, matcher: PairMatcher, config: FrontEndConfig = FrontEndConfig(),
                 match_settings: PipelineSettings = PipelineSettings()) -> None:
        self.matcher = matcher
        self.config = config
        self.match_settings = match_settings
        self.state = TrackingState()
        self._timed = _TimedMatcher(matcher)
        self._frontend = FrontEnd(self._timed, config)
        self._last_stamp_ns: Optional[int] = None
        self._said: set[str] = set()  # CAMERA_INFO_SCALED notices already reported

    def process(self, inputs: FrameMessages) -> FrameRecord:
        """Track one frame. Raises InputProblem when it cannot be used (the tracking state is then
        as before, apart from a reset for a stamp that went back)."""
        start = time.perf_counter()
        image = decode_message(image_to_matcher_input, inputs.image, "image")
        problems: list[Problem] = []
        depth = None if inputs.depth is None else decode_depth(inputs.depth, image, "depth", problems)
        camera, camera_problem = decode_camera(inputs.camera_info, image, "camera_info", problems)
        if camera_problem is not None:
            raise InputProblem(camera_problem.kind, camera_problem.message.replace("no pose", "frame skipped", 1))
        if camera is None:
            raise InputProblem(ProblemKind.CAMERA_INFO_MISSING, "frame skipped: the front end needs K, and "
                               "camera_info is missing or has no usable K (all zero?)")
        # A scaled camera_info is said once per size change, not on every frame.
        problems = [p for p in problems if p.kind is not ProblemKind.CAMERA_INFO_SCALED or p.message not in self._said]
        self._said.update(p.message for p in problems if p.kind is ProblemKind.CAMERA_INFO_SCALED)
        stamp_ns = stamp_to_ns(inputs.image.header.stamp)
        if stamp_ns == 0:
            # An unset header stamp (a driver without a clock): frames cannot be ordered, and
            # every frame would look like time going back and reset the tracks.
            raise InputProblem(ProblemKind.ZERO_STAMP, "frame skipped: the image's header.stamp is 0; the front "
                               "end orders frames by stamp (set the stamp in the driver, or play bags with "
                               "their recorded times)")
        decoded = time.perf_counter()

        matcher = self.matcher
        self.match_settings.apply_to(matcher)
        self._timed.inner, self._timed.seconds, self._timed.searched = matcher, 0.0, False
        self._frontend.config = self.config
        reset = self._last_stamp_ns is not None and stamp_ns <= self._last_stamp_ns
        if reset:
            self._frontend.reset()
            self._last_stamp_ns = None
            self.state = replace(self.state, resets=self.state.resets + 1)
        try:
            result = self._frontend.process(image, stamp_ns * 1e-9, camera, depth)
        except InputError as exc:
            raise InputProblem(ProblemKind.MATCHER_ERROR, f"the front end rejected the frame: {exc}") from exc
        tracked = time.perf_counter()
        self._last_stamp_ns = stamp_ns
        self.state = self.state.after(result)
        match_s = self._timed.seconds
        return FrameRecord(stamp_ns=stamp_ns, frame_id=str(inputs.image.header.frame_id), result=result, reset=reset,
                           problems=tuple(problems),
                           timings=FrameTimings(decode_s=decoded - start, match_s=match_s,
                                                geometry_s=max(tracked - decoded - match_s, 0.0)),
                           searched=self._timed.searched)
