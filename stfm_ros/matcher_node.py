"""`matcher_node`: the executable. Its ``mode`` parameter picks the node class:

    student / teacher -> pair_node.PairNode      (matches + relative pose between two streams)
    frontend          -> frontend_node.FrontEndNode (a SLAM front end on one camera, + /tf)

Both share node_base.MatcherNodeBase (parameters, model loading, latest-only worker,
/diagnostics); pairing.py forms their inputs, messages.py has the topic contract and
parameters.py the parameters. The node never dies on a bad message: each problem is counted
(``problem.<kind>`` on /diagnostics) and logged once per kind, then at most every 10 s. A bad
argument or parameter value at start is said in one line with the usage, exit code 2.

Run:  ros2 run stfm_ros matcher_node --ros-args --params-file config/matcher.yaml
 or:  matcher_node --ros-args -p weights:=/path/to/checkpoint.pt   (pip-only venv)
      matcher_node --ros-args -p mode:=frontend -p weights:=sift -r image:=/camera/image_rect \
          -r camera_info:=/camera/camera_info
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional, Sequence

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.utilities import remove_ros_args

from stfm_core.errors import InputError

from .frontend_node import FrontEndNode
from .node_base import NODE_NAME, MatcherNodeBase
from .pair_node import PairNode
from .parameters import SPECS, help_text

RCLError = rclpy_implementation.RCLError
UnknownROSArgsError = rclpy_implementation.UnknownROSArgsError
RCLInvalidROSArgsError = rclpy_implementation.RCLInvalidROSArgsError
EXIT_BAD_ARGUMENTS = 2

# rcl's ROS arguments (rcl/src/rcl/arguments.c): flags that take a value, and flags alone.
_ROS_FLAGS_WITH_VALUE = {"-r", "--remap", "-p", "--param", "--params-file", "-e", "--enclave", "--log-level",
                         "--log-file-name", "--log-config-file"}
_ROS_FLAGS = {f"--{on}-{what}-logs" for on in ("enable", "disable") for what in ("rosout", "stdout", "external-lib")}
_PARAMETERS_ROS_DECLARES = ("use_sim_time", "start_type_description_service")


def _parser() -> argparse.ArgumentParser:
    return argparse.ArgumentParser(
        prog=NODE_NAME,
        usage=f"{NODE_NAME} [-h] [--ros-args (-p NAME:=VALUE | --params-file FILE | -r FROM:=TO) ...]",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Dense feature matching (3DG-STFM) between two image streams, or a SLAM front end on one.",
        epilog="topics: subscribes image0, image1, camera_info0, camera_info1 (+ depth0, depth1 in teacher\n"
               "mode); publishes matches, relative_pose, debug_image, /diagnostics.\n"
               "mode frontend: subscribes image, camera_info (+ depth with frontend_depth); publishes tracks,\n"
               "odometry, keyframe_pose, /tf, /diagnostics.\n"
               "Set parameters with --ros-args -p name:=value or --ros-args --params-file FILE.\n\n"
               "parameters:\n" + help_text(),
    )


def ros_argument_problem(argv: Sequence[str]) -> Optional[str]:
    """What is wrong with the ROS arguments in ``argv`` (the part after each ``--ros-args``), or None.

    rcl would refuse these too, but with a traceback; and it ignores an unknown parameter name,
    so a typo (``-p match_treshold:=0.5``) would silently leave the default in place.
    """
    inside, i = False, 0
    while i < len(argv):
        token = argv[i]
        i += 1
        if token == "--ros-args":
            inside = True
            continue
        if not inside:
            continue
        if token == "--":
            inside = False
        elif token in _ROS_FLAGS:
            continue
        elif token in _ROS_FLAGS_WITH_VALUE:
            if i >= len(argv):
                return f"{token} needs a value"
            value = argv[i]
            i += 1
            problem = _ros_value_problem(token, value)
            if problem is not None:
                return problem
        else:
            return (f"unknown ROS argument {token!r} (after --ros-args: -p NAME:=VALUE, --params-file FILE, "
                    "-r FROM:=TO, --log-level LEVEL)")
    return None


def _ros_value_problem(flag: str, value: str) -> Optional[str]:
    if flag in ("-p", "--param", "-r", "--remap"):
        name, sep, _ = value.partition(":=")
        kind = "parameter" if flag in ("-p", "--param") else "remapping"
        if not sep or not name:
            return f"{flag} {value!r}: a {kind} is written NAME:=VALUE (with ':=')"
        if kind == "parameter" and ":" not in name and name not in SPECS \
                and name not in _PARAMETERS_ROS_DECLARES and not name.startswith("qos_overrides."):
            return f"{flag} {value!r}: {NODE_NAME} has no parameter {name!r} (see --help)"
    if flag == "--params-file" and not Path(value).is_file():
        return f"--params-file {value}: no such file"
    return None


def node_class(context_args: Optional[list[str]] = None) -> type[MatcherNodeBase]:
    """The node class for the ``mode`` the ROS arguments give: read by a short-lived probe node,
    so that params files, wildcards and remapped node names count exactly as rclpy counts them."""
    probe = rclpy.create_node(NODE_NAME, start_parameter_services=False, enable_rosout=False)
    try:
        mode = probe.declare_parameter("mode", SPECS["mode"].default).value
    finally:
        probe.destroy_node()
    return FrontEndNode if mode in FrontEndNode.MODES else PairNode  # a bad mode: PairNode says why


def _bad_arguments(reason: str) -> int:
    print(f"{_parser().format_usage().rstrip()}\n{NODE_NAME}: error: {reason}", file=sys.stderr)
    return EXIT_BAD_ARGUMENTS


def _rcl_reason(exc: Exception) -> str:
    """rcl's message without its source locations ("..., at /project/src/rcl/arguments.c:352")."""
    text = str(exc).removeprefix("failed to initialize rcl: ").removeprefix("Failed to parse ROS arguments: ")
    return text.split(". Error:")[0].split(", at /")[0]


def main(argv: Optional[list[str]] = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    problem = ros_argument_problem(argv)
    if problem is not None:
        return _bad_arguments(problem)
    try:
        non_ros_args = remove_ros_args(argv)[1:]
    except RCLError as exc:  # rcl's parser knows more than the check above (log levels, rule syntax)
        return _bad_arguments(_rcl_reason(exc))
    _parser().parse_args(non_ros_args)  # --help prints and exits here; unknown flags exit 2
    try:
        rclpy.init(args=argv)
    except RCLError as exc:
        return _bad_arguments(_rcl_reason(exc))
    node: Optional[MatcherNodeBase] = None
    try:
        node = node_class()()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except UnknownROSArgsError as exc:
        return _bad_arguments(f"unknown ROS arguments {exc}")
    except RCLInvalidROSArgsError as exc:
        return _bad_arguments(_rcl_reason(exc))
    except (InputError, ParameterException) as exc:  # a bad parameter value at start (ROS checks ranges first)
        return _bad_arguments(str(exc))
    except RCLError:
        # rclpy's deferred signal handler shuts the context down asynchronously; an executor that
        # builds its next wait set in that moment raises this instead (ros2/ros2cli#854).
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
