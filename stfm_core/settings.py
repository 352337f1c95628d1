"""The live matching settings: one typed object with each setting's range and meaning.

`MatchSettings` is the one place these settings are defined. `Matcher` holds one (and validates a
change of any of them through `check_setting`), `ModelConfig` carries the defaults a checkpoint
was saved with, and the ROS node's parameter table, `config/matcher.yaml`, the bag replay, the
evaluation CLI and the demo take their names, defaults and ranges from `SETTINGS`.

Optional integers (`max_matches`, `resize_long_side`, `max_pixels`) are None for "no limit"; interfaces that
cannot carry None (ROS parameters) write 0 for it (`SettingSpec.none_as`).
"""

from __future__ import annotations

import argparse
import dataclasses
import numbers
import os
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional, Union

from .errors import InputError

SettingValue = Union[None, int, float, str]
PRECISIONS = ("fp32", "bf16")
REFINEMENTS = ("ncc", "corners", "off")
# Cap of threads=0 (auto), a guess (only two cores were there to measure): the lite model's small
# convolutions and matrices are unlikely to gain from many more threads.
AUTO_THREADS_CAP = 4


@dataclass(frozen=True)
class SettingSpec:
    """Range and meaning of one setting. Numbers: `low`..`high` (ints in steps of `step` from `low`);
    strings: one of `choices`; `optional`: None is allowed and means what `none_doc` says;
    `none_as` is how None is written where None cannot be (ROS parameters, YAML)."""

    doc: str
    low: Optional[float] = None
    high: Optional[float] = None
    step: int = 1
    choices: Optional[tuple[str, ...]] = None
    optional: bool = False
    none_doc: str = ""
    none_as: int = 0


def _setting(default: SettingValue, doc: str, **spec: Any) -> Any:
    return field(default=default, metadata={"spec": SettingSpec(doc, **spec)})


@dataclass(frozen=True)
class MatchSettings:
    """What a `Matcher` does with the next pair (the network's weights are not touched by any of these).

    Construct with keywords; every value is checked (`check_setting`) and an int given for a float
    setting is taken as that float. `replace(**changes)` gives a checked copy.
    """

    match_threshold: float = _setting(
        0.2, "coarse confidence threshold theta_c: higher = fewer, surer matches", low=0.0, high=1.0)
    window_size: int = _setting(5, "fine window w in coarse-grid pixels (odd)", low=3, high=9, step=2)
    border_rm: int = _setting(2, "coarse cells ignored at the image border", low=0, high=16)
    max_matches: Optional[int] = _setting(
        None, "keep at most this many matches, strongest first", low=1, high=1_000_000, optional=True,
        none_doc="all")
    resize_long_side: Optional[int] = _setting(
        None, "working resolution cap on the long side: an image whose long side exceeds this is downscaled "
        "to it (aspect kept); never upscaled. Lower is faster and less accurate (README, Resolution)",
        low=64, high=2048, optional=True, none_doc="no long-side cap")
    max_pixels: Optional[int] = _setting(
        640 * 480, "working resolution cap in pixels: an image with more pixels than this is downscaled to fit "
        "(aspect kept), so that any camera format costs at most a 640x480 frame's work; never upscaled; the "
        "tighter of this and resize_long_side applies", low=4096, high=2048 * 2048, optional=True,
        none_doc="no pixel cap")
    precision: str = _setting("fp32", "arithmetic of the network: fp32, or bf16 autocast (faster on CPUs with "
                              "bf16 instructions; matches differ slightly)", choices=PRECISIONS)
    refine: str = _setting(
        "ncc", "sub-pixel refinement of image 1's points at full image resolution after the fine level: ncc = patch "
        "correlation under the local affine map of the neighbouring matches, applied where its peak is clear "
        "(stfm_core.refine); corners = first move each textured keypoint 0 to the strongest corner in its coarse cell "
        "(from image 0 alone), then ncc; off = the fine level's points", choices=REFINEMENTS)
    search_below: float = _setting(
        0.1, "rotation and scale search: a pair whose matches agree on one epipolar geometry for fewer than this share "
        "of image 0's coarse cells is tried again with image 1 turned by multiples of 45 degrees and either image at "
        "half size, and a view with more than twice the consistent matches replaces it (stfm_core.search; about five "
        "times the work on such a pair); 0 = never (a bounded time per pair)", low=0.0, high=1.0)
    threads: int = _setting(0, "CPU threads of torch (0 = auto: one per core less one, 1..4; 1 on two cores, "
                            "where a second thread runs several times slower once another process is busy)",
                            low=0, high=256)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, check_setting(f.name, getattr(self, f.name)))

    def replace(self, **changes: Any) -> "MatchSettings":
        """A checked copy with some settings changed; unknown names are an error."""
        unknown = sorted(set(changes) - set(SETTINGS))
        if unknown:
            raise InputError(f"unknown match setting(s) {unknown}; known: {list(SETTINGS)}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, SettingValue]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "MatchSettings":
        """Settings from a mapping that may hold other keys (those are ignored)."""
        return cls(**{k: v for k, v in values.items() if k in SETTINGS})


SETTINGS: dict[str, SettingSpec] = {f.name: f.metadata["spec"] for f in dataclasses.fields(MatchSettings)}
# float, int or str: the type of each setting's value when it is not None (the optional ones are ints)
KINDS: dict[str, type] = {f.name: int if f.default is None else type(f.default)
                          for f in dataclasses.fields(MatchSettings)}


def check_setting(name: str, value: Any) -> SettingValue:
    """`value` checked for setting `name` and normalised (an int for a float setting becomes a float);
    raises InputError naming the setting, its range and what it does."""
    if name not in SETTINGS:
        raise InputError(f"unknown match setting {name!r}; known: {list(SETTINGS)}")
    spec, kind = SETTINGS[name], KINDS[name]
    if value is None:
        if spec.optional:
            return None
        raise InputError(f"{name} cannot be None: {spec.doc}")
    if kind is str:
        if value not in (spec.choices or ()):
            raise InputError(f"{name} must be one of {', '.join(spec.choices or ())}, got {value!r}")
        return str(value)
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or (
            kind is int and not isinstance(value, numbers.Integral)):
        raise InputError(f"{name} takes {'an integer' if kind is int else 'a number'}"
                         f"{' or None' if spec.optional else ''}, got {value!r}")
    value = kind(value)
    assert spec.low is not None and spec.high is not None
    if not spec.low <= value <= spec.high or (kind is int and (value - spec.low) % spec.step):
        steps = f" in steps of {spec.step}" if spec.step > 1 else ""
        none = f" (or None: {spec.none_doc})" if spec.optional else ""
        raise InputError(f"{name} must be in {spec.low:g}..{spec.high:g}{steps}{none}, got {value}: {spec.doc}")
    return value


def resolve_threads(threads: int) -> int:
    """The torch thread count `threads` stands for: itself when > 0; for 0 (auto) one per core
    this process may run on, less one, at most AUTO_THREADS_CAP and at least 1 (so 1 on two cores).

    Why one core is left over (scripts/bench_threads.py): a torch thread that shares its core with
    another busy process stalls its siblings at every synchronisation point, so two threads on two
    cores ran 3-10x slower than one thread as soon as one other process was busy, while one thread
    loses at most the second core's share on an idle machine. Auto depends on the machine only, not
    on its current load, so that two processes (the node and a replay) pick the same count and
    compute the same floating-point results.
    """
    if threads > 0:
        return threads
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cores - 1, AUTO_THREADS_CAP))


DEFAULTS = MatchSettings()


def add_setting_flags(group: Union[argparse.ArgumentParser, argparse._ArgumentGroup]) -> None:
    """One ``--match-threshold`` ... ``--threads`` flag per setting on a command line (``stfm eval``,
    ``stfm match``), with its meaning and default; each is None when not given. Read them back
    with `settings_from_flags`."""
    for name, spec in SETTINGS.items():
        none = f"; {spec.none_as} = {spec.none_doc}" if spec.optional else ""
        default = getattr(DEFAULTS, name)
        group.add_argument("--" + name.replace("_", "-"), type=KINDS[name], choices=spec.choices,
                           metavar=None if spec.choices else name.split("_")[-1].upper(),
                           help=f"{spec.doc}{none} (default {spec.none_as if default is None else default})")


def settings_from_flags(args: argparse.Namespace) -> dict[str, SettingValue]:
    """The settings given by `add_setting_flags` flags (``none_as`` read as None), checked; raises
    InputError. Only those given: the rest stay the matcher's own (a checkpoint's defaults)."""
    given = {name: getattr(args, name) for name in SETTINGS if getattr(args, name) is not None}
    given = {name: None if SETTINGS[name].optional and v == SETTINGS[name].none_as else v for name, v in given.items()}
    DEFAULTS.replace(**given)  # checked before any model loads
    return given
