"""Homography sets (Oxford affine / HPatches sequences, EVD) and WxBS (GT correspondences).

Homography convention (all): H maps pixels of the first image to the second, ``x1 ~ H x0``,
pixel origin at the top-left pixel centre (0-based, as OpenCV's warpPerspective).

* Oxford / HPatches: a sequence folder has ``img1..imgN`` + ``H1to{k}p`` (Oxford) or
  ``1..N.ppm`` + ``H_1_{k}`` (HPatches). Pairs (1, k) for every k with an H file.
  HPatches' 8 sequences that LoFTR leaves out are skipped (``hpatches_excluded``).
* EVD: ``1/<name>.png``, ``2/<name>.png``, ``h/<name>.txt``; one pair per name.
* WxBS: per ``<category>/<scene>/``: ``01.*``, ``02.*`` and ``corrs.txt`` (``x1 y1 x2 y2`` per line).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stfm_core.evaluation.readers.base import DatasetError, PairReader, find_image, read_matrix
from stfm_core.evaluation.types import CorrespondenceGT, EvalPair, HomographyGT
from stfm_core.image_io import read_rgb

# Sequences LoFTR / DKM exclude from HPatches (reference-code facts §6).
HPATCHES_EXCLUDED = frozenset(
    {"i_contruction", "i_crownnight", "i_dc", "i_pencils", "i_whitebuilding", "v_artisans", "v_astronautis", "v_talent"}
)


def _sequence_pairs(seq: Path) -> list[tuple[Path, Path, Path]]:
    """(image1, imagek, H file) for one Oxford- or HPatches-style sequence folder."""
    pairs: list[tuple[int, Path, Path, Path]] = []
    for h_file in sorted(seq.iterdir()):
        name = h_file.name
        if name.startswith("H1to") and name.endswith("p"):
            k, first, other = name[4:-1], find_image(seq, "img1"), find_image(seq, f"img{name[4:-1]}")
        elif name.startswith("H_1_"):
            k, first, other = name[4:], find_image(seq, "1"), find_image(seq, name[4:])
        else:
            continue
        if not k.isdigit():
            continue
        if first is None or other is None:
            raise DatasetError(f"{seq}: {name} present but image 1 or {k} is missing")
        pairs.append((int(k), first, other, h_file))
    return [(first, other, h_file) for _, first, other, h_file in sorted(pairs)]


class HomographySequenceReader(PairReader):
    """Oxford affine / HPatches sequences: ``root`` is one sequence folder or a folder of them."""

    name = "oxford-affine"
    task = "homography"
    description = "Oxford affine / HPatches sequences, pairs (1, k)"

    def __init__(self, root: Path | str, hpatches_excluded: frozenset[str] = HPATCHES_EXCLUDED) -> None:
        super().__init__(root)
        self._pairs: list[tuple[Path, Path, Path]] = []
        for seq in self._sequence_dirs(self.root):
            if seq.name in hpatches_excluded:
                continue
            for first, other, h_file in _sequence_pairs(seq):
                self._pairs.append((first, other, h_file))
                self.pair_names.append(f"{seq.name}/{first.stem}_{other.stem}")
        self._require_pairs()

    @staticmethod
    def _sequence_dirs(root: Path) -> list[Path]:
        if _sequence_pairs_exist(root):
            return [root]
        return sorted(d for d in root.iterdir() if d.is_dir() and _sequence_pairs_exist(d))

    @classmethod
    def detect(cls, root: Path) -> bool:
        return bool(cls._sequence_dirs(root))

    def load(self, index: int) -> EvalPair:
        first, other, h_file = self._pairs[index]
        H = read_matrix(h_file, (3, 3))
        return EvalPair(self.pair_names[index], read_rgb(first), read_rgb(other), HomographyGT(H))


def _sequence_pairs_exist(folder: Path) -> bool:
    return folder.is_dir() and any(
        p.name.startswith(("H1to", "H_1_")) for p in folder.iterdir() if p.is_file()
    )


class EvdReader(PairReader):
    """EVD (Extreme View Dataset): ``1/``, ``2/`` images and ``h/<name>.txt`` homographies."""

    name = "evd"
    task = "homography"
    description = "EVD extreme-view pairs with GT homography"

    def __init__(self, root: Path | str) -> None:
        super().__init__(root)
        self._pairs: list[tuple[Path, Path, Path]] = []
        for h_file in sorted((self.root / "h").glob("*.txt")):
            first, second = find_image(self.root / "1", h_file.stem), find_image(self.root / "2", h_file.stem)
            if first is None or second is None:
                raise DatasetError(f"evd: {h_file} has no image pair 1/{h_file.stem}.*, 2/{h_file.stem}.*")
            self._pairs.append((first, second, h_file))
            self.pair_names.append(h_file.stem)
        self._require_pairs()

    @classmethod
    def detect(cls, root: Path) -> bool:
        return all((root / d).is_dir() for d in ("1", "2", "h"))

    def load(self, index: int) -> EvalPair:
        first, second, h_file = self._pairs[index]
        H = read_matrix(h_file, (3, 3))
        return EvalPair(self.pair_names[index], read_rgb(first), read_rgb(second), HomographyGT(H))


class WxbsReader(PairReader):
    """WxBS: every folder under ``root`` with ``corrs.txt``, ``01.*`` and ``02.*`` is one pair."""

    name = "wxbs"
    task = "correspondence"
    description = "WxBS wide-baseline pairs with hand-labelled correspondences"

    def __init__(self, root: Path | str) -> None:
        super().__init__(root)
        self._pairs: list[tuple[Path, Path, Path]] = []
        for corrs in sorted(self.root.rglob("corrs.txt")):
            first, second = find_image(corrs.parent, "01"), find_image(corrs.parent, "02")
            if first is None or second is None:
                raise DatasetError(f"wxbs: {corrs.parent} has corrs.txt but not 01.* and 02.*")
            self._pairs.append((first, second, corrs))
            self.pair_names.append(corrs.parent.relative_to(self.root).as_posix())
        self._require_pairs()

    @classmethod
    def detect(cls, root: Path) -> bool:
        return next(root.rglob("corrs.txt"), None) is not None

    def load(self, index: int) -> EvalPair:
        first, second, corrs_file = self._pairs[index]
        corrs = _read_corrs(corrs_file)
        gt = CorrespondenceGT(points0=corrs[:, :2], points1=corrs[:, 2:])
        return EvalPair(self.pair_names[index], read_rgb(first), read_rgb(second), gt)


def _read_corrs(path: Path) -> np.ndarray:
    try:
        corrs = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DatasetError(f"{path}: {exc}") from exc
    if corrs.shape[1] != 4 or len(corrs) < 8:
        raise DatasetError(f"{path}: need >= 8 lines of 'x1 y1 x2 y2', got shape {corrs.shape}")
    return corrs

