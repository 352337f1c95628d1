"""Validation on held-out synthetic seeds: pose AUC@5/10/20 and epipolar precision (the command line that
compares checkpoints is `validate.py`)."""

from __future__ import annotations

import sys
from functools import lru_cache
from typing import Optional

import numpy as np
import torch
from tqdm import tqdm

from ..data.sample import RGBDPair
from ..geometry import estimate_relative_pose, pose_auc, relative_pose_error, symmetric_epipolar_distance
from ..matcher import Matcher
from ..model import STFMNet

VALIDATION_FAMILIES = ("rooms_v1", "rooms", "photo_planes_wide", "street", "corridor")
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


@lru_cache(maxsize=8)
def validation_pairs(count: int, width: int, height: int, texture_dir: Optional[str],
                     family: str = "rooms_v1") -> tuple[RGBDPair, ...]:
    """The first `count` held-out seeds of one family. rooms_v1 (the default, and what the training log
    reports) is the validation of every run so far: rooms without rotation or appearance changes; the
    other families are those of data mix v2 (``data/mixture.py``) with its appearance changes."""
    from ..data.mixture import TrainingMixture
    from ..data.synthetic import VALIDATION_SEEDS
    mixture = TrainingMixture((width, height), texture_dir, "v2")
    return tuple(mixture.render_family(family, seed) for seed in list(VALIDATION_SEEDS)[:count])


@torch.no_grad()
def validate(net: STFMNet, count: int, width: int, height: int, texture_dir: Optional[str],
             device: torch.device, family: str = "rooms_v1", progress: Optional[str] = None) -> dict[str, float]:
    """Match `count` held-out pairs through `Matcher` with the network's default settings (`refine` and the
    rotation / scale search included); AUC in percent, and how many pairs the search matched in another
    view. With `progress`, a progress bar of that name on stderr."""
    was_training = net.training
    matcher = Matcher(net.config, _model=net, device=device)
    errors, precisions, counts, searched = [], [], [], 0
    pairs = validation_pairs(count, width, height, texture_dir, family)
    for pair in tqdm(pairs, desc=progress, unit="pair", file=sys.stderr, leave=False, disable=progress is None):
        result = matcher.match(pair.image0, pair.image1, pair.depth0, pair.depth1)
        searched += result.searched is not None
        k0, k1 = result.keypoints0.astype(np.float64), result.keypoints1.astype(np.float64)
        counts.append(len(k0))
        dist = symmetric_epipolar_distance(k0, k1, pair.T_0to1, pair.K0, pair.K1) if len(k0) else np.zeros(0)
        precisions.append(float(np.mean(dist < 5e-4)) if len(k0) else 0.0)
        pose = estimate_relative_pose(k0, k1, pair.K0, pair.K1)
        if pose is None:
            errors.append(np.inf)
        else:
            errors.append(max(relative_pose_error(pose.R, pose.t, pair.T_0to1[:3, :3], pair.T_0to1[:3, 3])))
    # Matcher keeps the weights channels_last (faster inference); training goes on in the default layout
    net.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]  # (as in Matcher)
    net.train(was_training)
    auc = pose_auc(errors, (5, 10, 20))
    return {"val_auc5": 100 * auc[5], "val_auc10": 100 * auc[10], "val_auc20": 100 * auc[20],
            "val_precision": 100 * float(np.mean(precisions)), "val_matches": float(np.mean(counts)),
            "val_searched": float(searched)}
