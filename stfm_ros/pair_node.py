"""The pair node (``mode`` student or teacher): matches and relative pose between two image streams.

Subscribes (relative names, remappable) image0, image1 (sensor_msgs/Image), camera_info0,
camera_info1 (CameraInfo, paired with the image of the same stamp) and, in teacher mode, depth0,
depth1. Publishes matches (PointCloud2), relative_pose (PoseWithCovarianceStamped), debug_image
(Image, only while subscribed) and /diagnostics. messages.py has the topic contract.
"""

from __future__ import annotations

import time
from typing import Any

from geometry_msgs.msg import PoseWithCovarianceStamped
from sensor_msgs.msg import Image, PointCloud2

from .messages import debug_image_msg, matches_msg, relative_pose_msg
from .monitor import PairStats
from .node_base import OUTPUT_QOS, MatcherNodeBase
from .pairing import STUDENT_STREAMS, TEACHER_STREAMS, PairAssembler
from .parameters import NodeConfig
from .pipeline import MatchingPipeline, PairMessages
from .problems import InputProblem


class PairNode(MatcherNodeBase[PairMessages, MatchingPipeline]):
    MODES = ("student", "teacher")
    camera_info_topics = "camera_info0/1"

    @staticmethod
    def input_streams(config: NodeConfig) -> tuple[str, ...]:
        return TEACHER_STREAMS if config.is_teacher else STUDENT_STREAMS

    def _make_assembler(self, config: NodeConfig) -> PairAssembler:
        return PairAssembler(config.is_teacher, config.sync_slop, config.sync_queue_size, config.camera_info_wait,
                             on_unmatched=self._on_unmatched, on_fallback=self._on_camera_info_fallback)

    def _setup_outputs(self, config: NodeConfig) -> None:
        self._matches_pub = self.create_publisher(PointCloud2, "matches", OUTPUT_QOS)
        self._pose_pub = self.create_publisher(PoseWithCovarianceStamped, "relative_pose", OUTPUT_QOS)
        self._debug_pub = self.create_publisher(Image, "debug_image", OUTPUT_QOS)

    def _new_pipeline(self, matcher: Any, config: NodeConfig) -> MatchingPipeline:
        return MatchingPipeline(matcher, config.pipeline)

    # -- worker --------------------------------------------------------------------------------------
    def _process(self, pipeline: MatchingPipeline, pair: PairMessages, put_time: float) -> None:
        start = time.perf_counter()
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
            num_matches=result.num_matches, num_inliers=None if result.pose is None else result.pose.num_inliers,
            searched=result.searched))
