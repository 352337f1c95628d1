"""What the node reports on /diagnostics: rates, latency, drops, inliers, problems. Pure logic.

Events are recorded from several threads (subscription callbacks, the worker); ``snapshot`` is
taken once per diagnostics period and starts the next period.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np

from .problems import ProblemKind, ProblemLog

STAGES = ("wait", "decode", "model", "pose", "publish")


@dataclass(frozen=True)
class PairStats:
    """What one processed pair cost, in seconds: ``wait`` in the latest-only slot, then the
    pipeline's decode / model / pose stages and building + publishing all outputs. latency_s =
    time the matches were published - header stamp of image0 (including transport and waiting)."""

    latency_s: float
    wait_s: float
    decode_s: float
    model_s: float
    pose_s: float
    publish_s: float
    num_matches: int
    num_inliers: Optional[int]
    searched: bool = False  # the matches come from the rotation / scale search (stfm_core.search)


@dataclass(frozen=True)
class MonitorSnapshot:
    """One diagnostics period. Rates in Hz over the period; latency in ms (None: nothing processed),
    p50/max over the period and last_* of the last pair processed; stage_ms_mean: mean ms per pair
    of each of STAGES over the period. Counters named *_total run since start."""

    period_s: float
    input_rate_hz: dict[str, float]
    received_total: dict[str, int]
    lost_total: dict[str, int]  # what DDS reported lost before it arrived (message_lost)
    processed_rate_hz: float
    processed_total: int
    searched_total: int  # pairs matched in a turned or zoomed view (each costs several passes)
    latency_ms_p50: Optional[float]
    latency_ms_max: Optional[float]
    last_latency_ms: Optional[float]
    stage_ms_mean: dict[str, float]
    dropped_total: int
    unmatched_total: dict[str, int]
    last_num_matches: Optional[int]
    last_num_inliers: Optional[int]
    mean_num_inliers: Optional[float]
    problems_total: dict[ProblemKind, int]
    problems_in_period: dict[ProblemKind, int]
    last_error: Optional[str]
    model: str
    model_loaded: bool


@dataclass
class Monitor:
    """Thread-safe accumulator of node events; see MonitorSnapshot for what comes out."""

    streams: Sequence[str]
    problems: ProblemLog = field(default_factory=ProblemLog)
    clock: Callable[[], float] = time.monotonic
    model: str = "none"  # what is loaded (or why nothing is), for people
    model_loaded: bool = False
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self._period_start = self.clock()
        self._inputs = {name: 0 for name in self.streams}
        self._received_total = {name: 0 for name in self.streams}
        self._lost_total = {name: 0 for name in self.streams}
        self._processed_total = 0
        self._searched_total = 0
        self._pairs: list[PairStats] = []
        self._last: Optional[PairStats] = None
        self._problems_at_start = self.problems.snapshot()

    def on_input(self, stream: str) -> None:
        with self._lock:
            self._inputs[stream] += 1
            self._received_total[stream] += 1

    def on_lost(self, stream: str, count: int) -> None:
        with self._lock:
            self._lost_total[stream] += count

    def on_processed(self, stats: PairStats) -> None:
        with self._lock:
            self._processed_total += 1
            self._searched_total += stats.searched
            self._pairs.append(stats)
            self._last = stats

    def snapshot(self, dropped_total: int, unmatched_total: dict[str, int]) -> MonitorSnapshot:
        """Summarise the period that ends now and start the next one."""
        problems = self.problems.snapshot()
        with self._lock:
            now = self.clock()
            period = max(now - self._period_start, 1e-9)
            pairs, last = self._pairs, self._last
            latency_ms = np.array([p.latency_s for p in pairs]) * 1e3
            inliers = [p.num_inliers for p in pairs if p.num_inliers is not None]
            snap = MonitorSnapshot(
                period_s=period,
                input_rate_hz={name: count / period for name, count in self._inputs.items()},
                received_total=dict(self._received_total),
                lost_total=dict(self._lost_total),
                processed_rate_hz=len(pairs) / period,
                processed_total=self._processed_total,
                searched_total=self._searched_total,
                latency_ms_p50=float(np.median(latency_ms)) if pairs else None,
                latency_ms_max=float(latency_ms.max()) if pairs else None,
                last_latency_ms=None if last is None else last.latency_s * 1e3,
                stage_ms_mean={stage: float(np.mean([getattr(p, f"{stage}_s") for p in pairs])) * 1e3
                               for stage in STAGES} if pairs else {},
                dropped_total=dropped_total,
                unmatched_total=dict(unmatched_total),
                last_num_matches=None if last is None else last.num_matches,
                last_num_inliers=None if last is None else last.num_inliers,
                mean_num_inliers=float(np.mean(inliers)) if inliers else None,
                problems_total=problems,
                problems_in_period={k: problems[k] - self._problems_at_start[k] for k in problems},
                last_error=self.problems.last_message,
                model=self.model,
                model_loaded=self.model_loaded,
            )
            self._period_start = now
            self._inputs = {name: 0 for name in self.streams}
            self._pairs = []
            self._problems_at_start = problems
            return snap
