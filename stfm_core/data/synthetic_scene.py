"""Synthetic indoor scenes: the configuration, the scene description and the random furnished room.

A scene is the inside of a box-shaped room (floor, ceiling, four walls) with furniture made of
axis-aligned or yaw-rotated boxes (cabinets, tables, low boxes, pillars, clutter), often several
copies of one object at different depths. Every face carries a texture from the atlas
(``textures.py``): flat or near-flat paint (low texture), noise, stripes, tiles, bricks, wood,
blobs, gradients, and photos when a texture folder is given. Rendering is in ``synthetic_render.py``,
the camera pairs and the dataset in ``synthetic.py``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Optional, Sequence

import numpy as np

from stfm_core.data.textures import TEXTURE_SIZE, TextureAtlas, TextureKind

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
    in_plane_rotation_deg: float = 0.0  # extra roll of camera 1, uniform in +-this (the training mix: 30)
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
