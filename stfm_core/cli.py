"""`stfm <command> ...`: train, eval, match, bench, render-bag."""

from __future__ import annotations

import importlib
import sys
from typing import Optional

from stfm_core.errors import MissingDependencyError

COMMANDS = {
    "train": ("stfm_core.training.cli", "train the RGB-D teacher or the distilled student"),
    "eval": ("stfm_core.evaluation.cli", "evaluate matchers on real data sets (pose / homography protocols)"),
    "match": ("stfm_core.match_cli", "match two images and draw the matches"),
    # ROS-side commands are found by module name, so stfm_core itself imports nothing from ROS
    "render-bag": ("stfm_ros.bag_render", "render a synthetic RGB-D stereo sequence into a rosbag2 bag"),
    "replay": ("stfm_ros.replay", "match the image topics of a bag and write the results to a new bag"),
}


def main(argv: Optional[list[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        lines = [f"  {name:8s} {help_}" for name, (_, help_) in COMMANDS.items()]
        print("usage: stfm <command> [options]\n\ncommands:\n" + "\n".join(lines))
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    try:
        module = importlib.import_module(COMMANDS[argv[0]][0])
    except MissingDependencyError as exc:  # an extra this command needs is not installed
        print(f"stfm {argv[0]}: error: {exc}", file=sys.stderr)
        return 2
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
