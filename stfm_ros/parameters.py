"""The node's parameters: one table of specs, their descriptors, validation and the settings they make.

Kept apart from the node so that the table is the single place a parameter is defined: the node
declares from it, config/matcher.yaml is written from it (``python -m stfm_ros.parameters >
config/matcher.yaml``; a test checks the file is what this prints), ``--help`` prints it, and the
bag replay checks a params file or ``-p NAME=VALUE`` with the same `ParamSpec.check` as the node.

The matcher's live settings (match_threshold ... threads) are not defined here: their entries are
made from `stfm_core.settings.MatchSettings` (name, default, range and description), with 0
standing for None where a setting may be None (a ROS parameter cannot).

The ``frontend_*`` parameters are the fields of `stfm_core.frontend.FrontEndConfig` (``mode:
frontend``); they apply from the next frame on when changed at run time.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Mapping, Optional, Union

import yaml
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from stfm_core.errors import InputError
from stfm_core.frontend import FrontEndConfig
from stfm_core.matcher import REFINED_ONLY_SHARE
from stfm_core.matchers import CLASSICAL, PEERS
from stfm_core.settings import DEFAULTS, KINDS, SETTINGS, MatchSettings

from .frames import DEFAULT_EXTRINSIC, OdomFrames, extrinsic_matrix
from .pipeline import PipelineSettings
from .qos import INPUT_DEPTH, QOS_CHOICES

Value = Union[bool, int, float, str]
MODES = ("student", "teacher", "frontend")
# `weights` values that select a matcher of RGB images only: OpenCV SIFT / ORB, the learned peers
RGB_MATCHER_NAMES = (*CLASSICAL, *PEERS)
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
        # A float parameter is dynamically typed so that `-p match_threshold:=1` (an integer to
        # ROS) is accepted, as the replay accepts it; the node's `check` then takes it as 1.0
        # and applies the range, which ROS applies to floats only.
        d = ParameterDescriptor(name=self.name, description=self.description, read_only=self.read_only,
                                dynamic_typing=isinstance(self.default, float))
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
        number or bool is parsed (``"0.3"``, ``"5"``, ``"true"``); an int is accepted for a float,
        as the node accepts one (its float parameters are declared with ``dynamic_typing``).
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


def match_setting_spec(name: str) -> ParamSpec:
    """The parameter of match setting ``name``: its default, range and description from
    stfm_core.settings (None written as 0). ``threads`` is read-only: the node gives a count > 0
    to OpenCV once, at start (the Matcher applies it, auto included, to torch on each pair)."""
    setting, kind, default = SETTINGS[name], KINDS[name], getattr(DEFAULTS, name)
    description = setting.doc + (f" ({setting.none_as} = {setting.none_doc})" if setting.optional else "")
    value = setting.none_as if default is None else default
    read_only = name == "threads"
    if kind is str:
        return ParamSpec(name, value, description, choices=setting.choices, read_only=read_only)
    assert setting.low is not None and setting.high is not None
    if kind is float:
        return ParamSpec(name, value, description, float_range=(setting.low, setting.high), read_only=read_only)
    # An optional int's range starts at none_as; values between it and `low` fail MatchSettings' check.
    low = setting.none_as if setting.optional else int(setting.low)
    return ParamSpec(name, value, description, int_range=(low, int(setting.high), setting.step),
                     read_only=read_only)


def match_settings(values: Mapping[str, Any]) -> MatchSettings:
    """The match settings in checked parameter values (0 back to None where it stands for None)."""
    settings: dict[str, Any] = {name: None if SETTINGS[name].optional and values[name] == SETTINGS[name].none_as
                                else values[name] for name in SETTINGS}
    return MatchSettings(**settings)


MATCH_PARAMETERS: tuple[ParamSpec, ...] = tuple(match_setting_spec(name) for name in SETTINGS)

_FRONTEND = FrontEndConfig()
FRONTEND_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("frontend_min_matches", _FRONTEND.min_matches, "frontend: fewer matches (or geometric inliers) "
              "against the keyframe and the frame is LOST", int_range=(5, 100_000, 1)),
    ParamSpec("frontend_min_inliers", _FRONTEND.min_inliers, "frontend: fewer inliers and the pose is "
              "FEW_MATCHES (still published, with its covariance)", int_range=(0, 100_000, 1)),
    ParamSpec("frontend_min_parallax_px", _FRONTEND.min_parallax_px, "frontend: median rotation-compensated "
              "parallax (px) below which a view without depth is LOW_PARALLAX (rotation only); also where a "
              "scale-free segment initialises", float_range=(0.0, 1000.0)),
    ParamSpec("frontend_max_direction_std_deg", _FRONTEND.max_direction_std_deg, "frontend: below the parallax "
              "gate, a view whose essential matrix fixes the translation direction within this std (deg) still "
              "observes its translation (0: the parallax alone decides)", float_range=(0.0, 90.0)),
    ParamSpec("frontend_ransac_px", _FRONTEND.ransac_px, "frontend: inlier threshold (px) of the essential "
              "matrix, homography and epipolar checks", float_range=(0.05, 50.0)),
    ParamSpec("frontend_pnp_ransac_px", _FRONTEND.pnp_ransac_px, "frontend: reprojection inlier threshold (px) "
              "of PnP", float_range=(0.05, 50.0)),
    ParamSpec("frontend_ransac_confidence", _FRONTEND.ransac_confidence, "frontend: RANSAC confidence",
              float_range=(0.5, 0.9999999)),
    ParamSpec("frontend_min_pnp_points", _FRONTEND.min_pnp_points, "frontend: depth-backed matches needed for "
              "PnP; with fewer, two-view geometry is used", int_range=(6, 100_000, 1)),
    ParamSpec("frontend_refined_only_share", _FRONTEND.refined_only_share, "frontend: track on the matches the "
              "stfm matcher refined at full resolution alone when they are at least this share of all (1 = always "
              "all)", float_range=(0.0, 1.0)),
    ParamSpec("frontend_keyframe_min_overlap", _FRONTEND.keyframe_min_overlap, "frontend: a new keyframe when "
              "the inliers fall below this fraction of the most the keyframe had", float_range=(0.0, 1.0)),
    ParamSpec("frontend_keyframe_min_inliers", _FRONTEND.keyframe_min_inliers, "frontend: a new keyframe when "
              "the inliers, or the PnP inliers with a depth, fall below this count (keep it well above "
              "frontend_min_inliers)",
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

# The front end's output frames (stfm_ros.frames.OdomFrames); prefixed stfm_ so as not to clash
# with a robot's own odom.
FRAME_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("odom_frame", "stfm_odom", "frontend: frame_id of odometry and parent on /tf: the first frame's "
              "base, REP 103 axes (x forward, y left, z up)"),
    ParamSpec("base_frame", "", "frontend: the frame whose pose odometry and /tf give (camera_extrinsic "
              "places the camera in it); empty = the camera itself (the images' frame_id, optical axes)"),
    ParamSpec("camera_extrinsic", " ".join(f"{v:g}" for v in DEFAULT_EXTRINSIC), "frontend, with base_frame: "
              "T_base_camera, the camera's optical frame in base_frame, as 'x y z qx qy qz qw' (m, unit "
              "quaternion); the default is a camera at base_frame's origin looking along its x axis"),
    ParamSpec("keyframe_frame", "stfm_keyframe", "frontend: frame_id of keyframe_pose, the optical frame of "
              "the camera at the current keyframe (child of odom_frame on /tf)"),
)

PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("mode", "student", "student: RGB model, pose by essential matrix (unit translation); "
              "teacher: RGB-D model, also subscribes depth0/depth1, metric pose by PnP; "
              "frontend: one camera (image, camera_info, depth if frontend_depth), publishes tracks, "
              "odometry and keyframe_pose", choices=MODES, read_only=True),
    ParamSpec("weights", "", "checkpoint path; empty = the embedded weights for `mode`; or a matcher name of "
              f"stfm_core.matchers: {', '.join(RGB_MATCHER_NAMES)} (student and frontend modes; the "
              "match_threshold..refine settings apply to the stfm models only). "
              "A change reloads the model in the background; the old one keeps matching until then"),
    *MATCH_PARAMETERS,
    ParamSpec("ransac_threshold_px", 1.0, "student/teacher: RANSAC inlier threshold in pixels (essential "
              "matrix / PnP)", float_range=(0.05, 50.0)),
    ParamSpec("ransac_confidence", 0.99999, "student/teacher: RANSAC confidence", float_range=(0.5, 0.9999999)),
    ParamSpec("min_inliers", 15, "student/teacher: fewer RANSAC inliers and no pose is published",
              int_range=(5, 100_000, 1)),
    ParamSpec("refined_only_share", REFINED_ONLY_SHARE, "student/teacher: the pose rests on the matches the stfm "
              "matcher refined at full resolution alone when they are at least this share of all (1 = all)",
              float_range=(0.0, 1.0)),
    ParamSpec("sync_slop", 0.02, "largest stamp difference (s) within a synchronised set",
              float_range=(0.0, 1.0)),
    ParamSpec("sync_queue_size", INPUT_DEPTH, "messages kept per input while waiting for partners (60: 2 s at "
              "30 Hz, as many as the reliable input history holds, so that a stream trailing the other by a "
              "reliable repair keeps its pairs)",
              int_range=(1, 1000, 1)),
    ParamSpec("camera_info_wait", 0.5, "longest wait (s) of a synchronised set for the camera_info of its "
              "stamp; then (or when stamps never match) the latest camera_info is used, counted as "
              "problem.camera_info_unmatched", float_range=(0.0, 10.0)),
    ParamSpec("qos", "reliable", "input QoS: reliable (keep last max(sync_queue_size, 60); loses no image "
              "of a reliable publisher) or sensor_data (best effort: also receives best-effort publishers, "
              "but Fast DDS drops images over 512 KB sent by UDP fragments under load; see README)",
              choices=QOS_CHOICES, read_only=True),
    ParamSpec("device", "cpu", "torch device of the model; a change reloads it", choices=("cpu", "cuda")),
    ParamSpec("publish_debug_image", True, "student/teacher: draw matches on debug_image (only while it has "
              "subscribers)"),
    ParamSpec("diagnostics_period", 1.0, "seconds between /diagnostics messages",
              float_range=(0.05, 60.0), read_only=True),
    ParamSpec("frontend_depth", False, "frontend: also subscribe depth (16UC1 mm or 32FC1 m), synchronised "
              "with image; a segment that starts with depth is metric, else scale-free", read_only=True),
    *FRAME_PARAMETERS,
    ParamSpec("publish_tf", True, "frontend: broadcast odom_frame -> base_frame (or the camera frame) and "
              "odom_frame -> keyframe_frame on /tf (needs tf2_msgs)"),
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
    camera_info_wait: float
    threads: int
    publish_debug_image: bool
    diagnostics_period: float
    pipeline: PipelineSettings
    frontend_depth: bool
    frames: OdomFrames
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
    then what a range cannot express: the matcher's own rules (stfm_core.settings.MatchSettings)
    and FrontEndConfig's.
    """
    checked = {spec.name: spec.check(values[spec.name]) for spec in PARAMETERS}
    pipeline = PipelineSettings(
        match=match_settings(checked),
        ransac_threshold_px=float(checked["ransac_threshold_px"]),
        ransac_confidence=float(checked["ransac_confidence"]),
        min_inliers=int(checked["min_inliers"]),
        refined_only_share=float(checked["refined_only_share"]),
    )
    if checked["weights"] in RGB_MATCHER_NAMES and checked["mode"] == "teacher":
        raise InputError(f"weights `{checked['weights']}` matches RGB images only; mode teacher needs an RGB-D "
                         "checkpoint")
    frames = OdomFrames(odom_frame=str(checked["odom_frame"]), base_frame=str(checked["base_frame"]),
                        keyframe_frame=str(checked["keyframe_frame"]),
                        T_base_camera=extrinsic_matrix(parse_numbers("camera_extrinsic", checked["camera_extrinsic"])),
                        publish_tf=bool(checked["publish_tf"]))
    frontend = FrontEndConfig(**{f.name: checked[FRONTEND_PREFIX + f.name] for f in fields(FrontEndConfig)})
    return NodeConfig(
        mode=str(checked["mode"]),
        weights=str(checked["weights"]),
        device=str(checked["device"]),
        qos=str(checked["qos"]),
        sync_slop=float(checked["sync_slop"]),
        sync_queue_size=int(checked["sync_queue_size"]),
        camera_info_wait=float(checked["camera_info_wait"]),
        threads=int(checked["threads"]),
        publish_debug_image=bool(checked["publish_debug_image"]),
        diagnostics_period=float(checked["diagnostics_period"]),
        pipeline=pipeline,
        frontend_depth=bool(checked["frontend_depth"]),
        frames=frames,
        frontend=frontend,
    )


def parse_numbers(name: str, text: str) -> list[float]:
    """A parameter holding numbers separated by spaces or commas -> floats; raises InputError."""
    try:
        return [float(v) for v in str(text).replace(",", " ").split()]
    except ValueError:
        raise InputError(f"{name} takes numbers separated by spaces, got {text!r}") from None


def _limits(spec: ParamSpec) -> str:
    """The range or choices of a parameter as help text shows them ("" when it has none)."""
    if spec.int_range is not None:
        lo, hi, step = spec.int_range
        return f"[{lo}..{hi}{', step ' + str(step) if step > 1 else ''}]"
    if spec.float_range is not None:
        return f"[{spec.float_range[0]:g}..{spec.float_range[1]:g}]"
    if spec.choices is not None:
        return f"[{'|'.join(spec.choices)}]"
    return ""


def help_text() -> str:
    """The parameter table as printed by ``matcher_node --help``."""
    lines = []
    for spec in PARAMETERS:
        limits = _limits(spec)
        ro = " (read-only)" if spec.read_only else ""
        lines.append(f"  {spec.name} = {spec.default!r}{' ' + limits if limits else ''}{ro}\n      {spec.description}")
    return "\n".join(lines)


def params_yaml() -> str:
    """config/matcher.yaml: every parameter at its default, its range as a comment."""
    lines = ["# Defaults of stfm_ros matcher_node, written from the table in stfm_ros/parameters.py by",
             "#   python -m stfm_ros.parameters > config/matcher.yaml",
             "# (a test checks that this file is what that prints; what each one does: matcher_node --help).",
             "# ros2 run stfm_ros matcher_node --ros-args --params-file config/matcher.yaml",
             "/**:", "  ros__parameters:"]
    for spec in PARAMETERS:
        value = yaml.safe_dump(spec.default, default_flow_style=True).removesuffix("\n").removesuffix("\n...")
        setting = SETTINGS.get(spec.name)
        none = f"{setting.none_as} = {setting.none_doc}" if setting is not None and setting.optional else ""
        notes = [n for n in (_limits(spec), none, "read-only" if spec.read_only else "") if n]
        lines.append(f"    {spec.name}: {value}" + (f"  # {', '.join(notes)}" if notes else ""))
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(params_yaml(), end="")
