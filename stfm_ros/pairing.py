"""Input messages -> the sets the pipelines run on, the same way in the node and in the bag replay.

    images (+ depth) --ApproximateTimeSync--> a synchronised set --camera_info by stamp--> ready

`PairAssembler` forms stereo pairs (student / teacher: image0, image1, + depth0, depth1) and
`FrameAssembler` the frames of one camera (front end: image, + depth). Both pair every image with
the camera_info of its own stamp, as image_transport's CameraSubscriber does, so that a camera_info
written after its image (a bag) or arriving late (a slow driver, 300 ms behind) still goes with
the right image, and a calibration change applies from its own stamp on. A complete set waits for
its camera_info, and is given the latest camera_info instead when the one of its stamp cannot
come any more: a newer camera_info (beyond ``slop``) is already there, it waited ``max_wait_s``
(of the ``now`` its caller gives: the node's clock, the bag's log time), more than ``queue_size``
sets wait, or the input ended (``flush``). When a camera's stamps have never matched
(a driver that stamps camera_info with zero or another clock) the latest is used at once; each
such fallback is reported through ``on_fallback`` (the node counts it on /diagnostics).

The replay's pairings: `StereoPairing` (the node's pairs) and `SequencePairing` (consecutive
frames of camera 0, ``--sequence``). Pure logic, no rclpy; messages are duck-typed (rclpy or
rosbags). Thread-safe.
"""

from __future__ import annotations

import bisect
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Generic, Optional, Sequence, TypeVar

from .conversions import stamp_to_ns
from .frontend_pipeline import FrameMessages
from .pipeline import PairMessages
from .sync import ApproximateTimeSync, UnmatchedCallback

STUDENT_STREAMS = ("image0", "image1")
TEACHER_STREAMS = ("image0", "image1", "depth0", "depth1")
FRAME_STREAMS = ("image",)
FRAME_STREAMS_WITH_DEPTH = ("image", "depth")
DEPTH_OF = {"image0": "depth0", "image1": "depth1", "image": "depth"}  # the depth stream paired with an image
CAMERA_INFO_CAPACITY = 64  # camera_info messages kept per camera for the lookup by stamp
DEFAULT_WAIT_S = 0.5  # the camera_info_wait parameter's default

# on_fallback(camera_info role, image stamp ns, stamp ns of the camera_info used instead)
FallbackCallback = Callable[[str, int, int], None]
ReadyT = TypeVar("ReadyT")


class CameraInfoByStamp:
    """The recent camera_info messages of one camera, by header stamp (not thread-safe alone)."""

    def __init__(self, capacity: int = CAMERA_INFO_CAPACITY) -> None:
        self.capacity = capacity
        self.latest: Optional[Any] = None
        self.matched = False  # a lookup by stamp has succeeded at least once
        self.gave_up = 0  # sets released without the camera_info of their stamp
        self._stamps: list[int] = []
        self._messages: list[Any] = []

    def add(self, msg: Any) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        index = bisect.bisect_left(self._stamps, stamp)
        if index < len(self._stamps) and self._stamps[index] == stamp:
            self._messages[index] = msg  # a repeated stamp: the newer message wins
        else:
            self._stamps.insert(index, stamp)
            self._messages.insert(index, msg)
        if len(self._stamps) > self.capacity:
            del self._stamps[0], self._messages[0]
        self.latest = msg

    def lookup(self, stamp_ns: int, slop_ns: int) -> Optional[Any]:
        """The camera_info nearest to ``stamp_ns`` within ``slop_ns``, or None."""
        index = bisect.bisect_left(self._stamps, stamp_ns)
        best: Optional[int] = None
        for i in (index - 1, index):
            if 0 <= i < len(self._stamps) and abs(self._stamps[i] - stamp_ns) <= slop_ns:
                if best is None or abs(self._stamps[i] - stamp_ns) < abs(self._stamps[best] - stamp_ns):
                    best = i
        if best is None:
            return None
        self.matched = True
        return self._messages[best]

    def cannot_come(self, stamp_ns: int, slop_ns: int) -> bool:
        """True when waiting for the camera_info of ``stamp_ns`` is pointless: a newer one is here
        already (camera_info arrives in stamp order), or this camera's stamps never matched."""
        if self.gave_up > 0 and not self.matched:
            return True
        return bool(self._stamps) and self._stamps[-1] > stamp_ns + slop_ns


class _StampedAssembler(Generic[ReadyT]):
    """ApproximateTimeSync over ``streams`` + one CameraInfoByStamp per ``info_roles`` entry, looked
    up by the stamp of stream ``keyed_by[i]``; ``make`` builds the ready item from (set, infos)."""

    def __init__(self, streams: tuple[str, ...], info_roles: tuple[str, ...], keyed_by: tuple[int, ...],
                 make: Callable[[list[Any], list[Optional[Any]]], ReadyT], slop_s: float, queue_size: int,
                 max_wait_s: float, on_unmatched: Optional[UnmatchedCallback],
                 on_fallback: Optional[FallbackCallback]) -> None:
        self.streams = streams
        self.info_roles = info_roles
        self.sync = ApproximateTimeSync(len(streams), slop_s, queue_size, on_unmatched)
        self.max_wait_s = max_wait_s
        self._keyed_by = keyed_by
        self._make = make
        self._on_fallback = on_fallback
        self._infos = [CameraInfoByStamp() for _ in info_roles]
        # complete sets waiting for their camera_info, with the `now` they were completed at
        self._waiting: deque[tuple[list[Any], Optional[float]]] = deque()
        self._lock = threading.Lock()

    def configure(self, slop_s: float, queue_size: int, max_wait_s: float) -> None:
        """New sync_slop / sync_queue_size / camera_info_wait, applied from the next message on."""
        self.sync.slop_s, self.sync.queue_size, self.max_wait_s = slop_s, queue_size, max_wait_s

    def add(self, role: str, msg: Any, now: Optional[float] = None) -> list[ReadyT]:
        """Take one message (a stream's or a camera_info) arriving at ``now`` (seconds of any clock;
        None: no time limit on the wait); returns the sets it made ready, oldest first."""
        fallbacks: list[tuple[str, int, int]] = []
        with self._lock:
            if role in self.info_roles:
                self._infos[self.info_roles.index(role)].add(msg)
            else:
                synced = self.sync.add(self.streams.index(role), stamp_to_ns(msg.header.stamp), msg)
                if synced is not None:
                    self._waiting.append((synced, now))
            ready = self._release(False, now, fallbacks)
        self._report(fallbacks)
        return ready

    def release_stale(self, now: float) -> list[ReadyT]:
        """The sets that have waited ``max_wait_s`` by ``now`` (the node calls this on a timer)."""
        fallbacks: list[tuple[str, int, int]] = []
        with self._lock:
            ready = self._release(False, now, fallbacks)
        self._report(fallbacks)
        return ready

    def flush(self) -> list[ReadyT]:
        """Release every waiting set (the input has ended), with the latest camera_info if need be."""
        fallbacks: list[tuple[str, int, int]] = []
        with self._lock:
            ready = self._release(True, None, fallbacks)
        self._report(fallbacks)
        return ready

    def unmatched(self) -> dict[str, int]:
        return dict(zip(self.streams, self.sync.stats.unmatched))

    def _release(self, flush: bool, now: Optional[float], fallbacks: list[tuple[str, int, int]]) -> list[ReadyT]:
        slop_ns = int(round(self.sync.slop_s * 1e9))
        ready: list[ReadyT] = []
        while self._waiting:  # in stamp order: a set never overtakes an older one
            synced, completed = self._waiting[0]
            stamps = [stamp_to_ns(synced[i].header.stamp) for i in self._keyed_by]
            found = [cache.lookup(stamp, slop_ns) for cache, stamp in zip(self._infos, stamps)]
            waited_enough = now is not None and completed is not None and now - completed >= self.max_wait_s
            give_up = flush or waited_enough or len(self._waiting) > max(1, self.sync.queue_size)
            if not give_up and any(info is None and not cache.cannot_come(stamp, slop_ns)
                                   for info, cache, stamp in zip(found, self._infos, stamps)):
                break
            for i, (cache, stamp) in enumerate(zip(self._infos, stamps)):
                if found[i] is not None:
                    continue
                cache.gave_up += 1
                if cache.latest is not None:
                    found[i] = cache.latest
                    fallbacks.append((self.info_roles[i], stamp, stamp_to_ns(cache.latest.header.stamp)))
            self._waiting.popleft()
            ready.append(self._make(synced, found))
        return ready

    def _report(self, fallbacks: Sequence[tuple[str, int, int]]) -> None:
        if self._on_fallback is not None:  # outside the lock, so that it may call back in
            for item in fallbacks:
                self._on_fallback(*item)


class PairAssembler(_StampedAssembler[PairMessages]):
    """Stereo pairs: image0, image1 (+ depth0, depth1 with ``teacher``) within the slop, with
    camera_info0 / camera_info1 of image0's / image1's stamp."""

    def __init__(self, teacher: bool, slop_s: float, queue_size: int, max_wait_s: float = DEFAULT_WAIT_S,
                 on_unmatched: Optional[UnmatchedCallback] = None,
                 on_fallback: Optional[FallbackCallback] = None) -> None:
        def make(synced: list[Any], infos: list[Optional[Any]]) -> PairMessages:
            depth0, depth1 = synced[2:] if teacher else (None, None)
            return PairMessages(image0=synced[0], image1=synced[1], camera_info0=infos[0], camera_info1=infos[1],
                                depth0=depth0, depth1=depth1)

        super().__init__(TEACHER_STREAMS if teacher else STUDENT_STREAMS, ("camera_info0", "camera_info1"), (0, 1),
                         make, slop_s, queue_size, max_wait_s, on_unmatched, on_fallback)


class FrameAssembler(_StampedAssembler[FrameMessages]):
    """Frames of one camera: image (+ depth within the slop, with ``use_depth``) with the
    camera_info of the image's stamp."""

    def __init__(self, use_depth: bool, slop_s: float, queue_size: int, max_wait_s: float = DEFAULT_WAIT_S,
                 on_unmatched: Optional[UnmatchedCallback] = None,
                 on_fallback: Optional[FallbackCallback] = None) -> None:
        def make(synced: list[Any], infos: list[Optional[Any]]) -> FrameMessages:
            return FrameMessages(image=synced[0], camera_info=infos[0], depth=synced[1] if use_depth else None)

        super().__init__(FRAME_STREAMS_WITH_DEPTH if use_depth else FRAME_STREAMS, ("camera_info",), (0,),
                         make, slop_s, queue_size, max_wait_s, on_unmatched, on_fallback)


# ------------------------------------------------------------------------------ replay pairings


@dataclass(frozen=True)
class Pair:
    """Synchronised messages of one pair, and which cameras they come from (ground truth lookup)."""

    messages: PairMessages
    cameras: tuple[int, int]

    @property
    def stamps_ns(self) -> tuple[int, int]:
        return stamp_to_ns(self.messages.image0.header.stamp), stamp_to_ns(self.messages.image1.header.stamp)


class StereoPairing:
    """The node's pairs (PairAssembler) from bag roles image0, image1, depth0, depth1, camera_info0/1."""

    def __init__(self, teacher: bool, slop_s: float, queue_size: int, max_wait_s: float = DEFAULT_WAIT_S) -> None:
        self.assembler = PairAssembler(teacher, slop_s, queue_size, max_wait_s)

    def add(self, role: str, msg: Any, now: Optional[float] = None) -> list[Pair]:
        return [Pair(messages, cameras=(0, 1)) for messages in self.assembler.add(role, msg, now)]

    def flush(self) -> list[Pair]:
        return [Pair(messages, cameras=(0, 1)) for messages in self.assembler.flush()]

    def unmatched(self) -> dict[str, int]:
        return self.assembler.unmatched()


class SequencePairing:
    """Consecutive frames of camera 0: a frame is image0 (+ depth0 synchronised with it for the
    teacher) with camera_info0 of its stamp, formed as the node's front end forms frames
    (FrameAssembler); each frame makes a pair with the one before it."""

    ROLES = {"image0": "image", "depth0": "depth", "camera_info0": "camera_info"}  # bag role -> frame role

    def __init__(self, teacher: bool, slop_s: float, queue_size: int, max_wait_s: float = DEFAULT_WAIT_S) -> None:
        self.frames = FrameAssembler(teacher, slop_s, queue_size, max_wait_s)
        self._previous: Optional[FrameMessages] = None

    def add(self, role: str, msg: Any, now: Optional[float] = None) -> list[Pair]:
        return self._pairs(self.frames.add(self.ROLES[role], msg, now))

    def flush(self) -> list[Pair]:
        return self._pairs(self.frames.flush())

    def _pairs(self, frames: list[FrameMessages]) -> list[Pair]:
        pairs = []
        for frame in frames:
            previous, self._previous = self._previous, frame
            if previous is not None:
                pairs.append(Pair(PairMessages(image0=previous.image, image1=frame.image,
                                               camera_info0=previous.camera_info, camera_info1=frame.camera_info,
                                               depth0=previous.depth, depth1=frame.depth), cameras=(0, 0)))
        return pairs

    def unmatched(self) -> dict[str, int]:
        return {f"{stream}0": count for stream, count in self.frames.unmatched().items()}
