"""Calibrated multi-view sets: Middlebury MVS (``*_par.txt``) and Redwood / Open3D RGB-D logs.

Middlebury pose convention: each ``*_par.txt`` line ``name k11..k33 r11..r33 t1 t2 t3`` gives the
projection ``x ~ K [R | t] X``, i.e. world-to-camera ``T_ci``; so ``T_0to1 = T_c1 @ inv(T_c0)``.
Pairs: the views present on disk in file order, (i, i+1) and (i, i+2) (~7.7 and ~15 deg apart
on the temple ring).

Redwood pose convention: ``trajectory.log`` holds per frame a line ``id id n`` then a row-major
4x4 camera-to-world ``T_w_ci``; so ``T_i_to_j = inv(T_w_cj) @ T_w_ci``. Depth PNG in mm.
Intrinsics from the Open3D ``camera_*.json`` (column-major 3x3). Pairs: all (i, j), i < j.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stfm_core.evaluation.readers.base import (
    DatasetError,
    PairReader,
    frame_pairs,
    read_depth_png,
)
from stfm_core.evaluation.types import EvalPair, PoseGT
from stfm_core.geometry import make_se3, se3_compose, se3_inverse
from stfm_core.image_io import read_rgb

MIDDLEBURY_GAPS = (1, 2)


@dataclass(frozen=True)
class _View:
    image: Path
    K: np.ndarray
    T_c_w: np.ndarray  # world-to-camera


def read_middlebury_par(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``*_par.txt`` -> {image name: (K (3, 3), T_c_w (4, 4) world-to-camera)}."""
    lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    if not lines or len(lines[0]) != 1:
        raise DatasetError(f"{path}: first line must be the number of views")
    views = {}
    for fields in lines[1:]:
        if len(fields) != 22:
            raise DatasetError(f"{path}: expected 22 fields (name + 21 numbers), got {len(fields)}")
        numbers = np.array(fields[1:], dtype=np.float64)
        views[fields[0]] = (numbers[0:9].reshape(3, 3), make_se3(numbers[9:18].reshape(3, 3), numbers[18:21]))
    return views


class MiddleburyReader(PairReader):
    """Middlebury multi-view stereo (e.g. templeRing): ``root`` holds images and ``*_par.txt``."""

    name = "middlebury"
    task = "pose"
    description = "Middlebury MVS, views (i, i+1), (i, i+2)"

    def __init__(self, root: Path | str) -> None:
        super().__init__(root)
        par_files = sorted(self.root.glob("*_par.txt"))
        if not par_files:
            raise DatasetError(f"middlebury: no *_par.txt under {self.root}")
        self._views: list[_View] = []
        for name, (K, T_c_w) in read_middlebury_par(par_files[0]).items():
            if (self.root / name).is_file():
                self._views.append(_View(self.root / name, K, T_c_w))
        self._pairs = frame_pairs(len(self._views), MIDDLEBURY_GAPS)
        self.pair_names = [f"{self._views[i].image.stem}_{self._views[j].image.stem}" for i, j in self._pairs]
        self._require_pairs()

    @classmethod
    def detect(cls, root: Path) -> bool:
        return any(root.glob("*_par.txt"))

    def load(self, index: int) -> EvalPair:
        i, j = self._pairs[index]
        v0, v1 = self._views[i], self._views[j]
        T_0to1 = se3_compose(v1.T_c_w, se3_inverse(v0.T_c_w))
        return EvalPair(self.pair_names[index], read_rgb(v0.image), read_rgb(v1.image), PoseGT(v0.K, v1.K, T_0to1))


def read_redwood_log(path: Path) -> list[np.ndarray]:
    """Redwood ``.log`` -> list of (4, 4) camera-to-world poses in file order."""
    lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    if len(lines) % 5:
        raise DatasetError(f"{path}: expected blocks of 5 lines (header + 4x4), got {len(lines)} lines")
    try:
        return [np.array(lines[k + 1 : k + 5], dtype=np.float64) for k in range(0, len(lines), 5)]
    except ValueError as exc:
        raise DatasetError(f"{path}: {exc}") from exc


def read_open3d_intrinsics(path: Path) -> np.ndarray:
    """Open3D pinhole camera json -> K (3, 3) (the file stores it column-major)."""
    try:
        values = json.loads(path.read_text())["intrinsic_matrix"]
        return np.array(values, dtype=np.float64).reshape(3, 3).T
    except (KeyError, ValueError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: not an Open3D pinhole camera file ({exc})") from exc


class RedwoodReader(PairReader):
    """Redwood / Open3D RGB-D sample: ``color/``, ``depth/`` (mm), ``trajectory.log``, ``camera*.json``.

    ``rgbd.match`` (``depth/N.png color/N.jpg`` per line) pairs depth and colour when present,
    otherwise the sorted files are paired in order.
    """

    name = "redwood"
    task = "pose"
    description = "Redwood / Open3D RGB-D (synthetic ICL-NUIM), all pairs"

    def __init__(self, root: Path | str) -> None:
        super().__init__(root)
        cameras = sorted(self.root.glob("camera*.json"))
        if not cameras or not (self.root / "trajectory.log").is_file():
            raise DatasetError(f"redwood: need trajectory.log and camera*.json under {self.root}")
        self.K = read_open3d_intrinsics(cameras[0])
        self._poses = read_redwood_log(self.root / "trajectory.log")
        self._frames = self._frame_files()
        if len(self._frames) != len(self._poses):
            raise DatasetError(f"redwood: {len(self._frames)} frames but {len(self._poses)} poses in trajectory.log")
        self._pairs = list(itertools.combinations(range(len(self._frames)), 2))
        self.pair_names = [f"{self._frames[i][0].stem}_{self._frames[j][0].stem}" for i, j in self._pairs]
        self._require_pairs()

    def _frame_files(self) -> list[tuple[Path, Path]]:
        match_file = self.root / "rgbd.match"
        if match_file.is_file():
            pairs = [line.split() for line in match_file.read_text().splitlines() if line.strip()]
            return [(self.root / color, self.root / depth) for depth, color in pairs]
        colors = sorted((self.root / "color").glob("*"))
        depths = sorted((self.root / "depth").glob("*.png"))
        return list(zip(colors, depths))

    @classmethod
    def detect(cls, root: Path) -> bool:
        return (root / "trajectory.log").is_file() and any(root.glob("camera*.json"))

    def load(self, index: int) -> EvalPair:
        i, j = self._pairs[index]
        (c0, d0), (c1, d1) = self._frames[i], self._frames[j]
        T_0to1 = se3_compose(se3_inverse(self._poses[j]), self._poses[i])
        return EvalPair(
            self.pair_names[index], read_rgb(c0), read_rgb(c1), PoseGT(self.K, self.K.copy(), T_0to1),
            depth0=read_depth_png(d0, 1000.0), depth1=read_depth_png(d1, 1000.0),
        )
