"""Shared test fixtures: an isolated ROS 2 domain, an rclpy context, tiny checkpoints, node processes."""

from __future__ import annotations

import os
import signal
import subprocess
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np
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


@dataclass
class RenderedPair:
    """Two views of a textured room corner. image: (H, W, 3) uint8 RGB; depth: (H, W) float32 m;
    K: (3, 3); T_0to1: (4, 4) with X1 = R X0 + t (the project's convention)."""

    image0: np.ndarray
    image1: np.ndarray
    depth0: np.ndarray
    depth1: np.ndarray
    K: np.ndarray
    T_0to1: np.ndarray


# Planes n . X = d in camera-0 coordinates (x right, y down, z forward): back wall, floor,
# ceiling, side walls. Several orientations and depths keep the essential matrix well posed.
_PLANES = ((2, 4.0), (1, 1.0), (1, -1.2), (0, -1.8), (0, 1.8))


def render_pair(width: int = 320, height: int = 240, seed: int = 0) -> RenderedPair:
    """Ray-cast both views of the room; each wall carries its own multi-scale noise texture."""
    rng = np.random.default_rng(seed)
    textures = []
    for _ in _PLANES:
        texture = sum(cv2.resize(rng.random((cells, cells, 3)), (512, 512), interpolation=cv2.INTER_CUBIC) / cells ** 0.5
                      for cells in (8, 32, 128, 512))
        texture -= texture.min()
        textures.append((255 * texture / texture.max()).astype(np.float32))
    K = np.array([[0.8 * width, 0, (width - 1) / 2], [0, 0.8 * width, (height - 1) / 2], [0, 0, 1]])
    yaw, pitch = np.deg2rad(8.0), np.deg2rad(3.0)
    Ry = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(pitch), -np.sin(pitch)], [0, np.sin(pitch), np.cos(pitch)]])
    T_0to1 = np.eye(4)
    T_0to1[:3, :3], T_0to1[:3, 3] = Ry @ Rx, [-0.3, 0.03, 0.05]

    def view(T_cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u, v = np.meshgrid(np.arange(width), np.arange(height))
        rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1
        R, t = T_cam_from_world[:3, :3], T_cam_from_world[:3, 3]
        origin, rays = -R.T @ t, rays_cam @ R  # world-frame ray directions (R^T r for each r)
        depth = np.full((height, width), np.inf)
        image = np.zeros((height, width, 3), np.float32)
        for (axis, d), texture in zip(_PLANES, textures):
            with np.errstate(divide="ignore", invalid="ignore"):
                s = (d - origin[axis]) / rays[..., axis]
            hit = (s > 0) & (s < depth)
            point = origin + rays * s[..., None]
            uv = np.delete(point, axis, axis=-1) * 120.0 % 512  # 120 texels a metre, tiled
            colour = cv2.remap(texture, uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32),
                               cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            depth = np.where(hit, s, depth)
            image[hit] = colour[hit]
        return image.clip(0, 255).astype(np.uint8), depth.astype(np.float32)

    image0, depth0 = view(np.eye(4))
    image1, depth1 = view(T_0to1)
    return RenderedPair(image0, image1, depth0, depth1, K, T_0to1)


@pytest.fixture(scope="session")
def rendered_pair() -> RenderedPair:
    """The room corner at 320x240 with a known pose."""
    return render_pair(320, 240)
