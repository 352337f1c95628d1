"""The matcher of a node configuration, loaded the same way by the node and the bag replay.

``weights`` goes to `stfm_core.matchers.load_matcher`: empty = the embedded weights of the mode
(student, or teacher in teacher mode; the front end uses the student), a checkpoint path, or a
matcher name (``sift``, ``orb``, the peers: `stfm_core.matchers.MATCHER_NAMES`). Here it is
only checked against the mode and this machine (`checked_config`).
"""

from __future__ import annotations

from typing import Any, Mapping

import torch

from stfm_core.errors import CheckpointError, InputError
from stfm_core.matchers import MATCHER_NAMES, PairMatcher, describe, is_known_matcher
from stfm_core.matchers import load_matcher as load_named_matcher

from .parameters import NodeConfig, node_config


def _name(config: NodeConfig) -> str:
    return config.weights or ("teacher" if config.is_teacher else "student")


def matcher_source(config: NodeConfig) -> str:
    """What ``config`` loads, for people: 'embedded student', 'SIFT (OpenCV)', a path..."""
    return describe(_name(config))


def matcher_for_config(config: NodeConfig, mode_name: str = "mode") -> PairMatcher:
    """The matcher of ``config`` on its device. Raises CheckpointError (see `load_named_matcher`),
    also for a matcher of another kind than the mode needs (the message calls the mode
    ``mode_name``: a parameter, or the replay's flag)."""
    matcher = load_named_matcher(_name(config), device=config.device)
    if matcher.is_teacher != config.is_teacher:
        held = "a teacher (RGB-D)" if matcher.is_teacher else "a student (RGB)"
        raise CheckpointError(f"it holds {held} model but {mode_name} is {config.mode}")
    return matcher


def checked_config(values: Mapping[str, Any], device_name: str = "device") -> NodeConfig:
    """`node_config` plus what depends on this machine: that ``weights`` is a matcher name or an
    existing file, and that CUDA is there for device cuda. The node and the replay both check
    here; ``device_name`` is what the message calls the device (a parameter, or the replay's
    flag). Raises InputError."""
    config = node_config(values)
    if not is_known_matcher(config.weights):
        raise InputError(f"weights file not found: {config.weights} (nor is it a matcher name: "
                         f"{', '.join(MATCHER_NAMES)})")
    if config.device == "cuda" and not torch.cuda.is_available():
        built = "without CUDA" if torch.version.cuda is None else f"with CUDA {torch.version.cuda}"
        raise InputError(f"{device_name} cuda: CUDA is not available on this machine (torch {torch.__version__}, "
                         f"built {built}); use {device_name} cpu")
    return config
