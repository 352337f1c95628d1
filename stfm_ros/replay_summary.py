"""The summaries a replay prints: what was read, matched (tracked), skipped and written, timings,
and the scores against ground truth when the bag has it."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Optional

import numpy as np

from stfm_core.evaluation.trajectory import PoseAccuracy, TrajectoryError
from stfm_core.frontend import TrackingStatus

from .frontend_pipeline import FrameRecord, TrackingState
from .pipeline import PairResult
from .problems import ProblemKind

POSE_PROBLEMS = frozenset({ProblemKind.CAMERA_INFO_MISSING, ProblemKind.POSE_FAILED})  # matched, no pose


@dataclass(kw_only=True)
class BagSummary:
    """What every replay reports. bad_messages: topic -> messages that could not be deserialised;
    unmatched: stream -> messages that found no partner within sync_slop; written: topic ->
    messages in the output bag."""

    in_bag: Path
    out_bag: Path
    storage: str
    messages_read: int = 0
    bad_messages: Counter[str] = field(default_factory=Counter)
    unmatched: dict[str, int] = field(default_factory=dict)
    written: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0

    def _first_line(self, done: str) -> str:
        return (f"replayed {self.in_bag} -> {self.out_bag} ({self.storage}): {done}, "
                f"{self.messages_read} messages read in {self.wall_s:.1f} s")

    def _last_lines(self, unit: str, notices: Counter[str], skipped: Counter[str], processed: int) -> list[str]:
        """The lines every replay ends with; ``unit`` names what is processed ("pair", "frame")."""
        out = []
        if any(self.unmatched.values()):
            out.append(f"  unsynchronised messages (no partner within sync_slop): {_counts(self.unmatched)}")
        if notices:
            out.append(f"  notices ({unit}s processed anyway): {_counts(notices)}")
        if skipped:
            out.append(f"  skipped {unit}s: {_counts(skipped)}")
        if self.bad_messages:
            out.append(f"  skipped messages (could not be deserialised): {_counts(self.bad_messages)}")
        if processed == 0:
            out.append(f"  WARNING: no {unit} was processed; check the topics, their stamps and sync_slop")
        out.append(f"  wrote {_counts(self.written) or 'nothing'}")
        return out


@dataclass(kw_only=True)
class ReplaySummary(BagSummary):
    """What a pair replay did. skipped_pairs: problem kind -> pairs the pipeline rejected;
    pose_skipped: problem kind -> pairs matched without a pose; notices: other problems of matched
    pairs (e.g. NaN depth)."""

    sequence: bool
    metric: bool
    pairs: int = 0
    num_matches: list[int] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)  # per matched pair: pipeline + serialise + write
    stage_seconds: dict[str, list[float]] = field(default_factory=lambda: {"decode": [], "model": [], "pose": []})
    poses: int = 0
    skipped_pairs: Counter[str] = field(default_factory=Counter)
    pose_skipped: Counter[str] = field(default_factory=Counter)
    notices: Counter[str] = field(default_factory=Counter)
    accuracy: Optional[PoseAccuracy] = None
    gt_missing: int = 0

    def add(self, result: PairResult, seconds: float) -> None:
        self.pairs += 1
        self.num_matches.append(result.num_matches)
        self.seconds.append(seconds)
        for stage, value in zip(("decode", "model", "pose"),
                                (result.timings.decode_s, result.timings.match_s, result.timings.pose_s)):
            self.stage_seconds[stage].append(value)
        if result.pose is not None:
            self.poses += 1
        for problem in result.problems:
            counts = self.pose_skipped if problem.kind in POSE_PROBLEMS else self.notices
            counts[problem.kind.value] += 1

    def lines(self) -> list[str]:
        kind = "consecutive frames of image0" if self.sequence else "image0/image1 pairs"
        out = [self._first_line(f"{self.pairs} {kind} matched")]
        if self.pairs:
            m = np.asarray(self.num_matches)
            ms = {stage: 1e3 * float(np.mean(v)) for stage, v in self.stage_seconds.items()}
            out.append(f"  matches per pair: mean {m.mean():.0f}, median {np.median(m):.0f}, min {m.min()}, "
                       f"max {m.max()}")
            out.append(f"  time per pair: mean {1e3 * np.mean(self.seconds):.0f} ms, median "
                       f"{1e3 * np.median(self.seconds):.0f} ms (decode {ms['decode']:.1f}, model {ms['model']:.0f}, "
                       f"pose {ms['pose']:.1f} ms)")
            unit = "metric translation (PnP on depth)" if self.metric else "unit translation (essential matrix)"
            out.append(f"  poses: {self.poses} of {self.pairs}, {unit}"
                       + (f"; skipped: {_counts(self.pose_skipped)}" if self.pose_skipped else ""))
        if self.accuracy is not None:
            out.append("  ground truth: " + self.accuracy.line()
                       + (f"; {self.gt_missing} pairs had no ground truth sample" if self.gt_missing else ""))
        elif self.gt_missing:
            out.append(f"  ground truth: none of the {self.gt_missing} pairs had a ground-truth sample "
                       "within sync_slop")
        return out + self._last_lines("pair", self.notices, self.skipped_pairs, self.pairs)


@dataclass(kw_only=True)
class FrontEndSummary(BagSummary):
    """What a front-end replay did. skipped_frames: problem kind -> frames the pipeline rejected;
    notices: problems of tracked frames (e.g. NaN depth); tracking: the pipeline's TrackingState at
    the end; trajectory: the error against ground truth (None without it)."""

    matcher: str
    frames: int = 0
    track_counts: list[int] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)  # per tracked frame: pipeline + serialise + write
    stage_seconds: dict[str, list[float]] = field(default_factory=lambda: {"decode": [], "match": [], "geometry": []})
    tracking: TrackingState = field(default_factory=TrackingState)
    skipped_frames: Counter[str] = field(default_factory=Counter)
    notices: Counter[str] = field(default_factory=Counter)
    trajectory: Optional[TrajectoryError] = None
    gt_missing: int = 0

    def add(self, record: FrameRecord, seconds: float) -> None:
        self.frames += 1
        self.track_counts.append(len(record.result.tracks))
        self.seconds.append(seconds)
        t = record.timings
        for stage, value in zip(("decode", "match", "geometry"), (t.decode_s, t.match_s, t.geometry_s)):
            self.stage_seconds[stage].append(value)
        for problem in record.problems:
            self.notices[problem.kind.value] += 1

    def lines(self) -> list[str]:
        out = [self._first_line(f"{self.frames} frames tracked by the front end ({self.matcher})")]
        state = self.tracking
        if self.frames:
            statuses = ", ".join(f"{s.name} {state.count(s)}" for s in TrackingStatus)
            scale = "metric" if state.metric_scale else "scale-free"
            out.append(f"  tracking: {statuses}; {state.keyframes} keyframes, {state.segment + 1} segment(s), "
                       f"{scale} at the end" + (f", {state.resets} reset(s) (time went back)" if state.resets else ""))
            n = np.asarray(self.track_counts)
            ms = {stage: 1e3 * float(np.mean(v)) for stage, v in self.stage_seconds.items()}
            out.append(f"  tracks per frame: mean {n.mean():.0f}, median {np.median(n):.0f}, min {n.min()}, "
                       f"max {n.max()}")
            out.append(f"  time per frame: mean {1e3 * np.mean(self.seconds):.0f} ms, median "
                       f"{1e3 * np.median(self.seconds):.0f} ms (decode {ms['decode']:.1f}, match {ms['match']:.0f}, "
                       f"geometry {ms['geometry']:.1f} ms)")
        if self.trajectory is not None:
            out.append("  ground truth: " + self.trajectory.line()
                       + (f"; {self.gt_missing} frames had no ground truth sample" if self.gt_missing else ""))
        elif self.gt_missing:
            out.append(f"  ground truth: fewer than 2 of the first segment's frames had a ground-truth sample within "
                       f"sync_slop ({self.gt_missing} had none)")
        return out + self._last_lines("frame", self.notices, self.skipped_frames, self.frames)


def _counts(counts: Mapping[str, int]) -> str:
    return ", ".join(f"{key} x{n}" for key, n in counts.items() if n)
