#!/usr/bin/env python3
"""How many images reach the node (or a bare subscriber) under an input QoS (not a test).

Publishes WIDTHxHEIGHT rgb8 stereo (+ camera_info) at RATE Hz for SECONDS from this process, with a
reliable publisher as a camera driver has, and prints what arrived in the other process:

    .venv/bin/python scripts/qos_flood.py --qos reliable            # through matcher_node (weights:=sift)
    .venv/bin/python scripts/qos_flood.py --qos sensor_data --seconds 10
    .venv/bin/python scripts/qos_flood.py --raw --qos sensor_data   # a bare subscriber, no node
    .venv/bin/python scripts/qos_flood.py --raw --qos sensor_data --publisher-profile config/fastdds_large_shm.xml

Through the node: received_total per stream, processed_total, dropped_total (the latest-only
policy), problem.input_lost (DDS's message_lost count) and unmatched pairs, from /diagnostics.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.pop("ROS_LOCALHOST_ONLY", None)

import numpy as np  # noqa: E402
import rclpy  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, PointCloud2  # noqa: E402

from stfm_ros.conversions import make_header  # noqa: E402
from stfm_ros.peer import NodePeer  # noqa: E402

NAMESPACE = "/stfm_qos_flood"

_RAW_SUBSCRIBER = """
import sys, time, rclpy
from rclpy.event_handler import SubscriptionEventCallbacks
from sensor_msgs.msg import Image
from stfm_ros.qos import input_qos
rclpy.init()
node = rclpy.create_node("stfm_qos_probe", namespace=sys.argv[1])
counts, lost = [0, 0], [0, 0]
def on_lost(i, info): lost[i] += info.total_count_change
for i in (0, 1):
    events = SubscriptionEventCallbacks(message_lost=lambda info, i=i: on_lost(i, info))
    node.create_subscription(Image, f"image{i}", lambda m, i=i: counts.__setitem__(i, counts[i] + 1),
                             input_qos(sys.argv[2], 30), event_callbacks=events)
end = time.monotonic() + float(sys.argv[3])
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.1)
print(f"received {counts[0]} + {counts[1]}, DDS reports lost {lost[0]} + {lost[1]}", flush=True)
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--qos", default="reliable", choices=("reliable", "sensor_data"))
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=30.0)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--raw", action="store_true", help="a bare subscriber instead of matcher_node")
    parser.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE", help="more node parameters")
    parser.add_argument("--publisher-profile", type=Path, help="a Fast DDS XML profile for this (publishing) side only")
    args = parser.parse_args()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if args.publisher_profile is not None:
        os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(args.publisher_profile.resolve())  # read at rclpy.init
    log = tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False)
    if args.raw:
        argv = [sys.executable, "-c", _RAW_SUBSCRIBER, NAMESPACE, args.qos, str(args.seconds + 10)]
    else:
        argv = [sys.executable, "-m", "stfm_ros.matcher_node", "--ros-args", "-r", f"__ns:={NAMESPACE}",
                "-p", "weights:=sift", "-p", "threads:=1", "-p", "diagnostics_period:=0.5",
                "-p", f"qos:={args.qos}", *(a for p in args.param for a in ("-p", p))]
    other = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=REPO)
    rclpy.init()
    peer = NodePeer(None, NAMESPACE, {"matches": PointCloud2}, node_name="stfm_qos_flood")
    images = [peer.publisher(Image, f"image{i}") for i in (0, 1)]
    infos = [peer.publisher(CameraInfo, f"camera_info{i}") for i in (0, 1)]
    try:
        peer.wait(lambda: all(p.get_subscription_count() for p in images)
                  and (args.raw or peer.diagnostics is not None), "the subscriber", 60.0)
        w, h = args.width, args.height
        texture = np.random.default_rng(0).integers(0, 255, (h, w + 16, 3), dtype=np.uint8)
        data = [texture[:, :w].tobytes(), texture[:, 16:].tobytes()]
        k = [500.0, 0.0, w / 2, 0.0, 500.0, h / 2, 0.0, 0.0, 1.0]
        sent = int(args.rate * args.seconds)
        start = time.monotonic()
        for n in range(sent):
            header = make_header(peer.node.get_clock().now().nanoseconds, "")
            for cam in (0, 1):
                infos[cam].publish(CameraInfo(header=header, width=w, height=h, k=k))
                images[cam].publish(Image(header=header, height=h, width=w, encoding="rgb8", step=w * 3,
                                          data=data[cam]))
            time.sleep(max(0.0, start + (n + 1) / args.rate - time.monotonic()))
        print(f"sent {sent} + {sent} {w}x{h} images at {args.rate:g} Hz in {time.monotonic() - start:.1f} s, "
              f"qos {args.qos}")
        if args.raw:
            other.wait(timeout=60)
            print(Path(log.name).read_text().strip().splitlines()[-1])
        else:
            time.sleep(5.0)
            d = peer.fresh_diagnostics(30.0)
            print(f"received {d['received_total.image0']} + {d['received_total.image1']}, processed "
                  f"{d['processed_total']}, dropped while busy {d['dropped_total']}, lost in transport "
                  f"{d['problem.input_lost']}, unmatched {d['unmatched_total.image0']} + {d['unmatched_total.image1']}")
    finally:
        peer.close()
        if other.poll() is None:
            other.send_signal(2)
            other.wait(timeout=30)
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
