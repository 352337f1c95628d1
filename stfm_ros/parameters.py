"""The node's parameters: one table of specs, their descriptors, validation and the settings they make.

Kept apart from the node so that the table is the single place a parameter is defined: the node
declares from it, config/matcher.yaml mirrors it (a test checks), ``--help`` prints it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Optional, Union

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from stfm_core.config import validate_match_settings
from stfm_core.errors import InputError

from .pipeline import PipelineSettings

Value = Union[bool, int, float, str]


@dataclass(frozen=True)
class ParamSpec:
    """One parameter. ``int_range`` = (from, to, step); ``float_range`` = (from, to);
    ``choices`` for strings; ``read_only`` where a change at run time is impossible."""

    name: str
    default: Value
    description: str
    int_range: Optional[tuple[int, int, int]] = None
    float_range: Optional[tuple[float, float]] = None
    choices: Optional[tuple[str, ...]] = None
    read_only: bool = False

    def descriptor(self) -> ParameterDescriptor:
        d = ParameterDescriptor(name=self.name, description=self.description, read_only=self.read_only)
        if self.int_range is not None:
            lo, hi, step = self.int_range
            d.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=step)]
        if self.float_range is not None:
            lo_f, hi_f = self.float_range
            d.floating_point_range = [FloatingPointRange(from_value=lo_f, to_value=hi_f, step=0.0)]
        if self.choices is not None:
            d.additional_constraints = "one of: " + ", ".join(self.choices)
        return d


PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("mode", "student", "student: RGB model, pose by essential matrix (unit translation); "
              "teacher: RGB-D model, also subscribes depth0/depth1, metric pose by PnP",
              choices=("student", "teacher"), read_only=True),
    ParamSpec("weights", "", "checkpoint path; empty = the embedded weights for `mode`. A change "
              "reloads the model in the background; the old one keeps matching until then"),
    ParamSpec("match_threshold", 0.2, "coarse confidence threshold theta_c: higher = fewer, surer matches",
              float_range=(0.0, 1.0)),
    ParamSpec("window_size", 5, "fine window w in coarse-grid pixels (odd)", int_range=(3, 9, 2)),
    ParamSpec("border_rm", 2, "coarse cells ignored at the image border", int_range=(0, 16, 1)),
    ParamSpec("max_matches", 0, "keep at most this many matches, strongest first (0 = all)",
              int_range=(0, 1_000_000, 1)),
    ParamSpec("resize_long_side", 320, "the long image side the model sees, 64..2048 "
              "(0 = the input size, which must then be a multiple of 8)", int_range=(0, 2048, 1)),
    ParamSpec("ransac_threshold_px", 1.0, "RANSAC inlier threshold in pixels (essential matrix / PnP)",
              float_range=(0.05, 50.0)),
    ParamSpec("ransac_confidence", 0.99999, "RANSAC confidence", float_range=(0.5, 0.9999999)),
    ParamSpec("min_inliers", 15, "fewer RANSAC inliers and no pose is published", int_range=(5, 100_000, 1)),
    ParamSpec("sync_slop", 0.02, "largest stamp difference (s) within a synchronised set",
              float_range=(0.0, 1.0)),
    ParamSpec("sync_queue_size", 10, "messages kept per input while waiting for partners",
              int_range=(1, 1000, 1)),
    ParamSpec("qos", "sensor_data", "input QoS: sensor_data (best effort; also receives reliable "
              "publishers) or reliable", choices=("sensor_data", "reliable"), read_only=True),
    ParamSpec("device", "cpu", "torch device of the model; a change reloads it", choices=("cpu", "cuda")),
    ParamSpec("publish_debug_image", True, "draw matches on debug_image (only while it has subscribers)"),
    ParamSpec("diagnostics_period", 1.0, "seconds between /diagnostics messages",
              float_range=(0.05, 60.0), read_only=True),
)
SPECS: dict[str, ParamSpec] = {spec.name: spec for spec in PARAMETERS}


@dataclass(frozen=True)
class NodeConfig:
    """Typed view of all parameter values."""

    mode: str
    weights: str
    device: str
    qos: str
    sync_slop: float
    sync_queue_size: int
    publish_debug_image: bool
    diagnostics_period: float
    pipeline: PipelineSettings

    @property
    def is_teacher(self) -> bool:
        return self.mode == "teacher"


def node_config(values: Mapping[str, Any]) -> NodeConfig:
    """Parameter values (all of PARAMETERS) -> NodeConfig; raises InputError naming a bad value.

    Ranges are checked by ROS from the descriptors already; this adds what they cannot express:
    the string choices, and the matcher's own rules (stfm_core.config.validate_match_settings).
    """
    for spec in PARAMETERS:
        if spec.choices is not None and values[spec.name] not in spec.choices:
            raise InputError(f"{spec.name} must be one of {', '.join(spec.choices)}, got {values[spec.name]!r}")
    pipeline = PipelineSettings(
        match_threshold=float(values["match_threshold"]),
        window_size=int(values["window_size"]),
        border_rm=int(values["border_rm"]),
        max_matches=int(values["max_matches"]) or None,
        resize_long_side=int(values["resize_long_side"]) or None,
        ransac_threshold_px=float(values["ransac_threshold_px"]),
        ransac_confidence=float(values["ransac_confidence"]),
        min_inliers=int(values["min_inliers"]),
    )
    validate_match_settings(pipeline.match_threshold, pipeline.border_rm, pipeline.window_size,
                            pipeline.resize_long_side, pipeline.max_matches)
    return NodeConfig(
        mode=str(values["mode"]),
        weights=str(values["weights"]),
        device=str(values["device"]),
        qos=str(values["qos"]),
        sync_slop=float(values["sync_slop"]),
        sync_queue_size=int(values["sync_queue_size"]),
        publish_debug_image=bool(values["publish_debug_image"]),
        diagnostics_period=float(values["diagnostics_period"]),
        pipeline=pipeline,
    )


def help_text() -> str:
    """The parameter table as printed by ``matcher_node --help``."""
    lines = []
    for spec in PARAMETERS:
        limits = ""
        if spec.int_range is not None:
            lo, hi, step = spec.int_range
            limits = f" [{lo}..{hi}{', step ' + str(step) if step > 1 else ''}]"
        elif spec.float_range is not None:
            limits = f" [{spec.float_range[0]:g}..{spec.float_range[1]:g}]"
        elif spec.choices is not None:
            limits = f" [{'|'.join(spec.choices)}]"
        ro = " (read-only)" if spec.read_only else ""
        lines.append(f"  {spec.name} = {spec.default!r}{limits}{ro}\n      {spec.description}")
    return "\n".join(lines)
