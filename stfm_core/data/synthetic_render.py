"""Rendering a synthetic scene: vectorised numpy ray casting, shading and the camera / depth sensor models.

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
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from typing import Sequence

import cv2
import numpy as np

from stfm_core.data.synthetic_scene import PinholeView, Scene, SyntheticConfig
from stfm_core.data.textures import TextureAtlas

_NEAR = 0.01  # m, faces are clipped at this camera depth when computing screen rectangles
_AUTO_EXPOSURE_MEDIAN = 0.42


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


def _rgb(values: np.ndarray) -> tuple[float, float, float]:
    """(3,) array -> a per-channel (r, g, b) tuple of floats."""
    r, g, b = (float(v) for v in values)
    return r, g, b


def sample_exposure(rng: np.random.Generator, config: SyntheticConfig) -> Exposure:
    exposure = Exposure()
    if config.photometric:
        exposure = replace(
            exposure,
            auto_exposure=True,
            gain=float(np.exp(rng.uniform(np.log(0.7), np.log(1.4)))),
            colour_cast=_rgb(1.0 + rng.uniform(-0.08, 0.08, 3)),
            gamma=float(rng.uniform(0.8, 1.25)),
            vignetting=float(rng.uniform(0.0, 0.35)),
            light_scale=_rgb(rng.uniform(0.75, 1.25, 3)),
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

    def texel(c: Sequence[np.ndarray]) -> np.ndarray:  # c: 4 coefficient planes (H, W)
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
    kernels: list[np.ndarray] = []
    if exposure.blur_sigma > 0:
        kernels.append(cv2.getGaussianKernel(2 * math.ceil(3 * exposure.blur_sigma) + 1, exposure.blur_sigma))
    if exposure.motion_blur_px > 0:
        length = int(round(exposure.motion_blur_px)) | 1
        kernel = np.zeros((length, length), np.float32)
        c = length // 2
        dx, dy = math.cos(exposure.motion_angle) * c, math.sin(exposure.motion_angle) * c
        cv2.line(kernel, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0, 1)
        kernels.append(kernel / kernel.sum())
    for blur in kernels:
        for plane in image:
            if blur.shape[1] == 1:  # separable Gaussian
                plane[...] = cv2.sepFilter2D(plane, -1, blur, blur, borderType=cv2.BORDER_REFLECT)
            else:
                plane[...] = cv2.filter2D(plane, -1, blur, borderType=cv2.BORDER_REFLECT)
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
    decoded = cv2.imdecode(encoded, cv2.IMREAD_COLOR)
    if decoded is None:  # OpenCV decodes what it just encoded; None would be a broken OpenCV build
        raise RuntimeError("OpenCV could not decode its own JPEG")
    return cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)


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
    with np.errstate(invalid="ignore"):  # rays that hit nothing: depth inf, inf - inf; set to 0 below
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
