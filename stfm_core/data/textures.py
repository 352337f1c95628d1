"""Textures for the synthetic scenes: procedural patterns, optional photos, and a mip-mapped atlas.

The atlas keeps every texture at ``TEXTURE_SIZE`` squared plus its mip levels in one flat
(N, 3) uint8 array, so texturing a whole image is a single gather. Lookups repeat textures by
mirroring (continuous at the seams, so no artificial edges) and pick the mip level from the
texel footprint of each pixel (no aliasing shimmer on far or grazing surfaces).
"""
from __future__ import annotations

import enum
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import cv2
import numpy as np

TEXTURE_SIZE = 256
MIP_LEVELS = 6  # 256 .. 8 texels
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")


class TextureKind(enum.Enum):
    FLAT = "flat"  # near-constant colour: low-texture walls and ceilings
    GRADIENT = "gradient"
    NOISE = "noise"  # multi-scale value noise (plaster, fabric, stone)
    STRIPES = "stripes"
    CHECKER = "checker"
    TILES = "tiles"  # repeated tiles with grout
    BRICKS = "bricks"
    WOOD = "wood"  # noise-warped rings
    BLOBS = "blobs"  # random ellipses
    PHOTO = "photo"


def _random_colour(rng: np.random.Generator, saturation_scale: float = 1.0) -> np.ndarray:
    """An RGB colour in [0, 1], mostly desaturated like indoor materials."""
    hue = rng.uniform(0.0, 1.0)
    saturation = min(1.0, rng.beta(1.3, 3.5) * saturation_scale)
    value = rng.uniform(0.25, 0.95)
    hsv = np.array([[[hue * 180.0, saturation * 255.0, value * 255.0]]], dtype=np.float32)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255.0


def _value_noise(rng: np.random.Generator, size: int, base_cells: int, octaves: int, persistence: float) -> np.ndarray:
    """Fractal value noise in [0, 1], (size, size) float32."""
    total = np.zeros((size, size), np.float32)
    amplitude, norm = 1.0, 0.0
    for octave in range(octaves):
        cells = min(base_cells * 2**octave, size)
        grid = rng.random((cells + 1, cells + 1), dtype=np.float32)
        total += amplitude * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        norm += amplitude
        amplitude *= persistence
    total /= norm
    lo, hi = total.min(), total.max()
    return (total - lo) / max(hi - lo, 1e-6)


def _mix(a: np.ndarray, b: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(S, S, 3) blend of two colours by a (S, S) weight in [0, 1]."""
    return a[None, None] + (b - a)[None, None] * weight[..., None]


def _grain(rng: np.random.Generator, size: int, strength: float) -> np.ndarray:
    """Faint (S, S, 1) multiplicative grain around 1."""
    return 1.0 + strength * (_value_noise(rng, size, 32, 3, 0.6)[..., None] - 0.5)


def _flat(rng: np.random.Generator, s: int) -> np.ndarray:
    stains = _value_noise(rng, s, 2, 2, 0.5)[..., None] - 0.5
    return np.ones((s, s, 3), np.float32) * _random_colour(rng) * (1.0 + 0.03 * stains) * _grain(rng, s, 0.015)


def _gradient(rng: np.random.Generator, s: int) -> np.ndarray:
    angle = rng.uniform(0, np.pi)
    ys, xs = np.mgrid[0:s, 0:s].astype(np.float32) / s
    ramp = np.cos(angle) * xs + np.sin(angle) * ys
    ramp = (ramp - ramp.min()) / max(np.ptp(ramp), 1e-6)
    return _mix(_random_colour(rng), _random_colour(rng), ramp) * _grain(rng, s, 0.03)


def _noise(rng: np.random.Generator, s: int) -> np.ndarray:
    noise = _value_noise(rng, s, int(rng.integers(2, 12)), int(rng.integers(3, 6)), rng.uniform(0.4, 0.75))
    contrast = rng.uniform(0.3, 1.0)
    return _mix(_random_colour(rng), _random_colour(rng, 1.5), 0.5 + contrast * (noise - 0.5))


def _stripes(rng: np.random.Generator, s: int) -> np.ndarray:
    period = rng.uniform(6, 48)
    ys, xs = np.mgrid[0:s, 0:s].astype(np.float32)
    coord = xs if rng.random() < 0.5 else ys
    duty = rng.uniform(0.25, 0.75)
    phase = (coord / period) % 1.0
    hard = (phase < duty).astype(np.float32)
    pattern = cv2.GaussianBlur(hard, (0, 0), rng.uniform(0.5, 1.5))
    return _mix(_random_colour(rng), _random_colour(rng, 1.5), pattern) * _grain(rng, s, 0.05)


def _checker(rng: np.random.Generator, s: int) -> np.ndarray:
    cell = int(rng.integers(12, 64))
    ys, xs = np.mgrid[0:s, 0:s]
    pattern = ((xs // cell + ys // cell) % 2).astype(np.float32)
    return _mix(_random_colour(rng), _random_colour(rng), pattern) * _grain(rng, s, 0.05)


def _tiles(rng: np.random.Generator, s: int) -> np.ndarray:
    tile = int(rng.integers(20, 96))
    grout = int(rng.integers(1, 5))
    ys, xs = np.mgrid[0:s, 0:s]
    is_grout = ((xs % tile) < grout) | ((ys % tile) < grout)
    base = _random_colour(rng)
    n_tiles = s // tile + 1
    shade = 1.0 + rng.uniform(0.0, 0.15) * (rng.random((n_tiles, n_tiles), dtype=np.float32) - 0.5)
    out = base[None, None] * shade[ys // tile, xs // tile][..., None]
    out[is_grout] = _random_colour(rng) * 0.8
    return out * _grain(rng, s, 0.06)


def _bricks(rng: np.random.Generator, s: int) -> np.ndarray:
    height = int(rng.integers(10, 40))
    width = int(height * rng.uniform(2.0, 3.0))
    mortar = int(rng.integers(1, 4))
    ys, xs = np.mgrid[0:s, 0:s]
    row = ys // height
    shifted = xs + (row % 2) * (width // 2)
    is_mortar = ((ys % height) < mortar) | ((shifted % width) < mortar)
    base = _random_colour(rng, 1.5)
    n_rows, n_cols = s // height + 1, s // width + 2
    shade = 1.0 + 0.25 * (rng.random((n_rows, n_cols), dtype=np.float32) - 0.5)
    out = base[None, None] * shade[row, shifted // width][..., None]
    out[is_mortar] = _random_colour(rng) * 0.9
    return out * _grain(rng, s, 0.15)


def _wood(rng: np.random.Generator, s: int) -> np.ndarray:
    ys, xs = np.mgrid[0:s, 0:s].astype(np.float32)
    warp = _value_noise(rng, s, 4, 3, 0.5) * rng.uniform(10, 40)
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (xs + warp) / rng.uniform(8, 32))
    base = _random_colour(rng)
    return _mix(base, base * rng.uniform(0.5, 0.8), rings) * _grain(rng, s, 0.1)


def _blobs(rng: np.random.Generator, s: int) -> np.ndarray:
    out = np.ones((s, s, 3), np.float32) * _random_colour(rng)
    for _ in range(int(rng.integers(8, 50))):
        centre = (int(rng.integers(0, s)), int(rng.integers(0, s)))
        axes = (int(rng.integers(3, 40)), int(rng.integers(3, 40)))
        colour = tuple(float(c) for c in _random_colour(rng, 2.0))
        cv2.ellipse(out, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour, -1, cv2.LINE_AA)
    return out


_GENERATORS: dict[TextureKind, Callable[[np.random.Generator, int], np.ndarray]] = {
    TextureKind.FLAT: _flat,
    TextureKind.GRADIENT: _gradient,
    TextureKind.NOISE: _noise,
    TextureKind.STRIPES: _stripes,
    TextureKind.CHECKER: _checker,
    TextureKind.TILES: _tiles,
    TextureKind.BRICKS: _bricks,
    TextureKind.WOOD: _wood,
    TextureKind.BLOBS: _blobs,
}


def procedural_texture(kind: TextureKind, rng: np.random.Generator, size: int = TEXTURE_SIZE) -> np.ndarray:
    """One (size, size, 3) uint8 RGB texture of the given kind."""
    rgb = _GENERATORS[kind](rng, size)
    return np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)


def photo_paths(texture_dir: Path) -> list[Path]:
    """Image files under texture_dir (recursively), sorted so the bank is reproducible."""
    return sorted(p for p in Path(texture_dir).rglob("*") if p.suffix.lower() in PHOTO_SUFFIXES and p.is_file())


def load_photo_texture(path: Path, size: int = TEXTURE_SIZE) -> np.ndarray:
    """Central square crop of a photo, downscaled to (size, size, 3) uint8 RGB."""
    # Reduced decoding skips most of the work for the large photos; the crop is resized anyway.
    bgr = cv2.imread(str(path), cv2.IMREAD_REDUCED_COLOR_2)
    if bgr is None:
        raise OSError(f"cannot read texture photo {path}")
    h, w = bgr.shape[:2]
    side = min(h, w)
    y0, x0 = (h - side) // 2, (w - side) // 2
    square = bgr[y0 : y0 + side, x0 : x0 + side]
    return cv2.cvtColor(cv2.resize(square, (size, size), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)


@dataclass(frozen=True)
class TextureAtlas:
    """All textures with their mip levels in one flat texel array per colour channel.

    texels: (3, N) uint8, planar (a gather per channel is much faster than one of 3-byte rows);
    level_base: (T, MIP_LEVELS) int64 index of texel (0, 0) of each level;
    kinds: (T,) kind of each texture; ids_by_kind: kind -> (n,) texture ids.
    """

    texels: np.ndarray
    level_base: np.ndarray
    kinds: tuple[TextureKind, ...]
    ids_by_kind: dict[TextureKind, np.ndarray]

    def __len__(self) -> int:
        return len(self.kinds)

    def ids_of(self, kind: TextureKind) -> np.ndarray:
        """(n,) ids of the textures of one kind."""
        return self.ids_by_kind.get(kind, np.zeros(0, np.int64))

    def sample(self, texture: np.ndarray, u: np.ndarray, v: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Nearest-texel lookup at the mip level matching the footprint.

        texture: (...) int ids; u, v: (...) float32 coordinates in level-0 texels (any range,
        mirrored repeat); footprint: (...) level-0 texels covered by one pixel. Returns (3, ...) uint8
        RGB planes.
        """
        # Grazing rays can give NaN / inf coordinates and footprints; such texels read texel 0, level 0
        # instead of indexing out of bounds.
        footprint = np.nan_to_num(footprint, nan=1.0, posinf=1.0, neginf=1.0)
        u = np.nan_to_num(u, nan=0.0, posinf=0.0, neginf=0.0)
        v = np.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0)
        level = (np.log2(np.maximum(footprint, np.float32(1.0))) + np.float32(0.5)).astype(np.intp)
        np.minimum(level, MIP_LEVELS - 1, out=level)
        inv_step = np.take(_LEVEL_INV_STEP, level)
        side = np.take(_LEVEL_SIDE, level)

        def mirrored(coordinate: np.ndarray) -> np.ndarray:
            c = coordinate * inv_step
            period = side * np.float32(2.0)
            c = c - np.floor(c / period) * period  # [0, 2 side)
            c = side - np.abs(c - side)  # mirrored back into [0, side]
            return np.minimum(c, side - np.float32(1.0)).astype(np.intp)

        index = np.take(self.level_base.ravel(), texture * MIP_LEVELS + level)
        index += mirrored(v) * np.take(_LEVEL_SIDE_INT, level) + mirrored(u)
        return np.stack([np.take(channel, index) for channel in self.texels])


_LEVEL_SIDE_INT = np.array([TEXTURE_SIZE >> level for level in range(MIP_LEVELS)], dtype=np.intp)
_LEVEL_SIDE = _LEVEL_SIDE_INT.astype(np.float32)
_LEVEL_INV_STEP = np.array([2.0**-level for level in range(MIP_LEVELS)], dtype=np.float32)


def build_atlas(textures: list[np.ndarray], kinds: list[TextureKind]) -> TextureAtlas:
    """Stack (TEXTURE_SIZE, TEXTURE_SIZE, 3) uint8 textures and their mip pyramids."""
    chunks, bases, offset = [], np.zeros((len(textures), MIP_LEVELS), np.int64), 0
    for t, texture in enumerate(textures):
        if texture.shape != (TEXTURE_SIZE, TEXTURE_SIZE, 3) or texture.dtype != np.uint8:
            raise ValueError(f"texture {t} must be ({TEXTURE_SIZE}, {TEXTURE_SIZE}, 3) uint8, got {texture.shape}")
        level_image = texture
        for level in range(MIP_LEVELS):
            bases[t, level] = offset
            chunks.append(level_image.reshape(-1, 3))
            offset += level_image.shape[0] * level_image.shape[1]
            level_image = cv2.resize(level_image, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    texels = np.ascontiguousarray(np.concatenate(chunks).T)
    ids_by_kind = {kind: np.flatnonzero([k == kind for k in kinds]) for kind in set(kinds)}
    return TextureAtlas(texels=texels, level_base=bases, kinds=tuple(kinds), ids_by_kind=ids_by_kind)


# How many procedural textures of each kind the bank holds. Scenes add variety on top with
# per-face scale, rotation, offset and colour tint.
PROCEDURAL_COUNTS: dict[TextureKind, int] = {
    TextureKind.FLAT: 24,
    TextureKind.GRADIENT: 12,
    TextureKind.NOISE: 28,
    TextureKind.STRIPES: 14,
    TextureKind.CHECKER: 8,
    TextureKind.TILES: 14,
    TextureKind.BRICKS: 8,
    TextureKind.WOOD: 12,
    TextureKind.BLOBS: 12,
}
PROCEDURAL_SEED = 20220723


@functools.lru_cache(maxsize=4)
def texture_atlas(texture_dir: Optional[Path] = None) -> TextureAtlas:
    """The process-wide texture bank: fixed procedural textures plus the photos of texture_dir.

    Cached per process (each DataLoader worker builds its own on first use); identical in every
    process, so rendering by seed is reproducible anywhere.
    """
    paths = [] if texture_dir is None else photo_paths(Path(texture_dir))
    if texture_dir is not None and not paths:
        raise FileNotFoundError(f"texture_dir {texture_dir} holds no {'/'.join(PHOTO_SUFFIXES)} images")
    rng = np.random.default_rng(PROCEDURAL_SEED)
    textures, kinds = [], []
    for kind, count in PROCEDURAL_COUNTS.items():
        for _ in range(count):
            textures.append(procedural_texture(kind, rng))
            kinds.append(kind)
    for path in paths:
        textures.append(load_photo_texture(path))
        kinds.append(TextureKind.PHOTO)
    return build_atlas(textures, kinds)
