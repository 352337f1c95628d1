"""`stfm match IMAGE0 IMAGE1`: match two image files, print a summary, draw the matches."""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Optional

from .errors import StfmError
from .image_io import read_rgb
from .matchers import MATCHER_NAMES, load_matcher
from .settings import add_setting_flags, settings_from_flags


def check_writable(path: Path) -> None:
    """Raise StfmError unless a file can be written at ``path``: not a folder, and its folder
    (or, where that is missing, the nearest existing parent, under which it will be created)
    takes a new file, tried for real (a probe file, removed at once)."""
    if path.is_dir():
        raise StfmError(f"--out {path} is a folder; give a file name such as {path / 'matches.png'}")
    folder = path.absolute().parent
    while not folder.exists():
        folder = folder.parent
    if not folder.is_dir():
        raise StfmError(f"cannot write --out {path}: {folder} is not a folder")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise StfmError(f"cannot write --out {path}: {folder}: {exc.strerror or exc}") from exc


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="stfm match", description=__doc__)
    p.add_argument("image0", type=Path)
    p.add_argument("image1", type=Path)
    p.add_argument("--weights", help="checkpoint, or a matcher name of stfm_core.matchers: "
                   f"{', '.join(MATCHER_NAMES)} (default: the embedded student)")
    p.add_argument("--out", type=Path, default=Path("matches.png"))
    add_setting_flags(p.add_argument_group("match settings of the stfm models and checkpoints (the names of the "
                                           "node's parameters; default: the model's, see stfm_core.settings)"))
    args = p.parse_args(argv)
    try:
        settings: dict[str, Any] = settings_from_flags(args)  # keywords of load_matcher beside its device
        check_writable(args.out)  # before the model loads: a bad --out fails at once
        matcher = load_matcher(args.weights, **settings)
        if matcher.is_teacher:
            raise StfmError("stfm match takes RGB images; the teacher needs depth (use the Python API)")
        rgb0, rgb1 = read_rgb(args.image0), read_rgb(args.image1)
        start = time.perf_counter()
        result = matcher.match(rgb0, rgb1)
        elapsed = time.perf_counter() - start
    except StfmError as exc:
        print(f"stfm match: error: {exc}", file=sys.stderr)
        return 2
    from .evaluation.plots import draw_matches
    try:
        draw_matches(rgb0, rgb1, result.keypoints0, result.keypoints1, 1.0 - result.confidence, 0.5,
                     f"{args.image0.name} - {args.image1.name}", args.out, error_name="1 - confidence")
    except OSError as exc:  # e.g. the disk filled up since the check
        args.out.unlink(missing_ok=True)
        print(f"stfm match: error: cannot write --out {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    view = result.searched  # the rotation / scale search's view, None for the images as given (and SIFT / ORB)
    found = "" if view is None else (f" (found with image 1 turned {view.turn_deg} degrees"
                                     f"{'' if view.shrink is None else f', {view.shrink} at half size'})")
    refined = "" if result.refined is None else f", {int(result.refined.sum())} refined at full resolution"
    print(f"{len(result)} matches{refined}{found} in {1000 * elapsed:.0f} ms; picture: {args.out}")
    return 0
