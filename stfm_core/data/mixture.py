"""The training mixture: which generator renders the pair of a seed, and the appearance changes on top.

Mixes (stored in each run's TrainConfig, so a resumed run keeps its data):
- ``v1`` (the runs up to the 320x240 student): rooms, and photo planes for `photo_fraction` of the seeds;
- ``v2`` (the native-resolution campaign): what the real sets need and the rooms lack:
  rooms with in-plane rotation up to +-30 deg (25 %), mild photo planes (10 %), wide photo planes with
  scale changes 0.5-2x, rotation up to +-30 deg and tilts up to 70 deg (25 %), KITTI-like streets with
  forward motion and 2-80 m depth (30 %), corridors (10 %); then appearance changes (``appearance.py``)
  on one view of 60 % of the pairs and on the other of 20 %;
- ``v1+v2``: odd seeds (by ``seed % 1000``) as v2, even seeds as v1 with a 50 % photo-plane share, so a
  fine-tune on the new families keeps seeing the old distribution.
The family depends only on ``seed % 1000`` and every generator is deterministic in the seed, so a pair
is the same in any process. Without a photo folder the photo-plane shares go to the rooms.
"""

from __future__ import annotations

from dataclasses import replace
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Optional, Union

import numpy as np

from .appearance import change_appearance, load_reference_photos
from .sample import RGBDPair

if TYPE_CHECKING:  # the renderers are imported where first built (once per DataLoader worker)
    from .photo_planes import PhotoPlanes
    from .street import StreetScenes
    from .synthetic import SyntheticScenes
Renderer = Union["SyntheticScenes", "PhotoPlanes", "StreetScenes"]  # each has render_pair(seed)

MIXES = ("v1", "v2", "v1+v2")
# (family, share in per mille) of mix v2, in seed % 1000 order
_V2 = (("rooms", 250), ("photo_planes", 100), ("photo_planes_wide", 250), ("street", 300), ("corridor", 100))
FAMILIES = tuple(name for name, _ in _V2)
_P_APPEARANCE = (0.6, 0.2)  # probability of an appearance change on view 1, on view 0


class TrainingMixture:
    """`render_pair(seed)` of a mix; `render_family(family, seed)` for one family (validation)."""

    def __init__(self, size: tuple[int, int], texture_dir: Optional[str], mix: str = "v2",
                 photo_fraction: float = 0.5) -> None:
        if mix not in MIXES:
            raise ValueError(f"unknown data mix {mix!r}; known: {', '.join(MIXES)}")
        self.size = (int(size[0]), int(size[1]))
        self.texture_dir = Path(texture_dir) if texture_dir else None
        self.mix = mix
        self.photo_fraction = photo_fraction if texture_dir else 0.0
        self._generators: dict[str, Renderer] = {}

    def family(self, seed: int) -> str:
        bucket = seed % 1000
        if self.mix == "v1" or (self.mix == "v1+v2" and bucket % 2 == 0):
            return "photo_planes_v1" if bucket < 1000 * self.photo_fraction else "rooms_v1"
        for name, share in _V2:
            if bucket < share:
                return "rooms" if name.startswith("photo") and self.texture_dir is None else name
            bucket -= share
        raise AssertionError("shares of _V2 must sum to 1000")

    @cached_property
    def _references(self) -> list[np.ndarray]:
        if self.texture_dir is None:
            return []
        from .textures import photo_paths
        return load_reference_photos([str(p) for p in photo_paths(self.texture_dir)])

    def _generator(self, family: str):  # -> a renderer with render_pair(seed)
        if family not in self._generators:  # built lazily: once per DataLoader worker
            from . import photo_planes, street, synthetic, synthetic_scene
            gen: Renderer
            if family == "rooms_v1":
                gen = synthetic.SyntheticScenes(self.texture_dir, self.size)
            elif family == "rooms":
                config = replace(synthetic_scene.SyntheticConfig(), in_plane_rotation_deg=30.0, max_rotation_deg=55.0)
                gen = synthetic.SyntheticScenes(self.texture_dir, self.size, config)
            elif family.startswith("photo_planes"):
                shared = next((g for name, g in self._generators.items() if name.startswith("photo_planes")), None)
                if shared is not None:
                    gen = shared
                elif self.texture_dir is not None:
                    gen = photo_planes.PhotoPlanes(self.texture_dir, size=self.size)
                else:
                    raise ValueError(f"family {family!r} renders photos: it needs a texture_dir")
            elif family in ("street", "corridor"):
                gen = street.StreetScenes(self.texture_dir, self.size, street.STREET if family == "street"
                                          else street.CORRIDOR)
            else:
                raise ValueError(f"unknown family {family!r}; known: {', '.join(FAMILIES)}")
            self._generators[family] = gen
        return self._generators[family]

    def render_family(self, family: str, seed: int) -> RGBDPair:
        """The pair of `seed` from one family, with the appearance changes of mix v2."""
        if family.startswith("photo_planes"):
            pair = self._generator(family).render_pair(seed, _plane_kind(family))
        else:
            pair = self._generator(family).render_pair(seed)
        if family in ("rooms_v1", "photo_planes_v1"):  # the v1 distribution: no appearance changes
            return pair
        rng = np.random.default_rng([seed, 7])  # apart from the generator's own draws
        if rng.random() < _P_APPEARANCE[0]:
            pair.image1 = change_appearance(pair.image1, rng, self._references)
        if rng.random() < _P_APPEARANCE[1]:
            pair.image0 = change_appearance(pair.image0, rng, self._references)
        return pair

    def render_pair(self, seed: int) -> RGBDPair:
        return self.render_family(self.family(seed), seed)

    def plane_homography(self, family: str, seed: int) -> np.ndarray:
        """(3, 3) exact H_0to1 (image-0 -> image-1 pixels) of ``render_family(family, seed)`` for a photo-plane
        family (the appearance changes are photometric, so they leave it alone)."""
        if not family.startswith("photo_planes"):
            raise ValueError(f"{family!r} is not a photo-plane family")
        H0, H1 = self._generator(family).homographies(seed, _plane_kind(family))
        return H1 @ np.linalg.inv(H0)


def _plane_kind(family: str) -> str:
    """PhotoPlanes' kind of a photo-plane family: photo_planes and photo_planes_v1 are the mild planes."""
    return family.removeprefix("photo_planes_") if family in ("photo_planes_wide", "photo_planes_turned") else "mild"


__all__ = ["FAMILIES", "MIXES", "TrainingMixture"]
