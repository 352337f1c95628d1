"""Errors raised by stfm: each says what was wrong with which input."""

import importlib
from types import ModuleType


class StfmError(Exception):
    """Base class of every error stfm raises on purpose."""


class InputError(StfmError, ValueError):
    """An image, depth map, intrinsics matrix or setting that cannot be used as given."""


class CheckpointError(StfmError, RuntimeError):
    """A checkpoint that is missing, unreadable, or does not fit the model."""


class MissingWeightsError(CheckpointError):
    """The embedded weights asked for are not part of this installation."""


class MissingDependencyError(StfmError, ImportError):
    """An optional package (an extra of setup.py: train, eval, peers) that this use needs is not installed."""


def import_optional(module: str, install: str, purpose: str) -> ModuleType:
    """``importlib.import_module(module)``, or MissingDependencyError saying what needs it
    (``purpose``) and how to install it (``install``: e.g. "pip install .[eval]"). For the packages
    the ROS node's lean install leaves out, imported where they are used."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingDependencyError(f"{purpose}: {module.split('.')[0]} is not installed ({exc}); "
                                     f"install it with `{install}`") from None
