"""Photo planes: a photograph on a plane seen by two cameras, as an RGB-D pair with exact geometry.

The room scenes teach 3-D structure, occlusion and low texture; they cannot show the variety of real
surfaces. A photo on a plane can: both views are exact homographies of the photo, the depth of a plane
is known in closed form, and the pair has the same K / T_0to1 / depth structure as every other sample, so
one supervision path serves all. Textures come only from the folder given (training photos), never from
evaluation sets.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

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


class PhotoPlanes:
    """Pairs of views of a photo on the world plane z = 0 (photo spanning `plane_width_m`)."""

    def __init__(self, photo_dir: Path, size: tuple[int, int] = (320, 240), max_side: int = 640) -> None:
        self.size = size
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

    def render_pair(self, seed: int) -> RGBDPair:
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

        def camera() -> tuple[np.ndarray, np.ndarray]:
            dist = rng.uniform(1.0, 3.5)
            tilt = np.deg2rad(rng.uniform(0, 45))
            azim = rng.uniform(0, 2 * np.pi)
            pos = centre + dist * np.array([np.sin(tilt) * np.cos(azim), np.sin(tilt) * np.sin(azim),
                                            -np.cos(tilt)])
            target = centre + np.array([*rng.uniform(-0.3, 0.3, 2) * plane_w, 0.0])
            R = _look_at(pos, target, np.deg2rad(rng.uniform(-20, 20)))
            return R, -R @ pos

        R0, t0 = camera()
        for _ in range(50):  # second camera: 0.1-1 m away, looking at the same part of the plane
            R1, t1 = camera()
            c0, c1 = -R0.T @ t0, -R1.T @ t1
            if 0.1 <= np.linalg.norm(c1 - c0) <= 1.2:
                break
        views = []
        for R, t in ((R0, t0), (R1, t1)):
            # photo pixel (u, v) -> world (u m, v m, 0) -> camera: H = K [r1 r2 t] diag(m, m, 1)
            H = K @ np.column_stack([R[:, 0] * m_per_px, R[:, 1] * m_per_px, t])
            img = cv2.warpPerspective(photo, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            views.append((img, self._plane_depth(K, R, t)))
        T0 = np.eye(4)
        T0[:3, :3], T0[:3, 3] = R0, t0
        T1 = np.eye(4)
        T1[:3, :3], T1[:3, 3] = R1, t1
        (img0, d0), (img1, d1) = views
        img0, img1 = self._photometric(img0, rng), self._photometric(img1, rng)
        return RGBDPair(img0, img1, d0, d1, K.copy(), K.copy(), T1 @ np.linalg.inv(T0), name=f"photo-plane-{seed}")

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
            x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 1.2))
        x = x + rng.normal(0, rng.uniform(0.002, 0.02), x.shape).astype(np.float32)
        return (np.clip(x, 0, 1) * 255).astype(np.uint8)

