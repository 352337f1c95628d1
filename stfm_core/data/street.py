"""Forward camera motion along a street or a corridor (KITTI-like), rendered by the room ray caster.

A street is a long box [0, L] x [0, W] x [0, H] seen from inside, like a room of ``synthetic_scene.py``: the two
long walls are building facades (photos of the training folder, bricks, tiles), the floor is the road, the
ceiling is the sky (drawn as a sky gradient, no depth), the far end lies beyond the depth range. Boxes stand
along the facades: shop fronts and building blocks (depth steps in the facade), parked cars, poles. The
driving lane in the middle stays free. Light is outdoor: a strong sun and sky ambient, no lamp.
A corridor is the same with indoor sizes, a textured ceiling, a lamp and cabinets and doors along the walls.

Cameras: camera 0 stands in the lane at a car's camera height looking along the street; camera 1 drives
0.5-8 m further (street) or walks 0.3-3 m (corridor), turning a little. Half of the pairs are swapped
(backward motion). Depth is exact z-depth, 0 (no ground truth) on the sky and beyond the range
(80 m street, as a lidar; 40 m corridor), so the pose + depth supervision stays exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from stfm_core.data.sample import RGBDPair
from stfm_core.data.synthetic import look_at
from stfm_core.data.synthetic_render import Exposure, capture_image, cast_rays, sample_exposure, shade
from stfm_core.data.synthetic_scene import (
    Box,
    Lights,
    PinholeView,
    Scene,
    SyntheticConfig,
    _assemble_faces,
    _box_rectangles,
    _Material,
    _room_rectangles,
)
from stfm_core.data.textures import TextureAtlas, TextureKind, texture_atlas
from stfm_core.geometry import se3_inverse

SKY_FACE = 5  # the ceiling of the street box
_MAX_BOXES = 40  # 6 room faces + 6 per box must fit the uint8 face ids of cast_rays


@dataclass(frozen=True)
class StreetConfig:
    """Sizes and motion of one preset (`STREET` or `CORRIDOR`)."""

    name: str
    length_m: tuple[float, float]
    width_m: tuple[float, float]
    height_m: tuple[float, float]
    sky: bool  # ceiling is open sky (no depth) or a textured ceiling
    max_depth_m: float  # no ground truth beyond (lidar range)
    camera_height_m: tuple[float, float]
    forward_m: tuple[float, float]  # distance camera 1 moves along the street
    max_yaw_change_deg: float
    hfov_deg: tuple[float, float]
    facade_period_m: tuple[float, float]  # metres one photo covers on a facade


STREET = StreetConfig("street", (140.0, 220.0), (10.0, 24.0), (8.0, 30.0), True, 80.0, (1.4, 1.8), (0.5, 8.0),
                      8.0, (70.0, 90.0), (6.0, 20.0))
CORRIDOR = StreetConfig("corridor", (30.0, 80.0), (2.0, 4.5), (2.4, 3.5), False, 40.0, (1.2, 1.8), (0.3, 3.0),
                        10.0, (60.0, 80.0), (1.5, 5.0))


def _material(rng: np.random.Generator, atlas: TextureAtlas, kinds: dict[TextureKind, float],
              period_m: tuple[float, float], upright: bool = True) -> _Material:
    """A texture of one of `kinds` (weights; kinds missing from the atlas are skipped) repeating every
    period_m metres, with a brightness / colour tint."""
    present = [k for k in kinds if len(atlas.ids_of(k))]
    p = np.array([kinds[k] for k in present])
    kind = present[int(rng.choice(len(present), p=p / p.sum()))]
    ids = atlas.ids_of(kind)
    tint = rng.uniform(0.75, 1.15) * (1.0 + rng.uniform(-0.1, 0.1, 3))
    return _Material(int(ids[rng.integers(len(ids))]), float(rng.uniform(*period_m)), tint.astype(np.float32),
                     upright)


_FACADE = {TextureKind.PHOTO: 6.0, TextureKind.BRICKS: 2.0, TextureKind.TILES: 1.5, TextureKind.STRIPES: 1.0,
           TextureKind.NOISE: 0.5}
_ROAD = {TextureKind.NOISE: 4.0, TextureKind.TILES: 1.0, TextureKind.PHOTO: 1.0, TextureKind.FLAT: 0.5}
_OBJECT = {TextureKind.PHOTO: 3.0, TextureKind.NOISE: 2.0, TextureKind.FLAT: 1.0, TextureKind.STRIPES: 1.0,
           TextureKind.WOOD: 1.0, TextureKind.BLOBS: 1.0}
_CEILING = {TextureKind.FLAT: 3.0, TextureKind.TILES: 2.0, TextureKind.NOISE: 1.0}


def _side_objects(rng: np.random.Generator, atlas: TextureAtlas, size: np.ndarray,
                  preset: StreetConfig) -> list[tuple[Box, _Material, bool]]:
    """Boxes along both long walls: (box, material, top visible). Street: building blocks / shop fronts
    stepping out of the facade, parked cars, poles. Corridor: cabinets, door frames, pillars."""
    length, width, height = size
    lane_half = 1.6 if preset.sky else 0.6  # kept free around the centre line
    out: list[tuple[Box, _Material, bool]] = []
    for side in (0, 1):
        x = float(rng.uniform(0.0, 10.0))
        while x < length - 5.0 and len(out) < _MAX_BOXES:
            kind = rng.choice(["block", "car", "pole", "gap"], p=[0.35, 0.3, 0.15, 0.2] if preset.sky
                              else [0.45, 0.0, 0.25, 0.3])
            room_left = width / 2 - lane_half  # from the wall to the lane
            if kind == "block":
                depth = float(rng.uniform(0.1, max(0.15, min(3.0, 0.5 * room_left))))
                along = float(rng.uniform(3.0, 18.0) if preset.sky else rng.uniform(0.5, 3.0))
                tall = float(rng.uniform(0.6 * height, height) if rng.random() < 0.6 else height)
                half = np.array([along / 2, depth / 2, tall / 2])
                y = depth / 2 + 0.01 if side == 0 else width - depth / 2 - 0.01
                box = Box(np.array([x + along / 2, y, tall / 2]), half, 0.0)
                material = _material(rng, atlas, _FACADE if preset.sky else _OBJECT,
                                     (0.4 * preset.facade_period_m[0], preset.facade_period_m[1]))
                out.append((box, material, tall < height - 0.05))
                x += along
            elif kind == "car" and room_left > 2.2:
                half = np.array([rng.uniform(1.9, 2.4), rng.uniform(0.85, 0.95), rng.uniform(0.7, 0.8)])
                offset = float(rng.uniform(0.5, min(2.5, room_left - 2 * half[1])))
                y = offset + half[1] if side == 0 else width - offset - half[1]
                box = Box(np.array([x + half[0], y, half[2]]), half, float(rng.normal(0.0, 0.05)))
                out.append((box, _material(rng, atlas, _OBJECT, (1.0, 4.0), upright=False), True))
                x += 2 * half[0] + float(rng.uniform(0.5, 3.0))
            elif kind == "pole":
                half = np.array([rng.uniform(0.06, 0.25), rng.uniform(0.06, 0.25), 0.0])
                half[2] = rng.uniform(1.0, min(4.0, height / 2))
                offset = float(rng.uniform(0.3, max(0.4, room_left - 0.3)))
                y = offset if side == 0 else width - offset
                box = Box(np.array([x + half[0], y, half[2]]), half, float(rng.uniform(0, np.pi)))
                out.append((box, _material(rng, atlas, _OBJECT, (0.5, 2.0), upright=False), True))
                x += float(rng.uniform(1.0, 8.0))
            else:
                x += float(rng.uniform(1.0, 10.0))
    return out[:_MAX_BOXES]


def sample_street(rng: np.random.Generator, atlas: TextureAtlas, preset: StreetConfig) -> Scene:
    """A random street (or corridor) scene."""
    size = np.array([rng.uniform(*preset.length_m), rng.uniform(*preset.width_m), rng.uniform(*preset.height_m)])
    rects = _room_rectangles(size)
    facade = (_FACADE if preset.sky else {**_FACADE, TextureKind.FLAT: 4.0})
    end = _material(rng, atlas, facade, preset.facade_period_m)
    materials = [end, end, _material(rng, atlas, facade, preset.facade_period_m),
                 _material(rng, atlas, facade, preset.facade_period_m),
                 _material(rng, atlas, _ROAD, (2.0, 8.0) if preset.sky else (1.0, 4.0), upright=False),
                 _material(rng, atlas, _CEILING, (1.0, 4.0))]
    objects = _side_objects(rng, atlas, size, preset)
    for box, material, top in objects:
        box_rects = _box_rectangles(box, top, False)
        rects += box_rects
        materials += [material] * len(box_rects)
    elevation = rng.uniform(0.15, 1.2)  # rad above the horizon
    azimuth = rng.uniform(0, 2 * np.pi)
    sun = -np.array([math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
                     math.sin(elevation)])
    if preset.sky:
        lights = Lights(float(rng.uniform(0.25, 0.5)), sun, float(rng.uniform(0.5, 1.1)), size / 2, 0.0, 1.0)
    else:
        lamp = np.array([rng.uniform(0.0, 30.0), size[1] / 2, size[2] - 0.2])
        lights = Lights(float(rng.uniform(0.35, 0.55)), sun, float(rng.uniform(0.0, 0.2)), lamp,
                        float(rng.uniform(1.0, 3.0)), float(rng.uniform(3.0, 8.0)))
    faces = _assemble_faces(rng, rects, materials)
    return Scene(size, tuple(box for box, _, _ in objects), faces, lights, preset.max_depth_m,
                 np.ones(len(faces), bool))


def _sky(view: PinholeView, rng: np.random.Generator) -> np.ndarray:
    """(3, H, W) float32 sky radiance: bright whitish at the horizon, bluer towards the zenith."""
    width, height = view.size
    K, R_wc = view.K, view.T_world_cam[:3, :3]
    rx = (np.arange(width) - K[0, 2]) / K[0, 0]
    ry = (np.arange(height) - K[1, 2]) / K[1, 1]
    up = (R_wc[2, 0] * rx[None] + R_wc[2, 1] * ry[:, None] + R_wc[2, 2]) / np.sqrt(rx[None] ** 2 + ry[:, None] ** 2 + 1)
    elevation = np.clip(up, 0.0, 1.0).astype(np.float32)
    horizon = np.array([0.95, 0.95, 0.97], np.float32) * rng.uniform(1.0, 1.6)
    zenith = np.array([0.35, 0.55, 0.95], np.float32) * rng.uniform(0.8, 1.3)
    weight = elevation ** np.float32(0.6)
    return horizon[:, None, None] * (1 - weight) + zenith[:, None, None] * weight


@dataclass(frozen=True)
class StreetGeometry:
    scene: Scene
    K: np.ndarray  # (3, 3)
    T_world_cam0: np.ndarray  # (4, 4) camera-to-world
    T_world_cam1: np.ndarray


def _camera(rng: np.random.Generator, scene: Scene, preset: StreetConfig, x: float, y: float,
            heading_deg: float) -> np.ndarray:
    """Camera-to-world pose at (x, y, camera height) heading along +x (yaw heading, small pitch and roll)."""
    eye = np.array([x, y, rng.uniform(*preset.camera_height_m)])
    yaw, pitch = np.deg2rad(heading_deg), np.deg2rad(rng.normal(-1.0, 2.0))
    forward = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)])
    return look_at(eye, eye + forward, float(np.deg2rad(rng.normal(0.0, 1.0))))


def sample_street_intrinsics(rng: np.random.Generator, size: tuple[int, int], preset: StreetConfig,
                             principal_jitter: float = 0.02) -> np.ndarray:
    """(3, 3) K of a camera of ``size`` (W, H) with the preset's horizontal field of view, its principal
    point off the centre by up to ``principal_jitter`` of the image size."""
    width, height = size
    focal = (width / 2) / math.tan(np.deg2rad(rng.uniform(*preset.hfov_deg)) / 2)
    if principal_jitter:
        cx = (width - 1) / 2 + rng.uniform(-principal_jitter, principal_jitter) * width
        cy = (height - 1) / 2 + rng.uniform(-principal_jitter, principal_jitter) * height
    else:
        cx, cy = (width - 1) / 2, (height - 1) / 2
    return np.array([[focal, 0, cx], [0, focal, cy], [0, 0, 1.0]])


def sample_street_geometry(rng: np.random.Generator, atlas: TextureAtlas, size: tuple[int, int],
                           preset: StreetConfig) -> StreetGeometry:
    """Scene, shared K and the two camera poses (camera 1 ahead of camera 0 or, swapped, behind it)."""
    scene = sample_street(rng, atlas, preset)
    K = sample_street_intrinsics(rng, size, preset)
    length, street_width = scene.room_size[:2]
    lane = min(1.0, street_width / 2 - 0.4)
    x0 = float(rng.uniform(2.0, 0.3 * length))
    y0 = float(street_width / 2 + rng.uniform(-lane, lane))
    heading0 = float(rng.normal(0.0, 4.0))
    T0 = _camera(rng, scene, preset, x0, y0, heading0)
    step = float(rng.uniform(*preset.forward_m))
    heading1 = heading0 + float(rng.uniform(-preset.max_yaw_change_deg, preset.max_yaw_change_deg))
    mean_heading = np.deg2rad((heading0 + heading1) / 2)
    y1 = float(np.clip(y0 + step * math.sin(mean_heading), street_width / 2 - lane, street_width / 2 + lane))
    T1 = _camera(rng, scene, preset, x0 + step * math.cos(mean_heading), y1, heading1)
    if rng.random() < 0.5:
        T0, T1 = T1, T0
    return StreetGeometry(scene, K, T0, T1)


class StreetScenes:
    """Deterministic street / corridor pairs: ``render_pair(seed)`` depends on the seed only.

    texture_dir: photos for facades (procedural bricks, tiles ... without); size: (W, H)."""

    def __init__(self, texture_dir: Optional[Path] = None, size: tuple[int, int] = (320, 240),
                 preset: StreetConfig = STREET, photometric: bool = True) -> None:
        self.texture_dir = None if texture_dir is None else Path(texture_dir).resolve()
        self.size = (int(size[0]), int(size[1]))
        self.preset = preset
        self.camera_model = SyntheticConfig(photometric=photometric, sensor_noise=photometric, depth_noise=False)

    @property
    def atlas(self) -> TextureAtlas:
        return texture_atlas(self.texture_dir)

    def pair_geometry(self, seed: int) -> StreetGeometry:
        return sample_street_geometry(np.random.default_rng(seed), self.atlas, self.size, self.preset)

    def capture(self, scene: Scene, view: PinholeView, exposure: Exposure,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """One view: (H, W, 3) uint8 image and (H, W) float32 z-depth (0 on the sky and beyond the range)."""
        hits = cast_rays(scene, view)
        rendered = shade(scene, self.atlas, view, hits, exposure.light_scale)
        colour, depth = rendered.colour, rendered.depth.copy()
        if self.preset.sky:
            sky = hits.face == SKY_FACE
            colour = np.where(sky[None], _sky(view, rng), colour)
            depth[sky] = 0.0
        depth[depth > self.preset.max_depth_m] = 0.0
        return capture_image(colour, exposure, rng), np.ascontiguousarray(depth, dtype=np.float32)

    def render_pair(self, seed: int) -> RGBDPair:
        rng = np.random.default_rng(seed)
        geometry = sample_street_geometry(rng, self.atlas, self.size, self.preset)
        images, depths = [], []
        for T in (geometry.T_world_cam0, geometry.T_world_cam1):
            exposure = sample_exposure(rng, self.camera_model)
            image, depth = self.capture(geometry.scene, PinholeView(geometry.K, T, self.size), exposure, rng)
            images.append(image)
            depths.append(depth)
        T_0to1 = se3_inverse(geometry.T_world_cam1) @ geometry.T_world_cam0
        return RGBDPair(images[0], images[1], depths[0], depths[1], geometry.K.copy(), geometry.K.copy(), T_0to1,
                        name=f"{self.preset.name}_{seed}")


__all__ = ["CORRIDOR", "STREET", "StreetConfig", "StreetScenes", "sample_street", "sample_street_intrinsics"]
