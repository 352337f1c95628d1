"""Which matcher a node configuration names, loaded the same way by the node and the bag replay.

``weights``: empty = the embedded weights of the mode (student, or teacher in teacher mode; the
front end uses the student), a checkpoint path, or ``sift`` = OpenCV SIFT with the ratio test
(`stfm_core.frontend.SiftMatcher`: a classical baseline that needs no trained weights).
"""

from __future__ import annotations

from stfm_core import Matcher
from stfm_core.errors import CheckpointError
from stfm_core.frontend import SiftMatcher

from .parameters import SIFT_WEIGHTS, NodeConfig
from .pipeline import AnyMatcher


def matcher_source(config: NodeConfig) -> str:
    """What ``config`` loads, for people: 'SIFT (OpenCV)', 'embedded student', or the path."""
    if config.weights == SIFT_WEIGHTS:
        return "SIFT (OpenCV)"
    return config.weights or ("embedded teacher" if config.is_teacher else "embedded student")


def load_matcher(config: NodeConfig, mode_name: str = "mode") -> AnyMatcher:
    """The matcher of ``config`` on its device. Raises CheckpointError (MissingWeightsError while
    the embedded weights are not trained), also for a checkpoint of another kind than the mode
    needs (the message calls the mode ``mode_name``: a parameter, or the replay's flag)."""
    if config.weights == SIFT_WEIGHTS:
        return SiftMatcher()
    matcher = Matcher.from_pretrained(config.weights or ("teacher" if config.is_teacher else None),
                                      device=config.device)
    if matcher.is_teacher != config.is_teacher:
        held = "a teacher (RGB-D)" if matcher.is_teacher else "a student (RGB)"
        raise CheckpointError(f"it holds {held} model but {mode_name} is {config.mode}")
    return matcher
