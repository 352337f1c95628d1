"""Short synthetic sequences: one static scene, a camera moving smoothly through it.

`render_sequence`: a stereo RGB-D rig circling in a room, for replaying through the matcher (the
bag-replay task writes it into a rosbag); `render_orbit`: its left camera alone. `render_drive`: one
camera driving down a street (or walking a corridor), KITTI-like. The last two are the clips of the
promotion suite's sequence check. All use the pair generators' scenes, cameras and sensor models
(``synthetic*.py``, ``street.py``); only the trajectories are new.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from stfm_core.data.street import STREET, StreetConfig, StreetScenes, sample_street, sample_street_intrinsics
from stfm_core.data.synthetic import (
    SyntheticScenes,
    look_at,
    sample_intrinsics,
    sample_look_target,
    worth_matching,
)
from stfm_core.data.synthetic_render import Exposure, cast_rays, sample_exposure
from stfm_core.data.synthetic_scene import PinholeView, Scene, SyntheticConfig


@dataclass(frozen=True)
class StereoFrame:
    """One time step of a rectified stereo RGB-D rig.

    left, right: (H, W, 3) uint8 RGB; left_depth, right_depth: (H, W) float32 metres (0 = invalid);
    K: (3, 3) float64, the same for both cameras; T_world_left: (4, 4) camera-to-world pose of the
    left camera; T_left_right: (4, 4) pose of the right camera in the left camera's frame
    (a pure +x translation by the baseline).
    """

    stamp_s: float
    left: np.ndarray
    right: np.ndarray
    left_depth: np.ndarray
    right_depth: np.ndarray
    K: np.ndarray
    T_world_left: np.ndarray
    T_left_right: np.ndarray

    @property
    def T_world_right(self) -> np.ndarray:
        return self.T_world_left @ self.T_left_right


@dataclass(frozen=True)
class _Trajectory:
    """The camera circles a point at constant speed (a loop, so any length stays in the room),
    bobbing up and down a little, while looking at a slowly drifting target."""

    centre: np.ndarray  # (3,) of the circle
    radius: float  # m
    axes: np.ndarray  # (2, 3) orthonormal horizontal axes of the circle
    bob: float  # m, vertical amplitude
    target: np.ndarray  # (3,)
    target_drift: np.ndarray  # (3,) m
    angle0: float  # rad
    step: float  # m per frame along the circle
    roll: float  # rad

    def pose(self, i: int) -> np.ndarray:
        """(4, 4) camera-to-world pose at frame i."""
        angle = self.angle0 + i * self.step / self.radius
        eye = self.centre + self.radius * (math.cos(angle) * self.axes[0] + math.sin(angle) * self.axes[1])
        eye[2] += self.bob * math.sin(0.5 * angle)
        target = self.target + self.target_drift * math.sin(0.7 * (angle - self.angle0))
        return look_at(eye, target, self.roll)


def _sample_trajectory(rng: np.random.Generator, scene: Scene, K: np.ndarray, size: tuple[int, int],
                       n_frames: int, baseline: float, config: SyntheticConfig) -> _Trajectory:
    """A smooth path (2-5 cm and about 1-2 degrees per frame) whose every pose, left and right,
    stands in free space, and whose first, middle and last views are worth matching (not facing
    a surface closer than the sensor's range, not only blank walls)."""
    room = scene.room_size
    T_left_right = np.eye(4)
    T_left_right[0, 3] = baseline
    for _ in range(200):
        centre = rng.uniform([0.6, 0.6, 1.1], [room[0] - 0.6, room[1] - 0.6, min(1.7, room[2] - 0.5)])
        target = sample_look_target(rng, scene)
        if not 1.2 < np.linalg.norm(target - centre) < 4.0:
            continue
        heading = rng.uniform(0, 2 * math.pi)
        axes = np.array([[math.cos(heading), math.sin(heading), 0.0], [-math.sin(heading), math.cos(heading), 0.0]])
        trajectory = _Trajectory(
            centre=centre, radius=float(rng.uniform(0.3, 0.7)), axes=axes, bob=float(rng.uniform(0.0, 0.1)),
            target=target, target_drift=rng.normal(0, 0.2, 3) * [1.0, 1.0, 0.3],
            angle0=float(rng.uniform(0, 2 * math.pi)), step=float(rng.uniform(0.02, 0.05)),
            roll=float(rng.normal(0, np.deg2rad(3))),
        )
        poses = [trajectory.pose(i) for i in range(n_frames)]
        if not all(scene.is_free(T[:3, 3], 0.25) and scene.is_free((T @ T_left_right)[:3, 3], 0.25) for T in poses):
            continue
        checked = [poses[0], poses[n_frames // 2], poses[-1]]
        low = [PinholeView(K, T, size).scaled(4) for T in checked]
        if all(worth_matching(scene, cast_rays(scene, view), config) for view in low):
            return trajectory
    raise RuntimeError("no free smooth trajectory found in the scene; the samplers are broken")


# m, left to right camera of the rig; render_orbit's path is checked free for the right camera too, so
# that a seed gives the same path with or without it
RIG_BASELINE_M = 0.1


def _orbit(seed: int, n_frames: int, size: tuple[int, int], stereo_baseline: float, texture_dir: Optional[Path],
           config: SyntheticConfig) -> tuple[SyntheticScenes, np.random.Generator, Scene, np.ndarray, _Trajectory,
                                             Exposure]:
    """The room, intrinsics, rig trajectory and exposure of one seed, and the generator left for the
    sensor noise: shared by the stereo rig and its left camera alone."""
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    generator = SyntheticScenes(texture_dir, size, config)
    rng = np.random.default_rng(seed)
    scene = generator.sample_scene(rng)
    K = sample_intrinsics(rng, generator.size, config)
    trajectory = _sample_trajectory(rng, scene, K, generator.size, n_frames, stereo_baseline, config)
    return generator, rng, scene, K, trajectory, sample_exposure(rng, config)


def render_sequence(seed: int, n_frames: int, size: tuple[int, int] = (320, 240),
                    stereo_baseline: float = RIG_BASELINE_M, texture_dir: Optional[Path] = None, fps: float = 30.0,
                    config: SyntheticConfig = SyntheticConfig()) -> list[StereoFrame]:
    """``n_frames`` stereo RGB-D frames at ``fps`` of one synthetic room, deterministic by seed.

    The camera circles at constant speed (2-5 cm per frame, about 1-2 degrees of turn per frame);
    both cameras share one exposure setting (a synchronised rig) but get their own sensor noise.
    """
    generator, rng, scene, K, trajectory, exposure = _orbit(seed, n_frames, size, stereo_baseline, texture_dir, config)
    T_left_right = np.eye(4)
    T_left_right[0, 3] = stereo_baseline
    frames = []
    for i in range(n_frames):
        T_world_left = trajectory.pose(i)
        left, right = (generator.capture(scene, PinholeView(K, T, generator.size), exposure, rng)
                       for T in (T_world_left, T_world_left @ T_left_right))
        frames.append(StereoFrame(
            stamp_s=i / fps, left=left.image, right=right.image, left_depth=left.depth, right_depth=right.depth,
            K=K.copy(), T_world_left=T_world_left, T_left_right=T_left_right.copy(),
        ))
    return frames


def render_orbit(seed: int, n_frames: int, size: tuple[int, int] = (320, 240), texture_dir: Optional[Path] = None,
                 fps: float = 30.0, config: SyntheticConfig = SyntheticConfig()) -> list["MonoFrame"]:
    """The left camera of `render_sequence`'s rig alone, at half the rendering cost: the same room,
    intrinsics, path and exposure for a seed; only the sensor noise differs (no right camera draws
    from the generator between frames)."""
    generator, rng, scene, K, trajectory, exposure = _orbit(seed, n_frames, size, RIG_BASELINE_M, texture_dir, config)
    frames = []
    for i in range(n_frames):
        T_world_camera = trajectory.pose(i)
        view = generator.capture(scene, PinholeView(K, T_world_camera, generator.size), exposure, rng)
        frames.append(MonoFrame(stamp_s=i / fps, image=view.image, depth=view.depth, K=K.copy(),
                                T_world_camera=T_world_camera))
    return frames


@dataclass(frozen=True)
class MonoFrame:
    """One time step of a single camera: image (H, W, 3) uint8 RGB; depth (H, W) float32 metres
    (0 = invalid); K (3, 3) float64; T_world_camera (4, 4) camera-to-world pose."""

    stamp_s: float
    image: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray


# metres per frame at 10 Hz: a car at 20-50 km/h (KITTI's 10 Hz clips move about 1 m a frame) and a walker
_DRIVE_STEP_M = {"street": (0.6, 1.4), "corridor": (0.1, 0.3)}


def render_drive(seed: int, n_frames: int, size: tuple[int, int] = (640, 192), texture_dir: Optional[Path] = None,
                 preset: StreetConfig = STREET, fps: float = 10.0, photometric: bool = True) -> list[MonoFrame]:
    """``n_frames`` frames at ``fps`` of one camera moving forward along a street (or a corridor),
    deterministic by seed: constant speed (`_DRIVE_STEP_M`), the heading weaving by up to 6 degrees
    about the street's axis, steady camera height, pitch and roll; one exposure setting for the clip,
    sensor noise per frame (``photometric=False``: neither, for exact tests)."""
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    generator = StreetScenes(texture_dir, size, preset, photometric)
    rng = np.random.default_rng(seed)
    scene = sample_street(rng, generator.atlas, preset)
    K = sample_street_intrinsics(rng, generator.size, preset, principal_jitter=0.0)
    length, street_width = scene.room_size[:2]
    lane = min(1.0, street_width / 2 - 0.4)
    step = float(rng.uniform(*_DRIVE_STEP_M[preset.name]))
    x = float(rng.uniform(2.0, max(2.0, length - n_frames * step - 0.25 * length)))
    y = float(street_width / 2 + rng.uniform(-lane / 2, lane / 2))
    eye_height = float(rng.uniform(*preset.camera_height_m))
    pitch, roll = np.deg2rad(rng.normal(-1.0, 2.0)), float(np.deg2rad(rng.normal(0.0, 1.0)))
    weave, period, phase = np.deg2rad(rng.uniform(0.0, 6.0)), rng.uniform(20.0, 60.0), rng.uniform(0, 2 * math.pi)
    exposure = sample_exposure(rng, generator.camera_model)
    frames = []
    for i in range(n_frames):
        yaw = weave * math.sin(2 * math.pi * i / period + phase)
        eye = np.array([x, y, eye_height])
        forward = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)])
        T_world_camera = look_at(eye, eye + forward, roll)
        image, depth = generator.capture(scene, PinholeView(K, T_world_camera, generator.size), exposure, rng)
        frames.append(MonoFrame(stamp_s=i / fps, image=image, depth=depth, K=K.copy(), T_world_camera=T_world_camera))
        x += step * math.cos(yaw)
        y = float(np.clip(y + step * math.sin(yaw), street_width / 2 - lane, street_width / 2 + lane))
    return frames
