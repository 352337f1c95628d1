"""The node's parameters: one table of specs, their descriptors, validation and the settings they make.

Kept apart from the node so that the table is the single place a parameter is defined: the node
declares from it, config/matcher.yaml mirrors it (a test checks), ``--help`` prints it, and the
bag replay checks a params file or ``-p NAME=VALUE`` with the same `ParamSpec.check` as the node.

The ``frontend_*`` parameters are the fields of `stfm_core.frontend.FrontEndConfig` (``mode:
frontend``); they apply from the next frame on when changed at run time.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Mapping, Optional, Union

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from stfm_core.config import validate_match_settings
from stfm_core.errors import InputError
from stfm_core.frontend import FrontEndConfig

from .pipeline import PipelineSettings

Value = Union[bool, int, float, str]
MODES = ("student", "teacher", "frontend")
SIFT_WEIGHTS = "sift"  # the `weights` value that selects OpenCV SIFT (stfm_core.frontend.SiftMatcher)
FRONTEND_PREFIX = "frontend_"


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

    def check(self, value: Any) -> Value:
        """``value`` as the type of the default, inside the declared range or choices; raises InputError.

        What ROS checks from the descriptor for the live node, for values that did not come
        through ROS (a params file or ``-p NAME=VALUE`` read by the replay). A string given for a
        number or bool is parsed (``"0.3"``, ``"5"``, ``"true"``); an int is accepted for a float.
        """
        kind = type(self.default)
        if isinstance(value, str) and kind is not str:
            text = value.strip().lower()
            try:
                value = {"true": True, "false": False}[text] if kind is bool else kind(text)
            except (KeyError, ValueError):
                raise InputError(f"{self.name} takes a {kind.__name__}, got {value!r}") from None
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise InputError(f"{self.name} takes a {kind.__name__}, got {value!r}")
        if self.int_range is not None:
            lo, hi, step = self.int_range
            if not lo <= value <= hi or (value - lo) % step:
                raise InputError(f"{self.name} must be in {lo}..{hi}{f' in steps of {step}' if step > 1 else ''}, "
                                 f"got {value}: {self.description}")
        if self.float_range is not None and not self.float_range[0] <= value <= self.float_range[1]:
            raise InputError(f"{self.name} must be in {self.float_range[0]:g}..{self.float_range[1]:g}, got {value}: "
                             f"{self.description}")
        if self.choices is not None and value not in self.choices:
            raise InputError(f"{self.name} must be one of {', '.join(self.choices)}, got {value!r}")
        return value


_FRONTEND = FrontEndConfig()
FRONTEND_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("frontend_min_matches", _FRONTEND.min_matches, "frontend: fewer matches (or geometric inliers) "
              "against the keyframe and the frame is LOST", int_range=(5, 100_000, 1)),
    ParamSpec("frontend_min_inliers", _FRONTEND.min_inliers, "frontend: fewer inliers and the pose is "
              "FEW_MATCHES (still published, with its covariance)", int_range=(0, 100_000, 1)),
    ParamSpec("frontend_min_parallax_px", _FRONTEND.min_parallax_px, "frontend: median rotation-compensated "
              "parallax (px) below which a view without depth is LOW_PARALLAX (rotation only); also where a "
              "scale-free segment initialises", float_range=(0.0, 1000.0)),
    ParamSpec("frontend_ransac_px", _FRONTEND.ransac_px, "frontend: inlier threshold (px) of the essential "
              "matrix, homography and epipolar checks", float_range=(0.05, 50.0)),
    ParamSpec("frontend_pnp_ransac_px", _FRONTEND.pnp_ransac_px, "frontend: reprojection inlier threshold (px) "
              "of PnP", float_range=(0.05, 50.0)),
    ParamSpec("frontend_ransac_confidence", _FRONTEND.ransac_confidence, "frontend: RANSAC confidence",
              float_range=(0.5, 0.9999999)),
    ParamSpec("frontend_min_pnp_points", _FRONTEND.min_pnp_points, "frontend: depth-backed matches needed for "
              "PnP; with fewer, two-view geometry is used", int_range=(6, 100_000, 1)),
    ParamSpec("frontend_keyframe_min_overlap", _FRONTEND.keyframe_min_overlap, "frontend: a new keyframe when "
              "the inliers fall below this fraction of the most the keyframe had", float_range=(0.0, 1.0)),
    ParamSpec("frontend_keyframe_min_inliers", _FRONTEND.keyframe_min_inliers, "frontend: a new keyframe when "
              "the inliers fall below this count (keep it well above frontend_min_inliers)",
              int_range=(0, 100_000, 1)),
    ParamSpec("frontend_keyframe_max_parallax_px", _FRONTEND.keyframe_max_parallax_px, "frontend: a new keyframe "
              "when the median parallax (px) exceeds this", float_range=(0.0, 5000.0)),
    ParamSpec("frontend_same_point_px", _FRONTEND.same_point_px, "frontend: a keyframe keypoint this close (px) "
              "to one seen before continues its track (<= frontend_carry_radius_px)", float_range=(0.0, 64.0)),
    ParamSpec("frontend_carry_radius_px", _FRONTEND.carry_radius_px, "frontend: at a keyframe switch, a new "
              "keyframe keypoint within this radius (px) continues a carried track", float_range=(0.0, 64.0)),
    ParamSpec("frontend_min_triangulation_deg", _FRONTEND.min_triangulation_deg, "frontend, scale-free: tracks "
              "get a depth at a keyframe switch only if their rays meet at this angle (deg)",
              float_range=(0.0, 90.0)),
)

PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("mode", "student", "student: RGB model, pose by essential matrix (unit translation); "
              "teacher: RGB-D model, also subscribes depth0/depth1, metric pose by PnP; "
              "frontend: one camera (image, camera_info, depth if frontend_depth), publishes tracks, "
              "odometry and keyframe_pose", choices=MODES, read_only=True),
    ParamSpec("weights", "", "checkpoint path; empty = the embedded weights for `mode`; `sift` = OpenCV SIFT "
              "(student and frontend modes; the match_threshold..resize_long_side settings do not apply). "
              "A change reloads the model in the background; the old one keeps matching until then"),
    ParamSpec("match_threshold", 0.2, "coarse confidence threshold theta_c: higher = fewer, surer matches",
              float_range=(0.0, 1.0)),
    ParamSpec("window_size", 5, "fine window w in coarse-grid pixels (odd)", int_range=(3, 9, 2)),
    ParamSpec("border_rm", 2, "coarse cells ignored at the image border", int_range=(0, 16, 1)),
    ParamSpec("max_matches", 0, "keep at most this many matches, strongest first (0 = all)",
              int_range=(0, 1_000_000, 1)),
    ParamSpec("resize_long_side", 320, "the long image side the model sees, 64..2048 "
              "(0 = the input size, which must then be a multiple of 8)", int_range=(0, 2048, 1)),
    ParamSpec("ransac_threshold_px", 1.0, "student/teacher: RANSAC inlier threshold in pixels (essential "
              "matrix / PnP)", float_range=(0.05, 50.0)),
    ParamSpec("ransac_confidence", 0.99999, "student/teacher: RANSAC confidence", float_range=(0.5, 0.9999999)),
    ParamSpec("min_inliers", 15, "student/teacher: fewer RANSAC inliers and no pose is published",
              int_range=(5, 100_000, 1)),
    ParamSpec("sync_slop", 0.02, "largest stamp difference (s) within a synchronised set",
              float_range=(0.0, 1.0)),
    ParamSpec("sync_queue_size", 10, "messages kept per input while waiting for partners",
              int_range=(1, 1000, 1)),
    ParamSpec("qos", "sensor_data", "input QoS: sensor_data (best effort; also receives reliable "
              "publishers) or reliable", choices=("sensor_data", "reliable"), read_only=True),
    ParamSpec("device", "cpu", "torch device of the model; a change reloads it", choices=("cpu", "cuda")),
    ParamSpec("threads", 0, "CPU threads of torch and OpenCV (0 = leave their defaults); on shared cores 1 "
              "is often fastest", int_range=(0, 256, 1), read_only=True),
    ParamSpec("publish_debug_image", True, "student/teacher: draw matches on debug_image (only while it has "
              "subscribers)"),
    ParamSpec("diagnostics_period", 1.0, "seconds between /diagnostics messages",
              float_range=(0.05, 60.0), read_only=True),
    ParamSpec("frontend_depth", False, "frontend: also subscribe depth (16UC1 mm or 32FC1 m), synchronised "
              "with image; a segment that starts with depth is metric, else scale-free", read_only=True),
    ParamSpec("odom_frame", "odom", "frontend: frame_id of odometry, the first frame's camera (optical axes: "
              "x right, y down, z forward)"),
    *FRONTEND_PARAMETERS,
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
    threads: int
    publish_debug_image: bool
    diagnostics_period: float
    pipeline: PipelineSettings
    frontend_depth: bool
    odom_frame: str
    frontend: FrontEndConfig

    @property
    def is_teacher(self) -> bool:
        return self.mode == "teacher"

    @property
    def is_frontend(self) -> bool:
        return self.mode == "frontend"


def node_config(values: Mapping[str, Any]) -> NodeConfig:
    """Parameter values (all of PARAMETERS) -> NodeConfig; raises InputError naming a bad value.

    Each value is checked by its spec (type, range, choices: what ROS checks from the descriptor
    for the live node, checked here too so that every source of values gets the same rules),
    then what a range cannot express: the matcher's own rules
    (stfm_core.config.validate_match_settings) and FrontEndConfig's.
    """
    checked = {spec.name: spec.check(values[spec.name]) for spec in PARAMETERS}
    pipeline = PipelineSettings(
        match_threshold=float(checked["match_threshold"]),
        window_size=int(checked["window_size"]),
        border_rm=int(checked["border_rm"]),
        max_matches=int(checked["max_matches"]) or None,
        resize_long_side=int(checked["resize_long_side"]) or None,
        ransac_threshold_px=float(checked["ransac_threshold_px"]),
        ransac_confidence=float(checked["ransac_confidence"]),
        min_inliers=int(checked["min_inliers"]),
    )
    validate_match_settings(pipeline.match_threshold, pipeline.border_rm, pipeline.window_size,
                            pipeline.resize_long_side, pipeline.max_matches)
    if checked["weights"] == SIFT_WEIGHTS and checked["mode"] == "teacher":
        raise InputError("weights `sift` matches RGB images only; mode teacher needs an RGB-D checkpoint")
    if not str(checked["odom_frame"]).strip("/"):
        raise InputError("odom_frame must name a frame, got an empty name")
    frontend = FrontEndConfig(**{f.name: checked[FRONTEND_PREFIX + f.name] for f in fields(FrontEndConfig)})
    return NodeConfig(
        mode=str(checked["mode"]),
        weights=str(checked["weights"]),
        device=str(checked["device"]),
        qos=str(checked["qos"]),
        sync_slop=float(checked["sync_slop"]),
        sync_queue_size=int(checked["sync_queue_size"]),
        threads=int(checked["threads"]),
        publish_debug_image=bool(checked["publish_debug_image"]),
        diagnostics_period=float(checked["diagnostics_period"]),
        pipeline=pipeline,
        frontend_depth=bool(checked["frontend_depth"]),
        odom_frame=str(checked["odom_frame"]),
        frontend=frontend,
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
