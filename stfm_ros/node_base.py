"""What the pair node and the front-end node share: parameters, model loading, the latest-only
worker, problem reporting and /diagnostics.

    subscriptions -> assembler (pairing.py) -> LatestSlot -> worker thread: _process -> publishers

A subclass says how its inputs are assembled (`_make_assembler`: pairing.PairAssembler or
FrameAssembler, whose streams and camera_info roles are the subscriptions), what it publishes
(`_setup_outputs`), what pipeline it runs (`_new_pipeline`) and what it does with one input
(`_process`). A set waiting for its camera_info is released by the next message or, at the
latest, by a timer after camera_info_wait. Parameters: every value is validated in the on-set
callback (a bad one is refused with its reason, nothing changes) and applied in the post-set
callback, when ``get_parameter`` already returns the new values.
"""

from __future__ import annotations

import threading
import time
import traceback
from functools import partial
from typing import Any, Generic, Optional, Sequence, TypeVar

import cv2
import torch
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from sensor_msgs.msg import CameraInfo, Image

from stfm_core.errors import InputError
from stfm_core.matchers import CLASSICAL

from .frontend_pipeline import TrackingState
from .matchers import checked_config, matcher_for_config, matcher_source
from .messages import diagnostics_msg, diagnostics_name
from .monitor import Monitor
from .pairing import DEPTH_OF
from .parameters import PARAMETERS, NodeConfig
from .problems import ProblemKind
from .qos import input_qos
from .sync import LatestSlot

NODE_NAME = "matcher_node"
OUTPUT_QOS = QoSProfile(depth=10)  # reliable, volatile (REP 2003: publishers use system defaults)
STALE_CHECK_PERIOD_S = 0.05  # how often sets waiting for their camera_info are checked against camera_info_wait

InputsT = TypeVar("InputsT")  # what the assembler hands the worker (PairMessages / FrameMessages)
PipelineT = TypeVar("PipelineT")  # MatchingPipeline / FrontEndPipeline


class MatcherNodeBase(Node, Generic[InputsT, PipelineT]):
    """The shared shell of the pair node (student / teacher) and the front-end node."""

    MODES: tuple[str, ...] = ()  # the `mode` values this class runs

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        for spec in PARAMETERS:
            self.declare_parameter(spec.name, spec.default, spec.descriptor())
        self._config = checked_config(self._parameter_values())  # InputError: bad value at start
        if self._config.mode not in self.MODES:
            raise InputError(f"{type(self).__name__} runs mode {' or '.join(self.MODES)}, not {self._config.mode}")
        if self._config.threads > 0:
            torch.set_num_threads(self._config.threads)
            cv2.setNumThreads(self._config.threads)  # SIFT, RANSAC and PnP run in OpenCV
        self._monitor = Monitor(streams=self.input_streams(self._config))
        self._slot: LatestSlot[tuple[InputsT, float]] = LatestSlot()  # (inputs, perf_counter at put)
        self._pipeline: Optional[PipelineT] = None
        self._load_generation = 0
        self._load_lock = threading.Lock()

        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", OUTPUT_QOS)
        self._setup_outputs(self._config)
        self._assembler = self._make_assembler(self._config)
        qos = input_qos(self._config.qos, self._config.sync_queue_size)
        # camera_info is subscribed first: an executor takes ready callbacks in creation order, so
        # a camera_info that arrives with its image is taken first and the image need not wait.
        for role in self._assembler.info_roles:
            self.create_subscription(CameraInfo, role, partial(self._on_input, role), qos,
                                     event_callbacks=self._lost_events(role))
        for name in self._assembler.streams:
            self.create_subscription(Image, name, partial(self._on_input, name), qos,
                                     event_callbacks=self._lost_events(name))
        self._stale_timer = self.create_timer(STALE_CHECK_PERIOD_S, self._release_stale)
        self._load_model(self._config, generation=0)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._diagnostics_timer = self.create_timer(self._config.diagnostics_period, self._publish_diagnostics)
        self._worker = threading.Thread(target=self._work, name="stfm-matcher-worker", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"{self._config.mode} mode, inputs {', '.join(self.input_streams(self._config))} + "
            f"{self.camera_info_topics} ({self._config.qos}); model: {self._monitor.model}")

    # -- what a subclass provides --------------------------------------------------------------------
    @staticmethod
    def input_streams(config: NodeConfig) -> tuple[str, ...]:
        """The image (and depth) topics counted on /diagnostics, in synchroniser order."""
        raise NotImplementedError

    camera_info_topics = ""  # for the start-up log line

    def _make_assembler(self, config: NodeConfig) -> Any:
        """The PairAssembler / FrameAssembler of this node, reporting to _on_unmatched / _on_camera_info_fallback."""
        raise NotImplementedError

    def _setup_outputs(self, config: NodeConfig) -> None:
        """Create the publishers."""
        raise NotImplementedError

    def _new_pipeline(self, matcher: Any, config: NodeConfig) -> PipelineT:
        raise NotImplementedError

    def _process(self, pipeline: PipelineT, inputs: InputsT, put_time: float) -> None:
        """Run one input through ``pipeline`` and publish; called on the worker thread."""
        raise NotImplementedError

    def _tracking(self) -> Optional[TrackingState]:
        return None

    # -- inputs --------------------------------------------------------------------------------------
    def _on_input(self, role: str, msg: Any) -> None:
        if role in self._assembler.streams:
            self._monitor.on_input(role)
        for inputs in self._assembler.add(role, msg, now=time.monotonic()):
            self._hand_over(inputs)

    def _lost_events(self, role: str) -> SubscriptionEventCallbacks:
        """DDS's count of messages lost on the way (a best-effort reader missing fragments, or a
        reliable publisher whose history let go of a sample before its repair): the evidence of
        transport loss, as against the drops the latest-only slot makes on purpose."""
        def on_lost(info: Any) -> None:
            if role in self._assembler.streams:
                self._monitor.on_lost(role, info.total_count_change)
            self._report(ProblemKind.INPUT_LOST, f"{role}: {info.total_count_change} message(s) lost in transport "
                         f"({info.total_count} in all; with qos:=sensor_data, large images are lost this way)",
                         count=info.total_count_change)
        return SubscriptionEventCallbacks(message_lost=on_lost)

    def _release_stale(self) -> None:
        for inputs in self._assembler.release_stale(time.monotonic()):
            self._hand_over(inputs)

    def _on_unmatched(self, stream: int, stamp_ns: int, msg: Any) -> None:
        streams = self._assembler.streams
        name = streams[stream]
        depth = DEPTH_OF.get(name)
        if depth in streams and self._assembler.sync.pending(streams.index(depth)) == 0:
            self._report(ProblemKind.DEPTH_MISSING,
                         f"{name} at {stamp_ns * 1e-9:.3f} s had no {depth} within sync_slop (is {depth} published?)")
            return
        self._report(ProblemKind.UNSYNCHRONISED,
                     f"{name} at {stamp_ns * 1e-9:.3f} s found no partner within sync_slop "
                     f"{self._assembler.sync.slop_s} s: the partner was lost in transport or the stamps "
                     "differ by more than sync_slop")

    def _on_camera_info_fallback(self, role: str, image_stamp_ns: int, info_stamp_ns: int) -> None:
        self._report(ProblemKind.CAMERA_INFO_UNMATCHED,
                     f"no {role} with the image's stamp {image_stamp_ns * 1e-9:.3f} s within camera_info_wait "
                     f"{self._config.camera_info_wait} s: using the latest {role} (stamp {info_stamp_ns * 1e-9:.3f} s)")

    def _hand_over(self, inputs: InputsT) -> None:
        if self._slot.put((inputs, time.perf_counter())):
            self._report(ProblemKind.DROPPED, "the matcher was still busy: an input was replaced by a newer one")

    # -- worker --------------------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            item = self._slot.take(timeout=None)
            if item is None:
                return  # closed
            inputs, put_time = item
            pipeline = self._pipeline
            if pipeline is None:
                self._report(ProblemKind.MODEL_UNAVAILABLE, f"input skipped, no model: {self._monitor.model}")
                continue
            try:
                self._process(pipeline, inputs, put_time)
            except Exception as exc:  # a bug must not kill the worker; it is counted and logged
                self._report(ProblemKind.MATCHER_ERROR, f"{type(exc).__name__}: {exc}", traceback.format_exc())

    # -- model ---------------------------------------------------------------------------------------
    def _load_model(self, config: NodeConfig, generation: int) -> None:
        """Load the weights of ``config`` and swap them in, unless a newer request came first. A
        pipeline keeps its state across a swap (the front end its tracks): only its matcher changes."""
        source = matcher_source(config)
        try:
            matcher = matcher_for_config(config)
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
            if self._pipeline is None:
                self._pipeline = self._new_pipeline(matcher, config)
            else:
                self._pipeline.matcher = matcher  # type: ignore[attr-defined]
            device = "" if config.weights in CLASSICAL else f" on {config.device}"  # OpenCV: no torch device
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

    def _validate_parameters(self, params: Sequence[Parameter]) -> SetParametersResult:
        # get_parameter() still returns the old values inside this callback: overlay the new ones.
        values = {**self._parameter_values(), **{p.name: p.value for p in params}}
        try:
            checked_config(values)
        except InputError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params: Sequence[Parameter]) -> None:
        try:
            config = checked_config(self._parameter_values())
        except InputError as exc:  # e.g. the weights file went away since the on-set check
            self._report(ProblemKind.MODEL_LOAD_FAILED, f"parameters set but not applied: {exc}")
            return
        previous, self._config = self._config, config
        self._assembler.configure(config.sync_slop, config.sync_queue_size, config.camera_info_wait)
        if (config.weights, config.device) != (previous.weights, previous.device):
            self._start_reload(config)

    # -- diagnostics ---------------------------------------------------------------------------------
    def _report(self, kind: ProblemKind, message: str, detail: str = "", count: int = 1) -> None:
        """Count a problem ``count`` times; log it when ProblemLog says so (detail, e.g. a traceback,
        goes to the log only)."""
        line = self._monitor.problems.record(kind, message, count)
        if line is None:
            return
        line = f"{line}\n{detail}" if detail else line
        if kind in (ProblemKind.MATCHER_ERROR, ProblemKind.MODEL_UNAVAILABLE, ProblemKind.MODEL_LOAD_FAILED):
            self.get_logger().error(line)
        else:
            self.get_logger().warning(line)

    def _publish_diagnostics(self) -> None:
        snapshot = self._monitor.snapshot(dropped_total=self._slot.dropped, unmatched_total=self._assembler.unmatched())
        self._diagnostics_pub.publish(
            diagnostics_msg(snapshot, self.diagnostics_name, self.get_clock().now().nanoseconds, self._tracking()))

    @property
    def diagnostics_name(self) -> str:
        return diagnostics_name(self.get_fully_qualified_name())

    def destroy_node(self) -> None:
        self._slot.close()
        self._worker.join(timeout=10.0)
        super().destroy_node()

