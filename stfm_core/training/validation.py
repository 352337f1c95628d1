"""Validation on held-out synthetic seeds: pose AUC@5/10/20 and epipolar precision (the command line that
compares checkpoints is `validate.py`)."""

from __future__ import annotations

import sys
from functools import lru_cache
from typing import Optional

import numpy as np
import torch
from tqdm import tqdm

from ..data.mixture import TrainingMixture
from ..data.sample import RGBDPair
from ..data.synthetic import VALIDATION_SEEDS
from ..evaluation.estimators import OpenCVEstimator
from ..evaluation.protocols import HOMOGRAPHY_AUC_THRESHOLDS_PX, HomographyProtocol, Matches
from ..evaluation.types import EvalPair, HomographyGT
from ..geometry import estimate_relative_pose, pose_auc, relative_pose_error, symmetric_epipolar_distance
from ..matcher import Matcher
from ..model import STFMNet

# photo_planes_v1: the mild photo planes of mix v1 (no appearance changes), a quarter of the v1+v2 training
# pairs; planes seen from near-frontal views ask for sub-pixel precision more than for wide-baseline recall.
VALIDATION_FAMILIES = ("rooms_v1", "rooms", "photo_planes_v1", "photo_planes_wide", "street", "corridor")
# Families outside the promotion suite: photo planes turned by any angle and zoomed 1/3-3x, beyond the
# training data, for the rotation / scale search (stfm_core.search).
EXTRA_FAMILIES = ("photo_planes_turned",)
# The promotion suite: (family, width, height). Every pair family at 640x480, the resolution users run, and
# the forward-motion families again at 1008x304, the format a 1241x376 car camera (KITTI's) is matched at
# under the default pixel cap (1006x305): there the coarse grid is 126 x 38 cells, and a student can gain
# at 640x480 yet not there. Then the clips of `sequence_validation.py` through the front end, in the same
# formats.
PROMOTION_SUITE: tuple[tuple[str, int, int], ...] = (
    *((family, 640, 480) for family in VALIDATION_FAMILIES), ("street", 1008, 304), ("corridor", 1008, 304),
    ("room_clip", 640, 480), ("street_drive", 1008, 304), ("corridor_walk", 1008, 304))
# A candidate replaces the embedded weights only if it is nowhere more than this behind them at AUC@10.
PROMOTION_MAX_LOSS = 3.0


@lru_cache(maxsize=2)
def _validation_mixture(width: int, height: int, texture_dir: Optional[str]) -> TrainingMixture:
    """One renderer per format: the pairs and their homographies come from the same generators (their photos
    load once)."""
    return TrainingMixture((width, height), texture_dir, "v2")


@lru_cache(maxsize=8)
def validation_pairs(count: int, width: int, height: int, texture_dir: Optional[str],
                     family: str = "rooms_v1") -> tuple[RGBDPair, ...]:
    """The first `count` held-out seeds of one family. rooms_v1 (the default, and what the training log
    reports) is the validation of every run so far: rooms without rotation or appearance changes; the
    other families are those of data mix v2 (``data/mixture.py``) with its appearance changes."""
    mixture = _validation_mixture(width, height, texture_dir)
    return tuple(mixture.render_family(family, seed) for seed in list(VALIDATION_SEEDS)[:count])


@lru_cache(maxsize=8)
def validation_homographies(count: int, width: int, height: int, texture_dir: Optional[str],
                            family: str) -> tuple[np.ndarray, ...]:
    """The exact H_0to1 of each of ``validation_pairs(...)`` for a photo-plane family."""
    mixture = _validation_mixture(width, height, texture_dir)
    return tuple(mixture.plane_homography(family, seed) for seed in list(VALIDATION_SEEDS)[:count])


def is_plane_family(family: str) -> bool:
    """Photo planes have an exact homography: validate() also scores them as the homography sets are."""
    return family.startswith("photo_planes")


@torch.no_grad()
def validate(net: STFMNet, count: int, width: int, height: int, texture_dir: Optional[str],
             device: torch.device, family: str = "rooms_v1", progress: Optional[str] = None) -> dict[str, float]:
    """Match `count` held-out pairs through `Matcher` with the network's default settings (`refine` and the
    rotation / scale search included); AUC in percent, and how many pairs the search matched in another
    view. With `progress`, a progress bar of that name on stderr.

    Photo-plane families are also scored by `stfm eval`'s HomographyProtocol, as the real planar sets are
    (RANSAC H from the 1000 most confident matches, AUC of the mean corner error at 3 / 5 / 10 px,
    ``val_hauc*``): relative pose is ambiguous for a plane seen near head-on (the
    essential matrix of a planar scene has two solutions), so the pose AUC there says little about
    sub-pixel precision."""
    was_training = net.training
    matcher = Matcher(net.config, _model=net, device=device)
    errors, precisions, counts, searched = [], [], [], 0
    pairs = validation_pairs(count, width, height, texture_dir, family)
    homographies = validation_homographies(count, width, height, texture_dir, family) if is_plane_family(family) else ()
    planar, estimator, planar_results = HomographyProtocol(), OpenCVEstimator(), []
    for k, pair in enumerate(tqdm(pairs, desc=progress, unit="pair", file=sys.stderr, leave=False,
                                  disable=progress is None)):
        result = matcher.match(pair.image0, pair.image1, pair.depth0, pair.depth1)
        searched += result.searched is not None
        k0, k1 = result.keypoints0.astype(np.float64), result.keypoints1.astype(np.float64)
        counts.append(len(k0))
        dist = symmetric_epipolar_distance(k0, k1, pair.T_0to1, pair.K0, pair.K1) if len(k0) else np.zeros(0)
        precisions.append(float(np.mean(dist < 5e-4)) if len(k0) else 0.0)
        if homographies:  # the pair is already at the protocol's short side at 640x480: no prepare()
            scored = EvalPair(pair.name, pair.image0, pair.image1, HomographyGT(homographies[k]))
            planar_results.append(planar.evaluate(scored, Matches(k0, k1, result.confidence, 0.0), estimator))
        pose = estimate_relative_pose(k0, k1, pair.K0, pair.K1)
        if pose is None:
            errors.append(np.inf)
        else:
            errors.append(max(relative_pose_error(pose.R, pose.t, pair.T_0to1[:3, :3], pair.T_0to1[:3, 3])))
    # Matcher keeps the weights channels_last (faster inference); training goes on in the default layout
    net.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]  # (as in Matcher)
    net.train(was_training)
    auc = pose_auc(errors, (5, 10, 20))
    out = {"val_auc5": 100 * auc[5], "val_auc10": 100 * auc[10], "val_auc20": 100 * auc[20],
           "val_precision": 100 * float(np.mean(precisions)), "val_matches": float(np.mean(counts)),
           "val_searched": float(searched)}
    if homographies:
        summary = planar.summarize(planar_results)
        out.update({f"val_hauc{t:g}": summary[f"auc@{t:g}"] for t in HOMOGRAPHY_AUC_THRESHOLDS_PX})
    return out
