"""The kinds of problem the node survives, the error that carries one, and throttled reporting.

Pure logic (no rclpy): the node, the bag replay and the tests share it.
"""

from __future__ import annotations

import enum
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

from stfm_core.errors import InputError


class ProblemKind(str, enum.Enum):
    """One kind of problem; the value is the key used in /diagnostics (``problem.<value>``)."""

    UNSUPPORTED_ENCODING = "unsupported_encoding"
    STEP_TOO_SMALL = "step_too_small"
    DATA_TOO_SHORT = "data_too_short"
    ZERO_SIZE = "zero_size"
    IMAGE_SIZE_MISMATCH = "image_size_mismatch"  # allowed (the pair is matched); counted as a notice
    DEPTH_SIZE_MISMATCH = "depth_size_mismatch"
    DEPTH_MISSING = "depth_missing"
    DEPTH_NONFINITE = "depth_nonfinite"  # NaN/inf depth pixels (treated as invalid); a notice
    CAMERA_INFO_MISSING = "camera_info_missing"  # no K or an all-zero K: matches only, no pose
    CAMERA_INFO_UNUSABLE = "camera_info_unusable"  # an unsupported distortion model / D: matches, no pose
    CAMERA_INFO_SIZE_MISMATCH = "camera_info_size_mismatch"  # camera_info for another aspect ratio: no pose
    CAMERA_INFO_SCALED = "camera_info_scaled"  # camera_info for another size, same aspect: K scaled; a notice
    ZERO_STAMP = "zero_stamp"  # an image stamped 0 (no clock): the front end cannot order it
    CAMERA_INFO_UNMATCHED = "camera_info_unmatched"  # no camera_info of the image's stamp: the latest used; a notice
    POSE_FAILED = "pose_failed"  # RANSAC found no pose or too few inliers
    MATCHER_ERROR = "matcher_error"  # the model raised on this pair
    MODEL_UNAVAILABLE = "model_unavailable"  # a pair skipped: no weights loaded (yet)
    MODEL_LOAD_FAILED = "model_load_failed"  # (re)loading weights failed; the previous model, if any, stays
    INPUT_LOST = "input_lost"  # messages DDS reports lost before they reached the node (best-effort QoS)
    UNSYNCHRONISED = "unsynchronised"  # a message evicted from the synchroniser without a partner
    DROPPED = "dropped"  # a synchronised pair replaced by a newer one before the worker took it


class InputProblem(InputError):
    """An input message that cannot be used; ``kind`` says which problem it is."""

    def __init__(self, kind: ProblemKind, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass
class ProblemLog:
    """Counts problems per kind and decides when each kind is worth a log line.

    The first occurrence of a kind is always reported; afterwards at most one line per kind every
    ``throttle_s`` seconds, saying how many occurred in between. Thread-safe.
    """

    throttle_s: float = 10.0
    clock: Callable[[], float] = time.monotonic
    counts: dict[ProblemKind, int] = field(default_factory=lambda: {k: 0 for k in ProblemKind})
    last_message: Optional[str] = None
    _last_logged: dict[ProblemKind, float] = field(default_factory=dict)
    _logged_count: dict[ProblemKind, int] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def record(self, kind: ProblemKind, message: str, count: int = 1) -> Optional[str]:
        """Count ``count`` occurrences; return the line to log now, or None while throttled."""
        with self._lock:
            self.counts[kind] += count
            self.last_message = f"{kind.value}: {message}"
            now = self.clock()
            last = self._last_logged.get(kind)
            if last is not None and now - last < self.throttle_s:
                return None
            since = self.counts[kind] - self._logged_count.get(kind, 0)
            self._last_logged[kind] = now
            self._logged_count[kind] = self.counts[kind]
            if last is None:
                return f"[{kind.value}] {message}"
            return f"[{kind.value}] {message} ({since} times since the last report)"

    def snapshot(self) -> dict[ProblemKind, int]:
        with self._lock:
            return dict(self.counts)
