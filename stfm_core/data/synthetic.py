"""Synthetic indoor RGB-D pairs, rendered on the CPU by vectorised numpy ray casting.

A scene is the inside of a box-shaped room (floor, ceiling, four walls) with furniture made of
axis-aligned or yaw-rotated boxes (cabinets, tables, low boxes, pillars, clutter), often several
copies of one object at different depths. Every face carries a texture from the atlas
(``textures.py``): flat or near-flat paint (low texture), noise, stripes, tiles, bricks, wood,
blobs, gradients, and photos when a texture folder is given.

Rendering a view: the room is hit analytically (slab method, the camera is inside it); each
front-facing furniture face is intersected as a plane, only inside its projected screen
rectangle, with a bounds test in face coordinates; a z-buffer keeps the first hit. Everything
after the hit (texture coordinates, mip level, shading) is per-face constants gathered by face id
and combined with per-pixel z, because on a plane all of them are affine in the pixel ray.
Shading (ambient + directional + a soft point lamp, all by face normal) is fixed in the world, so
the two views agree except for what a camera changes: auto exposure and its error, gamma, colour
cast, vignetting, a per-view rescale of the light strengths, blur, noise and JPEG compression.
Colour is handled as RGB planes (3, H, W) until the end. Depth is z-depth with a
Kinect-like sensor model (axial noise growing with z², mm quantisation, no return beyond a far
range, at grazing angles, behind occluding edges, and in random dropout blobs).

Pairs: camera 0 stands in the free space of the room looking at furniture or a wall; camera 1 is
moved 0.1-1.0 m and rotated up to 30 degrees and is resampled (bounded, deterministic) until the
covisible fraction, measured both ways with a depth-consistency check, is in 0.4-0.8 as in
ScanNet training pairs.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple, Optional, Sequence

import cv2
import numpy as np
import torch.utils.data

from stfm_core.data.sample import RGBDPair
from stfm_core.data.textures import TEXTURE_SIZE, TextureAtlas, TextureKind, texture_atlas
from stfm_core.geometry import rotation_angle_deg, se3_inverse

TRAIN_SEEDS = range(0, 10**6)
VALIDATION_SEEDS = range(10**6, 10**6 + 200)  # held out: never in TRAIN_SEEDS

_NEAR = 0.01  # m, faces are clipped at this camera depth when computing screen rectangles
_LOW_RES_FACTOR = 4  # camera sampling measures overlap at 1/4 resolution
_AUTO_EXPOSURE_MEDIAN = 0.42
_MIN_INFORMATIVE = 0.3  # least image fraction on furniture or textured room faces


# ----------------------------------------------------------------------------------------------
# Configuration


@dataclass(frozen=True)
class SyntheticConfig:
    """What the generator varies. Switch the effects off for exact-geometry tests.

    photometric: per-view auto exposure + gain error, gamma, colour cast, vignetting and light strengths.
    sensor_noise: image blur (defocus / small motion), read + shot noise and JPEG compression.
    depth_noise: depth noise, mm quantisation and invalid (0) pixels like a Kinect.
    """

    photometric: bool = True
    sensor_noise: bool = True
    depth_noise: bool = True
    overlap_range: tuple[float, float] = (0.4, 0.8)
    translation_range: tuple[float, float] = (0.1, 1.0)  # m between the two cameras
    max_rotation_deg: float = 30.0
    hfov_deg_range: tuple[float, float] = (56.0, 64.0)
    depth_range_m: tuple[float, float] = (0.3, 5.0)  # sensor min range, mean max range
    camera0_tries: int = 8  # camera-0 poses per scene
    camera1_tries: int = 24  # camera-1 candidates per camera-0 pose
    scene_tries: int = 6  # scenes before settling for the pair closest to the overlap range


# ----------------------------------------------------------------------------------------------
# Scene description


@dataclass(frozen=True)
class Box:
    """A box resting on something, yaw-rotated about the vertical (world z) axis."""

    center: np.ndarray  # (3,) m
    half_size: np.ndarray  # (3,) m
    yaw: float  # rad

    @property
    def axes(self) -> np.ndarray:
        """(3, 3) rows are the box's x, y, z axes in world coordinates."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])

    def contains(self, point: np.ndarray, margin: float) -> bool:
        local = self.axes @ (point - self.center)
        return bool(np.all(np.abs(local) <= self.half_size + margin))


@dataclass(frozen=True)
class Faces:
    """F planar rectangles as arrays: point = origin + a * axis_u + b * axis_v, a in [0, extent_u].

    origin, axis_u, axis_v, normal: (F, 3) (axes and normal unit length, normal facing the free
    side); extent: (F, 2) m; texture: (F,) atlas ids; tex_u, tex_v: (F, 4) world-to-texel affine
    maps ``texel = [X, 1] @ tex``; tint: (F, 3) colour multipliers.
    """

    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    normal: np.ndarray
    extent: np.ndarray
    texture: np.ndarray
    tex_u: np.ndarray
    tex_v: np.ndarray
    tint: np.ndarray

    def __len__(self) -> int:
        return len(self.texture)

    @property
    def corners(self) -> np.ndarray:
        """(F, 4, 3) corners in order origin, +u, +u+v, +v."""
        a = np.array([0.0, 1.0, 1.0, 0.0])[None, :, None] * self.extent[:, None, 0:1]
        b = np.array([0.0, 0.0, 1.0, 1.0])[None, :, None] * self.extent[:, None, 1:2]
        return self.origin[:, None] + a * self.axis_u[:, None] + b * self.axis_v[:, None]


@dataclass(frozen=True)
class Lights:
    ambient: float
    sun_direction: np.ndarray  # (3,) unit, direction the light travels
    sun_strength: float
    lamp_position: np.ndarray  # (3,) m
    lamp_strength: float
    lamp_radius: float  # m, distance at which the lamp's falloff halves


@dataclass(frozen=True)
class Scene:
    """A room [0, Lx] x [0, Ly] x [0, Lz] (z up) whose faces 0..5 are x=0, x=Lx, y=0, y=Ly,
    floor, ceiling, followed by the furniture faces."""

    room_size: np.ndarray  # (3,)
    boxes: tuple[Box, ...]
    faces: Faces
    lights: Lights
    depth_max_range: float  # m, beyond this the simulated sensor returns nothing
    informative: np.ndarray  # (F,) bool, faces that give a matcher something: furniture, textured room faces

    def is_free(self, point: np.ndarray, margin: float) -> bool:
        """Whether a camera can stand at ``point`` (inside the room, away from furniture)."""
        if np.any(point < margin) or np.any(point > self.room_size - margin):
            return False
        return not any(box.contains(point, margin) for box in self.boxes)


@dataclass(frozen=True)
class PinholeView:
    """Where a picture is taken: K (3, 3), T_world_cam (4, 4) camera-to-world, size (W, H)."""

    K: np.ndarray
    T_world_cam: np.ndarray
    size: tuple[int, int]

    def scaled(self, factor: int) -> "PinholeView":
        """The same camera with the image shrunk by an integer factor (pixel centres kept)."""
        K = self.K.copy()
        K[:2, :2] /= factor
        K[:2, 2] = (K[:2, 2] + 0.5) / factor - 0.5
        return PinholeView(K, self.T_world_cam, (self.size[0] // factor, self.size[1] // factor))


# ----------------------------------------------------------------------------------------------
# Scene sampling


class _Rect(NamedTuple):
    origin: np.ndarray  # (3,)
    axis_u: np.ndarray  # (3,) unit
    axis_v: np.ndarray  # (3,) unit
    normal: np.ndarray  # (3,) unit, towards the free side
    extent: tuple[float, float]  # m along u and v


def _rectangle(origin: Sequence[float], axis_u: Sequence[float], axis_v: Sequence[float], extent_u: float,
               extent_v: float, normal: Sequence[float]) -> _Rect:
    return _Rect(np.asarray(origin, float), np.asarray(axis_u, float), np.asarray(axis_v, float),
                 np.asarray(normal, float), (float(extent_u), float(extent_v)))


def _room_rectangles(size: np.ndarray) -> list[_Rect]:
    """The six inner faces (normals inward), walls with v pointing down so photos stand upright."""
    lx, ly, lz = size
    down = (0, 0, -1)
    return [
        _rectangle((0, ly, lz), (0, -1, 0), down, ly, lz, (1, 0, 0)),
        _rectangle((lx, 0, lz), (0, 1, 0), down, ly, lz, (-1, 0, 0)),
        _rectangle((0, 0, lz), (1, 0, 0), down, lx, lz, (0, 1, 0)),
        _rectangle((lx, ly, lz), (-1, 0, 0), down, lx, lz, (0, -1, 0)),
        _rectangle((0, 0, 0), (1, 0, 0), (0, 1, 0), lx, ly, (0, 0, 1)),
        _rectangle((0, 0, lz), (1, 0, 0), (0, 1, 0), lx, ly, (0, 0, -1)),
    ]


def _box_rectangles(box: Box, with_top: bool, with_bottom: bool) -> list[_Rect]:
    """Outward faces of a box: 4 sides (v down), and the top and bottom when they can be seen."""
    ex, ey, ez = box.axes
    hx, hy, hz = box.half_size
    c = box.center
    sides = [(ex, hx, ey, hy), (-ex, hx, -ey, hy), (ey, hy, -ex, hx), (-ey, hy, ex, hx)]
    faces = [
        _rectangle(c + n * hn - u * hu + ez * hz, u, -ez, 2 * hu, 2 * hz, n) for n, hn, u, hu in sides
    ]
    if with_top:
        faces.append(_rectangle(c + ez * hz - ex * hx - ey * hy, ex, ey, 2 * hx, 2 * hy, ez))
    if with_bottom:
        faces.append(_rectangle(c - ez * hz - ex * hx - ey * hy, ex, ey, 2 * hx, 2 * hy, -ez))
    return faces


@dataclass(frozen=True)
class _Material:
    texture: int
    period_m: float  # metres covered by one texture repeat
    tint: np.ndarray  # (3,)
    upright: bool  # keep texture axes aligned with the face (photos, wallpaper)


def _sample_material(rng: np.random.Generator, atlas: TextureAtlas, weights: dict[TextureKind, float]) -> _Material:
    kinds = [k for k in weights if len(atlas.ids_of(k))]
    p = np.array([weights[k] for k in kinds])
    kind = kinds[int(rng.choice(len(kinds), p=p / p.sum()))]
    ids = atlas.ids_of(kind)
    texture = int(ids[rng.integers(len(ids))])
    period = float(np.exp(rng.uniform(np.log(0.5), np.log(3.0))))
    if kind == TextureKind.FLAT:
        period = float(rng.uniform(1.5, 4.0))
    brightness = rng.uniform(0.75, 1.15)
    tint = brightness * (1.0 + rng.uniform(-0.12, 0.12, 3))
    upright = kind in (TextureKind.PHOTO, TextureKind.STRIPES, TextureKind.BRICKS) or rng.random() < 0.5
    return _Material(texture, period, tint.astype(np.float32), upright)


_WALL_PAINT = {TextureKind.FLAT: 6.0, TextureKind.GRADIENT: 2.0, TextureKind.NOISE: 1.0}
_WALL_ANY = {TextureKind.FLAT: 2.0, TextureKind.NOISE: 2.0, TextureKind.STRIPES: 1.5, TextureKind.BRICKS: 1.0,
             TextureKind.TILES: 1.0, TextureKind.BLOBS: 0.5, TextureKind.PHOTO: 3.0}
_FLOOR = {TextureKind.TILES: 3.0, TextureKind.CHECKER: 1.0, TextureKind.WOOD: 3.0, TextureKind.NOISE: 2.0,
          TextureKind.FLAT: 1.0, TextureKind.PHOTO: 2.0}
_CEILING = {TextureKind.FLAT: 8.0, TextureKind.NOISE: 1.0, TextureKind.TILES: 1.0}
_FURNITURE = {TextureKind.WOOD: 3.0, TextureKind.NOISE: 2.0, TextureKind.FLAT: 2.0, TextureKind.STRIPES: 1.0,
              TextureKind.CHECKER: 0.5, TextureKind.BLOBS: 1.0, TextureKind.GRADIENT: 0.5, TextureKind.PHOTO: 4.0}


def _room_materials(rng: np.random.Generator, atlas: TextureAtlas) -> list[_Material]:
    """Walls share one paint most of the time (as in real rooms), else each wall differs."""
    style = rng.random()
    if style < 0.6:
        walls = [_sample_material(rng, atlas, _WALL_PAINT)] * 4
    elif style < 0.75:
        walls = [_sample_material(rng, atlas, _WALL_ANY)] * 4
    else:
        walls = [_sample_material(rng, atlas, _WALL_ANY) for _ in range(4)]
    return walls + [_sample_material(rng, atlas, _FLOOR), _sample_material(rng, atlas, _CEILING)]


@dataclass(frozen=True)
class _Part:
    """One box of a furniture design, relative to the design's footprint centre (yaw 0)."""

    offset: np.ndarray  # (3,) box centre
    half_size: np.ndarray  # (3,)
    top_visible: bool = True  # False when something always covers it (table legs)


@dataclass(frozen=True)
class _Prototype:
    parts: tuple[_Part, ...]
    footprint_radius: float
    against_wall: bool


@dataclass(frozen=True)
class _PlacedBox:
    box: Box
    material: _Material
    with_top: bool
    with_bottom: bool


def _sample_prototype(rng: np.random.Generator) -> _Prototype:
    kind = rng.choice(["cabinet", "table", "low", "pillar"], p=[0.35, 0.25, 0.3, 0.1])
    if kind == "table":
        hx, hy = rng.uniform(0.35, 0.9), rng.uniform(0.3, 0.5)
        height, top, leg = rng.uniform(0.68, 0.8), rng.uniform(0.015, 0.03), rng.uniform(0.02, 0.04)
        parts = [_Part(np.array([0, 0, height - top]), np.array([hx, hy, top]))]
        leg_half = (height - 2 * top) / 2
        for sx in (-1, 1):
            for sy in (-1, 1):
                offset = np.array([sx * (hx - leg - 0.03), sy * (hy - leg - 0.03), leg_half])
                parts.append(_Part(offset, np.array([leg, leg, leg_half]), top_visible=False))
        return _Prototype(tuple(parts), math.hypot(hx, hy), False)
    if kind == "cabinet":
        half = np.array([rng.uniform(0.2, 0.6), rng.uniform(0.15, 0.3), rng.uniform(0.3, 1.0)])
    elif kind == "low":
        half = np.array([rng.uniform(0.2, 1.0), rng.uniform(0.2, 0.5), rng.uniform(0.1, 0.3)])
    else:
        half = np.array([rng.uniform(0.1, 0.25), rng.uniform(0.1, 0.25), rng.uniform(0.8, 1.3)])
    return _Prototype((_Part(np.array([0, 0, half[2]]), half),), float(math.hypot(half[0], half[1])),
                      kind == "cabinet" and rng.random() < 0.6)


def _place(rng: np.random.Generator, proto: _Prototype, room: np.ndarray,
           placed: list[tuple[np.ndarray, float]]) -> Optional[tuple[np.ndarray, float]]:
    """A free floor position (x, y) and yaw for the prototype, or None after bounded tries."""
    r = proto.footprint_radius
    for _ in range(20):
        if proto.against_wall:
            wall = int(rng.integers(4))
            depth = proto.parts[0].half_size[1] + 0.01  # back face 1 cm off the wall
            along = rng.uniform(r, (room[1] if wall < 2 else room[0]) - r)
            xy, yaw = {
                0: (np.array([depth, along]), -np.pi / 2),
                1: (np.array([room[0] - depth, along]), np.pi / 2),
                2: (np.array([along, depth]), 0.0),
                3: (np.array([along, room[1] - depth]), np.pi),
            }[wall]
        else:
            xy = rng.uniform([r + 0.05, r + 0.05], [room[0] - r - 0.05, room[1] - r - 0.05])
            yaw = float(rng.choice([0.0, np.pi / 2])) if rng.random() < 0.6 else float(rng.uniform(0, np.pi))
        if all(np.hypot(*(xy - other)) > r + other_r + 0.1 for other, other_r in placed):
            return xy, yaw
    return None


_MAX_BOXES = 18
assert 6 + 6 * _MAX_BOXES <= 256, "face ids must fit in uint8 (see Hits)"


def _sample_furniture(rng: np.random.Generator, atlas: TextureAtlas, room: np.ndarray) -> list[_PlacedBox]:
    """Furniture boxes. Several copies of one design at different places make look-alike objects
    at different depths; small clutter boxes stand on some tops."""
    out: list[_PlacedBox] = []
    placed: list[tuple[np.ndarray, float]] = []
    for _ in range(int(rng.integers(2, 6))):
        proto = _sample_prototype(rng)
        material = _sample_material(rng, atlas, _FURNITURE)
        copies = int(rng.integers(2, 4)) if rng.random() < 0.5 else 1
        for _ in range(copies):
            if len(out) + len(proto.parts) > _MAX_BOXES:
                return out
            spot = _place(rng, proto, room, placed)
            if spot is None:
                continue
            xy, yaw = spot
            placed.append((xy, proto.footprint_radius))
            floor_point = np.array([xy[0], xy[1], 0.0])
            to_world = Box(floor_point, np.zeros(3), yaw).axes.T
            for part in proto.parts:
                center = floor_point + to_world @ part.offset
                raised = part.offset[2] - part.half_size[2] > 0.01
                out.append(_PlacedBox(Box(center, part.half_size, yaw), material, part.top_visible, raised))
            top = max(proto.parts, key=lambda part: part.offset[2] + part.half_size[2])
            if rng.random() < 0.4 and len(out) < _MAX_BOXES:
                half = rng.uniform([0.05, 0.05, 0.03], [0.2, 0.15, 0.15])
                free = np.maximum(top.half_size[:2] - half[:2], 0.0)
                local = np.array([*rng.uniform(-free, free), top.offset[2] + top.half_size[2] + half[2]])
                clutter = Box(floor_point + to_world @ local, half, yaw + float(rng.uniform(0, np.pi)))
                out.append(_PlacedBox(clutter, _sample_material(rng, atlas, _FURNITURE), True, False))
    return out


def _assemble_faces(rng: np.random.Generator, rects: list[_Rect], materials: list[_Material]) -> Faces:
    """Face arrays with per-face texture placement: scale, rotation (0 or 90 degrees plus a little
    unless upright) and a random offset, as affine maps world point -> texel."""
    origin, axis_u, axis_v, normal = (np.array([getattr(r, name) for r in rects]) for name in _Rect._fields[:4])
    texels_per_m = TEXTURE_SIZE / np.array([m.period_m for m in materials])[:, None]
    upright = np.array([m.upright for m in materials])
    angle = np.where(upright, 0.0, rng.choice([0.0, np.pi / 2], len(rects)) + rng.normal(0, 0.05, len(rects)))
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    row_u = texels_per_m * (c * axis_u - s * axis_v)
    row_v = texels_per_m * (s * axis_u + c * axis_v)
    offset = rng.uniform(0, 2 * TEXTURE_SIZE, (len(rects), 2))
    return Faces(
        origin=origin,
        axis_u=axis_u,
        axis_v=axis_v,
        normal=normal,
        extent=np.array([r.extent for r in rects]),
        texture=np.array([m.texture for m in materials], dtype=np.int64),
        tex_u=np.concatenate([row_u, (offset[:, 0] - np.einsum("fi,fi->f", row_u, origin))[:, None]], axis=1),
        tex_v=np.concatenate([row_v, (offset[:, 1] - np.einsum("fi,fi->f", row_v, origin))[:, None]], axis=1),
        tint=np.array([m.tint for m in materials], dtype=np.float32),
    )


# Room faces with these textures give a matcher something to hold on to (noise may be faint).
_INFORMATIVE_KINDS = (TextureKind.STRIPES, TextureKind.CHECKER, TextureKind.TILES, TextureKind.BRICKS,
                      TextureKind.WOOD, TextureKind.BLOBS, TextureKind.PHOTO)


def sample_scene(rng: np.random.Generator, atlas: TextureAtlas, config: SyntheticConfig = SyntheticConfig()) -> Scene:
    """A random furnished room."""
    room = np.array([rng.uniform(3.0, 8.0), rng.uniform(3.0, 7.0), rng.uniform(2.4, 3.2)])
    rects = _room_rectangles(room)
    materials = _room_materials(rng, atlas)
    furniture = _sample_furniture(rng, atlas, room)
    for item in furniture:
        box_rects = _box_rectangles(item.box, item.with_top, item.with_bottom)
        rects += box_rects
        materials += [item.material] * len(box_rects)
    sun = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-1.5, -0.3)])
    lights = Lights(
        ambient=float(rng.uniform(0.35, 0.6)),
        sun_direction=sun / np.linalg.norm(sun),
        sun_strength=float(rng.uniform(0.15, 0.45)),
        lamp_position=np.array([rng.uniform(0.5, room[0] - 0.5), rng.uniform(0.5, room[1] - 0.5), room[2] - 0.3]),
        lamp_strength=float(rng.uniform(0.3, 0.9)),
        lamp_radius=float(rng.uniform(1.5, 3.5)),
    )
    max_range = float(config.depth_range_m[1] * rng.uniform(0.85, 1.15))
    faces = _assemble_faces(rng, rects, materials)
    informative = np.array([atlas.kinds[t] in _INFORMATIVE_KINDS for t in faces.texture])
    informative[6:] = True
    return Scene(room, tuple(item.box for item in furniture), faces, lights, max_range, informative)


# ----------------------------------------------------------------------------------------------
# Ray casting


@dataclass(frozen=True)
class Hits:
    """First hits of a view's pixel rays. depth: (H, W) float32 z-depth; face: (H, W) uint8 ids
    (a scene has at most 256 faces, so per-face tables can be applied with cv2.LUT, the fastest
    gather there is)."""

    depth: np.ndarray
    face: np.ndarray


@dataclass(frozen=True)
class _Rays:
    """Pixel rays r = K^-1 [x, y, 1] (z component 1, so the ray parameter is z-depth)."""

    rx: np.ndarray  # (W,) float32
    ry: np.ndarray  # (H,) float32


def _rays(K: np.ndarray, size: tuple[int, int]) -> _Rays:
    width, height = size
    rx = ((np.arange(width) - K[0, 2]) / K[0, 0]).astype(np.float32)
    ry = ((np.arange(height) - K[1, 2]) / K[1, 1]).astype(np.float32)
    return _Rays(rx, ry)


def _affine(rays: _Rays, coefficients: np.ndarray) -> np.ndarray:
    """(H, W) float32 values of coefficients . r (the dot product is affine in the pixel x, y)."""
    a, b, c = (float(v) for v in coefficients)
    return (rays.ry * b + c)[:, None] + rays.rx * a


def _screen_windows(corners_cam: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(F, 4) pixel windows [x0, x1, y0, y1) covering convex polygons (F, 4, 3) given in camera
    coordinates, clipped at the near plane; empty (x0 >= x1) when behind the camera or off screen."""
    z = corners_cam[..., 2]
    front = z > _NEAR
    bounds = np.zeros((len(corners_cam), 4))
    with np.errstate(divide="ignore", invalid="ignore"):
        x = K[0, 0] * corners_cam[..., 0] / z + K[0, 2]
        y = K[1, 1] * corners_cam[..., 1] / z + K[1, 2]
    all_front = front.all(axis=1)
    bounds[all_front] = np.stack([x.min(1), x.max(1), y.min(1), y.max(1)], axis=1)[all_front]
    for f in np.flatnonzero(front.any(axis=1) & ~all_front):  # straddles the near plane: clip it
        polygon = corners_cam[f]
        points = [polygon[front[f]]]
        for i in range(4):
            p, q = polygon[i], polygon[(i + 1) % 4]
            if front[f, i] != front[f, (i + 1) % 4]:
                points.append((p + (_NEAR - p[2]) / (q[2] - p[2]) * (q - p))[None])
        pts = np.concatenate(points)
        px = K[0, 0] * pts[:, 0] / pts[:, 2] + K[0, 2]
        py = K[1, 1] * pts[:, 1] / pts[:, 2] + K[1, 2]
        bounds[f] = px.min(), px.max(), py.min(), py.max()
    width, height = size
    windows = np.empty((len(corners_cam), 4), np.int64)
    windows[:, 0] = np.clip(np.floor(bounds[:, 0]) - 1, 0, width)
    windows[:, 1] = np.clip(np.ceil(bounds[:, 1]) + 2, 0, width)
    windows[:, 2] = np.clip(np.floor(bounds[:, 2]) - 1, 0, height)
    windows[:, 3] = np.clip(np.ceil(bounds[:, 3]) + 2, 0, height)
    windows[~front.any(axis=1)] = 0
    return windows


def cast_rays(scene: Scene, view: PinholeView) -> Hits:
    """First hit of every pixel ray: room by the slab method, furniture faces by z-buffer."""
    rays = _rays(view.K, view.size)
    R_wc, centre = view.T_world_cam[:3, :3], view.T_world_cam[:3, 3]

    # Room: the camera is inside, so along each axis the ray leaves through the plane it heads
    # for (x = Lx if it goes +x, else x = 0); the nearest of the three exits is the hit.
    exits, heads_up = [], []
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in range(3):
            direction = _affine(rays, R_wc[axis])
            positive = direction > 0
            bound = np.where(positive, np.float32(scene.room_size[axis] - centre[axis]), np.float32(-centre[axis]))
            exits.append(bound / direction)
            heads_up.append(positive.view(np.uint8))
    depth = np.minimum(np.minimum(exits[0], exits[1]), exits[2])
    face = np.where(exits[2] == depth, heads_up[2] + np.uint8(4),
                    np.where(exits[1] == depth, heads_up[1] + np.uint8(2), heads_up[0]))

    # Furniture: front-facing faces inside the view, each a plane tested only in its window.
    faces = scene.faces
    origin_cam = (faces.origin[6:] - centre) @ R_wc
    normal_cam, u_cam, v_cam = faces.normal[6:] @ R_wc, faces.axis_u[6:] @ R_wc, faces.axis_v[6:] @ R_wc
    offset_n = np.einsum("fi,fi->f", normal_cam, origin_cam)  # n . o < 0 when front-facing
    offset_u = np.einsum("fi,fi->f", u_cam, origin_cam)
    offset_v = np.einsum("fi,fi->f", v_cam, origin_cam)
    windows = _screen_windows((faces.corners[6:] - centre) @ R_wc, view.K, view.size)
    visible = (offset_n < 0) & (windows[:, 0] < windows[:, 1]) & (windows[:, 2] < windows[:, 3])
    # Python floats (weak scalars) keep the window arithmetic in float32 without per-call casts.
    per_face = np.concatenate([windows, normal_cam, u_cam, v_cam, offset_n[:, None], offset_u[:, None],
                               offset_v[:, None], faces.extent[6:]], axis=1)[visible].tolist()
    with np.errstate(divide="ignore", invalid="ignore"):
        for f, (x0, x1, y0, y1, na, nb, nc, ua, ub, uc, va, vb, vc, on, ou, ov, eu, ev) in zip(
                (np.flatnonzero(visible) + 6).tolist(), per_face):
            ys, xs = slice(int(y0), int(y1)), slice(int(x0), int(x1))
            rx, ry = rays.rx[xs], rays.ry[ys, None]
            z = on / ((ry * nb + nc) + rx * na)
            u = z * ((ry * ub + uc) + rx * ua) - ou
            v = z * ((ry * vb + vc) + rx * va) - ov
            depth_window = depth[ys, xs]
            hit = (z > 0) & (z < depth_window) & (u >= 0) & (u <= eu) & (v >= 0) & (v <= ev)
            np.copyto(depth_window, z, where=hit)
            np.copyto(face[ys, xs], f, where=hit)
    return Hits(depth, face)


# ----------------------------------------------------------------------------------------------
# Shading and the camera model


@dataclass(frozen=True)
class Exposure:
    """Per-picture camera and light changes (neutral values change nothing)."""

    auto_exposure: bool = False  # first scale the picture to a mid-grey median, like a camera's AE
    gain: float = 1.0  # exposure error on top of auto exposure
    colour_cast: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gamma: float = 1.0
    vignetting: float = 0.0  # relative darkening at the image corners
    light_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)  # ambient, sun, lamp
    blur_sigma: float = 0.0  # px, defocus
    motion_blur_px: float = 0.0
    motion_angle: float = 0.0  # rad
    read_noise: float = 0.0  # std in [0, 1] intensity units
    shot_noise: float = 0.0  # std = shot_noise * sqrt(intensity)
    jpeg_quality: int = 0  # 0: none; else JPEG round trip at this quality (ScanNet's colour is JPEG)


def sample_exposure(rng: np.random.Generator, config: SyntheticConfig) -> Exposure:
    exposure = Exposure()
    if config.photometric:
        exposure = replace(
            exposure,
            auto_exposure=True,
            gain=float(np.exp(rng.uniform(np.log(0.7), np.log(1.4)))),
            colour_cast=tuple(float(c) for c in 1.0 + rng.uniform(-0.08, 0.08, 3)),
            gamma=float(rng.uniform(0.8, 1.25)),
            vignetting=float(rng.uniform(0.0, 0.35)),
            light_scale=tuple(float(c) for c in rng.uniform(0.75, 1.25, 3)),
        )
    if config.sensor_noise:
        exposure = replace(
            exposure,
            blur_sigma=float(rng.uniform(0.2, 0.8)),
            motion_blur_px=float(rng.uniform(2, 6)) if rng.random() < 0.2 else 0.0,
            motion_angle=float(rng.uniform(0, np.pi)),
            read_noise=float(rng.uniform(0.003, 0.015)),
            shot_noise=float(rng.uniform(0.005, 0.03)),
            jpeg_quality=int(rng.integers(60, 96)) if rng.random() < 0.5 else 0,
        )
    return exposure


@dataclass(frozen=True)
class RenderedView:
    """Noise-free result of a view. colour: (3, H, W) float32 RGB planes, linear radiance (about [0, 1]);
    depth: (H, W) float32 z-depth; cos_incidence: (H, W) float32 |cos| between ray and normal."""

    colour: np.ndarray
    depth: np.ndarray
    cos_incidence: np.ndarray


def _lookup_tables(per_face: np.ndarray) -> np.ndarray:
    """(k, F) per-face values -> (k, 256) contiguous cv2.LUT tables (unused ids 0)."""
    tables = np.zeros((len(per_face), 256), per_face.dtype)
    tables[:, : per_face.shape[1]] = per_face
    return tables


def shade(scene: Scene, atlas: TextureAtlas, view: PinholeView, hits: Hits,
          light_scale: Sequence[float] = (1.0, 1.0, 1.0)) -> RenderedView:
    """Texture and light the first hits.

    On a face plane everything is a per-face constant combined with the pixel's z and ray r:
    texel coordinates are affine in the camera point z * r (4 constants each); the ray's incidence
    cosine needs only the camera's distance to the plane, the lamp's cosine only the lamp's. So one
    gather of a per-face table gives every pixel what it needs."""
    rays = _rays(view.K, view.size)
    faces, lights = scene.faces, scene.lights
    R_wc, centre = view.T_world_cam[:3, :3], view.T_world_cam[:3, 3]
    z, f = hits.depth, hits.face

    ambient, sun, lamp = (float(s) * base for s, base in zip(light_scale, (lights.ambient, lights.sun_strength,
                                                                          lights.lamp_strength)))
    sun_lambert = np.maximum(-(faces.normal @ lights.sun_direction), 0.0)
    lamp_height = np.maximum(np.einsum("fi,fi->f", faces.normal, lights.lamp_position - faces.origin), 0.0)
    camera_height = np.abs(np.einsum("fi,fi->f", faces.normal, centre - faces.origin))
    texels_per_m = np.linalg.norm(faces.tex_u[:, :3], axis=1)
    table = np.concatenate([
        faces.tex_u[:, :3] @ R_wc, (faces.tex_u[:, :3] @ centre + faces.tex_u[:, 3])[:, None],  # 0-3
        faces.tex_v[:, :3] @ R_wc, (faces.tex_v[:, :3] @ centre + faces.tex_v[:, 3])[:, None],  # 4-7
        np.stack([camera_height, texels_per_m / view.K[0, 0], lamp_height * lamp,  # 8-10
                  ambient + sun * sun_lambert], axis=1),  # 11
        faces.tint,  # 12-14
    ], axis=1).T.astype(np.float32)  # (15, F)
    px = [cv2.LUT(f, lut) for lut in _lookup_tables(table)]  # 15 x (H, W)

    def texel(c: np.ndarray) -> np.ndarray:
        return z * (rays.rx * c[0] + rays.ry[:, None] * c[1] + c[2]) + c[3]

    tu, tv = texel(px[0:4]), texel(px[4:8])
    r2 = rays.ry[:, None] ** 2 + rays.rx**2 + np.float32(1.0)  # |r|^2
    r_norm = np.sqrt(r2)
    zr = z * r_norm  # distance along the ray
    cos = np.minimum(px[8] / zr, np.float32(1.0))
    footprint = px[9] * zr / np.maximum(cos, np.float32(0.2))
    albedo = atlas.sample(cv2.LUT(f, _lookup_tables(faces.texture[None].astype(np.int32))[0]), tu, tv, footprint)

    lamp_cam = R_wc.T @ (lights.lamp_position - centre)
    dist2 = z * (z * r2 - 2 * _affine(rays, lamp_cam)) + np.float32(lamp_cam @ lamp_cam)
    np.maximum(dist2, np.float32(1e-4), out=dist2)
    light = px[10] / (np.sqrt(dist2) * (1 + dist2 * np.float32(1 / lights.lamp_radius**2))) + px[11]
    light *= np.float32(1 / 255)
    colour = np.stack([plane * (tint * light) for plane, tint in zip(albedo, px[12:15])])
    return RenderedView(colour, z, cos)


def render(scene: Scene, atlas: TextureAtlas, view: PinholeView,
           light_scale: Sequence[float] = (1.0, 1.0, 1.0)) -> RenderedView:
    """Noise-free colour and depth of one view."""
    return shade(scene, atlas, view, cast_rays(scene, view), light_scale)


@functools.lru_cache(maxsize=8)
def _radius2(size: tuple[int, int]) -> np.ndarray:
    """(H, W) squared distance from the image centre, 1 at the middle of the long sides' ends."""
    width, height = size
    x = (np.arange(width, dtype=np.float32) - (width - 1) / 2) / (width / 2)
    y = (np.arange(height, dtype=np.float32) - (height - 1) / 2) / (height / 2)
    return (y[:, None] ** 2 + x**2) / np.float32(2.0)


def _unit_noise(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Zero-mean unit-variance uniform noise: a fifth of the cost of Gaussian sampling, and after
    blur, gamma and quantisation no one can tell the difference."""
    noise = rng.random(shape, dtype=np.float32)
    noise -= np.float32(0.5)
    noise *= np.float32(math.sqrt(12.0))
    return noise


def capture_image(colour: np.ndarray, exposure: Exposure, rng: np.random.Generator) -> np.ndarray:
    """Camera response: exposure, colour cast, vignetting, blur, noise, gamma, JPEG.

    colour: (3, H, W) float32 planes (planar because numpy broadcasts over contiguous planes
    many times faster than over an innermost axis of 3). Returns (H, W, 3) uint8 RGB."""
    height, width = colour.shape[1:]
    gain = exposure.gain
    if exposure.auto_exposure:
        median = float(np.median(colour[:, ::4, ::4].mean(axis=0)))
        gain *= (_AUTO_EXPOSURE_MEDIAN / max(median, 1e-3)) ** 0.8  # cameras correct most, not all
    image = colour * (np.float32(gain) * np.asarray(exposure.colour_cast, np.float32))[:, None, None]
    if exposure.vignetting > 0:
        image *= np.float32(1.0) - np.float32(exposure.vignetting) * _radius2((width, height))
    kernels = []
    if exposure.blur_sigma > 0:
        kernels.append(cv2.getGaussianKernel(2 * math.ceil(3 * exposure.blur_sigma) + 1, exposure.blur_sigma))
    if exposure.motion_blur_px > 0:
        length = int(round(exposure.motion_blur_px)) | 1
        kernel = np.zeros((length, length), np.float32)
        c = length // 2
        dx, dy = math.cos(exposure.motion_angle) * c, math.sin(exposure.motion_angle) * c
        cv2.line(kernel, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0, 1)
        kernels.append(kernel / kernel.sum())
    for kernel in kernels:
        for plane in image:
            if kernel.shape[1] == 1:  # separable Gaussian
                plane[...] = cv2.sepFilter2D(plane, -1, kernel, kernel, borderType=cv2.BORDER_REFLECT)
            else:
                plane[...] = cv2.filter2D(plane, -1, kernel, borderType=cv2.BORDER_REFLECT)
    if exposure.read_noise > 0 or exposure.shot_noise > 0:
        std = np.maximum(image, np.float32(0.0))
        std *= np.float32(exposure.shot_noise**2)
        std += np.float32(exposure.read_noise**2)
        np.sqrt(std, out=std)
        std *= _unit_noise(rng, image.shape)
        image += std
    # 8-bit quantisation (saturating), then the gamma curve as a lookup table.
    lut = np.round(255.0 * (np.arange(256) / 255.0) ** (1.0 / exposure.gamma)).astype(np.uint8)
    planes = [cv2.LUT(cv2.convertScaleAbs(np.maximum(plane, np.float32(0.0)), alpha=255.0), lut) for plane in image]
    if not exposure.jpeg_quality:
        return cv2.merge(planes)
    bgr = cv2.merge(planes[::-1])  # OpenCV's JPEG expects BGR (its luma weights depend on it)
    _, encoded = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, exposure.jpeg_quality])
    return cv2.cvtColor(cv2.imdecode(encoded, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def capture_depth(depth: np.ndarray, cos_incidence: np.ndarray, max_range: float, min_range: float,
                  rng: np.random.Generator) -> np.ndarray:
    """Kinect-like depth: axial noise 1.2 mm + 1.9 mm * (z - 0.4)^2 (Nguyen et al. 2012),
    mm quantisation, 0 outside [min_range, max_range], at grazing incidence, in the occlusion
    shadow on the far side of depth edges, and in random dropout blobs and specks."""
    height, width = depth.shape
    sigma = depth - np.float32(0.4)
    sigma *= sigma
    sigma *= np.float32(0.0019)
    sigma += np.float32(0.0012)
    noisy = depth + sigma * _unit_noise(rng, depth.shape)
    noisy = np.round(noisy * np.float32(1000.0)) * np.float32(1e-3)
    invalid = (depth > max_range) | (depth < min_range) | (cos_incidence < 0.12)
    # Far side of a depth jump, where the projector's pattern is hidden by the near side.
    far_right = depth[:, 1:] > np.float32(1.04) * depth[:, :-1]
    far_left = depth[:, :-1] > np.float32(1.04) * depth[:, 1:]
    far_below = depth[1:] > np.float32(1.04) * depth[:-1]
    far_above = depth[:-1] > np.float32(1.04) * depth[1:]
    shadow = np.zeros(depth.shape, np.uint8)
    shadow[:, 1:] |= far_right
    shadow[:, :-1] |= far_left
    shadow[1:] |= far_below
    shadow[:-1] |= far_above
    width_px = int(rng.integers(1, 4))
    invalid |= cv2.dilate(shadow, np.ones((width_px, width_px), np.uint8)).view(bool)
    blobs = cv2.resize(rng.random((height // 16 + 2, width // 16 + 2), dtype=np.float32), (width, height),
                       interpolation=cv2.INTER_CUBIC)
    invalid |= blobs > np.float32(rng.uniform(0.97, 1.03))
    invalid |= rng.random(depth.shape, dtype=np.float32) < np.float32(rng.uniform(0.0, 0.003))
    noisy[invalid] = 0.0
    return noisy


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
    T1 = look_at(eye, target, roll0 + float(rng.normal(0, np.deg2rad(4))))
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
