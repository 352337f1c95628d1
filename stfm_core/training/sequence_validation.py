"""The sequence check of the promotion suite: held-out synthetic clips run through the SLAM front end.

Pairs alone missed a regression users saw: stage 18 scored better than stage 5 on every pair family of
the suite at 640x192, yet its visual odometry on the real clips was worse (one bad frame of a drive
ruins a trajectory; a pair AUC averages it away). So the suite also runs short clips, one camera each,
through `stfm_core.frontend.FrontEnd` exactly as a SLAM user does (keyframes, tracking, scale-free),
and scores the motion from each clip's first frame to every later frame of the trajectory it returns.
"""

from __future__ import annotations

import math
import sys
from functools import lru_cache
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from tqdm import tqdm

from ..data.sequence import MonoFrame, render_drive, render_orbit
from ..data.street import CORRIDOR, STREET
from ..evaluation.trajectory import pose_error_deg
from ..frontend import FrontEnd, FrontEndConfig, TrackingStatus
from ..geometry import pose_auc, se3_inverse
from ..matcher import Matcher
from ..model import STFMNet

# room_clip: the stereo rig's left camera circling in a room at 30 Hz (render_orbit, 2-5 cm a frame);
# street_drive and corridor_walk: forward motion at 10 Hz (render_drive), KITTI-like
SEQUENCE_FAMILIES = ("room_clip", "street_drive", "corridor_walk")
SEQUENCE_FRAMES = 12


@lru_cache(maxsize=6)
def validation_sequences(count: int, width: int, height: int, texture_dir: Optional[str], family: str,
                         frames: int = SEQUENCE_FRAMES) -> tuple[tuple[MonoFrame, ...], ...]:
    """The first `count` held-out seeds of a sequence family, `frames` frames each."""
    from ..data.synthetic import VALIDATION_SEEDS

    textures = None if texture_dir is None else Path(texture_dir)
    clips = []
    for seed in list(VALIDATION_SEEDS)[:count]:
        if family == "room_clip":
            clips.append(tuple(render_orbit(seed, frames, (width, height), textures)))
        elif family in ("street_drive", "corridor_walk"):
            preset = STREET if family == "street_drive" else CORRIDOR
            clips.append(tuple(render_drive(seed, frames, (width, height), textures, preset)))
        else:
            raise ValueError(f"unknown sequence family {family!r}; known: {', '.join(SEQUENCE_FAMILIES)}")
    return tuple(clips)


def motion_errors_since_start(poses: np.ndarray, gt: np.ndarray) -> list[tuple[float, float]]:
    """(rotation, translation-direction) errors in degrees of the motion from the first frame to each
    later one, camera-to-world poses (N, 4, 4) against gt (N, 4, 4); a motion without translation
    (LOW_PARALLAX, LOST) counts as a translation failure (inf). Against the first frame rather than the
    previous one: a bad frame that the trajectory integrates spoils every later frame, as it spoils a
    real trajectory's APE, and the baselines grow long enough to give the direction a meaning."""
    errors = []
    for i in range(1, len(poses)):
        T = se3_inverse(poses[i]) @ poses[0]  # T_0_to_i
        rotation, translation = pose_error_deg(T, se3_inverse(gt[i]) @ gt[0])
        errors.append((rotation, translation if np.linalg.norm(T[:3, 3]) > 1e-9 else math.inf))
    return errors


@torch.no_grad()
def validate_sequences(net: STFMNet, count: int, width: int, height: int, texture_dir: Optional[str],
                       family: str, progress: Optional[str] = None,
                       frames_per_clip: int = SEQUENCE_FRAMES) -> dict[str, float]:
    """Run `count` held-out clips of `frames_per_clip` frames through the front end (the network's
    default match settings, monocular: no depth). Returns AUC@5/10/20 in percent of the errors of the
    motions since the first frame (`motion_errors_since_start`, max of rotation and translation
    direction), the share of VALID frames and the mean matches per frame (both over the frames after
    the first)."""
    was_training = net.training
    matcher = Matcher(net.config, _model=net)
    errors: list[float] = []
    valid, frames, matches = 0, 0, 0
    clips = validation_sequences(count, width, height, texture_dir, family, frames_per_clip)
    for clip in tqdm(clips, desc=progress, unit="clip", file=sys.stderr, leave=False, disable=progress is None):
        frontend = FrontEnd(matcher, FrontEndConfig())
        poses = []
        for i, frame in enumerate(clip):
            result = frontend.process(frame.image, frame.stamp_s, frame.K)
            poses.append(result.T_world_camera)
            if i:  # the first frame only starts tracking (VALID by definition)
                valid += result.status == TrackingStatus.VALID
                matches += result.num_matches
                frames += 1
        errors += [max(error) for error in motion_errors_since_start(np.stack(poses),
                                                                  np.stack([f.T_world_camera for f in clip]))]
    net.train(was_training)
    auc = pose_auc(errors, (5, 10, 20))
    return {"val_auc5": 100 * auc[5], "val_auc10": 100 * auc[10], "val_auc20": 100 * auc[20],
            "val_valid": 100 * valid / max(1, frames), "val_matches": matches / max(1, frames)}
