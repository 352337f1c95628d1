"""stfm_core: 3DG-STFM dense feature matching, with no ROS dependency.

    from stfm_core import Matcher
    matcher = Matcher.from_pretrained()
    result = matcher.match(image0, image1)
"""

from .config import ModelConfig
from .errors import CheckpointError, InputError, MissingWeightsError, StfmError
from .matcher import Matcher, MatchResult

__all__ = ["Matcher", "MatchResult", "ModelConfig", "StfmError", "InputError", "CheckpointError",
           "MissingWeightsError"]
