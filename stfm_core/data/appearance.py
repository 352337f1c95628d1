"""Appearance changes between the two views of a pair: what WxBS and EVD test (day / night, season,
another camera), applied to the finished 8-bit picture.

Every change here is photometric: pixels keep their place, so depth, K and poses (or homographies) of a
pair stay exact. The training mixture applies them to one view of a pair (sometimes both), on top of the
per-view exposure and sensor model of each generator.

- day / night: a strong gamma curve, darkening and a colour cast (blue for night, orange for dusk);
- colour transfer: the Lab mean and spread of another training photo (Reinhard et al. 2001);
- local shading: a smooth multiplicative field with hard-ish shadow edges (clouds, cast shadows);
- blur (defocus) and noise (read + shot, stronger in the dark).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np


@dataclass(frozen=True)
class AppearanceConfig:
    """Probabilities of each change (applied independently) and their strengths."""

    p_day_night: float = 0.5
    p_colour_transfer: float = 0.35
    p_shading: float = 0.4
    p_blur: float = 0.3
    p_noise: float = 0.5
    gamma_range: tuple[float, float] = (0.45, 2.2)  # output = input ** gamma (>1 darkens: night)


def _lab_statistics(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and std (3,) of an (H, W, 3) uint8 RGB image in float Lab."""
    lab = cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB).reshape(-1, 3)
    return lab.mean(0), lab.std(0) + 1e-3


def colour_transfer(image: np.ndarray, reference: np.ndarray, amount: float) -> np.ndarray:
    """Move the Lab statistics of `image` (H, W, 3) uint8 towards those of `reference` (any size) by
    `amount` in [0, 1]; returns float32 RGB in [0, 1]."""
    lab = cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)
    mean, std = lab.reshape(-1, 3).mean(0), lab.reshape(-1, 3).std(0) + 1e-3
    ref_mean, ref_std = _lab_statistics(reference)
    target_mean = mean + amount * (ref_mean - mean)
    target_std = std * (ref_std / std) ** amount
    lab = (lab - mean) * (target_std / std) + target_mean
    lab[..., 0] = np.clip(lab[..., 0], 0.0, 100.0)
    return np.clip(cv2.cvtColor(lab.astype(np.float32), cv2.COLOR_LAB2RGB), 0.0, 1.0)


def shading_field(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 multiplicative light field in about [0.35, 1.3]: smooth blotches (clouds, bounce
    light) plus, half of the time, a cast-shadow region with a soft straight edge."""
    width, height = size
    cells = int(rng.integers(2, 6))
    coarse = rng.random((cells + 1, cells + 1)).astype(np.float32)
    field = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    field = 1.0 + rng.uniform(0.2, 0.6) * (field - 0.5)
    if rng.random() < 0.5:
        angle = rng.uniform(0, np.pi)
        xs, ys = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
        signed = (xs - rng.uniform(0, width)) * np.cos(angle) + (ys - rng.uniform(0, height)) * np.sin(angle)
        softness = rng.uniform(2.0, 0.05 * width)
        shadow = 1.0 / (1.0 + np.exp(-signed / softness))
        field *= 1.0 - rng.uniform(0.3, 0.6) * shadow
    return np.clip(field, 0.2, 1.5).astype(np.float32)


def change_appearance(image: np.ndarray, rng: np.random.Generator, references: Sequence[np.ndarray] = (),
                      config: AppearanceConfig = AppearanceConfig()) -> np.ndarray:
    """A photometrically changed copy of `image` (H, W, 3) uint8 RGB; same shape and dtype.

    references: photos (any size, uint8 RGB) whose colours may be transferred. The random draws depend
    only on `rng`, so a pair renders the same for the same seed."""
    height, width = image.shape[:2]
    draws = rng.random(5)
    x = image.astype(np.float32) / 255.0
    if references and draws[1] < config.p_colour_transfer:
        reference = references[int(rng.integers(len(references)))]
        x = colour_transfer(image, reference, float(rng.uniform(0.5, 1.0)))
    if draws[2] < config.p_shading:
        x *= shading_field(rng, (width, height))[..., None]
    dark = 1.0
    if draws[0] < config.p_day_night:
        gamma = float(np.exp(rng.uniform(np.log(config.gamma_range[0]), np.log(config.gamma_range[1]))))
        if gamma > 1.2 and rng.random() < 0.6:  # night: darker, bluish or sodium-orange
            dark = float(rng.uniform(0.35, 0.8))
            cast = np.array([0.8, 0.9, 1.2]) if rng.random() < 0.5 else np.array([1.25, 0.95, 0.6])
        else:
            cast = 1.0 + rng.uniform(-0.15, 0.15, 3)
        x = np.clip(x, 0.0, 1.0) ** gamma * (dark * cast).astype(np.float32)
    if draws[3] < config.p_blur:
        x = np.asarray(cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.6, 2.0))))  # (typed as cv2's MatLike)
    if draws[4] < config.p_noise:
        # Noise grows as the scene darkens (a night shot is a high-gain shot).
        read = rng.uniform(0.004, 0.02) / dark
        shot = rng.uniform(0.005, 0.03)
        std = np.sqrt(read**2 + shot**2 * np.clip(x, 0.0, None))
        x = x + std * rng.standard_normal(x.shape, dtype=np.float32)
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def load_reference_photos(paths: Sequence[str], max_side: int = 128) -> list[np.ndarray]:
    """Small RGB copies of photos for colour transfer (statistics only, so 128 px is plenty)."""
    photos = []
    for path in paths:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            continue
        scale = max_side / max(img.shape[:2])
        img = cv2.resize(img, None, fx=min(scale, 1.0), fy=min(scale, 1.0), interpolation=cv2.INTER_AREA)
        photos.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    return photos


__all__ = ["AppearanceConfig", "change_appearance", "colour_transfer", "load_reference_photos", "shading_field"]
