"""Synthetic indoor RGB-D pairs: camera pair sampling, covisibility and the public generator / dataset.

The scenes (rooms with furniture, ``SyntheticConfig``) are built in ``synthetic_scene.py`` and rendered on
the CPU by vectorised numpy ray casting, with camera and depth sensor models, in ``synthetic_render.py``.

Pairs: camera 0 stands in the free space of the room looking at furniture or a wall; camera 1 is
moved 0.1-1.0 m and rotated up to 30 degrees and is resampled (bounded, deterministic) until the
covisible fraction, measured both ways with a depth-consistency check, is in 0.4-0.8 as in
ScanNet training pairs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch.utils.data

from stfm_core.data.sample import RGBDPair
from stfm_core.data.synthetic_render import (
    Exposure,
    Hits,
    capture_depth,
    capture_image,
    cast_rays,
    render,
    sample_exposure,
)
from stfm_core.data.synthetic_scene import PinholeView, Scene, SyntheticConfig, sample_scene
from stfm_core.data.textures import TextureAtlas, texture_atlas
from stfm_core.geometry import rotation_angle_deg, se3_inverse

TRAIN_SEEDS = range(0, 10**6)
VALIDATION_SEEDS = range(10**6, 10**6 + 200)  # held out: never in TRAIN_SEEDS

_LOW_RES_FACTOR = 4  # camera sampling measures overlap at 1/4 resolution
_MIN_INFORMATIVE = 0.3  # least image fraction on furniture or textured room faces


# ----------------------------------------------------------------------------------------------
# Cameras and covisibility


def look_at(eye: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """(4, 4) camera-to-world pose of an OpenCV camera at eye looking at target (world z up)."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = math.cos(roll), math.sin(roll)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = c * right + s * down, -s * right + c * down, forward
    T[:3, 3] = eye
    return T


def covisible_fraction(depth0: np.ndarray, depth1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                       T_0to1: np.ndarray, rel_tol: float = 0.1) -> float:
    """Fraction of image 0's valid-depth pixels seen by image 1: warped into image 1 they land
    inside it, in front, and agree with depth1 at the nearest pixel within rel_tol (not occluded)."""
    ys, xs = np.nonzero(depth0 > 0)
    if len(xs) == 0:
        return 0.0
    z0 = depth0[ys, xs].astype(np.float64)
    X0 = np.stack([(xs - K0[0, 2]) / K0[0, 0] * z0, (ys - K0[1, 2]) / K0[1, 1] * z0, z0], axis=1)
    X1 = X0 @ T_0to1[:3, :3].T + T_0to1[:3, 3]
    z1 = X1[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x1 = np.round(K1[0, 0] * X1[:, 0] / z1 + K1[0, 2])
        y1 = np.round(K1[1, 1] * X1[:, 1] / z1 + K1[1, 2])
    height, width = depth1.shape
    inside = (z1 > 0) & (x1 >= 0) & (x1 <= width - 1) & (y1 >= 0) & (y1 <= height - 1)
    d1 = depth1[y1[inside].astype(int), x1[inside].astype(int)]
    seen = (d1 > 0) & (np.abs(d1 - z1[inside]) < rel_tol * z1[inside])
    return float(seen.sum() / len(xs))


def pair_overlap(depth0: np.ndarray, depth1: np.ndarray, K0: np.ndarray, K1: np.ndarray, T_0to1: np.ndarray) -> float:
    """Symmetric covisibility: the smaller of the two directions' covisible fractions."""
    forward = covisible_fraction(depth0, depth1, K0, K1, T_0to1)
    return min(forward, covisible_fraction(depth1, depth0, K1, K0, se3_inverse(T_0to1)))


def sample_look_target(rng: np.random.Generator, scene: Scene) -> np.ndarray:
    """A point worth looking at: on a piece of furniture, or on a wall or the floor."""
    room = scene.room_size
    if scene.boxes and rng.random() < 0.65:
        box = scene.boxes[int(rng.integers(len(scene.boxes)))]
        return box.center + box.axes.T @ (rng.uniform(-0.5, 0.5, 3) * box.half_size)
    point = rng.uniform([0.0, 0.0, 0.0], room)
    point[2] = rng.uniform(0.0, 2.2)
    axis = int(rng.integers(3))
    if axis < 2:  # onto a wall
        point[axis] = room[axis] * float(rng.integers(2))
    else:
        point[2] = 0.0
    return point


def _sample_camera0(rng: np.random.Generator, scene: Scene) -> Optional[np.ndarray]:
    room = scene.room_size
    for _ in range(30):
        eye = rng.uniform([0.3, 0.3, 1.0], [room[0] - 0.3, room[1] - 0.3, min(1.9, room[2] - 0.4)])
        if not scene.is_free(eye, 0.25):
            continue
        target = sample_look_target(rng, scene)
        distance = np.linalg.norm(target - eye)
        if 0.8 < distance < 5.0 and abs(target[2] - eye[2]) < 0.9 * distance:
            return look_at(eye, target, float(rng.normal(0, np.deg2rad(5))))
    return None


def _sample_camera1(rng: np.random.Generator, scene: Scene, T0: np.ndarray,
                    config: SyntheticConfig) -> Optional[np.ndarray]:
    """Camera 1 moved 0.1-1.0 m from camera 0, looking near camera 0's line of sight."""
    direction = rng.normal(size=3) * [1.0, 1.0, 0.4]
    direction /= np.linalg.norm(direction)
    eye = T0[:3, 3] + direction * rng.uniform(*config.translation_range)
    if not scene.is_free(eye, 0.25) or eye[2] < 0.4:
        return None
    gaze = rng.uniform(1.0, 3.0)
    target = T0[:3, 3] + T0[:3, 2] * gaze + rng.normal(0, 0.3 * gaze, 3) * [1.0, 1.0, 0.5]
    if np.linalg.norm(target - eye) < 0.3:
        return None
    roll0 = math.atan2(-T0[2, 0], -T0[2, 1])  # recover camera 0's roll to stay near it
    roll1 = roll0 + float(rng.normal(0, np.deg2rad(4)))
    if config.in_plane_rotation_deg > 0:  # drawn only when enabled, so the default pairs stay as they were
        roll1 += float(np.deg2rad(rng.uniform(-config.in_plane_rotation_deg, config.in_plane_rotation_deg)))
    T1 = look_at(eye, target, roll1)
    if rotation_angle_deg(T1[:3, :3].T @ T0[:3, :3]) > config.max_rotation_deg:
        return None
    return T1


def worth_matching(scene: Scene, hits: Hits, config: SyntheticConfig) -> bool:
    """Not too close to a surface, and not just blank walls (some are fine, all is useless)."""
    return bool(hits.depth.min() >= config.depth_range_m[0]
                and scene.informative[hits.face].mean() >= _MIN_INFORMATIVE)


def sample_intrinsics(rng: np.random.Generator, size: tuple[int, int], config: SyntheticConfig) -> np.ndarray:
    """(3, 3) K with ~60 degrees horizontal field of view and a slightly off-centre principal point."""
    width, height = size
    focal = (width / 2) / math.tan(np.deg2rad(rng.uniform(*config.hfov_deg_range)) / 2)
    cx = (width - 1) / 2 + rng.uniform(-0.02, 0.02) * width
    cy = (height - 1) / 2 + rng.uniform(-0.02, 0.02) * height
    return np.array([[focal, 0, cx], [0, focal, cy], [0, 0, 1]])


@dataclass(frozen=True)
class PairGeometry:
    """What a pair shows: the scene, shared intrinsics K (3, 3), both camera-to-world poses (4, 4)
    and the noise-free overlap (min of both covisible fractions, measured at 1/4 resolution)."""

    scene: Scene
    K: np.ndarray
    T_world_cam0: np.ndarray
    T_world_cam1: np.ndarray
    overlap: float

    @property
    def T_0to1(self) -> np.ndarray:
        return se3_inverse(self.T_world_cam1) @ self.T_world_cam0


def _overlap_gap(overlap: float, config: SyntheticConfig) -> float:
    """How far an overlap is from the wanted range (0 inside it); the low-resolution estimate is
    a little noisy, so it must land 0.02 inside."""
    lo, hi = config.overlap_range
    return max(lo + 0.02 - overlap, overlap - (hi - 0.02), 0.0)


def sample_camera_pair(rng: np.random.Generator, scene: Scene, K: np.ndarray, size: tuple[int, int],
                       config: SyntheticConfig) -> Optional[tuple[np.ndarray, np.ndarray, float]]:
    """Poses (T_world_cam0, T_world_cam1) and their overlap (measured at low resolution).

    Tries bounded camera-0 poses with bounded camera-1 candidates each; returns the first in the
    overlap range, else the candidate closest to it, or None if no candidate was worth matching."""
    best, best_gap = None, np.inf
    for _ in range(config.camera0_tries):
        T0 = _sample_camera0(rng, scene)
        if T0 is None:
            continue
        low0 = PinholeView(K, T0, size).scaled(_LOW_RES_FACTOR)
        hits0 = cast_rays(scene, low0)
        if not worth_matching(scene, hits0, config):
            continue
        for _ in range(config.camera1_tries):
            T1 = _sample_camera1(rng, scene, T0, config)
            if T1 is None:
                continue
            low1 = replace(low0, T_world_cam=T1)
            hits1 = cast_rays(scene, low1)
            if not worth_matching(scene, hits1, config):
                continue
            overlap = pair_overlap(hits0.depth, hits1.depth, low0.K, low1.K, se3_inverse(T1) @ T0)
            gap = _overlap_gap(overlap, config)
            if gap < best_gap:
                best, best_gap = (T0, T1, overlap), gap
            if gap == 0.0:
                return best
    return best


def sample_pair_geometry(rng: np.random.Generator, atlas: TextureAtlas, size: tuple[int, int],
                         config: SyntheticConfig) -> PairGeometry:
    """A scene and a camera pair in the overlap range. A scene where no pair lands in range (too
    little furniture in view, say) is replaced by a new one, a bounded number of times; then the
    closest pair found is used."""
    best: Optional[PairGeometry] = None
    for _ in range(config.scene_tries):
        scene = sample_scene(rng, atlas, config)
        K = sample_intrinsics(rng, size, config)
        cameras = sample_camera_pair(rng, scene, K, size, config)
        if cameras is None:
            continue
        candidate = PairGeometry(scene, K, *cameras)
        if best is None or _overlap_gap(candidate.overlap, config) < _overlap_gap(best.overlap, config):
            best = candidate
        if _overlap_gap(best.overlap, config) == 0.0:
            break
    if best is None:
        raise RuntimeError(f"no usable camera pair in {config.scene_tries} scenes; the scene sampler is broken")
    return best


# ----------------------------------------------------------------------------------------------
# Public generator


@dataclass(frozen=True)
class CapturedView:
    """One simulated RGB-D frame: image (H, W, 3) uint8, depth (H, W) float32 m (0 = invalid)."""

    image: np.ndarray
    depth: np.ndarray


class SyntheticScenes:
    """Deterministic synthetic RGB-D pairs: ``render_pair(seed)`` depends on the seed only.

    texture_dir: optional folder of photos (jpg/png, searched recursively) used as extra textures;
    size: (W, H) of the images. Textures are built lazily on first use, once per process.
    """

    def __init__(self, texture_dir: Optional[Path] = None, size: tuple[int, int] = (320, 240),
                 config: SyntheticConfig = SyntheticConfig()) -> None:
        self.texture_dir = None if texture_dir is None else Path(texture_dir).resolve()
        self.size = (int(size[0]), int(size[1]))
        self.config = config

    @property
    def atlas(self) -> TextureAtlas:
        return texture_atlas(self.texture_dir)

    def sample_scene(self, rng: np.random.Generator) -> Scene:
        return sample_scene(rng, self.atlas, self.config)

    def capture(self, scene: Scene, view: PinholeView, exposure: Exposure, rng: np.random.Generator) -> CapturedView:
        """Render a view and pass it through the simulated RGB and depth sensors."""
        rendered = render(scene, self.atlas, view, exposure.light_scale)
        image = capture_image(rendered.colour, exposure, rng)
        depth = rendered.depth
        if self.config.depth_noise:
            depth = capture_depth(depth, rendered.cos_incidence, scene.depth_max_range,
                                  self.config.depth_range_m[0], rng)
        return CapturedView(image, np.ascontiguousarray(depth, dtype=np.float32))

    def pair_geometry(self, seed: int) -> PairGeometry:
        """The scene and cameras of render_pair(seed), without rendering the images."""
        return sample_pair_geometry(np.random.default_rng(seed), self.atlas, self.size, self.config)

    def render_pair(self, seed: int) -> RGBDPair:
        """The pair of this seed (same seed, same arrays, in any process)."""
        rng = np.random.default_rng(seed)
        geometry = sample_pair_geometry(rng, self.atlas, self.size, self.config)
        views = [
            self.capture(geometry.scene, PinholeView(geometry.K, T, self.size), sample_exposure(rng, self.config), rng)
            for T in (geometry.T_world_cam0, geometry.T_world_cam1)
        ]
        return RGBDPair(
            image0=views[0].image, image1=views[1].image, depth0=views[0].depth, depth1=views[1].depth,
            K0=geometry.K.copy(), K1=geometry.K.copy(), T_0to1=geometry.T_0to1, name=f"synthetic_{seed}",
        )


class SyntheticPairDataset(torch.utils.data.Dataset):
    """Torch dataset of synthetic pairs, item i = render_pair(seeds[i]). Works with DataLoader
    workers: each worker builds its texture bank lazily on its first item."""

    def __init__(self, seeds: Sequence[int], size: tuple[int, int] = (320, 240),
                 texture_dir: Optional[Path] = None, config: SyntheticConfig = SyntheticConfig()) -> None:
        self.seeds = seeds
        self.scenes = SyntheticScenes(texture_dir, size, config)

    def __len__(self) -> int:
        return len(self.seeds)

    def __getitem__(self, index: int) -> RGBDPair:
        return self.scenes.render_pair(int(self.seeds[index]))
