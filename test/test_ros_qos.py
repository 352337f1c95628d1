"""The node's default input QoS loses no image in transport: 640x480 stereo at 30 Hz for 60 s.

A 640x480 rgb8 image is 900 KB: more than the 512 KB shared-memory segment of Fast DDS's default
profile, so it goes over UDP in ~15 fragments, and a best-effort reader that misses one fragment
loses the image (`scripts/qos_flood.py --raw --qos sensor_data`: 261 + 48 of 2 x 300 received at
30 Hz; DDS's message_lost count, problem.input_lost on /diagnostics, says so). The default
(reliable) receives every one, or, where the CPU is so busy that the publisher's history (keep
last 50 here) lets go of an image before its repair, DDS reports it lost and the node counts it
(lost_total.<stream>): nothing goes missing unaccounted, and that stays under 1 % (best effort
loses about half). The latest-only worker still drops, on purpose, what it has no time for, and
says so as dropped_total. The node matches with SIFT (`weights:=sift`): the point is
transport, not matching. QOS_SECONDS shortens the run for a quick look.
"""

from __future__ import annotations

import os
import time
from typing import Any, Iterator

import numpy as np
import pytest
from conftest import matcher_node_process
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from stfm_ros.conversions import make_header
from stfm_ros.peer import NodePeer
from stfm_ros.problems import ProblemKind

WIDTH, HEIGHT, RATE_HZ, SECONDS = 640, 480, 30.0, float(os.environ.get('QOS_SECONDS', 60))
TIMEOUT = 60.0


class Publisher(NodePeer):
    def __init__(self, context: Any, namespace: str) -> None:
        super().__init__(context, namespace, {"matches": PointCloud2}, node_name="stfm_flood_peer")
        self.images = [self.publisher(Image, f"image{i}") for i in (0, 1)]
        self.infos = [self.publisher(CameraInfo, f"camera_info{i}") for i in (0, 1)]


@pytest.fixture(scope="module")
def node(spawn, rclpy_context) -> Iterator[Publisher]:
    namespace = f"/stfm_qos_{os.getpid()}"
    peer = Publisher(rclpy_context, namespace)
    args = ["-p", "weights:=sift", "-p", "threads:=1", "-p", "diagnostics_period:=0.5"]  # qos: the default
    with matcher_node_process(spawn, namespace, args, peer, lambda: peer.wait(
            lambda: all(p.get_subscription_count() for p in peer.images + peer.infos)
            and peer.diagnostics is not None, "the node's subscriptions and /diagnostics", TIMEOUT)):
        yield peer


def test_stereo_640x480_at_30_hz_for_60_s_accounts_for_every_image(node):
    peer = node
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 255, (HEIGHT, WIDTH + 16, 3), dtype=np.uint8)
    data = [texture[:, :WIDTH].tobytes(), texture[:, 16:].tobytes()]
    k = [500.0, 0.0, WIDTH / 2, 0.0, 500.0, HEIGHT / 2, 0.0, 0.0, 1.0]
    sent = int(RATE_HZ * SECONDS)
    start = time.monotonic()
    for n in range(sent):
        header = make_header(peer.node.get_clock().now().nanoseconds, "")
        for cam in (0, 1):
            peer.infos[cam].publish(CameraInfo(header=header, width=WIDTH, height=HEIGHT, k=k))
            peer.images[cam].publish(Image(header=header, height=HEIGHT, width=WIDTH, encoding="rgb8",
                                           step=WIDTH * 3, data=data[cam]))
        time.sleep(max(0.0, start + (n + 1) / RATE_HZ - time.monotonic()))
    elapsed = time.monotonic() - start
    assert elapsed < SECONDS * 1.1, f"the publisher fell behind: {elapsed:.1f} s for {SECONDS:.0f} s of images"

    def all_accounted() -> bool:
        return all(peer.count(f"received_total.image{i}") + peer.count(f"lost_total.image{i}") == sent
                   for i in (0, 1))

    try:
        peer.wait(all_accounted, f"{sent} images received or reported lost on each stream", TIMEOUT)
    finally:
        d = peer.diagnostics or {}
        print(f"sent {sent} x 2 in {elapsed:.1f} s; received {d.get('received_total.image0')} + "
              f"{d.get('received_total.image1')}, lost {d.get('lost_total.image0')} + {d.get('lost_total.image1')}, "
              f"processed {d.get('processed_total')}, dropped while busy {d.get('dropped_total')}, unmatched "
              f"{d.get('unmatched_total.image0')} + {d.get('unmatched_total.image1')}, all lost in transport "
              f"(camera_info too) {d.get(f'problem.{ProblemKind.INPUT_LOST.value}')} ({d.get('last_error')})")
    diagnostics = peer.fresh_diagnostics(TIMEOUT)
    lost = [int(diagnostics[f"lost_total.image{i}"]) for i in (0, 1)]
    assert max(lost) <= sent // 100, f"reliable lost {lost[0]} + {lost[1]} of {sent} + {sent}"
    # Every image that arrived made its pair, except the partners of lost ones: a reliable repair
    # of one stream's image comes while the publisher (keep last 50) still holds it, within the
    # default sync_queue_size (60, stfm_ros/qos.py). A lost camera_info is harmless: the pair
    # takes the next one (pairing.py).
    assert int(diagnostics["unmatched_total.image0"]) <= lost[1]
    assert int(diagnostics["unmatched_total.image1"]) <= lost[0]
    processed, dropped = int(diagnostics["processed_total"]), int(diagnostics["dropped_total"])
    assert processed > 0 and processed + dropped <= sent  # the rest: dropped on purpose, and counted
