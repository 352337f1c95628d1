"""rosbag2 input and output of the replay: opening and reading a bag (the topics of each role
checked up front), the output bag (the node's topics with its QoS, input copies), written under a
staging name and moved into place only when complete, and CDR canonicalisation (zeroed padding),
which makes rclpy-serialised messages comparable byte for byte.

Every failure here is a ReplayError (exit code 2 in ``stfm-replay``) with one message
saying what is wrong, never a traceback: a missing or unreadable bag, a missing topic, an output
location that cannot be written (missing, read-only, full disk).
"""

from __future__ import annotations

import errno
import shutil
import sqlite3
import tempfile
from collections import Counter
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Sequence

from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection, Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_typestore

from stfm_core.errors import StfmError


class ReplayError(StfmError):
    """Input the replay cannot work with (a bag, a topic, an output path, a setting); exit code 2."""


# Typestores for bags without embedded message definitions (Humble's sqlite3 bags); the output
# bag is written with Jazzy definitions (metadata version 9, what Jazzy's `ros2 bag play` reads).
DISTROS = {"humble": Stores.ROS2_HUMBLE, "iron": Stores.ROS2_IRON, "jazzy": Stores.ROS2_JAZZY}

OUTPUT_TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

OUTPUT_BAG_VERSION = 9

STORAGES = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
# The node's publishers: reliable, volatile, keep last 10 (node_base.OUTPUT_QOS).
_NO_TIME = QosTime(sec=0, nsec=0)

OUTPUT_QOS = Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE, _NO_TIME, _NO_TIME,
                 QosLiveliness.AUTOMATIC, _NO_TIME, False)

IMAGE = "sensor_msgs/msg/Image"

CAMERA_INFO = "sensor_msgs/msg/CameraInfo"

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"

TF_MESSAGE = "tf2_msgs/msg/TFMessage"

TF_TOPICS = ("/tf", "/tf_static")


# ------------------------------------------------------------------------------------------- input


@dataclass(frozen=True)
class Topics:
    """Input topic of each role (None: not read). Pairs: image0 ... depth1; the front end: image,
    camera_info, depth (its ground truth is camera 0's: gt_pose0 or one frame in gt_tf).
    gt_tf: the frames of camera 0 (and camera 1) in /tf."""

    image0: Optional[str] = None
    image1: Optional[str] = None
    camera_info0: Optional[str] = None
    camera_info1: Optional[str] = None
    depth0: Optional[str] = None
    depth1: Optional[str] = None
    gt_pose0: Optional[str] = None
    gt_pose1: Optional[str] = None
    gt_tf: Optional[tuple[str, ...]] = None
    image: Optional[str] = None
    camera_info: Optional[str] = None
    depth: Optional[str] = None

    def roles(self) -> dict[str, tuple[str, str]]:
        """role -> (topic, expected message type) of every topic given."""
        expected = {"image0": IMAGE, "image1": IMAGE, "depth0": IMAGE, "depth1": IMAGE,
                    "camera_info0": CAMERA_INFO, "camera_info1": CAMERA_INFO,
                    "gt_pose0": POSE_STAMPED, "gt_pose1": POSE_STAMPED,
                    "image": IMAGE, "camera_info": CAMERA_INFO, "depth": IMAGE}
        return {role: (getattr(self, role), msgtype) for role, msgtype in expected.items()
                if getattr(self, role) is not None}


def open_bag(path: Path, distro: str = "jazzy") -> AnyReader:
    """An open AnyReader on a rosbag2 bag (directory, .db3 or .mcap); raises ReplayError."""
    if not path.exists():
        raise ReplayError(f"input bag not found: {path}")
    try:
        reader = AnyReader([path], default_typestore=get_typestore(DISTROS[distro]))
        reader.open()
    except Exception as exc:  # rosbags raises several types for unreadable files; all mean the same here
        raise ReplayError(f"cannot read {path} as a rosbag2 bag (unreadable, truncated or not a bag): {exc}") from exc
    return reader


def bag_storage(path: Path) -> str:
    """'mcap' or 'sqlite3': the storage of an existing bag (directory or file)."""
    names = [path.name] if path.is_file() else [p.name for p in path.iterdir()]
    return "mcap" if any(".mcap" in name for name in names) else "sqlite3"


def select_connections(reader: AnyReader, topics: Topics, ground_truth_only: bool = False) -> dict[int, str]:
    """connection id -> role for every requested topic (or only the ground-truth ones); raises
    ReplayError naming what is missing or of the wrong type."""
    by_topic: dict[str, list[Connection]] = {}
    for conn in reader.connections:
        by_topic.setdefault(conn.topic, []).append(conn)

    def available() -> str:
        return ", ".join(f"{t} ({c[0].msgtype})" for t, c in sorted(by_topic.items())) or "no topics at all"

    roles: dict[int, str] = {}
    wanted = {role: v for role, v in topics.roles().items() if role.startswith("gt_") or not ground_truth_only}
    seen: dict[str, str] = {}
    for role, (topic, msgtype) in wanted.items():
        if topic in seen:
            raise ReplayError(f"topic {topic} is given for both {role_flag(seen[topic])} and {role_flag(role)}"
                              + ("; for consecutive frames of one camera use --sequence" if "image" in role else ""))
        seen[topic] = role
        conns = by_topic.get(topic)
        if not conns:
            raise ReplayError(f"topic {topic} ({role_flag(role)}) is not in the bag; it has: {available()}")
        for conn in conns:
            if conn.msgtype != msgtype:
                raise ReplayError(f"topic {topic} ({role_flag(role)}) carries {conn.msgtype}, expected {msgtype}")
            roles[conn.id] = role
    if topics.gt_tf is not None:
        tf_conns = [c for t in TF_TOPICS for c in by_topic.get(t, [])]
        if not any(c.topic == "/tf" for c in tf_conns):
            raise ReplayError(f"--gt-tf needs a /tf topic, the bag has: {available()}")
        for conn in tf_conns:
            if conn.msgtype != TF_MESSAGE:
                raise ReplayError(f"topic {conn.topic} carries {conn.msgtype}, expected {TF_MESSAGE}")
            roles[conn.id] = "tf_static" if conn.topic == "/tf_static" else "tf"
    return roles


def role_flag(role: str) -> str:
    return "--" + role.replace("_", "-")


def read_messages(reader: AnyReader, connection_ids: Sequence[int]) -> Iterator[tuple[Connection, int, bytes]]:
    """(connection, receive time ns, CDR bytes) in receive order; a read failure (a bag corrupt in
    the middle) raises ReplayError."""
    conns = [c for c in reader.connections if c.id in connection_ids]
    messages = reader.messages(connections=conns)
    count = 0
    while True:
        try:
            item = next(messages)
        except StopIteration:
            return
        except Exception as exc:
            raise ReplayError(f"the bag cannot be read past message {count} (corrupt or truncated): {exc}") from exc
        count += 1
        yield item


# ------------------------------------------------------------------------------------------ output


def check_output_path(out_bag: Path, overwrite: bool, in_bag: Optional[Path] = None) -> None:
    """Raise ReplayError unless OUT_BAG may be written: it must not exist (or, with overwrite, be
    a rosbag2 directory, which is then replaced), and must not be or hold the input bag."""
    if in_bag is not None:
        out, inp = out_bag.resolve(), in_bag.resolve()
        if out == inp or out in inp.parents:
            raise ReplayError(f"output {out_bag} would replace the input bag {in_bag}")
    if not out_bag.exists() and not out_bag.is_symlink():
        return
    if not overwrite:
        raise ReplayError(f"output {out_bag} exists already; pass --overwrite to replace it")
    if not out_bag.is_dir() or not (out_bag / "metadata.yaml").is_file():
        raise ReplayError(f"output {out_bag} exists and is not a rosbag2 directory (no metadata.yaml); "
                          "refusing to replace it even with --overwrite")


def _write_failure(out_bag: Path, exc: BaseException) -> ReplayError:
    """The ReplayError for an OSError or sqlite3 error met while creating or writing ``out_bag``."""
    if isinstance(exc, OSError):
        full = exc.errno in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)
        reason = "no space left (disk full or file size limit)" if full else (exc.strerror or str(exc))
        reason += f" ({exc.filename})" if exc.filename else ""
    elif isinstance(exc, sqlite3.Error) and getattr(exc, "sqlite_errorname", "") == "SQLITE_FULL":
        reason = "no space left (disk full)"
    elif isinstance(exc, sqlite3.Error) and getattr(exc, "sqlite_errorname", "").startswith("SQLITE_IOERR"):
        # sqlite does not pass errno on; a file size limit (EFBIG) lands here too
        reason = f"the sqlite3 storage failed to write ({exc}: disk full, file size limit or a failing device)"
    else:
        reason = str(exc)
    return ReplayError(f"cannot write {out_bag}: {reason}; nothing was written")


@contextmanager
def write_errors(out_bag: Path) -> Iterator[None]:
    """Turn the OSError / sqlite3.Error / rosbags WriterError of a failed write of ``out_bag``
    (read-only or full file system, file size limit) into a ReplayError saying so."""
    try:
        yield
    except (OSError, sqlite3.Error, WriterError) as exc:
        raise _write_failure(out_bag, exc) from exc


@contextmanager
def atomic_output(out_bag: Path) -> Iterator[Path]:
    """Yield a path to write a bag to, in a hidden staging folder next to ``out_bag`` (its missing
    parent folders are created); when the block completes the bag is renamed to ``out_bag``
    (replacing an existing one), otherwise the staging folder and the parents it created are
    removed and ``out_bag`` is untouched. Entering it checks that the location can be written
    (ReplayError otherwise), so callers enter it before slow work such as loading a model."""
    parent = out_bag.absolute().parent
    created = [folder for folder in (parent, *parent.parents) if not folder.exists()]  # deepest first
    with write_errors(out_bag):
        try:
            parent.mkdir(parents=True, exist_ok=True)
            staging = Path(tempfile.mkdtemp(prefix=f".{out_bag.name}.partial-", dir=parent))
        except BaseException:
            _remove_empty(created)
            raise
    done = False
    try:
        written = staging / out_bag.name  # same name inside: the bag's file names stay right
        yield written
        replaced = staging / "replaced"
        with write_errors(out_bag):
            if out_bag.exists():
                out_bag.rename(replaced)
            try:
                written.rename(out_bag)
            except BaseException:
                if replaced.exists():
                    replaced.rename(out_bag)
                raise
        done = True
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        if not done:
            _remove_empty(created)


def _remove_empty(folders: Sequence[Path]) -> None:
    """Remove ``folders`` (deepest first) where they are empty."""
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:
            return


def canonical_cdr(raw: bytes, msgtype: str) -> bytes:
    """CDR bytes with zeroed alignment padding: rclpy's serialize_message (Fast-CDR) leaves the
    padding bytes uninitialised (osrf/ros2_serial_example#53), so two serialisations of one
    message differ there. A round trip through rosbags' Jazzy typestore, which zeroes them, makes
    equal messages equal bytes; every value byte stays as rclpy wrote it."""
    return bytes(OUTPUT_TYPESTORE.serialize_cdr(OUTPUT_TYPESTORE.deserialize_cdr(raw, msgtype), msgtype))


class OutputBag:
    """The output topics of a bag being written: the node's messages of one mode (``outputs``:
    PAIR_OUTPUTS or FRONTEND_OUTPUTS, name -> type; canonical CDR, see canonical_cdr), and copies
    of input messages (as recorded, with their QoS) on demand. A failed write raises ReplayError
    (see write_errors); use it through open_output_bag."""

    def __init__(self, writer: Writer, namespace: str, input_typestore: Any, outputs: Mapping[str, str],
                 out_bag: Path) -> None:
        ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
        self._writer = writer
        self._input_typestore = input_typestore
        self._out_bag = out_bag
        with write_errors(out_bag):
            self._outputs = {name: writer.add_connection(f"{ns}/{name}", msgtype, typestore=OUTPUT_TYPESTORE,
                                                         offered_qos_profiles=[OUTPUT_QOS])
                             for name, msgtype in outputs.items()}
        self._copies: dict[int, Connection] = {}
        self.counts: Counter[str] = Counter()

    def write(self, name: str, timestamp_ns: int, msg: Any) -> None:
        """An rclpy message of output ``name``, serialised by rclpy as the node's publisher does."""
        conn = self._outputs[name]
        self._write(conn, timestamp_ns, canonical_cdr(serialize_message(msg), conn.msgtype))

    def copy(self, conn: Connection, timestamp_ns: int, raw: bytes) -> None:
        out = self._copies.get(conn.id)
        if out is None:
            qos = list(getattr(conn.ext, "offered_qos_profiles", []) or [])
            with write_errors(self._out_bag):
                out = self._writer.add_connection(conn.topic, conn.msgtype, typestore=self._input_typestore,
                                                  offered_qos_profiles=qos)
            self._copies[conn.id] = out
        self._write(out, timestamp_ns, raw)

    def _write(self, conn: Connection, timestamp_ns: int, data: bytes) -> None:
        with write_errors(self._out_bag):
            self._writer.write(conn, timestamp_ns, data)
        self.counts[conn.topic] += 1


@contextmanager
def open_output_bag(path: Path, storage: str, out_bag: Path, namespace: str = "/", input_typestore: Any = None,
                    outputs: Mapping[str, str] = {}) -> Iterator[OutputBag]:
    """An OutputBag writing a new bag at ``path`` (a staging path of atomic_output) in ``storage``
    ("sqlite3", "mcap"); write failures raise ReplayError naming ``out_bag``, the bag's final name."""
    writer = Writer(path, version=OUTPUT_BAG_VERSION, storage_plugin=STORAGES[storage])
    with write_errors(out_bag):
        writer.open()
    try:
        yield OutputBag(writer, namespace, input_typestore, outputs, out_bag)
    except BaseException:
        with suppress(Exception):  # the first failure is the one to report; the bag is discarded anyway
            writer.close()
        raise
    with write_errors(out_bag):
        writer.close()
