#!/usr/bin/env python3
"""Benchmark matcher_node over real DDS: 640x480 pairs at 30 Hz for 60 s (not a test).

Starts the node in its own process, publishes image pairs + camera_info from this one, and prints
the node's processing rate, end-to-end latency percentiles (publish stamp -> matches received here),
drops, RSS of the node process over time, and the node's cost per pair beyond the model call, with
the model time measured in the same run (the node reports each stage on /diagnostics).

    .venv/bin/python scripts/bench_node.py                      # the embedded student
    .venv/bin/python scripts/bench_node.py --weights ckpt.pt --duration 20 --plot bench.png
    .venv/bin/python scripts/bench_node.py --weights sift       # any stfm_core.matchers.load_matcher name
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.pop("ROS_LOCALHOST_ONLY", None)

import cv2  # noqa: E402
import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, PointCloud2  # noqa: E402
from tqdm import tqdm  # noqa: E402

from stfm_core.matchers import describe  # noqa: E402
from stfm_ros.conversions import ns_to_stamp, numpy_to_image, stamp_to_ns  # noqa: E402
from stfm_ros.messages import diagnostic_values, diagnostics_name  # noqa: E402
from stfm_ros.monitor import STAGES  # noqa: E402

WARM_UP_S = 5.0  # excluded from the latency statistics (first model calls, DDS discovery)


def textured_pair(width: int, height: int, shift: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Two overlapping views (a horizontal shift) of a multi-scale noise texture, uint8 RGB."""
    rng = np.random.default_rng(0)
    size = (width + shift, height)
    texture = sum(cv2.resize(rng.random((cells * height // width + 1, cells, 3)), size,
                             interpolation=cv2.INTER_CUBIC) for cells in (8, 32, 128))
    texture = (255 * (texture - texture.min()) / np.ptp(texture)).astype(np.uint8)
    return np.ascontiguousarray(texture[:, :width]), np.ascontiguousarray(texture[:, shift:])


@dataclass
class Observations:
    """What the bench saw, with times in seconds since the start of publishing."""

    published: int = 0
    latency: list[tuple[float, float]] = field(default_factory=list)  # (t, seconds)
    rss_mb: list[tuple[float, float]] = field(default_factory=list)
    diagnostics: list[tuple[float, dict[str, str]]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of publishing")
    parser.add_argument("--rate", type=float, default=30.0, help="pairs per second")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--weights", default="", help="the node's weights parameter: a checkpoint or a matcher name "
                        "(default: the embedded student)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="extra node parameter, repeatable (e.g. resize_long_side:=640)")
    parser.add_argument("--plot", type=Path, default=Path("bench_node.png"), help="figure to write")
    args = parser.parse_args(argv)

    workdir = Path(tempfile.mkdtemp(prefix="stfm_bench_"))
    weights, weights_text = args.weights, describe(args.weights)
    namespace = f"/stfm_bench_{os.getpid()}"
    ros_args = ["-r", f"__ns:={namespace}", "-p", f"weights:={weights}"]
    for extra in args.param:
        ros_args += ["-p", extra]
    log_path = workdir / "node.log"
    with open(log_path, "wb") as log:
        node_process = subprocess.Popen([sys.executable, "-m", "stfm_ros.matcher_node", "--ros-args", *ros_args],
                                        cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    print(f"node pid {node_process.pid}, model: {weights_text}, log: {log_path}")

    rclpy.init(args=[sys.argv[0]])  # our own flags are not ROS arguments
    bench = rclpy.create_node("stfm_bench", namespace=namespace)
    obs = Observations()
    t_start = [time.monotonic()]
    diag_name = diagnostics_name(f"{namespace}/matcher_node")

    def on_matches(msg: PointCloud2) -> None:
        latency = (bench.get_clock().now().nanoseconds - stamp_to_ns(msg.header.stamp)) * 1e-9
        with obs.lock:
            obs.latency.append((time.monotonic() - t_start[0], latency))

    def on_diagnostics(msg: DiagnosticArray) -> None:
        values = diagnostic_values(msg, diag_name)
        if values is not None:
            with obs.lock:
                obs.diagnostics.append((time.monotonic() - t_start[0], values))

    qos = QoSProfile(depth=10)
    bench.create_subscription(PointCloud2, "matches", on_matches, qos)
    bench.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, qos)
    image_pubs = [bench.create_publisher(Image, f"image{i}", qos) for i in (0, 1)]
    info_pubs = [bench.create_publisher(CameraInfo, f"camera_info{i}", qos) for i in (0, 1)]
    executor = SingleThreadedExecutor()
    executor.add_node(bench)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()

    try:
        deadline = time.monotonic() + 120
        while not (obs.diagnostics and all(p.get_subscription_count() for p in image_pubs + info_pubs)):
            if node_process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the node did not come up; log:\n{log_path.read_text()}")
            time.sleep(0.1)
        obs.diagnostics.clear()

        image0, image1 = textured_pair(args.width, args.height)
        images = [numpy_to_image(im, "rgb8", frame_id=f"camera{i}") for i, im in enumerate((image0, image1))]
        f = 0.8 * args.width
        info = CameraInfo(width=args.width, height=args.height,
                          k=[f, 0.0, (args.width - 1) / 2, 0.0, f, (args.height - 1) / 2, 0.0, 0.0, 1.0])
        period = 1.0 / args.rate
        t_start[0] = time.monotonic()
        next_rss = 0.0
        total = int(args.duration * args.rate)
        for i in tqdm(range(total), desc="publishing pairs", unit="pair"):
            target = t_start[0] + i * period
            time.sleep(max(0.0, target - time.monotonic()))
            stamp = ns_to_stamp(bench.get_clock().now().nanoseconds)
            info.header.stamp = stamp
            for msg, pub, info_pub in zip(images, image_pubs, info_pubs):
                info_pub.publish(info)
                msg.header.stamp = stamp
                pub.publish(msg)
            obs.published += 1
            now = time.monotonic() - t_start[0]
            if now >= next_rss:
                obs.rss_mb.append((now, rss_mb(node_process.pid)))
                next_rss += 1.0
            if node_process.poll() is not None:
                raise RuntimeError(f"the node died (exit {node_process.returncode}); log:\n{log_path.read_text()}")
        time.sleep(2.0)  # the last pairs and one more /diagnostics period
        obs.rss_mb.append((time.monotonic() - t_start[0], rss_mb(node_process.pid)))
    finally:
        executor.shutdown(timeout_sec=2)
        bench.destroy_node()
        rclpy.try_shutdown()
        node_process.send_signal(2)  # SIGINT: the node's clean shutdown
        node_process.wait(timeout=30)

    report(obs, args, weights_text, node_process.returncode)
    return 0


def report(obs: Observations, args: argparse.Namespace, weights_text: str, exit_code: int) -> None:
    latency = np.array([(t, s) for t, s in obs.latency])
    steady = latency[latency[:, 0] >= WARM_UP_S, 1] * 1e3 if len(latency) else np.zeros(0)
    last = obs.diagnostics[-1][1]
    periods = [v for t, v in obs.diagnostics if t >= WARM_UP_S and v["model_ms_mean"] != "n/a"]

    def stage_mean(stage: str) -> float:
        # Means of per-period means, weighted by the pairs processed in each period.
        weights = np.array([float(v["processed_rate_hz"]) * float(v["period_s"]) for v in periods])
        values = np.array([float(v[f"{stage}_ms_mean"]) for v in periods])
        return float((weights * values).sum() / max(weights.sum(), 1e-9))

    stages = {stage: stage_mean(stage) for stage in STAGES} if periods else {}
    processed = int(last["processed_total"])
    rss = np.array(obs.rss_mb)
    half = rss[rss[:, 0] >= rss[-1, 0] / 2]
    slope = np.polyfit(half[:, 0], half[:, 1], 1)[0] * 60 if len(half) > 2 else float("nan")
    print()
    print(f"matcher_node benchmark: {args.width}x{args.height} pairs at {args.rate:g} Hz for {args.duration:g} s")
    print(f"  model                {weights_text}; node params {args.param or 'defaults'}")
    print(f"  published            {obs.published} pairs; processed {processed} "
          f"({processed / args.duration:.2f} pairs/s); node exit code {exit_code}")
    received = [int(last[f"received_total.image{i}"]) for i in (0, 1)]
    print(f"  inputs               image0/image1 received {received[0]}/{received[1]} of {obs.published} "
          f"(the rest lost by DDS before the node's callbacks); without a partner "
          f"{last['unmatched_total.image0']}/{last['unmatched_total.image1']}")
    print(f"  dropped              {last['dropped_total']} synchronised pairs replaced while the worker was busy")
    if steady.size:
        p50, p90, p99 = np.percentile(steady, [50, 90, 99])
        print(f"  end-to-end latency   p50 {p50:.1f} ms, p90 {p90:.1f} ms, p99 {p99:.1f} ms, max {steady.max():.1f} ms "
              f"(stamp -> matches received; after {WARM_UP_S:g} s warm-up, {steady.size} pairs)")
    if stages:
        overhead = stages["decode"] + stages["pose"] + stages["publish"]
        print("  per pair (ms)        " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()))
        print(f"  node overhead        {overhead:.2f} ms a pair beyond the model call of {stages['model']:.1f} ms "
              f"(decode + pose + build/publish; pose alone {stages['pose']:.2f}, after the matches are out); "
              f"without pose {stages['decode'] + stages['publish']:.2f} ms")
        if steady.size:
            # The node publishes the matches right after the model, before the pose.
            rest = steady.mean() - stages["wait"] - stages["decode"] - stages["model"]
            print(f"  transport + matches message ~{rest:.1f} ms (mean latency - wait - decode - model)")
    print(f"  node RSS             start {rss[0, 1]:.0f} MB, end {rss[-1, 1]:.0f} MB, max {rss[:, 1].max():.0f} MB, "
          f"second-half slope {slope:+.2f} MB/min")
    plot(latency, rss, obs.diagnostics, args.plot)
    print(f"  figure               {args.plot}")


def plot(latency: np.ndarray, rss: np.ndarray, diagnostics: list[tuple[float, dict[str, str]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    if len(latency):
        axes[0].plot(latency[:, 0], latency[:, 1] * 1e3, ".", ms=3)
    axes[0].set_ylabel("end-to-end latency (ms)")
    t = [t for t, _ in diagnostics]
    axes[1].plot(t, [float(v["processed_rate_hz"]) for _, v in diagnostics], label="processed")
    axes[1].plot(t, [float(v["input_rate_hz.image0"]) for _, v in diagnostics], label="image0 in")
    axes[1].set_ylabel("rate (Hz)")
    axes[1].legend()
    axes[2].plot(rss[:, 0], rss[:, 1])
    axes[2].set_ylabel("node RSS (MB)")
    axes[2].set_xlabel("time since first pair (s)")
    fig.suptitle("stfm_ros matcher_node under a 30 Hz stream")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
