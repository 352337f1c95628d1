"""The package as ROS sees it: `colcon build`, then `ros2 run stfm_ros matcher_node` resolution and start.

ros2cli has no wheel, so the resolution is done as ros2run does it (ros2pkg.api.get_executable_paths):
ament_index_python.get_package_prefix(pkg), then the one executable file named <exe> under
<prefix>/lib/<pkg>.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
import yaml
from ament_index_python.packages import get_package_prefix, get_package_share_directory
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor

from stfm_ros.messages import diagnostic_values
from stfm_ros.parameters import PARAMETERS

REPO = Path(__file__).resolve().parents[1]
EXECUTABLES = ("matcher_node", "stfm", "stfm-replay")


@pytest.fixture(scope="module")
def install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`colcon build` of the repository into a temporary build/install base (colcon is pinned in
    requirements-test.txt, so it is there or the environment is broken)."""
    base = tmp_path_factory.mktemp("colcon")
    colcon = Path(sys.executable).with_name("colcon")
    result = subprocess.run(
        [str(colcon), "--log-base", str(base / "log"), "build", "--base-paths", str(REPO),
         "--build-base", str(base / "build"), "--install-base", str(base / "install")],
        cwd=base, capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    return base / "install"


def ros2_run_resolve(package: str, executable: str) -> Path:
    """What `ros2 run <package> <executable>` would execute."""
    prefix = get_package_prefix(package)  # PackageNotFoundError unless on AMENT_PREFIX_PATH
    found = []
    for root, dirs, files in os.walk(os.path.join(prefix, "lib", package)):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        found += [Path(root, f) for f in sorted(files) if f == executable and os.access(Path(root, f), os.X_OK)]
    assert len(found) == 1, f"ros2 run would find {len(found)} executables named {executable}: {found}"
    return found[0]


@pytest.fixture
def sourced(install: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """The environment `source install/setup.bash` gives (its ament_prefix_path and pythonpath hooks)."""
    site_packages = next((install / "stfm_ros" / "lib").glob("python3*/site-packages"))
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(install / "stfm_ros"))
    monkeypatch.setenv("PYTHONPATH", str(site_packages))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # not setup.bash's doing: two shared cores
    return dict(os.environ)


def test_colcon_installs_executables_and_share_files(install: Path, sourced: dict[str, str]):
    prefix = Path(get_package_prefix("stfm_ros"))
    assert prefix == install / "stfm_ros"
    for name in EXECUTABLES:
        assert ros2_run_resolve("stfm_ros", name) == prefix / "lib" / "stfm_ros" / name
    share = Path(get_package_share_directory("stfm_ros"))
    for relative in ("package.xml", "config/matcher.yaml", "launch/matcher.launch.py"):
        assert (share / relative).is_file(), relative
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "stfm_ros").is_file()


def test_ros2_run_starts_matcher_node_and_it_stops_cleanly(
    sourced: dict[str, str], spawn, rclpy_context, lite_checkpoint: Path, tmp_path: Path
):
    executable = ros2_run_resolve("stfm_ros", "matcher_node")
    usage = subprocess.run([str(executable), "--help"], env=sourced, cwd=tmp_path, capture_output=True,
                           text=True, timeout=120)
    assert usage.returncode == 0 and "match_threshold" in usage.stdout, usage.stdout + usage.stderr

    params = Path(get_package_share_directory("stfm_ros")) / "config" / "matcher.yaml"
    namespace = f"/stfm_pkg_test_{os.getpid()}"
    listener = rclpy.create_node("stfm_pkg_listener", context=rclpy_context)
    statuses: list[dict[str, str]] = []

    def on_diagnostics(msg: DiagnosticArray) -> None:
        values = diagnostic_values(msg, f"{namespace}/matcher_node: matching")
        if values is not None:
            statuses.append(values)

    listener.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(listener)
    for sig in (signal.SIGINT, signal.SIGTERM):  # Ctrl-C and `kill` / launch shutdown
        process = spawn([str(executable), "--ros-args", "--params-file", str(params),
                         "-p", f"weights:={lite_checkpoint}", "-r", f"__ns:={namespace}"],
                        env=sourced, cwd=tmp_path)
        statuses.clear()
        deadline = time.monotonic() + 60
        while not statuses and time.monotonic() < deadline and process.alive():
            executor.spin_once(timeout_sec=0.2)
        assert statuses, f"no /diagnostics from the installed node; log:\n{process.log()}"
        assert "lite_student.pt" in statuses[-1]["model"]
        process.popen.send_signal(sig)
        assert process.popen.wait(timeout=30) == 0, process.log()
    executor.shutdown()
    listener.destroy_node()


def test_bad_parameter_at_start_exits_with_a_message():
    result = subprocess.run([sys.executable, "-m", "stfm_ros.matcher_node", "--ros-args", "-p", "mode:=stereo"],
                            cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "mode must be one of student, teacher" in result.stderr


@pytest.mark.parametrize("ros_args, words", [
    # the README's own example, with its literal "..."
    (["-r", "image0:=/left/image_raw", "-r", "image1:=/right/image_raw", "..."], "unknown ROS argument '...'"),
    (["-p", "match_threshold=0.5"], "'match_threshold=0.5': a parameter is written NAME:=VALUE"),
    (["-p", "match_treshold:=0.5"], "has no parameter 'match_treshold'"),  # a typo would be ignored by ROS
    (["-p"], "-p needs a value"),
    (["--params-file", "no/such/params.yaml"], "no such file"),
    (["-r", "image0:=..."], "Couldn't parse remap rule: '-r image0:=...'"),  # rcl's own reason
    (["--log-level", "loud"], "Couldn't parse log level"),
])
def test_malformed_ros_arguments_give_the_reason_and_the_usage(ros_args, words):
    result = subprocess.run([sys.executable, "-m", "stfm_ros.matcher_node", "--ros-args", *ros_args],
                            cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert words in result.stderr and "usage: matcher_node" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr, result.stderr


def test_config_file_holds_the_declared_defaults():
    with open(REPO / "config" / "matcher.yaml") as f:
        values = yaml.safe_load(f)["/**"]["ros__parameters"]
    assert values == {spec.name: spec.default for spec in PARAMETERS}
