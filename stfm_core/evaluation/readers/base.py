"""What every data-set reader shares: the reader interface, image/depth loading, pair lists."""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import ClassVar, Iterator, Literal, Optional, Sequence

import cv2
import numpy as np

from stfm_core.errors import InputError
from stfm_core.evaluation.types import EvalPair

Task = Literal["pose", "homography", "correspondence"]


class DatasetError(InputError):
    """A data-set folder that does not have the layout or content its reader expects."""


class PairReader(ABC):
    """A data set as an indexable list of evaluation pairs, loaded lazily (one pair at a time).

    Subclasses set ``name`` (the ``--dataset`` value), ``task`` (which protocol applies) and build
    ``self.pair_names`` in ``__init__``; ``load(i)`` reads pair i from disk.
    """

    name: ClassVar[str]
    task: ClassVar[Task]
    description: ClassVar[str]

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.name}: data-set root {self.root} is not a folder")
        self.pair_names: list[str] = []

    @classmethod
    @abstractmethod
    def detect(cls, root: Path) -> bool:
        """Whether ``root`` looks like this reader's layout (used by ``--all-shared``)."""

    @abstractmethod
    def load(self, index: int) -> EvalPair:
        """Read pair ``index`` (0 <= index < len(self))."""

    def __len__(self) -> int:
        return len(self.pair_names)

    def __iter__(self) -> Iterator[EvalPair]:
        for i in range(len(self)):
            yield self.load(i)

    def _require_pairs(self) -> None:
        if not self.pair_names:
            raise DatasetError(f"{self.name}: no evaluable pairs found under {self.root}")


def read_depth_png(path: Path, units_per_metre: float) -> np.ndarray:
    """16-bit depth PNG -> float32 (H, W) metres; 0 stays 0 (invalid)."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"cannot read depth map {path}")
    if raw.ndim != 2:
        raise DatasetError(f"depth map {path} has {raw.shape[2]} channels, expected 1")
    return raw.astype(np.float32) / np.float32(units_per_metre)


def read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """Whitespace-separated numbers in a text file -> float64 array of ``shape``."""
    try:
        values = np.loadtxt(path, dtype=np.float64).reshape(shape)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"cannot read a {shape[0]}x{shape[1]} matrix from {path}: {exc}") from exc
    return values


def resize_with_intrinsics(
    image: np.ndarray, K: np.ndarray, size: tuple[int, int], depth: Optional[np.ndarray] = None
) -> tuple[np.ndarray, np.ndarray, Optional[np.ndarray]]:
    """Resize image (and depth, nearest) to ``size`` = (W, H); K rows scaled by W/w and H/h.

    Pixel centres at integers: x' = x * s is the convention the reference code uses (row-scaled K).
    """
    h, w = image.shape[:2]
    W, H = size
    if (w, h) == (W, H):
        return image, K, depth
    K = K.copy()
    K[0] *= W / w
    K[1] *= H / h
    image = cv2.resize(image, (W, H), interpolation=cv2.INTER_AREA)
    if depth is not None:
        depth = cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST)
    return image, K, depth


def undistort_with_intrinsics(
    image: np.ndarray, K: np.ndarray, dist: Sequence[float], depth: Optional[np.ndarray] = None
) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """Remove lens distortion (OpenCV k1 k2 p1 p2 k3) keeping the same K; depth resampled nearest."""
    h, w = image.shape[:2]
    map_x, map_y = cv2.initUndistortRectifyMap(
        K, np.asarray(dist, np.float64), None, K, (w, h), cv2.CV_32FC1
    )
    image = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR)
    if depth is not None:
        depth = cv2.remap(depth, map_x, map_y, cv2.INTER_NEAREST)
    return image, depth


def frame_pairs(num_frames: int, gaps: Sequence[int], stride: int = 1) -> list[tuple[int, int]]:
    """Deterministic pairs (i, i + gap) for each gap, i = 0, stride, 2*stride, ...

    A gap too large for the sequence shrinks to ``num_frames - 1`` (so a 2-frame clip gives (0, 1)).
    """
    pairs: list[tuple[int, int]] = []
    for gap in gaps:
        gap = min(gap, num_frames - 1)
        if gap < 1:
            continue
        pairs.extend((i, i + gap) for i in range(0, num_frames - gap, stride))
    return sorted(set(pairs))


def find_image(folder: Path, stem: str,
               suffixes: Sequence[str] = (".png", ".jpg", ".jpeg", ".ppm", ".pgm")) -> Optional[Path]:
    """``folder/stem.<suffix>`` for the first suffix that exists, else None."""
    for suffix in suffixes:
        for candidate in (folder / f"{stem}{suffix}", folder / f"{stem}{suffix.upper()}"):
            if candidate.is_file():
                return candidate
    return None
