"""Matching methods under evaluation: a name and a `stfm_core.matchers.PairMatcher`.

Every method is loaded by `stfm_core.matchers.load_matcher`, so ``stfm eval --method NAME`` knows
the same names as the node's ``weights`` parameter: the embedded student and teacher, checkpoint
paths (``--checkpoint NAME=PATH``), the classical baselines ``sift`` / ``orb`` and the learned
peers ``xfeat``, ``xfeat_star``, ``xfeat_lighterglue``, ``aliked_lightglue``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Union

from stfm_core.matchers import MATCHER_NAMES, PairMatcher, load_matcher

METHOD_NAMES = MATCHER_NAMES  # the choices of ``stfm eval --method``


@dataclass
class Method:
    """A named matcher; methods that need depth (the teacher, RGB-D checkpoints) run only on data
    sets with depth."""

    name: str
    matcher: PairMatcher

    @property
    def needs_depth(self) -> bool:
        return self.matcher.is_teacher


def make_method(name: str, source: Union[str, Path, None] = None) -> Method:
    """Method ``name`` loading ``source`` (default: ``name`` itself, e.g. "sift"; for "student" a
    checkpoint path may replace the embedded weights). The stfm models and checkpoints match at
    their default settings (`stfm eval` then applies its match-setting flags to them); the baselines
    and peers run at full size.

    Raises CheckpointError / InputError / MissingDependencyError from `load_matcher`.
    """
    return Method(name, load_matcher(name if source is None else source))


__all__ = ["METHOD_NAMES", "Method", "make_method"]
