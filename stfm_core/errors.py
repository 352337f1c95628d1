"""Errors raised by stfm: each says what was wrong with which input."""


class StfmError(Exception):
    """Base class of every error stfm raises on purpose."""


class InputError(StfmError, ValueError):
    """An image, depth map, intrinsics matrix or setting that cannot be used as given."""


class CheckpointError(StfmError, RuntimeError):
    """A checkpoint that is missing, unreadable, or does not fit the model."""


class MissingWeightsError(CheckpointError):
    """The embedded weights asked for are not part of this installation."""
