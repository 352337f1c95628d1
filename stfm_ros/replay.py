"""`stfm-replay`: match the image pairs of a recorded rosbag2 bag offline, without ROS DDS, or
run the node's SLAM front end on one camera of it.

    IN_BAG --rosbags--> messages --ApproximateTimeSync--> PairMessages --MatchingPipeline--> PairResult
        --messages.py builders--> rclpy messages --serialize_message--> CDR --rosbags Writer--> OUT_BAG
    (--frontend: --FrameAssembler--> FrameMessages --FrontEndPipeline--> FrameRecord --> the same way out)

This module holds the runs and the CLI; bag_io the bag input and output (atomic write, canonical
CDR), pairing the pair assembly, ground_truth the ground truth and its scores (the metrics are
stfm_core.evaluation.trajectory's), replay_summary what is printed.

Everything between reading and writing is the node's own code (the same synchroniser class and
stream order, the same pipelines, the same parameter table and the same message builders), so the
messages in OUT_BAG are byte for byte what ``matcher_node`` publishes for the same input, once
the CDR alignment padding (uninitialised in rclpy's serialisation, zeroed here) is zeroed on both
sides: see bag_io.canonical_cdr. Two differences, both because a bag is not a live stream: every
synchronised pair (frame) is processed (the node drops inputs while it is busy), and each output
is stamped in the bag with the receive time of the message that completed its pair (frame).

Pairs: by default image0/image1 (+ depth0/depth1 in teacher mode) synchronised as in the node,
with the latest camera_info of each camera. With ``--sequence``, consecutive frames of camera 0
(image0, + depth0 in teacher mode): frame i is image0 and frame i+1 is image1 of a pair.

Front end (``--frontend --image T --camera-info T [--depth T]``): the node's frontend mode. Frames
of one camera (image, + depth synchronised with it, + the latest camera_info) go through the same
FrameAssembler and FrontEndPipeline as in the node, and OUT_BAG gets its ``tracks``, ``odometry``
and ``keyframe_pose`` messages; with ground truth (``--gt-pose0`` or ``--gt-tf FRAME``) the
summary reports the trajectory error (evo APE and RPE, drift) of the first tracking segment.

Ground truth (optional): PoseStamped topics with the pose of each camera in a common frame
(``--gt-pose0/1``), or /tf (+ /tf_static) with the camera frames (``--gt-tf``); the sample
nearest to an image's header stamp within ``sync_slop`` is used. For pairs the summary then
reports pose AUC@5/10/20 deg of max(rotation error, translation angle) and the median errors
(LoFTR protocol).

Bad input: a missing topic, an unreadable or truncated bag, an existing output path (unless
--overwrite), an output location that cannot be written (read-only, not creatable, a full disk)
or --device cuda without CUDA stops the replay with one message and exit code 2; everything but a
full disk is found before the model loads. The output is written under a
temporary name next to OUT_BAG and moved into place only when complete. A message that cannot be
deserialised, or a pair (frame) the pipeline rejects (wrong encoding, truncated data, no K for the
front end, ...), is skipped and counted in the summary.
"""

from __future__ import annotations

import argparse
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Protocol, Union

import cv2
import numpy as np
import torch
import yaml
from tqdm import tqdm

from stfm_core.errors import CheckpointError, InputError
from stfm_core.matchers import MATCHER_NAMES, PairMatcher
from stfm_core.settings import SETTINGS

from .bag_io import (
    DISTROS,
    STORAGES,
    OutputBag,
    ReplayError,
    Topics,
    atomic_output,
    bag_storage,
    check_output_path,
    open_bag,
    open_output_bag,
    read_messages,
    role_flag,
    select_connections,
)
from .frontend_pipeline import FrameMessages, FrontEndPipeline
from .ground_truth import GroundTruth, PairEstimate, make_ground_truth, score, score_trajectory
from .matchers import checked_config, matcher_for_config, matcher_source
from .messages import keyframe_pose_msg, matches_msg, odometry_msg, relative_pose_msg, tracks_msg
from .pairing import FrameAssembler, Pair, SequencePairing, StereoPairing
from .parameters import FRAME_PARAMETERS, FRONTEND_PARAMETERS, PARAMETERS, NodeConfig, Value
from .pipeline import MatchingPipeline
from .problems import InputProblem
from .replay_summary import FrontEndSummary, ReplaySummary

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130

# Node parameters that mean something offline (the rest are about DDS and diagnostics, or, like
# mode, weights and frontend_depth, set by the replay's own flags): the match settings, then the rest.
REPLAY_PARAMETERS = (*SETTINGS, "ransac_threshold_px", "ransac_confidence", "min_inliers", "sync_slop",
                     "sync_queue_size", "camera_info_wait",
                     *(spec.name for spec in (*FRAME_PARAMETERS, *FRONTEND_PARAMETERS)))

PAIR_OUTPUTS = {"matches": "sensor_msgs/msg/PointCloud2",
                "relative_pose": "geometry_msgs/msg/PoseWithCovarianceStamped"}
FRONTEND_OUTPUTS = {"tracks": "sensor_msgs/msg/PointCloud2", "odometry": "nav_msgs/msg/Odometry",
                    "keyframe_pose": "geometry_msgs/msg/PoseWithCovarianceStamped"}


# ----------------------------------------------------------------------------------------- options


@dataclass(frozen=True)
class ReplayOptions:
    in_bag: Path
    out_bag: Path
    topics: Topics
    config: NodeConfig
    sequence: bool = False
    frontend: bool = False  # config.mode is then "frontend"
    copy_inputs: bool = False
    overwrite: bool = False
    storage: Optional[str] = None  # None: the input bag's
    namespace: str = "/"
    distro: str = "jazzy"
    progress: bool = True


def replay_config(mode: str = "student", weights: str = "", device: str = "cpu",
                  overrides: Mapping[str, Value] = {}, frontend_depth: bool = False) -> NodeConfig:
    """The node's defaults with ``overrides`` (names of REPLAY_PARAMETERS; strings are parsed as
    ``-p NAME:=VALUE`` would be), each checked by its ParamSpec as in the node; raises ReplayError."""
    values: dict[str, Any] = {spec.name: spec.default for spec in PARAMETERS}
    for name in overrides:
        if name not in REPLAY_PARAMETERS:
            raise ReplayError(f"parameter {name!r} does not apply to a replay; these do: "
                              f"{', '.join(REPLAY_PARAMETERS)}")
    values.update(overrides)
    values.update(mode=mode, weights=weights, device=device, frontend_depth=frontend_depth)
    try:
        return checked_config(values, device_name="--device")  # as the node checks its parameters
    except InputError as exc:
        raise ReplayError(str(exc)) from exc


def read_params_file(path: Path) -> dict[str, Any]:
    """The ``ros__parameters`` of matcher_node (or ``/**``) in a ROS 2 parameter file such as
    config/matcher.yaml, restricted to REPLAY_PARAMETERS."""
    try:
        document = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ReplayError(f"cannot read parameter file {path}: {exc}") from exc
    found: dict[str, Any] = {}
    for node_name, section in (document or {}).items() if isinstance(document, dict) else ():
        if (str(node_name) == "/**" or str(node_name).rstrip("/").endswith("matcher_node")) and \
                isinstance(section, dict) and isinstance(section.get("ros__parameters"), dict):
            found.update(section["ros__parameters"])
    if not found:
        raise ReplayError(f"{path} has no ros__parameters for /** or matcher_node")
    return {name: value for name, value in found.items() if name in REPLAY_PARAMETERS}


# ---------------------------------------------------------------------------------------- replay


def replay_matcher(config: NodeConfig) -> PairMatcher:
    """The matcher the node would load for this config; raises ReplayError."""
    try:
        return matcher_for_config(config, mode_name="mode" if config.is_frontend else "--mode")
    except CheckpointError as exc:
        raise ReplayError(f"cannot load {matcher_source(config)}: {exc}") from exc


class _Run(Protocol):
    """One kind of replay: what it writes (``outputs``), how it turns input messages into them."""

    outputs: Mapping[str, str]
    summary: Union[ReplaySummary, FrontEndSummary]

    def add(self, role: str, msg: Any, timestamp_ns: int, output: OutputBag) -> Optional[dict[str, int]]:
        """Take one input message; write what it completes; return figures for the progress bar."""

    def flush(self, timestamp_ns: int, output: OutputBag) -> None:
        """The bag has ended: write what still waited for its camera_info."""

    def finish(self, gt: Optional[GroundTruth]) -> None:
        """Complete the summary (ground truth, if any, has been read by now)."""


class _PairRun:
    """Pairs (stereo, or consecutive frames with --sequence) -> MatchingPipeline -> matches, relative_pose."""

    outputs = PAIR_OUTPUTS

    def __init__(self, options: ReplayOptions, matcher: PairMatcher, storage: str) -> None:
        config = options.config
        pairing_type = SequencePairing if options.sequence else StereoPairing
        self.pairing = pairing_type(config.is_teacher, config.sync_slop, config.sync_queue_size,
                                    config.camera_info_wait)
        self.pipeline = MatchingPipeline(matcher, config.pipeline)
        self.summary = ReplaySummary(in_bag=options.in_bag, out_bag=options.out_bag, storage=storage,
                                     sequence=options.sequence, metric=config.is_teacher)
        self.estimates: list[PairEstimate] = []

    def add(self, role: str, msg: Any, timestamp_ns: int, output: OutputBag) -> Optional[dict[str, int]]:
        figures = None
        for pair in self.pairing.add(role, msg, now=timestamp_ns * 1e-9):  # the bag's log time
            figures = self._run(pair, timestamp_ns, output) or figures
        return figures

    def flush(self, timestamp_ns: int, output: OutputBag) -> None:
        for pair in self.pairing.flush():
            self._run(pair, timestamp_ns, output)

    def _run(self, pair: Pair, timestamp_ns: int, output: OutputBag) -> Optional[dict[str, int]]:
        start = time.perf_counter()
        try:
            result = self.pipeline.process(pair.messages)
        except InputProblem as exc:
            self.summary.skipped_pairs[exc.kind.value] += 1
            return None
        output.write("matches", timestamp_ns, matches_msg(result))
        pose = relative_pose_msg(result)
        if pose is not None:
            output.write("relative_pose", timestamp_ns, pose)
        self.summary.add(result, time.perf_counter() - start)
        self.estimates.append(PairEstimate(pair.cameras, pair.stamps_ns,
                                           None if result.pose is None else result.pose.relative.T_0to1))
        return {"pairs": self.summary.pairs, "matches": result.num_matches}

    def finish(self, gt: Optional[GroundTruth]) -> None:
        self.summary.unmatched = self.pairing.unmatched()
        if gt is not None:
            self.summary.accuracy, self.summary.gt_missing = score(self.estimates, gt)


class _FrontEndRun:
    """Frames of one camera -> FrameAssembler -> FrontEndPipeline -> tracks, odometry, keyframe_pose,
    as in the node's frontend mode; the first segment's poses are kept for the trajectory error."""

    outputs = FRONTEND_OUTPUTS

    def __init__(self, options: ReplayOptions, matcher: PairMatcher, storage: str) -> None:
        config = options.config
        self.assembler = FrameAssembler(config.frontend_depth, config.sync_slop, config.sync_queue_size,
                                        config.camera_info_wait)
        self.pipeline = FrontEndPipeline(matcher, config.frontend, config.pipeline)
        self.frames = config.frames
        self.summary = FrontEndSummary(in_bag=options.in_bag, out_bag=options.out_bag, storage=storage,
                                       matcher=matcher_source(config))
        self._poses: list[tuple[int, np.ndarray]] = []  # (stamp ns, T_world_camera) of the first segment
        self._first_segment = True
        self._metric = False

    def add(self, role: str, msg: Any, timestamp_ns: int, output: OutputBag) -> Optional[dict[str, int]]:
        figures = None
        for frame in self.assembler.add(role, msg, now=timestamp_ns * 1e-9):  # the bag's log time
            figures = self._run(frame, timestamp_ns, output) or figures
        return figures

    def flush(self, timestamp_ns: int, output: OutputBag) -> None:
        for frame in self.assembler.flush():
            self._run(frame, timestamp_ns, output)

    def _run(self, frame: FrameMessages, timestamp_ns: int, output: OutputBag) -> Optional[dict[str, int]]:
        start = time.perf_counter()
        try:
            record = self.pipeline.process(frame)
        except InputProblem as exc:
            self.summary.skipped_frames[exc.kind.value] += 1
            return None
        output.write("tracks", timestamp_ns, tracks_msg(record))
        output.write("odometry", timestamp_ns, odometry_msg(record, self.frames))
        output.write("keyframe_pose", timestamp_ns, keyframe_pose_msg(record, self.frames))
        self.summary.add(record, time.perf_counter() - start)
        result = record.result
        if not self._poses:
            self._metric = result.metric_scale
        self._first_segment = self._first_segment and not record.reset and result.segment == 0
        if self._first_segment:
            self._poses.append((record.stamp_ns, result.T_world_camera))
        return {"frames": self.summary.frames, "tracks": len(result.tracks)}

    def finish(self, gt: Optional[GroundTruth]) -> None:
        self.summary.unmatched = self.assembler.unmatched()
        self.summary.tracking = self.pipeline.state
        if gt is not None:
            self.summary.trajectory, self.summary.gt_missing = score_trajectory(self._poses, gt, self._metric)


@contextmanager
def cpu_threads(threads: int) -> Iterator[None]:
    """The CPU threads of torch and OpenCV set to ``threads`` inside the block, as the node's
    ``threads`` parameter sets them (0: left as they are)."""
    previous = torch.get_num_threads(), cv2.getNumThreads()
    if threads > 0:
        torch.set_num_threads(threads)
        cv2.setNumThreads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous[0])
        cv2.setNumThreads(previous[1])


def replay(options: ReplayOptions) -> Union[ReplaySummary, FrontEndSummary]:
    """Run the replay described by ``options`` (see the module docstring); raises ReplayError."""
    start = time.perf_counter()
    config, topics = options.config, options.topics
    check_output_path(options.out_bag, options.overwrite, options.in_bag)
    gt = make_ground_truth(topics, int(round(config.sync_slop * 1e9)))
    reader = open_bag(options.in_bag, options.distro)
    storage = options.storage or bag_storage(options.in_bag)
    try:
        roles = select_connections(reader, topics)  # bag and topic errors before the model loads
        total = sum(c.msgcount for c in reader.connections if c.id in roles)
        # The output location is checked (a staging folder made) before the model loads, too.
        with cpu_threads(config.threads), atomic_output(options.out_bag) as staging:
            run_type = _FrontEndRun if options.frontend else _PairRun
            run: _Run = run_type(options, replay_matcher(config), storage)
            summary = run.summary
            with open_output_bag(staging, storage, options.out_bag, options.namespace, reader.typestore,
                                 run.outputs) as output:
                progress = tqdm(total=total, unit="msg", desc="replay", disable=not options.progress,
                                mininterval=0.5, dynamic_ncols=True, file=sys.stderr)
                last_timestamp_ns = 0  # bag time of the last message read: the flushed outputs' time
                with progress:
                    for conn, timestamp_ns, raw in read_messages(reader, list(roles)):
                        progress.update()
                        summary.messages_read += 1
                        role = roles[conn.id]
                        try:
                            msg = reader.deserialize(raw, conn.msgtype)
                        except Exception:  # a truncated or foreign message: skipped and counted
                            summary.bad_messages[conn.topic] += 1
                            continue
                        if options.copy_inputs:
                            output.copy(conn, timestamp_ns, raw)
                        if role.startswith(("gt_pose", "tf")):
                            assert gt is not None
                            gt.add(role, msg)
                            continue
                        figures = run.add(role, msg, timestamp_ns, output)
                        if figures is not None:
                            progress.set_postfix(figures, refresh=False)
                        last_timestamp_ns = timestamp_ns
                run.flush(last_timestamp_ns, output)
                summary.written = dict(output.counts)
    finally:
        reader.close()
    run.finish(gt)
    summary.wall_s = time.perf_counter() - start
    return summary


# -------------------------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="stfm-replay",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Match the image pairs of a rosbag2 bag (sqlite3 or mcap) offline, without ROS DDS, and "
                    "write the node's matches (PointCloud2) and relative_pose (PoseWithCovarianceStamped) "
                    "messages to a new bag; or, with --frontend, run the node's SLAM front end on one camera "
                    "and write its tracks (PointCloud2), odometry (Odometry) and keyframe_pose messages.",
        epilog="examples:\n  stfm-replay sample_bag out_bag --image0 /stereo/left/image_raw --image1 "
               "/stereo/right/image_raw \\\n    --camera-info0 /stereo/left/camera_info --camera-info1 "
               "/stereo/right/camera_info \\\n    --gt-pose0 /gt/left_pose --gt-pose1 /gt/right_pose\n"
               "  stfm-replay sample_bag vo_bag --frontend --weights sift --image /stereo/left/image_raw \\\n"
               "    --camera-info /stereo/left/camera_info --depth /stereo/left/depth --gt-tf stereo_left_optical_frame"
               "\n\nexit codes: 0 done, 2 bad input (bag, topic, output path, setting), 130 interrupted",
    )
    parser.add_argument("in_bag", type=Path, metavar="IN_BAG", help="rosbag2 directory, .db3 or .mcap file")
    parser.add_argument("out_bag", type=Path, metavar="OUT_BAG", help="output bag directory (must not exist)")
    topics = parser.add_argument_group("input topics of pairs")
    topics.add_argument("--image0", metavar="TOPIC", help="sensor_msgs/Image of camera 0")
    topics.add_argument("--image1", metavar="TOPIC", help="sensor_msgs/Image of camera 1 (not with --sequence)")
    for i in (0, 1):
        topics.add_argument(f"--camera-info{i}", metavar="TOPIC", help=f"sensor_msgs/CameraInfo of camera {i} "
                            "(without it: matches, no pose)")
    for i in (0, 1):
        topics.add_argument(f"--depth{i}", metavar="TOPIC", help=f"depth of camera {i}, 16UC1 mm or 32FC1 m "
                            "(teacher mode)")
    front = parser.add_argument_group("front end (the node's mode frontend: one camera)")
    front.add_argument("--frontend", action="store_true",
                       help="track --image with the SLAM front end: tracks, odometry, keyframe_pose")
    front.add_argument("--image", metavar="TOPIC", help="sensor_msgs/Image of the camera")
    front.add_argument("--camera-info", metavar="TOPIC", help="its sensor_msgs/CameraInfo (required: K)")
    front.add_argument("--depth", metavar="TOPIC", help="its depth, 16UC1 mm or 32FC1 m: metric poses "
                       "(without: scale-free)")
    gt = parser.add_argument_group("ground truth (optional; the summary then reports pose AUC, or with --frontend "
                                   "the trajectory error)")
    gt.add_argument("--gt-pose0", metavar="TOPIC", help="geometry_msgs/PoseStamped: pose of camera 0 (with "
                    "--frontend: of the camera)")
    gt.add_argument("--gt-pose1", metavar="TOPIC", help="geometry_msgs/PoseStamped: pose of camera 1")
    gt.add_argument("--gt-tf", nargs="+", metavar="FRAME", help="camera frame(s) in /tf (+ /tf_static): "
                    "FRAME0 FRAME1, or FRAME0 with --sequence or --frontend")
    model = parser.add_argument_group("model and pairing")
    model.add_argument("--mode", choices=("student", "teacher"), help="student (default): RGB, unit-translation "
                       "pose; teacher: RGB-D, metric pose (needs depth)")
    model.add_argument("--weights", default="", metavar="PATH", help="checkpoint, or a matcher name: "
                       f"{', '.join(MATCHER_NAMES)} (default: the embedded weights of the mode)")
    model.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    model.add_argument("--threads", type=int, metavar="N", help="CPU threads of torch and OpenCV (the node's "
                       "`threads`, as -p threads=N; default 0 = auto, see `matcher_node --help`)")
    model.add_argument("--sequence", action="store_true",
                       help="pair consecutive frames of image0 instead of image0 with image1")
    model.add_argument("-p", "--param", action="append", default=[], metavar="NAME=VALUE",
                       help=f"a node parameter, as `-p NAME:=VALUE` for the node: {', '.join(REPLAY_PARAMETERS)}")
    model.add_argument("--params-file", type=Path, metavar="YAML", help="node parameter file (config/matcher.yaml)")
    output = parser.add_argument_group("output")
    output.add_argument("--copy-inputs", action="store_true", help="also write the input messages that were read")
    output.add_argument("--overwrite", action="store_true", help="replace OUT_BAG if it is an existing bag")
    output.add_argument("--storage", choices=tuple(STORAGES), help="output storage (default: the input's)")
    output.add_argument("--namespace", default="/", help="namespace of the output topics (default: /)")
    output.add_argument("--distro", choices=tuple(DISTROS), default="jazzy",
                        help="message definitions for bags that embed none (Humble sqlite3 bags)")
    output.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    return parser


PAIR_FLAGS = ("image0", "image1", "camera_info0", "camera_info1", "depth0", "depth1")
FRONTEND_FLAGS = ("image", "camera_info", "depth")


def _check_frontend_args(args: argparse.Namespace) -> None:
    used = [f for f in (*PAIR_FLAGS, "gt_pose1") if getattr(args, f)]
    if used:
        raise ReplayError(f"--frontend reads one camera (--image, --camera-info, --depth); "
                          f"{', '.join(map(role_flag, used))} does not apply")
    if args.sequence:
        raise ReplayError("--frontend tracks consecutive frames itself; --sequence does not apply")
    if args.mode is not None:
        raise ReplayError("--mode does not apply with --frontend (it tracks with the student, a checkpoint or a "
                          "matcher name such as sift)")
    if not (args.image and args.camera_info):
        raise ReplayError("--frontend needs --image and --camera-info (the front end needs K)")


def _check_pair_args(args: argparse.Namespace) -> None:
    used = [f for f in FRONTEND_FLAGS if getattr(args, f)]
    if used:
        raise ReplayError(f"{', '.join(map(role_flag, used))} go with --frontend; pairs take --image0/--image1 ...")
    if not args.image0:
        raise ReplayError("--image0 is required (or --frontend with --image)")
    if args.sequence:
        used = [f for f in ("image1", "camera_info1", "depth1", "gt_pose1") if getattr(args, f)]
        if used:
            raise ReplayError(f"--sequence pairs consecutive frames of camera 0; {', '.join(map(role_flag, used))} "
                              "does not apply")
    elif not args.image1:
        raise ReplayError("--image1 is required (or --sequence for consecutive frames of --image0)")
    if args.mode == "teacher" and not (args.depth0 and (args.sequence or args.depth1)):
        raise ReplayError("--mode teacher needs " + ("--depth0" if args.sequence else "--depth0 and --depth1"))
    if args.mode != "teacher" and (args.depth0 or args.depth1):
        raise ReplayError("depth topics are used in --mode teacher only")
    if not args.sequence and bool(args.gt_pose0) != bool(args.gt_pose1):
        raise ReplayError("--gt-pose0 and --gt-pose1 go together")
    if args.sequence and args.gt_pose1:
        raise ReplayError("--gt-pose1 does not apply with --sequence")


def options_from_args(args: argparse.Namespace) -> ReplayOptions:
    """Check the combination of arguments; raises ReplayError."""
    if args.frontend:
        _check_frontend_args(args)
    else:
        _check_pair_args(args)
    cameras = 1 if args.sequence or args.frontend else 2
    if args.gt_tf is not None and len(args.gt_tf) != cameras:
        raise ReplayError(f"--gt-tf takes {cameras} frame name(s) here, got {len(args.gt_tf)}")
    if args.gt_tf is not None and (args.gt_pose0 or args.gt_pose1):
        raise ReplayError("give ground truth either as --gt-pose0/--gt-pose1 or as --gt-tf, not both")
    overrides: dict[str, Any] = read_params_file(args.params_file) if args.params_file else {}
    for item in args.param:
        name, sep, value = item.replace(":=", "=", 1).partition("=")
        if not sep:
            raise ReplayError(f"-p takes NAME=VALUE, got {item!r}")
        overrides[name.strip()] = value
    if args.threads is not None:
        overrides["threads"] = args.threads
    topics = Topics(image0=args.image0, image1=args.image1, camera_info0=args.camera_info0,
                    camera_info1=args.camera_info1, depth0=args.depth0, depth1=args.depth1,
                    gt_pose0=args.gt_pose0, gt_pose1=args.gt_pose1,
                    gt_tf=tuple(args.gt_tf) if args.gt_tf else None,
                    image=args.image, camera_info=args.camera_info, depth=args.depth)
    mode = "frontend" if args.frontend else (args.mode or "student")
    config = replay_config(mode, args.weights, args.device, overrides,
                           frontend_depth=bool(args.frontend and args.depth))
    return ReplayOptions(in_bag=args.in_bag, out_bag=args.out_bag, topics=topics, config=config,
                         sequence=args.sequence, frontend=args.frontend, copy_inputs=args.copy_inputs,
                         overwrite=args.overwrite, storage=args.storage, namespace=args.namespace,
                         distro=args.distro, progress=not args.quiet)


def main(argv: Optional[list[str]] = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        summary = replay(options_from_args(args))
    except ReplayError as exc:
        print(f"stfm-replay: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"stfm-replay: interrupted; {args.out_bag} was not written", file=sys.stderr)
        return EXIT_INTERRUPTED
    print("\n".join(summary.lines()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
