"""Photo planes: a photograph on a plane seen by two cameras, as an RGB-D pair with exact geometry.

The room scenes teach 3-D structure, occlusion and low texture; they cannot show the variety of real
surfaces. A photo on a plane can: both views are exact homographies of the photo, the depth of a plane
is known in closed form, and the pair has the same K / T_0to1 / depth structure as every other sample, so
one supervision path serves all. Textures come only from the folder given (training photos), never from
evaluation sets.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .sample import RGBDPair

_SUFFIXES = {".png", ".jpg", ".jpeg"}


def _look_at(position: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """World->camera rotation (OpenCV axes) of a camera at `position` looking at `target`."""
    z = target - position
    z /= np.linalg.norm(z)
    down = np.array([0.0, 1.0, 0.0])  # photo rows run along world +y: keep images upright
    x = np.cross(down, z)
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    c, s = np.cos(roll), np.sin(roll)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R


def _photo_to_image(K: np.ndarray, R: np.ndarray, t: np.ndarray, m_per_px: float) -> np.ndarray:
    """(3, 3) homography photo pixel (u, v) -> world (u m, v m, 0) -> image: K [r1 r2 t] diag(m, m, 1)."""
    return K @ np.column_stack([R[:, 0] * m_per_px, R[:, 1] * m_per_px, t])


@dataclass(frozen=True)
class WideRanges:
    """Ranges of a wide pair: apparent scale ratio (log-uniform in [1/max_scale, max_scale]) and relative
    in-plane rotation (uniform in +-max_roll_deg) between the views."""

    max_scale: float
    max_roll_deg: float


# wide: training data mix v2 (and its validation family); turned: validation only, the rotations and
# zooms beyond training that a rotation / scale search (stfm_core.search) is for
KINDS = {"wide": WideRanges(2.0, 30.0), "turned": WideRanges(3.0, 180.0)}


class PhotoPlanes:
    """Pairs of views of a photo on the world plane z = 0 (photo spanning `plane_width_m`)."""

    def __init__(self, photo_dir: Path, size: tuple[int, int] = (320, 240), max_side: int = 640,
                 photometric: bool = True) -> None:
        self.size = size
        self.photometric = photometric  # per-view exposure, blur and noise (off for exact-geometry tests)
        files = sorted(p for p in Path(photo_dir).rglob("*") if p.suffix.lower() in _SUFFIXES)
        if not files:
            raise FileNotFoundError(f"no photos (.png/.jpg) under {photo_dir}")
        self.photos = []
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                continue
            s = max_side / max(img.shape[:2])
            if s < 1:
                img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
            self.photos.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))

    def render_pair(self, seed: int, kind: str = "mild") -> RGBDPair:
        """The pair of this seed. kind "wide": the hard family (scale change 0.5-2x, relative in-plane
        rotation up to 30 degrees, tilts up to 70 degrees); "turned": the same with scale 1/3-3x and any
        rotation; "mild": similar distances, tilt <= 45."""
        photo, K, poses, m_per_px = self._cameras(seed, kind)
        rng = np.random.default_rng([seed, 1])  # photometric draws, apart from the geometry's
        w, h = self.size
        views = []
        for R, t in poses:
            H = _photo_to_image(K, R, t, m_per_px)
            img = cv2.warpPerspective(photo, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            depth = self._plane_depth(K, R, t)
            # Beyond the horizon (or the 20 m cap) the plane gives no ground truth: draw a flat backdrop
            # there instead of the meaningless back-projection of warpPerspective.
            img[depth == 0] = rng.integers(60, 200, 3).astype(np.uint8)
            views.append((img, depth))
        (R0, t0), (R1, t1) = poses
        T0 = np.eye(4)
        T0[:3, :3], T0[:3, 3] = R0, t0
        T1 = np.eye(4)
        T1[:3, :3], T1[:3, 3] = R1, t1
        (img0, d0), (img1, d1) = views
        if self.photometric:
            img0, img1 = self._photometric(img0, rng), self._photometric(img1, rng)
        return RGBDPair(img0, img1, d0, d1, K.copy(), K.copy(), T1 @ np.linalg.inv(T0),
                        name=f"photo-plane{'' if kind == 'mild' else '-' + kind}-{seed}")

    def homographies(self, seed: int, kind: str = "mild") -> tuple[np.ndarray, np.ndarray]:
        """(3, 3) photo-pixel -> image-pixel homographies of both views of render_pair(seed, kind)."""
        _, K, poses, m_per_px = self._cameras(seed, kind)
        H0, H1 = (_photo_to_image(K, R, t, m_per_px) for R, t in poses)
        return H0, H1

    def _cameras(self, seed: int,
                 kind: str) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray]], float]:
        """The photo (possibly mirrored), K, the world->camera (R, t) of both views and the plane's metres
        per photo pixel, for one seed."""
        rng = np.random.default_rng(seed)
        w, h = self.size
        photo = self.photos[int(rng.integers(len(self.photos)))]
        if rng.random() < 0.5:
            photo = photo[:, ::-1]
        ph, pw = photo.shape[:2]
        plane_w = rng.uniform(2.0, 5.0)
        m_per_px = plane_w / pw
        f = w / (2 * np.tan(np.deg2rad(rng.uniform(56, 64)) / 2))
        K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
        centre = np.array([pw / 2 * m_per_px, ph / 2 * m_per_px, 0.0])

        def camera(dist: float, tilt_deg: float, azim: float, target: np.ndarray, roll_deg: float
                   ) -> tuple[np.ndarray, np.ndarray]:
            tilt = np.deg2rad(tilt_deg)
            pos = target + dist * np.array([np.sin(tilt) * np.cos(azim), np.sin(tilt) * np.sin(azim), -np.cos(tilt)])
            R = _look_at(pos, target, np.deg2rad(roll_deg))
            return R, -R @ pos

        def target() -> np.ndarray:
            return centre + np.array([*rng.uniform(-0.3, 0.3, 2) * plane_w, 0.0])

        if kind != "mild":
            ranges = KINDS[kind]
            d0, roll0, azim0 = rng.uniform(1.2, 3.5), rng.uniform(-15, 15), rng.uniform(0, 2 * np.pi)
            # apparent size ratio d0 / d1
            scale = np.exp(rng.uniform(-np.log(ranges.max_scale), np.log(ranges.max_scale)))
            tilts = rng.uniform(0, 50, 2)
            tilts[int(rng.integers(2))] = rng.uniform(40, 70) if rng.random() < 0.5 else tilts[0]
            p0 = target()
            p1 = p0 + np.array([*rng.normal(0, 0.08, 2) * plane_w, 0.0])
            first = camera(d0, tilts[0], azim0, p0, roll0)
            second = camera(d0 / scale, tilts[1], azim0 + rng.normal(0, 0.7), p1,
                            roll0 + rng.uniform(-ranges.max_roll_deg, ranges.max_roll_deg))
            return photo, K, [first, second], m_per_px

        def mild() -> tuple[np.ndarray, np.ndarray]:
            dist = rng.uniform(1.0, 3.5)
            tilt = rng.uniform(0, 45)
            azim = rng.uniform(0, 2 * np.pi)
            return camera(dist, tilt, azim, target(), rng.uniform(-20, 20))

        R0, t0 = mild()
        for _ in range(50):  # second camera: 0.1-1 m away, looking at the same part of the plane
            R1, t1 = mild()
            c0, c1 = -R0.T @ t0, -R1.T @ t1
            if 0.1 <= np.linalg.norm(c1 - c0) <= 1.2:
                break
        return photo, K, [(R0, t0), (R1, t1)], m_per_px

    def _plane_depth(self, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """z-depth of the world plane z = 0 at every pixel; 0 where the ray misses it (behind the camera)."""
        w, h = self.size
        n_c = R[:, 2]  # plane normal in camera coordinates
        offset = float(n_c @ t)  # n_c . X = offset for points X of the plane (camera coordinates)
        xs, ys = np.meshgrid(np.arange(w), np.arange(h))
        rays = np.stack([xs, ys, np.ones_like(xs)], -1).astype(np.float64) @ np.linalg.inv(K).T
        denom = rays @ n_c
        with np.errstate(divide="ignore", invalid="ignore"):
            z = offset / denom
        z[~np.isfinite(z) | (z <= 0) | (z > 20)] = 0.0
        return z.astype(np.float32)

    @staticmethod
    def _photometric(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x = img.astype(np.float32) / 255
        x = np.clip(x * rng.uniform(0.6, 1.4) * (1 + rng.uniform(-0.08, 0.08, 3)), 0, 1) ** rng.uniform(0.7, 1.4)
        if rng.random() < 0.3:
            x = np.asarray(cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 1.2)))  # (typed as cv2's MatLike)
        x = x + rng.normal(0, rng.uniform(0.002, 0.02), x.shape).astype(np.float32)
        return (np.clip(x, 0, 1) * 255).astype(np.uint8)

