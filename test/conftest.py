"""Shared test fixtures: an isolated ROS 2 domain, an rclpy context, tiny checkpoints, processes, a
rendered pair with known pose."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import pytest

REPO = Path(__file__).resolve().parents[1]

# One DDS domain per test session, discovery on this host only, so that concurrent sessions and
# other ROS traffic never meet ours. Set before anything initialises rclpy; child processes inherit it.
os.environ["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 100)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; it would override the range


@pytest.fixture(scope="session")
def rclpy_context() -> Iterator[object]:
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    yield context
    context.try_shutdown()


def _save_untrained(path: Path, **overrides: object) -> Path:
    import torch

    from stfm_core import Matcher

    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "random weights" is the point here
        model = Matcher("lite", **overrides).model
    torch.save(model.state_dict(), path)  # a plain state dict, as kornia saves them
    return path


@pytest.fixture(scope="session")
def lite_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained lite student (RGB) checkpoint: real loading path, meaningless matches."""
    return _save_untrained(tmp_path_factory.mktemp("weights") / "lite_student.pt")


@pytest.fixture(scope="session")
def lite_teacher_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained lite RGB-D teacher checkpoint (4 input channels)."""
    return _save_untrained(tmp_path_factory.mktemp("weights") / "lite_teacher.pt", in_channels=4)


class Process:
    """A child process with its output in a log file; stop() sends SIGINT, then SIGKILL."""

    def __init__(self, argv: list[str], log_path: Path, **popen_kwargs: object) -> None:
        self.argv = argv
        self.log_path = log_path
        with open(log_path, "wb") as log:
            popen_kwargs.setdefault("cwd", REPO)
            self.popen = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, **popen_kwargs)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self, timeout: float = 15.0) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
            try:
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        return self.popen.returncode


@pytest.fixture(scope="module")
def spawn(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Callable[..., Process]]:
    """spawn(argv, **popen_kwargs) -> Process (by default run from the repo root), stopped at module teardown."""
    logs = tmp_path_factory.mktemp("processes")
    processes: list[Process] = []

    def start(argv: list[str], **popen_kwargs: object) -> Process:
        processes.append(Process(argv, logs / f"process{len(processes)}.log", **popen_kwargs))
        return processes[-1]

    yield start
    for process in processes:
        process.stop()


@pytest.fixture(scope="session")
def rendered_pair():
    """The first held-out synthetic RGB-D pair (320x240), known pose: 29.8 deg of rotation, 0.22 m of
    baseline. Validation seeds are never used for training."""
    from stfm_core.data.synthetic import VALIDATION_SEEDS, SyntheticScenes

    return SyntheticScenes(size=(320, 240)).render_pair(VALIDATION_SEEDS[0])


@dataclass(frozen=True)
class PoseBounds:
    """The stated accuracy of the embedded student on ``rendered_pair`` (degrees)."""

    rotation_deg: float
    translation_direction_deg: float


@pytest.fixture(scope="session")
def stated_pose_error() -> PoseBounds:
    # rendered_pair rotates 29.8 deg, so the identity would be 29.8 deg off. The embedded lite_xfeat
    # student (5400 CPU training steps, see stfm_core/weights/MODEL_CARD.md) measures 1.5 deg / 12.7 deg
    # on it through the pipeline (the stage-5 student before it: 0.45 / 5.0; the 3000-step one: 1.2 /
    # 10.0): one pair, so these move by degrees between weights of equal validation; the bounds leave margin
    # for thread-count and BLAS differences, and still fail random matches. (Across the first six
    # held-out pairs the previous student's rotation error was 0.3-8.8 deg.)
    return PoseBounds(rotation_deg=5.0, translation_direction_deg=20.0)


@pytest.fixture(scope="session")
def embedded_student():
    """The embedded student Matcher; the test is skipped only while its weights do not exist."""
    from stfm_core import Matcher
    from stfm_core.errors import MissingWeightsError

    try:
        return Matcher.from_pretrained()
    except MissingWeightsError as exc:
        pytest.skip(f"embedded student weights not trained yet: {exc}")


@contextlib.contextmanager
def matcher_node_process(spawn: Callable[..., "Process"], namespace: str, params: Sequence[str],
                         peer: Any, ready: Callable[[], Any]) -> Iterator["Process"]:
    """matcher_node in its own process under `namespace`, with `peer` (a DDS peer with close()) talking to
    it: waits for `ready()` (raises AssertionError on timeout, which then carries the node's log), and
    on leaving closes the peer and checks that the node stopped cleanly on SIGINT."""
    argv = [sys.executable, "-m", "stfm_ros.matcher_node", "--ros-args", "-r", f"__ns:={namespace}", *params]
    process = spawn(argv, env={**os.environ, "OMP_NUM_THREADS": "1"})  # nodes and tests share 2 cores
    try:
        try:
            ready()
        except AssertionError as exc:
            raise AssertionError(f"{exc}; the node's log:\n{process.log()}") from None
        yield process
    finally:
        peer.close()
    assert process.stop() == 0, process.log()
