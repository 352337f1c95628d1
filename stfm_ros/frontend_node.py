"""The front-end node (``mode`` frontend): a SLAM front end on one camera.

Subscribes image, camera_info (paired with the image of the same stamp) and, with
frontend_depth, depth. Publishes for every frame it tracks: tracks (PointCloud2), odometry
(nav_msgs/Odometry), keyframe_pose (PoseWithCovarianceStamped), and on /tf odom_frame ->
base_frame (or the camera frame) and odom_frame -> keyframe_frame (frames.py has the tree; with
publish_tf). messages.py has the topic contract.
"""

from __future__ import annotations

import time
from typing import Any, Optional

from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2

from .frames import frame_transforms
from .frontend_pipeline import FrameMessages, FrontEndPipeline, TrackingState
from .messages import keyframe_pose_msg, odometry_msg, tracks_msg
from .monitor import PairStats
from .node_base import OUTPUT_QOS, MatcherNodeBase
from .pairing import FRAME_STREAMS, FRAME_STREAMS_WITH_DEPTH, FrameAssembler
from .parameters import NodeConfig
from .problems import InputProblem

try:  # no PyPI wheel: `make venv` builds it (scripts/build_tf2_msgs.sh); a ROS install has it
    from tf2_msgs.msg import TFMessage
except ImportError:  # pragma: no cover - depends on the install
    TFMessage = None

# tf2_ros.TransformBroadcaster's profile (DynamicBroadcasterQoS): reliable, volatile, keep last 100.
TF_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)


class FrontEndNode(MatcherNodeBase[FrameMessages, FrontEndPipeline]):
    MODES = ("frontend",)
    camera_info_topics = "camera_info"

    @staticmethod
    def input_streams(config: NodeConfig) -> tuple[str, ...]:
        return FRAME_STREAMS_WITH_DEPTH if config.frontend_depth else FRAME_STREAMS

    def _make_assembler(self, config: NodeConfig) -> FrameAssembler:
        return FrameAssembler(config.frontend_depth, config.sync_slop, config.sync_queue_size, config.camera_info_wait,
                              on_unmatched=self._on_unmatched, on_fallback=self._on_camera_info_fallback)

    def _setup_outputs(self, config: NodeConfig) -> None:
        self._tracks_pub = self.create_publisher(PointCloud2, "tracks", OUTPUT_QOS)
        self._odometry_pub = self.create_publisher(Odometry, "odometry", OUTPUT_QOS)
        self._keyframe_pose_pub = self.create_publisher(PoseWithCovarianceStamped, "keyframe_pose", OUTPUT_QOS)
        self._tf_pub = None if TFMessage is None else self.create_publisher(TFMessage, "/tf", TF_QOS)
        if TFMessage is None and config.frames.publish_tf:
            self.get_logger().warning("tf2_msgs is not installed: no /tf (build it with scripts/build_tf2_msgs.sh)")

    def _new_pipeline(self, matcher: Any, config: NodeConfig) -> FrontEndPipeline:
        return FrontEndPipeline(matcher, config.frontend, config.pipeline)

    def _tracking(self) -> Optional[TrackingState]:
        pipeline = self._pipeline
        return None if pipeline is None else pipeline.state

    # -- worker --------------------------------------------------------------------------------------
    def _process(self, pipeline: FrontEndPipeline, frame: FrameMessages, put_time: float) -> None:
        start = time.perf_counter()
        config = self._config
        pipeline.config, pipeline.match_settings = config.frontend, config.pipeline
        try:
            record = pipeline.process(frame)
        except InputProblem as exc:
            self._report(exc.kind, str(exc))
            return
        self._tracks_pub.publish(tracks_msg(record))
        latency_s = (self.get_clock().now().nanoseconds - record.stamp_ns) * 1e-9
        frames = config.frames
        self._odometry_pub.publish(odometry_msg(record, frames))
        self._keyframe_pose_pub.publish(keyframe_pose_msg(record, frames))
        if self._tf_pub is not None and frames.publish_tf:
            result = record.result
            self._tf_pub.publish(TFMessage(transforms=frame_transforms(
                frames, record.stamp_ns, record.frame_id, result.T_world_camera, result.T_keyframe_camera)))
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
            num_matches=record.result.num_matches, num_inliers=record.result.num_inliers, searched=record.searched))
