"""The main job (`make demo`): a rendered stereo bag through the live node over DDS, then offline.

    python -m stfm_ros.demo --out out/demo

1. Renders the sample bag (bag_render.py: a synthetic stereo RGB-D sequence with ground truth).
2. Live: starts ``matcher_node`` in its own process (the installed console script, as `ros2 run`
   would, or ``python -m stfm_ros.matcher_node``), and a player process that publishes the bag's
   messages with their recorded stamps at the recorded rate; this process records the node's
   ``matches`` and ``relative_pose`` and prints, per pair, the matches and the pose error against
   the bag's ground truth. All three share an isolated ROS_DOMAIN_ID with discovery on this host only.
3. Offline: the same bag through ``stfm-replay`` (no DDS; its ``main`` runs in this process, with
   the node's thread count), which prints its summary with pose AUC.
4. Checks that every pair the node published is byte for byte the replay's, and draws one pair's
   matches (coloured by their error against the ground-truth depth and pose) and the per-pair
   figures to --out.

The player is this module too: ``python -m stfm_ros.demo play BAG --topic T ... [--rate R]
[--start-paused]``.

Weights: the embedded student, or --weights (a checkpoint, or a matcher name such as ``sift``;
an RGB-D checkpoint runs node and replay in teacher mode).

Torch runs one thread per process by default (--threads): on two shared cores more threads make
each pair several times slower, not faster. Node and replay run with the same thread count so
their floating-point results are the same.
"""

from __future__ import annotations

import argparse
import importlib
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

PLAYER_QOS_DEPTH = 100
REPROJECTION_OK_PX = 3.0


# ------------------------------------------------------------------------------------ environment


def isolate_ros_domain(domain_id: int) -> dict[str, str]:
    """Put this process (and the children it starts) in DDS domain ``domain_id``, discovery on
    this host only; returns the variables set. Call before rclpy.init."""
    os.environ.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; it would override the range
    values = {"ROS_DOMAIN_ID": str(domain_id), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    os.environ.update(values)
    return values


def default_domain_id() -> int:
    """A domain in 101..200 (the tests use 1..100), varying by process so concurrent demos differ."""
    return 101 + os.getpid() % 100


def console_script(name: str, module: str) -> list[str]:
    """The installed console script next to this interpreter, else ``python -m module``."""
    script = shutil.which(name, path=str(Path(sys.executable).parent))
    return [script] if script else [sys.executable, "-m", module]


# ---------------------------------------------------------------------------------------- weights


@dataclass(frozen=True)
class WeightsChoice:
    """mode and weights for node and replay (weights "" = the embedded student); label: for people."""

    mode: str
    weights: str
    label: str


def choose_weights(explicit: Optional[str]) -> WeightsChoice:
    """The embedded student, or ``explicit`` (a checkpoint or a matcher name of
    `stfm_core.matchers.load_matcher`), whose kind decides the mode. Raises CheckpointError."""
    from stfm_core.matchers import describe, load_matcher

    if not explicit:
        return WeightsChoice("student", "", "embedded student (RGB)")
    matcher = load_matcher(explicit)
    return WeightsChoice("teacher" if matcher.is_teacher else "student", explicit, describe(explicit))


# ----------------------------------------------------------------------------------------- player


def message_class(msgtype: str) -> Optional[type]:
    """rclpy class of 'pkg/msg/Name', or None where no wheel provides it (e.g. tf2_msgs)."""
    package, _, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{package}.msg"), name)
    except (ImportError, AttributeError):
        return None


def play(bag: Path, topics: Sequence[str], rate: float, wait_s: float, start_paused: bool = False) -> int:
    """Publish ``topics`` of ``bag`` with their recorded timing (scaled by ``rate``), CDR bytes as
    recorded, once every topic has a subscriber (and, with ``start_paused``, a line arrives on
    stdin); like `ros2 bag play --topics ... [--start-paused]`. Returns the exit code."""
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import QoSProfile

    from .bag_io import ReplayError, open_bag, read_messages

    try:
        reader = open_bag(bag)
    except ReplayError as exc:
        print(f"player: {exc}", file=sys.stderr)
        return 2
    conns = [c for c in reader.connections if c.topic in topics]
    missing = sorted(set(topics) - {c.topic for c in conns})
    if missing:
        print(f"player: topics not in {bag}: {', '.join(missing)}", file=sys.stderr)
        reader.close()
        return 2
    rclpy.init()
    node = rclpy.create_node("stfm_bag_player")
    try:
        publishers = {}
        for conn in conns:
            cls = message_class(conn.msgtype)
            if cls is None:
                print(f"player: skipping {conn.topic}: no rclpy type for {conn.msgtype}", file=sys.stderr)
                continue
            publishers[conn.id] = node.create_publisher(cls, conn.topic, QoSProfile(depth=PLAYER_QOS_DEPTH))
        deadline = time.monotonic() + wait_s
        while not all(p.get_subscription_count() for p in publishers.values()):
            if time.monotonic() > deadline:
                unheard = [p.topic_name for p in publishers.values() if not p.get_subscription_count()]
                print(f"player: no subscriber after {wait_s:.0f} s on {', '.join(unheard)}", file=sys.stderr)
                return 2
            time.sleep(0.05)
        if start_paused:
            print("player: paused; a line on stdin starts playback", flush=True)
            sys.stdin.readline()
        start_wall, first_ns, count = time.monotonic(), None, 0
        for conn, timestamp_ns, raw in read_messages(reader, list(publishers)):
            first_ns = timestamp_ns if first_ns is None else first_ns
            delay = start_wall + (timestamp_ns - first_ns) * 1e-9 / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            publishers[conn.id].publish(bytes(raw))
            count += 1
        publishing_s = time.monotonic() - start_wall  # the pacing, without the wait for the acks below
        for publisher in publishers.values():
            publisher.wait_for_all_acked(Duration(seconds=10))
        print(f"player: published {count} messages on {len(publishers)} topics in {publishing_s:.1f} s")
        return 0
    finally:
        reader.close()
        node.destroy_node()
        rclpy.try_shutdown()


# --------------------------------------------------------------------------------------- recorder


def output_recorder(context: Any, namespace: str = "") -> Any:
    """A NodePeer (stfm_ros.peer) recording the pair outputs of the matcher_node in ``namespace``:
    ``outputs["matches"]`` and ``outputs["relative_pose"]``, CDR bytes by header stamp."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from sensor_msgs.msg import PointCloud2

    from .peer import NodePeer

    return NodePeer(context, namespace, {"matches": PointCloud2, "relative_pose": PoseWithCovarianceStamped},
                    node_name="stfm_demo_recorder", qos_depth=100)


# -------------------------------------------------------------------------------------- processes


class ChildProcess:
    """A child process logging to a file; stop() sends SIGINT, then SIGKILL after ``timeout``."""

    def __init__(self, name: str, argv: list[str], log_path: Path, env: dict[str, str]) -> None:
        self.name, self.log_path = name, log_path
        with open(log_path, "wb") as log:
            self.popen = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=log, stderr=subprocess.STDOUT, env=env)

    def send_line(self, text: str = "") -> None:
        assert self.popen.stdin is not None
        self.popen.stdin.write(text.encode() + b"\n")
        self.popen.stdin.flush()

    def alive(self) -> bool:
        return self.popen.poll() is None

    def wait(self, timeout: float) -> Optional[int]:
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, timeout: float = 15.0) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
            if self.wait(timeout) is None:
                self.popen.kill()
                self.popen.wait()
        return self.popen.returncode

    def log_tail(self, lines: int = 30) -> str:
        text = self.log_path.read_text(errors="replace").splitlines()
        return "\n".join(f"  [{self.name}] {line}" for line in text[-lines:])


# ---------------------------------------------------------------------------------------- results


@dataclass(frozen=True)
class PairOutcome:
    """One pair as published: stamp, number of matches, pose error (deg; inf: no pose, nan: no GT)."""

    stamp_ns: int
    num_matches: int
    err_R_deg: float
    err_t_deg: float


def outcomes(matches: dict[int, bytes], poses: dict[int, bytes], gt: Any) -> list[PairOutcome]:
    """Per pair (by stamp) of recorded CDR outputs: matches and pose error against stereo GT."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    from stfm_core.evaluation.trajectory import pose_error_deg
    from stfm_core.geometry import make_se3, se3_inverse

    from .conversions import msg_to_pose
    from .ground_truth import ground_truth_T_0to1

    result = []
    for stamp, raw in sorted(matches.items()):
        cloud = deserialize_message(raw, PointCloud2)
        T_0to1 = None
        if stamp in poses:
            R, t, _ = msg_to_pose(deserialize_message(poses[stamp], PoseWithCovarianceStamped))
            T_0to1 = se3_inverse(make_se3(R, t))  # the message holds camera 1 in camera 0's frame
        T_gt = None if gt is None else ground_truth_T_0to1(gt, (0, 1), (stamp, stamp))
        err = (float("nan"), float("nan")) if T_gt is None else pose_error_deg(T_0to1, T_gt)
        result.append(PairOutcome(stamp, int(cloud.width) * int(cloud.height), *err))
    return result


def read_outputs(bag: Path, namespace: str = "") -> tuple[dict[int, bytes], dict[int, bytes]]:
    """CDR bytes of matches and relative_pose in an output bag, by header stamp."""
    from .bag_io import open_bag, read_messages
    from .conversions import stamp_to_ns

    stores: dict[str, dict[int, bytes]] = {f"{namespace}/matches": {}, f"{namespace}/relative_pose": {}}
    reader = open_bag(bag)
    try:
        ids = [c.id for c in reader.connections if c.topic in stores]
        for conn, _, raw in read_messages(reader, ids):
            stores[conn.topic][stamp_to_ns(reader.deserialize(raw, conn.msgtype).header.stamp)] = bytes(raw)
    finally:
        reader.close()
    return stores[f"{namespace}/matches"], stores[f"{namespace}/relative_pose"]


@dataclass(frozen=True)
class Agreement:
    """How the node's published outputs compare with the replay's, pair by pair (by stamp)."""

    compared: int
    identical_matches: int
    identical_poses: int
    poses_compared: int
    missing_in_replay: list[int]
    differences: list[str]

    @property
    def agree(self) -> bool:
        return (self.compared > 0 and not self.missing_in_replay and self.identical_matches == self.compared
                and self.identical_poses == self.poses_compared)


def compare_outputs(node: tuple[dict[int, bytes], dict[int, bytes]],
                    replayed: tuple[dict[int, bytes], dict[int, bytes]]) -> Agreement:
    """Byte comparison of every matches / relative_pose message the node published (CDR as
    received, padding zeroed by canonical_cdr) with the replay bag's message of the same stamp;
    a difference is described numerically."""
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    from .bag_io import canonical_cdr
    from .conversions import msg_to_pose, pointcloud2_to_structured

    node_matches = {s: canonical_cdr(raw, "sensor_msgs/msg/PointCloud2") for s, raw in node[0].items()}
    node_poses = {s: canonical_cdr(raw, "geometry_msgs/msg/PoseWithCovarianceStamped") for s, raw in node[1].items()}
    replay_matches, replay_poses = replayed
    missing = sorted(s for s in node_matches if s not in replay_matches)
    same_matches = sum(replay_matches.get(s) == raw for s, raw in node_matches.items())
    pose_stamps = [s for s in node_matches if s in node_poses or s in replay_poses]
    same_poses = sum(node_poses.get(s) == replay_poses.get(s) for s in pose_stamps)
    differences = []
    for stamp, raw in sorted(node_matches.items()):
        other = replay_matches.get(stamp)
        if other is not None and other != raw:
            a = pointcloud2_to_structured(deserialize_message(raw, PointCloud2))
            b = pointcloud2_to_structured(deserialize_message(other, PointCloud2))
            detail = (f"{len(a)} vs {len(b)} matches" if len(a) != len(b) else
                      f"max |diff| {max(float(np.max(np.abs(a[n] - b[n]), initial=0)) for n in a.dtype.names):.3g}")
            differences.append(f"matches at {stamp}: {detail}")
    for stamp in pose_stamps:
        a, b = node_poses.get(stamp), replay_poses.get(stamp)
        if a != b:
            if a is None or b is None:
                differences.append(f"relative_pose at {stamp}: only the {'replay' if a is None else 'node'} has one")
            else:
                ta = msg_to_pose(deserialize_message(a, PoseWithCovarianceStamped))[1]
                tb = msg_to_pose(deserialize_message(b, PoseWithCovarianceStamped))[1]
                differences.append(f"relative_pose at {stamp}: |t diff| {np.linalg.norm(ta - tb):.3g}")
    return Agreement(len(node_matches), same_matches, same_poses, len(pose_stamps), missing, differences)


# --------------------------------------------------------------------------------------- pictures


@dataclass(frozen=True)
class PairView:
    """Decoded inputs of one stereo pair of the bag and its ground truth T_0to1."""

    image0: np.ndarray
    image1: np.ndarray
    depth0: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray


def read_pair_view(bag: Path, stamp_ns: int, gt: Any) -> Optional[PairView]:
    from .bag_io import open_bag, read_messages
    from .bag_render import SAMPLE
    from .conversions import camera_info_to_K, depth_to_metres, image_to_matcher_input, stamp_to_ns
    from .ground_truth import ground_truth_T_0to1

    wanted = {SAMPLE.image[0]: "image0", SAMPLE.image[1]: "image1", SAMPLE.depth[0]: "depth0",
              SAMPLE.camera_info[0]: "K0", SAMPLE.camera_info[1]: "K1"}
    found: dict[str, Any] = {}
    reader = open_bag(bag)
    try:
        ids = [c.id for c in reader.connections if c.topic in wanted]
        for conn, _, raw in read_messages(reader, ids):
            msg = reader.deserialize(raw, conn.msgtype)
            if stamp_to_ns(msg.header.stamp) == stamp_ns:
                found[wanted[conn.topic]] = msg
    finally:
        reader.close()
    T_0to1 = ground_truth_T_0to1(gt, (0, 1), (stamp_ns, stamp_ns)) if gt is not None else None
    if len(found) < len(wanted) or T_0to1 is None:
        return None
    return PairView(image_to_matcher_input(found["image0"]), image_to_matcher_input(found["image1"]),
                    depth_to_metres(found["depth0"]).metres, camera_info_to_K(found["K0"]),
                    camera_info_to_K(found["K1"]), T_0to1)


def reprojection_errors(view: PairView, matches: np.ndarray) -> np.ndarray:
    """(N,) pixels between each match in image1 and its image0 point moved by the ground truth
    (depth0 and T_0to1); NaN where depth0 is invalid."""
    x0, y0 = matches["x0"].astype(np.float64), matches["y0"].astype(np.float64)
    h, w = view.depth0.shape
    z = view.depth0[np.clip(np.round(y0).astype(int), 0, h - 1), np.clip(np.round(x0).astype(int), 0, w - 1)]
    rays = np.linalg.inv(view.K0) @ np.stack([x0, y0, np.ones_like(x0)])
    points1 = view.T_0to1[:3, :3] @ (rays * z) + view.T_0to1[:3, 3:4]
    with np.errstate(divide="ignore", invalid="ignore"):
        projected = (view.K1 @ points1)[:2] / points1[2]
        error = np.hypot(projected[0] - matches["x1"], projected[1] - matches["y1"])
    return np.where(z > 0, error, np.nan)


def draw_matches(path: Path, view: PairView, matches: np.ndarray, title: str) -> None:
    """The pair with its matches: green within REPROJECTION_OK_PX of the ground truth, red farther,
    grey where depth0 is invalid (no ground truth)."""
    from stfm_core.evaluation.plots import draw_matches as draw

    errors = reprojection_errors(view, matches)
    colors = np.where(~np.isfinite(errors[:, None]), (153, 153, 153),
                      np.where(errors[:, None] < REPROJECTION_OK_PX, (0, 255, 0), (255, 0, 0)))
    draw(view.image0, view.image1, np.stack([matches["x0"], matches["y0"]], axis=1),
         np.stack([matches["x1"], matches["y1"]], axis=1), errors, REPROJECTION_OK_PX,
         f"{title}; green: within {REPROJECTION_OK_PX:g} px of the ground truth, red: farther, grey: no depth",
         path, error_name="reprojection error (px)", colors=colors)


def draw_pairs(path: Path, frame_period_s: float, first_ns: int, live: list[PairOutcome],
               offline: list[PairOutcome]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for outcomes_, label, style in ((offline, "stfm-replay (offline)", "o-"), (live, "matcher_node (DDS)", "x")):
        frames = [(o.stamp_ns - first_ns) * 1e-9 / frame_period_s for o in outcomes_]
        top.plot(frames, [o.num_matches for o in outcomes_], style, label=label, markersize=5)
        bottom.plot(frames, [max(o.err_R_deg, o.err_t_deg) for o in outcomes_], style, label=label, markersize=5)
    top.set_ylabel("matches")
    bottom.set_ylabel("pose error max(R, t) [deg]")
    bottom.set_xlabel("stereo pair (frame index)")
    bottom.set_yscale("symlog", linthresh=1.0)
    bottom.xaxis.set_major_locator(MaxNLocator(integer=True))
    top.legend()
    top.set_title("per-pair matches and pose error against ground truth (missing points: no pose / dropped)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------- demo


def print_outcomes(outcomes_: list[PairOutcome], first_ns: int, frame_period_s: float) -> None:
    print("    pair   stamp [s]   matches   R err [deg]   t err [deg]")
    for o in outcomes_:
        frame = int(round((o.stamp_ns - first_ns) * 1e-9 / frame_period_s))
        print(f"    {frame:4d}   {(o.stamp_ns - first_ns) * 1e-9:9.3f}   {o.num_matches:7d}   "
              f"{o.err_R_deg:11.2f}   {o.err_t_deg:11.2f}")


def run_demo(args: argparse.Namespace) -> int:
    from stfm_core.evaluation.trajectory import PoseAccuracy

    from .bag_io import Topics
    from .bag_render import SAMPLE, START_S, render_bag
    from .ground_truth import read_ground_truth
    from .node_base import NODE_NAME
    from .peer import PeerTimeout
    from .replay import main as replay_main

    started = time.monotonic()
    out: Path = args.out
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    ros_env = isolate_ros_domain(args.domain_id)
    child_env = {**os.environ, **ros_env, "OMP_NUM_THREADS": str(args.threads), "PYTHONUNBUFFERED": "1"}
    import torch

    torch.set_num_threads(args.threads)

    weights = choose_weights(args.weights)
    print(f"stfm demo: model {weights.label}; ROS_DOMAIN_ID={args.domain_id}, discovery on localhost only")
    teacher = weights.mode == "teacher"

    bag = out / "sample_bag"
    print(f"[1/4] rendering the sample bag {bag}: {args.frames} stereo RGB-D frames, {args.size[0]}x{args.size[1]}, "
          f"{args.fps:g} fps", flush=True)
    render_bag(bag, frames=args.frames, size=args.size, fps=args.fps, seed=args.seed, overwrite=True)
    first_ns, period_s = START_S * 1_000_000_000, 1.0 / args.fps
    topics = Topics(image0=SAMPLE.image[0], image1=SAMPLE.image[1], camera_info0=SAMPLE.camera_info[0],
                    camera_info1=SAMPLE.camera_info[1], depth0=SAMPLE.depth[0] if teacher else None,
                    depth1=SAMPLE.depth[1] if teacher else None, gt_pose0=SAMPLE.gt_pose[0],
                    gt_pose1=SAMPLE.gt_pose[1])
    inputs = {role: topic for role, (topic, _) in topics.roles().items() if not role.startswith("gt_")}
    gt = read_ground_truth(bag, topics, tolerance_ns=1_000_000)
    # rcl cannot parse an empty override ("weights:="): the embedded weights are the node's default anyway
    weights_param = ["-p", f"weights:={weights.weights}"] if weights.weights else []
    params = ["-p", f"mode:={weights.mode}", *weights_param, "-p", "qos:=reliable", "-p", f"threads:={args.threads}",
              *(a for name, value in args.param for a in ("-p", f"{name}:={value}"))]
    remaps = [arg for role, topic in inputs.items() for arg in ("-r", f"{role}:={topic}")]

    print(f"[2/4] live: {NODE_NAME} and a bag player in their own processes, over DDS", flush=True)
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    recorder = output_recorder(context)
    node = player = None
    try:
        # qos reliable: the player offers reliable like `ros2 bag play`; no pair lost in transport
        node = ChildProcess(NODE_NAME, console_script(NODE_NAME, "stfm_ros.matcher_node")
                            + ["--ros-args", *params, *remaps], logs / "node.log", child_env)
        # Started paused, together with the node: it starts once the node spins with its model
        # loaded (the first /diagnostics), so that no pair waits in DDS queues during the load.
        topic_args = [a for t in inputs.values() for a in ("--topic", t)]
        player = ChildProcess("player", [sys.executable, "-m", "stfm_ros.demo", "play", str(bag), "--start-paused",
                                         "--rate", str(args.rate), *topic_args], logs / "player.log", child_env)
        try:
            recorder.wait(lambda: recorder.diagnostics, "the node's first /diagnostics", args.timeout)
        except PeerTimeout:
            print(f"demo: {NODE_NAME} did not come up within {args.timeout:.0f} s; its log:\n{node.log_tail()}")
            return 1
        if recorder.diagnostics.get("model", "").startswith("none"):
            print(f"demo: {NODE_NAME} has no model: {recorder.diagnostics['model']}")
            return 1
        player_started = time.monotonic()
        player.send_line()
        playback_s = (args.frames - 1) * period_s / args.rate
        if player.wait(timeout=playback_s + args.timeout) != 0:
            print(f"demo: the player failed; its log:\n{player.log_tail()}")
            return 1
        last_ns = first_ns + int(round((args.frames - 1) * period_s * 1e9))
        matches, poses = recorder.outputs["matches"], recorder.outputs["relative_pose"]
        try:
            recorder.wait(lambda: last_ns in matches, "the matches of the last pair", args.timeout)
        except PeerTimeout:
            print(f"demo: no matches for the last pair within {args.timeout:.0f} s; node log:\n{node.log_tail()}")
            return 1
        live_s = time.monotonic() - player_started
        try:
            diagnostics = recorder.fresh_diagnostics(timeout=5.0)
        except PeerTimeout:
            diagnostics = recorder.diagnostics or {}
        node_outputs = (dict(matches), dict(poses))
    finally:
        for process in (player, node):
            if process is not None:
                process.stop()
        recorder.close()
        context.try_shutdown()

    live = outcomes(*node_outputs, gt)
    print_outcomes(live, first_ns, period_s)
    dropped = diagnostics.get("dropped_total", "?")
    print(f"    node: {len(live)} of {args.frames} pairs published in {live_s:.1f} s "
          f"({dropped} dropped while busy; latest-only), {len(node_outputs[1])} with a pose")
    has_gt = [(o.err_R_deg, o.err_t_deg) for o in live if not np.isnan(o.err_R_deg)]
    if has_gt:
        print("    node " + PoseAccuracy.from_errors(has_gt).line())

    print("[3/4] offline: the same bag through stfm-replay (no DDS)", flush=True)
    replayed_bag = out / "replayed_bag"
    replay_argv = [
        str(bag), str(replayed_bag), "--overwrite", "--quiet", "--mode", weights.mode, "--threads", str(args.threads),
        *(["--weights", weights.weights] if weights.weights else []),
        *(a for name, value in args.param for a in ("-p", f"{name}={value}")),
        *(a for role, topic in inputs.items() for a in (f"--{role.replace('_', '-')}", topic)),
        "--gt-pose0", SAMPLE.gt_pose[0], "--gt-pose1", SAMPLE.gt_pose[1]]
    print("    $ stfm-replay " + " ".join(replay_argv), flush=True)
    # In this process (torch is loaded already, with the node's thread count): what the command runs.
    code = replay_main(replay_argv)
    if code != 0:
        print(f"demo: stfm-replay failed with exit code {code}")
        return 1
    replay_outputs = read_outputs(replayed_bag)
    offline = outcomes(*replay_outputs, gt)

    print("[4/4] live vs offline", flush=True)
    agreement = compare_outputs(node_outputs, replay_outputs)
    skipped = len(replay_outputs[0]) - agreement.compared
    print(f"    {agreement.identical_matches} of {agreement.compared} matches messages and {agreement.identical_poses} "
          f"of {agreement.poses_compared} relative_pose messages the node published are byte-identical to the "
          f"replay's" + (f" (the replay matched {skipped} more: pairs the busy node dropped)" if skipped else ""))
    for line in agreement.differences[:10]:
        print(f"    DIFFERENT: {line}")
    if agreement.missing_in_replay:
        print(f"    MISSING in the replay: {len(agreement.missing_in_replay)} stamps")
    print("    the two agree" if agreement.agree else "    THE TWO DISAGREE")

    pictures = []
    if live:
        shown = live[len(live) // 2]
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import PointCloud2

        from .conversions import pointcloud2_to_structured

        view = read_pair_view(bag, shown.stamp_ns, gt)
        if view is not None:
            matches = pointcloud2_to_structured(deserialize_message(node_outputs[0][shown.stamp_ns], PointCloud2))
            frame = int(round((shown.stamp_ns - first_ns) * 1e-9 / period_s))
            draw_matches(out / "matches.png", view, matches,
                         f"matcher_node, stereo pair {frame} of the sample bag ({weights.label})")
            pictures.append(out / "matches.png")
    draw_pairs(out / "pairs.png", period_s, first_ns, live, offline)
    pictures.append(out / "pairs.png")
    print(f"wrote {', '.join(map(str, pictures))}; logs in {logs}; total {time.monotonic() - started:.0f} s")
    return 0 if agreement.agree else 1


def _size(text: str) -> tuple[int, int]:
    from .bag_render import _size as parse

    return parse(text)


def _param(text: str) -> tuple[str, str]:
    from .replay import REPLAY_PARAMETERS

    name, sep, value = text.replace(":=", "=", 1).partition("=")
    if not sep or name not in REPLAY_PARAMETERS:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with NAME one of {', '.join(REPLAY_PARAMETERS)}")
    return name, value


def main(argv: Optional[list[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["play"]:
        player = argparse.ArgumentParser(prog="python -m stfm_ros.demo play",
                                         description="Publish topics of a bag over DDS at the recorded rate.")
        player.add_argument("bag", type=Path)
        player.add_argument("--topic", action="append", required=True, help="a topic to publish (repeatable)")
        player.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1)")
        player.add_argument("--wait", type=float, default=60.0, help="seconds to wait for subscribers")
        player.add_argument("--start-paused", action="store_true", help="start playback on a line on stdin")
        a = player.parse_args(argv[1:])
        return play(a.bag, a.topic, a.rate, a.wait, a.start_paused)
    parser = argparse.ArgumentParser(prog="python -m stfm_ros.demo", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    parser.add_argument("--frames", type=int, default=20, help="stereo frames in the sample bag (default 20)")
    parser.add_argument("--size", type=_size, default=(640, 480), metavar="WxH",
                        help="image size (default 640x480: matched at its own size, the default max_pixels)")
    parser.add_argument("--fps", type=float, default=2.0,
                        help="frame rate of the sample bag (default 2: a CPU keeps up; faster input is dropped)")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1: recorded rate)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed of the sample bag")
    parser.add_argument("--weights", help="a checkpoint or matcher name (e.g. sift) instead of the embedded student")
    parser.add_argument("-p", "--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                        help="a matcher parameter for both node and replay (e.g. match_threshold=0.3)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of node and replay (default 1)")
    parser.add_argument("--domain-id", type=int, default=default_domain_id(), help="ROS_DOMAIN_ID (default 101..200)")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for each step")
    return run_demo(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
