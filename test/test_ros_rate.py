"""matcher_node at 640x480 over real DDS: inputs faster than the model are dropped (latest-only), the
node publishes at the model's rate, and /diagnostics says so (input rate, processed rate, drops).

The node runs an untrained lite checkpoint at the default working resolution (640x480 inputs are
matched at their own size) with match_threshold 1 given as an integer (the int-for-float rule): no
match passes it, so each pair costs the network and nothing after it, and the test needs no weights.
"""

from __future__ import annotations

import os
import time
from typing import Any, Callable, Optional, TypeVar

import numpy as np
from conftest import matcher_node_process
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from stfm_ros.conversions import ns_to_stamp, numpy_to_image
from stfm_ros.peer import NodePeer

WIDTH, HEIGHT = 640, 480
INPUT_HZ = 10.0  # well above what a CPU matches at 640x480 (about 1-3 pairs/s on two cores)
BURST_S = 16.0
PERIOD_S = 2.0  # diagnostics_period: a few pairs per period even on a loaded machine
TIMEOUT = 60.0
T = TypeVar("T")


class RatePeer(NodePeer):
    """The other end of the node (stfm_ros.peer.NodePeer): publishes stereo pairs, records the
    matches messages, and keeps every /diagnostics status of the node with its arrival time."""

    def __init__(self, context: Any, namespace: str) -> None:
        super().__init__(context, namespace, {"matches": PointCloud2}, node_name="stfm_rate_peer")
        self.image_pubs = [self.publisher(Image, f"image{i}") for i in (0, 1)]
        self.info_pubs = [self.publisher(CameraInfo, f"camera_info{i}") for i in (0, 1)]
        self.statuses: list[tuple[float, dict[str, str]]] = []

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        seen = self.diagnostics_seen  # the executor runs one callback at a time: only this one changes it
        super()._on_diagnostics(msg)
        if self.diagnostics_seen > seen and self.diagnostics is not None:
            with self.cond:
                self.statuses.append((time.monotonic(), self.diagnostics))
                self.cond.notify_all()

    @property
    def matches(self) -> int:
        """matches messages received (one per pair: each pair has a stamp of its own)."""
        with self.cond:
            return len(self.outputs["matches"])

    def wait(self, predicate: Callable[[], Optional[T]], what: str, timeout: float = TIMEOUT) -> T:
        return super().wait(predicate, what, timeout)

    def ready(self) -> None:
        self.wait(lambda: all(p.get_subscription_count() for p in (*self.image_pubs, *self.info_pubs))
                  and bool(self.statuses) and self.statuses[-1][1]["model"].endswith("on cpu"),
                  "the node's subscriptions and a /diagnostics with its model loaded")

    def publish_pair(self, images: tuple[Image, Image], K: np.ndarray) -> None:
        stamp = ns_to_stamp(self.node.get_clock().now().nanoseconds)
        for pub in self.info_pubs:
            info = CameraInfo(k=K.reshape(9).tolist())
            info.header.stamp = stamp
            pub.publish(info)
        for pub, msg in zip(self.image_pubs, images):
            msg.header.stamp = stamp
            pub.publish(msg)

    def latest(self) -> dict[str, str]:
        with self.cond:
            return self.statuses[-1][1]


def test_node_at_640x480_publishes_at_the_models_rate_and_reports_it(spawn, rclpy_context, lite_checkpoint):
    namespace = f"/stfm_rate_test_{os.getpid()}"
    peer = RatePeer(rclpy_context, namespace)
    params = ("-p", f"weights:={lite_checkpoint}", "-p", "qos:=reliable", "-p", f"diagnostics_period:={PERIOD_S}",
              "-p", "match_threshold:=1")  # an integer for a float parameter: accepted as 1.0
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 256, (HEIGHT // 4 + 2, WIDTH // 4 + 2, 3), dtype=np.uint8).repeat(4, 0).repeat(4, 1)
    images = (numpy_to_image(np.ascontiguousarray(texture[:HEIGHT, :WIDTH]), "rgb8"),
              numpy_to_image(np.ascontiguousarray(texture[4:HEIGHT + 4, 4:WIDTH + 4]), "rgb8"))
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    with matcher_node_process(spawn, namespace, params, peer, peer.ready) as process:
        before = peer.latest()
        start = time.monotonic()
        published = 0
        while time.monotonic() < start + BURST_S:
            peer.publish_pair(images, K)
            published += 1
            time.sleep(max(0.0, start + published / INPUT_HZ - time.monotonic()))
        burst_end = time.monotonic()
        sent_hz = published / (burst_end - start)
        # Settled: nothing left in the slot and a diagnostics period with nothing new in it.
        settled: Optional[dict[str, str]] = peer.wait(
            lambda: peer.statuses[-1][1] if peer.statuses[-1][0] > burst_end + PERIOD_S
            and peer.statuses[-1][1]["processed_rate_hz"] == "0.00" else None, "the node idle after the burst")
        assert process.alive()

    assert settled is not None
    for key in ("input_rate_hz.image0", "input_rate_hz.image1", "processed_rate_hz", "processed_total",
                "dropped_total", "received_total.image0", "model_ms_mean", "latency_ms_p50"):
        assert key in settled, key
    received = int(settled["received_total.image0"]) - int(before["received_total.image0"])
    processed = int(settled["processed_total"]) - int(before["processed_total"])
    dropped = int(settled["dropped_total"]) - int(before["dropped_total"])
    assert 0.5 * published <= received <= published, (received, published)
    # Latest-only: a pair that found the worker busy replaced the waiting one (dropped) or waited;
    # every matches message is a processed pair; every processed pair was published.
    assert processed >= 2 and dropped >= 1, (processed, dropped)
    assert processed + dropped <= received
    assert peer.matches == int(settled["processed_total"])

    # Periods wholly inside the burst: inputs arrive at about the rate sent, pairs are processed at
    # the model's rate (the worker busy all the time: pairs x time per pair = the time covered; a pair
    # in flight at either end of the span makes this inexact, hence the margin), never faster than
    # they arrive. On a loaded machine DDS can hand a period's messages over in the next one (one
    # period reads 0 Hz, the next 2x), so the input rate is judged over the span, and a
    # period may also finish the pair in flight and the one waiting in the slot at its start.
    inside = [values for t, values in peer.statuses if start + PERIOD_S + 1.0 < t <= burst_end]
    assert inside, "no diagnostics period inside the burst"
    span_s = sum(float(v["period_s"]) for v in inside)
    inputs = [float(v["input_rate_hz.image0"]) * float(v["period_s"]) for v in inside]
    assert 0.3 * sent_hz <= sum(inputs) / span_s <= 1.5 * sent_hz, (inputs, span_s, sent_hz)
    for n_in, values in zip(inputs, inside):
        assert float(values["processed_rate_hz"]) * float(values["period_s"]) <= n_in + 2.05, (n_in, values)
    pairs = [float(v["processed_rate_hz"]) * float(v["period_s"]) for v in inside]
    busy_s = sum(n * sum(float(v[f"{s}_ms_mean"]) for s in ("decode", "model", "pose", "publish")) / 1000
                 for n, v in zip(pairs, inside) if n > 0)
    assert sum(pairs) >= 1 and 0.4 <= busy_s / span_s <= 1.6, (pairs, busy_s, span_s)
