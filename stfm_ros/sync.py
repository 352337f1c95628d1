"""Pairing N message streams by header stamp, and the latest-only slot in front of the worker.

Pure logic (no rclpy), thread-safe; message_filters has no pip wheel, so this is our own.

ApproximateTimeSync: each stream keeps its last ``queue_size`` messages sorted by stamp. Each
arrival is tried as the pivot of a set: for every other stream the messages within ``slop`` of it
are candidates, and the combination with the smallest spread (max - min stamp) wins if that spread
is <= ``slop``. The winners leave their queues and so does everything older in those queues: those
can no longer pair in stamp order and are counted as unmatched, as is any message pushed out of a
full queue.

LatestSlot: holds one item. A producer that finds the slot still full replaces the item and counts
the replaced one as dropped, so a busy worker always gets the newest pair and never a backlog.
"""

from __future__ import annotations

import bisect
import itertools
import threading
from dataclasses import dataclass, field
from typing import Any, Callable, Generic, Optional, Sequence, TypeVar

T = TypeVar("T")

# on_unmatched(stream index, stamp_ns, message) for every message that leaves without a partner
UnmatchedCallback = Callable[[int, int, Any], None]


@dataclass
class SyncStats:
    """Counters per stream (index order of the synchroniser's streams) and of emitted sets."""

    received: list[int]
    unmatched: list[int]
    emitted: int = 0


class ApproximateTimeSync:
    """Approximate-time synchroniser for ``num_streams`` streams.

    add(stream, stamp_ns, msg) returns the synchronised messages (one per stream, in stream order)
    when this arrival completes a set, else None. ``slop_s`` and ``queue_size`` may be changed
    between calls (applied to the next arrival).
    """

    def __init__(
        self,
        num_streams: int,
        slop_s: float,
        queue_size: int,
        on_unmatched: Optional[UnmatchedCallback] = None,
    ) -> None:
        if num_streams < 1:
            raise ValueError(f"num_streams must be >= 1, got {num_streams}")
        self.num_streams = num_streams
        self.slop_s = slop_s
        self.queue_size = queue_size
        self._on_unmatched = on_unmatched
        self._stamps: list[list[int]] = [[] for _ in range(num_streams)]
        self._messages: list[list[Any]] = [[] for _ in range(num_streams)]
        self._stats = SyncStats(received=[0] * num_streams, unmatched=[0] * num_streams)
        self._lock = threading.Lock()

    @property
    def stats(self) -> SyncStats:
        with self._lock:
            return SyncStats(list(self._stats.received), list(self._stats.unmatched), self._stats.emitted)

    def add(self, stream: int, stamp_ns: int, msg: Any) -> Optional[list[Any]]:
        dropped: list[tuple[int, int, Any]] = []
        with self._lock:
            result = self._add_locked(stream, stamp_ns, msg, dropped)
        # Callbacks run outside the lock so they may call back into the synchroniser.
        if self._on_unmatched is not None:
            for item in dropped:
                self._on_unmatched(*item)
        return result

    def _add_locked(
        self, stream: int, stamp_ns: int, msg: Any, dropped: list[tuple[int, int, Any]]
    ) -> Optional[list[Any]]:
        self._stats.received[stream] += 1
        stamps, messages = self._stamps[stream], self._messages[stream]
        while len(stamps) >= max(1, self.queue_size):
            self._pop(stream, 0, dropped)
        pivot = bisect.bisect_right(stamps, stamp_ns)
        stamps.insert(pivot, stamp_ns)
        messages.insert(pivot, msg)

        slop_ns = int(round(self.slop_s * 1e9))
        candidates: list[Sequence[int]] = []
        for s in range(self.num_streams):
            if s == stream:
                candidates.append([pivot])
                continue
            lo = bisect.bisect_left(self._stamps[s], stamp_ns - slop_ns)
            hi = bisect.bisect_right(self._stamps[s], stamp_ns + slop_ns)
            if lo == hi:
                return None
            candidates.append(range(lo, hi))
        best = min(itertools.product(*candidates), key=self._spread)
        if self._spread(best) > slop_ns:
            return None

        result = [self._messages[s][i] for s, i in enumerate(best)]
        for s, i in enumerate(best):
            for _ in range(i):  # older than the partner: can no longer pair in stamp order
                self._pop(s, 0, dropped)
            del self._stamps[s][0], self._messages[s][0]
        self._stats.emitted += 1
        return result

    def _spread(self, combo: Sequence[int]) -> int:
        chosen = [self._stamps[s][i] for s, i in enumerate(combo)]
        return max(chosen) - min(chosen)

    def _pop(self, stream: int, index: int, dropped: list[tuple[int, int, Any]]) -> None:
        stamp = self._stamps[stream].pop(index)
        msg = self._messages[stream].pop(index)
        self._stats.unmatched[stream] += 1
        dropped.append((stream, stamp, msg))

    def pending(self, stream: int) -> int:
        """Messages of ``stream`` waiting for partners."""
        with self._lock:
            return len(self._stamps[stream])


@dataclass
class LatestSlot(Generic[T]):
    """A one-item hand-over between producer threads and one consumer thread. Thread-safe."""

    dropped: int = 0
    _item: Optional[T] = None
    _closed: bool = False
    _cond: threading.Condition = field(default_factory=threading.Condition)

    def put(self, item: T) -> bool:
        """Store ``item``; returns True when it replaced an item the consumer never took."""
        with self._cond:
            replaced = self._item is not None
            if replaced:
                self.dropped += 1
            self._item = item
            self._cond.notify()
            return replaced

    def take(self, timeout: Optional[float] = None) -> Optional[T]:
        """The newest item (emptying the slot), or None on timeout or once closed."""
        with self._cond:
            self._cond.wait_for(lambda: self._item is not None or self._closed, timeout)
            item, self._item = self._item, None
            return None if self._closed else item

    def close(self) -> None:
        """Wake the consumer for good; later ``take`` calls return None at once."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
