"""`matcher_node`: the ROS 2 shell around MatchingPipeline (student / teacher) and FrontEndPipeline (frontend).

    subscriptions -> ApproximateTimeSync -> LatestSlot -> worker thread: pipeline -> publishers

Student / teacher mode: subscribes (relative names, remappable) image0, image1 (sensor_msgs/Image),
camera_info0, camera_info1 (CameraInfo, the latest of each is used), and in teacher mode depth0,
depth1. Publishes: matches (PointCloud2), relative_pose (PoseWithCovarianceStamped), debug_image
(Image, only while subscribed).
Frontend mode (one camera, a SLAM front end): subscribes image, camera_info (the latest is used)
and, with frontend_depth, depth; publishes tracks (PointCloud2), odometry (nav_msgs/Odometry) and
keyframe_pose (PoseWithCovarianceStamped) for every frame it tracks.
All modes publish /diagnostics (DiagnosticArray). See messages.py for the topic contract and
parameters.py for the parameters. The node never dies on a bad message: each problem is counted
(``problem.<kind>`` on /diagnostics) and logged once per kind, then at most every 10 s.

Run:  ros2 run stfm_ros matcher_node --ros-args --params-file config/matcher.yaml
 or:  matcher_node --ros-args -p weights:=/path/to/checkpoint.pt   (pip-only venv)
      matcher_node --ros-args -p mode:=frontend -p weights:=sift -r image:=/camera/image_rect \
          -r camera_info:=/camera/camera_info
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
import traceback
from functools import partial
from pathlib import Path
from typing import Any, Optional, Sequence

import cv2
import rclpy
import torch
from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from rclpy.utilities import remove_ros_args
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from stfm_core.errors import InputError

from .conversions import stamp_to_ns
from .frontend_pipeline import FRAME_STREAMS, FRAME_STREAMS_WITH_DEPTH, FrameAssembler, FrameMessages, FrontEndPipeline
from .matchers import load_matcher, matcher_source
from .messages import (debug_image_msg, diagnostics_msg, keyframe_pose_msg, matches_msg, odometry_msg,
                       relative_pose_msg, tracks_msg)
from .monitor import Monitor, PairStats
from .parameters import PARAMETERS, SIFT_WEIGHTS, NodeConfig, help_text, node_config
from .pipeline import MatchingPipeline, PairMessages
from .problems import InputProblem, ProblemKind
from .sync import ApproximateTimeSync, LatestSlot

RCLError = rclpy_implementation.RCLError
NODE_NAME = "matcher_node"
STUDENT_STREAMS = ("image0", "image1")
TEACHER_STREAMS = ("image0", "image1", "depth0", "depth1")
DEPTH_OF = {"image0": "depth0", "image1": "depth1", "image": "depth"}  # the depth stream paired with an image
OUTPUT_QOS = QoSProfile(depth=10)  # reliable, volatile (REP 2003: publishers use system defaults)


def input_streams(config: NodeConfig) -> tuple[str, ...]:
    """The synchronised image (and depth) inputs of a configuration, in synchroniser order."""
    if config.is_frontend:
        return FRAME_STREAMS_WITH_DEPTH if config.frontend_depth else FRAME_STREAMS
    return TEACHER_STREAMS if config.is_teacher else STUDENT_STREAMS


class MatcherNode(Node):
    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        for spec in PARAMETERS:
            self.declare_parameter(spec.name, spec.default, spec.descriptor())
        self._config = checked_config(self._parameter_values())  # InputError: bad value at start
        if self._config.threads > 0:
            torch.set_num_threads(self._config.threads)
            cv2.setNumThreads(self._config.threads)  # SIFT, RANSAC and PnP run in OpenCV
        self._streams = input_streams(self._config)
        self._monitor = Monitor(streams=self._streams)
        self._slot: LatestSlot[tuple[PairMessages | FrameMessages, float]] = LatestSlot()  # (inputs, perf_counter put)
        self._pipeline: Optional[MatchingPipeline | FrontEndPipeline] = None
        self._load_generation = 0
        self._load_lock = threading.Lock()

        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", OUTPUT_QOS)
        input_qos = qos_profile_sensor_data if self._config.qos == "sensor_data" else QoSProfile(depth=10)
        # camera_info is subscribed first everywhere: an executor takes ready callbacks in creation
        # order, so a camera_info that arrives with the first image is taken before that image.
        if self._config.is_frontend:
            self._assembler = FrameAssembler(self._config.frontend_depth, self._config.sync_slop,
                                             self._config.sync_queue_size, on_unmatched=self._on_unmatched)
            self._sync = self._assembler.sync
            self._tracks_pub = self.create_publisher(PointCloud2, "tracks", OUTPUT_QOS)
            self._odometry_pub = self.create_publisher(Odometry, "odometry", OUTPUT_QOS)
            self._keyframe_pose_pub = self.create_publisher(PoseWithCovarianceStamped, "keyframe_pose", OUTPUT_QOS)
            self.create_subscription(CameraInfo, "camera_info", partial(self._on_frame_input, "camera_info"),
                                     input_qos)
            for name in self._streams:
                self.create_subscription(Image, name, partial(self._on_frame_input, name), input_qos)
        else:
            self._sync = ApproximateTimeSync(len(self._streams), self._config.sync_slop,
                                             self._config.sync_queue_size, on_unmatched=self._on_unmatched)
            self._camera_info: list[Optional[CameraInfo]] = [None, None]
            self._matches_pub = self.create_publisher(PointCloud2, "matches", OUTPUT_QOS)
            self._pose_pub = self.create_publisher(PoseWithCovarianceStamped, "relative_pose", OUTPUT_QOS)
            self._debug_pub = self.create_publisher(Image, "debug_image", OUTPUT_QOS)
            for index in (0, 1):
                self.create_subscription(CameraInfo, f"camera_info{index}", partial(self._on_camera_info, index),
                                         input_qos)
            for index, name in enumerate(self._streams):
                self.create_subscription(Image, name, partial(self._on_stream, index), input_qos)

        self._load_model(self._config, generation=0)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._diagnostics_timer = self.create_timer(self._config.diagnostics_period, self._publish_diagnostics)
        self._worker = threading.Thread(target=self._work, name="stfm-matcher-worker", daemon=True)
        self._worker.start()
        camera_info = "camera_info" if self._config.is_frontend else "camera_info0/1"
        self.get_logger().info(
            f"{self._config.mode} mode, inputs {', '.join(self._streams)} + {camera_info} ({self._config.qos}); "
            f"model: {self._monitor.model}")

    # -- inputs --------------------------------------------------------------------------------------
    def _on_stream(self, index: int, msg: Image) -> None:
        self._monitor.on_input(self._streams[index])
        synced = self._sync.add(index, stamp_to_ns(msg.header.stamp), msg)
        if synced is None:
            return
        depth0, depth1 = synced[2:] if self._config.is_teacher else (None, None)
        self._hand_over(PairMessages(image0=synced[0], image1=synced[1], camera_info0=self._camera_info[0],
                                     camera_info1=self._camera_info[1], depth0=depth0, depth1=depth1))

    def _on_camera_info(self, index: int, msg: CameraInfo) -> None:
        self._camera_info[index] = msg

    def _on_frame_input(self, role: str, msg: Image | CameraInfo) -> None:
        if role != "camera_info":
            self._monitor.on_input(role)
        frame = self._assembler.add(role, msg)
        if frame is not None:
            self._hand_over(frame)

    def _hand_over(self, inputs: PairMessages | FrameMessages) -> None:
        if self._slot.put((inputs, time.perf_counter())):
            self._report(ProblemKind.DROPPED, "the matcher was still busy: an input was replaced by a newer one")

    def _on_unmatched(self, stream: int, stamp_ns: int, msg: Any) -> None:
        name = self._streams[stream]
        depth = DEPTH_OF.get(name)
        if depth in self._streams and self._sync.pending(self._streams.index(depth)) == 0:
            self._report(ProblemKind.DEPTH_MISSING,
                         f"{name} at {stamp_ns * 1e-9:.3f} s had no {depth} within sync_slop (is {depth} published?)")
            return
        self._report(ProblemKind.UNSYNCHRONISED,
                     f"{name} at {stamp_ns * 1e-9:.3f} s found no partner within sync_slop {self._sync.slop_s} s: "
                     "the partner was lost in transport (best-effort QoS drops large images under load; "
                     "try qos:=reliable) or the stamps differ by more than sync_slop")

    # -- worker --------------------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            item = self._slot.take(timeout=None)
            if item is None:
                return  # closed
            inputs, put_time = item
            try:
                if isinstance(inputs, FrameMessages):
                    self._process_frame(inputs, put_time)
                else:
                    self._process_pair(inputs, put_time)
            except Exception as exc:  # a bug must not kill the worker; it is counted and logged
                self._report(ProblemKind.MATCHER_ERROR, f"{type(exc).__name__}: {exc}", traceback.format_exc())

    def _process_pair(self, pair: PairMessages, put_time: float) -> None:
        start = time.perf_counter()
        pipeline = self._pipeline
        if pipeline is None:
            self._report(ProblemKind.MODEL_UNAVAILABLE, f"pair skipped, no model: {self._monitor.model}")
            return
        assert isinstance(pipeline, MatchingPipeline)
        config = self._config
        pipeline.settings = config.pipeline
        try:
            matched = pipeline.match(pair)
        except InputProblem as exc:
            self._report(exc.kind, str(exc))
            return
        self._matches_pub.publish(matches_msg(matched))  # before the pose: RANSAC may take a while
        latency_s = (self.get_clock().now().nanoseconds - matched.stamp_ns) * 1e-9
        result = pipeline.estimate(matched)
        pose = relative_pose_msg(result)
        if pose is not None:
            self._pose_pub.publish(pose)
        if config.publish_debug_image and self._debug_pub.get_subscription_count() > 0:
            self._debug_pub.publish(debug_image_msg(result))
        published = time.perf_counter()
        for problem in result.problems:
            self._report(problem.kind, problem.message)
        timings = result.timings
        self._monitor.on_processed(PairStats(
            latency_s=latency_s, wait_s=start - put_time, decode_s=timings.decode_s, model_s=timings.match_s,
            pose_s=timings.pose_s, publish_s=published - start - timings.total_s,
            num_matches=len(result.matches), num_inliers=None if result.pose is None else result.pose.num_inliers))

    def _process_frame(self, frame: FrameMessages, put_time: float) -> None:
        start = time.perf_counter()
        pipeline = self._pipeline
        if pipeline is None:
            self._report(ProblemKind.MODEL_UNAVAILABLE, f"frame skipped, no model: {self._monitor.model}")
            return
        assert isinstance(pipeline, FrontEndPipeline)
        config = self._config
        pipeline.config, pipeline.match_settings = config.frontend, config.pipeline
        try:
            record = pipeline.process(frame)
        except InputProblem as exc:
            self._report(exc.kind, str(exc))
            return
        self._tracks_pub.publish(tracks_msg(record))
        latency_s = (self.get_clock().now().nanoseconds - record.stamp_ns) * 1e-9
        self._odometry_pub.publish(odometry_msg(record, config.odom_frame))
        self._keyframe_pose_pub.publish(keyframe_pose_msg(record))
        published = time.perf_counter()
        if record.reset:
            self.get_logger().warning(
                f"image at {record.stamp_ns * 1e-9:.3f} s is not after the previous frame: time went back "
                "(a bag played again?), the front end starts over", throttle_duration_sec=10.0)
        for problem in record.problems:
            self._report(problem.kind, problem.message)
        timings = record.timings
        self._monitor.on_processed(PairStats(
            latency_s=latency_s, wait_s=start - put_time, decode_s=timings.decode_s, model_s=timings.match_s,
            pose_s=timings.geometry_s, publish_s=published - start - timings.total_s,
            num_matches=record.result.num_matches, num_inliers=record.result.num_inliers))

    # -- model ---------------------------------------------------------------------------------------
    def _load_model(self, config: NodeConfig, generation: int) -> None:
        """Load the weights of ``config`` and swap them in, unless a newer request came first. The
        front end keeps its tracks across a swap: only its matcher changes."""
        source = matcher_source(config)
        try:
            matcher = load_matcher(config)
        except Exception as exc:  # whatever the reason, the node keeps running and says why
            with self._load_lock:
                if generation != self._load_generation:
                    return
                if self._pipeline is None:
                    self._monitor.model = f"none ({exc})"
                kept = "; keeping the previous model" if self._pipeline is not None else ""
            self._report(ProblemKind.MODEL_LOAD_FAILED, f"cannot load {source}: {exc}{kept}")
            return
        with self._load_lock:
            if generation != self._load_generation:
                return
            if isinstance(self._pipeline, FrontEndPipeline):
                self._pipeline.matcher = matcher
            elif config.is_frontend:
                self._pipeline = FrontEndPipeline(matcher, config.frontend, config.pipeline)
            else:
                self._pipeline = MatchingPipeline(matcher, config.pipeline)
            device = "" if config.weights == SIFT_WEIGHTS else f" on {config.device}"
            self._monitor.model = f"{config.mode} from {source}{device}"
            self._monitor.model_loaded = True
        self.get_logger().info(f"model loaded: {self._monitor.model}")

    def _start_reload(self, config: NodeConfig) -> None:
        with self._load_lock:
            self._load_generation += 1
            generation = self._load_generation
        threading.Thread(target=self._load_model, args=(config, generation), name="stfm-model-loader",
                         daemon=True).start()

    # -- parameters ----------------------------------------------------------------------------------
    def _parameter_values(self) -> dict[str, Any]:
        return {spec.name: self.get_parameter(spec.name).value for spec in PARAMETERS}

    def _on_set_parameters(self, params: Sequence[Parameter]) -> SetParametersResult:
        # get_parameter() still returns the old values inside this callback: overlay the new ones.
        values = {**self._parameter_values(), **{p.name: p.value for p in params}}
        try:
            config = checked_config(values)
        except InputError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        previous, self._config = self._config, config
        self._sync.slop_s = config.sync_slop
        self._sync.queue_size = config.sync_queue_size
        if (config.weights, config.device) != (previous.weights, previous.device):
            self._start_reload(config)
        return SetParametersResult(successful=True)

    # -- diagnostics ---------------------------------------------------------------------------------
    def _report(self, kind: ProblemKind, message: str, detail: str = "") -> None:
        """Count a problem; log it when ProblemLog says so (detail, e.g. a traceback, goes to the log only)."""
        line = self._monitor.problems.record(kind, message)
        if line is None:
            return
        line = f"{line}\n{detail}" if detail else line
        if kind in (ProblemKind.MATCHER_ERROR, ProblemKind.MODEL_UNAVAILABLE, ProblemKind.MODEL_LOAD_FAILED):
            self.get_logger().error(line)
        else:
            self.get_logger().warning(line)

    def _publish_diagnostics(self) -> None:
        stats = self._sync.stats
        snapshot = self._monitor.snapshot(
            dropped_total=self._slot.dropped,
            unmatched_total=dict(zip(self._streams, stats.unmatched)),
        )
        pipeline = self._pipeline
        tracking = pipeline.state if isinstance(pipeline, FrontEndPipeline) else None
        self._diagnostics_pub.publish(
            diagnostics_msg(snapshot, self.diagnostics_name, self.get_clock().now().nanoseconds, tracking))

    @property
    def diagnostics_name(self) -> str:
        return f"{self.get_fully_qualified_name()}: matching"

    def destroy_node(self) -> None:
        self._slot.close()
        self._worker.join(timeout=10.0)
        super().destroy_node()


def checked_config(values: dict[str, Any]) -> NodeConfig:
    """node_config plus what depends on this machine: the weights file and CUDA. Raises InputError."""
    config = node_config(values)
    if config.weights not in ("", SIFT_WEIGHTS) and not Path(config.weights).expanduser().is_file():
        raise InputError(f"weights file not found: {config.weights}")
    if config.device == "cuda" and not torch.cuda.is_available():
        raise InputError("device cuda: CUDA is not available on this machine")
    return config


def _parser() -> argparse.ArgumentParser:
    return argparse.ArgumentParser(
        prog=NODE_NAME,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Dense feature matching (3DG-STFM) between two image streams, or a SLAM front end on one.",
        epilog="topics: subscribes image0, image1, camera_info0, camera_info1 (+ depth0, depth1 in teacher\n"
               "mode); publishes matches, relative_pose, debug_image, /diagnostics.\n"
               "mode frontend: subscribes image, camera_info (+ depth with frontend_depth); publishes tracks,\n"
               "odometry, keyframe_pose, /diagnostics.\n"
               "Set parameters with --ros-args -p name:=value or --ros-args --params-file FILE.\n\n"
               "parameters:\n" + help_text(),
    )


def main(argv: Optional[list[str]] = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    _parser().parse_args(remove_ros_args(argv)[1:])  # --help prints and exits here
    rclpy.init(args=argv)
    node: Optional[MatcherNode] = None
    try:
        node = MatcherNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError:
        # rclpy's deferred signal handler shuts the context down asynchronously; an executor that
        # builds its next wait set in that moment raises this instead (ros2/ros2cli#854).
        if rclpy.ok():
            raise
    except (InputError, ParameterException) as exc:  # a bad parameter value at start (ROS checks ranges first)
        print(f"{NODE_NAME}: {exc}", file=sys.stderr)
        return 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
