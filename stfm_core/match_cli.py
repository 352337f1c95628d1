"""`stfm match IMAGE0 IMAGE1`: match two image files, print a summary, draw the matches."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from .errors import StfmError


def read_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise StfmError(f"cannot read image {path}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="stfm match", description=__doc__)
    p.add_argument("image0", type=Path)
    p.add_argument("image1", type=Path)
    p.add_argument("--weights", help="checkpoint (default: the embedded student)")
    p.add_argument("--threshold", type=float, help="match threshold theta_c")
    p.add_argument("--precision", choices=["fp32", "bf16"], default="fp32")
    p.add_argument("--out", type=Path, default=Path("matches.png"))
    args = p.parse_args(argv)
    from . import Matcher
    try:
        matcher = Matcher.from_pretrained(args.weights)
        if matcher.is_teacher:
            raise StfmError("stfm match takes RGB images; the teacher needs depth (use the Python API)")
        if args.threshold is not None:
            matcher.match_threshold = args.threshold
        matcher.precision = args.precision
        rgb0, rgb1 = read_rgb(args.image0), read_rgb(args.image1)
        start = time.perf_counter()
        result = matcher.match(rgb0, rgb1)
        elapsed = time.perf_counter() - start
    except StfmError as exc:
        print(f"stfm match: error: {exc}", file=sys.stderr)
        return 2
    print(f"{len(result)} matches in {1000 * elapsed:.0f} ms; picture: {args.out}")
    from .evaluation.plots import draw_matches
    draw_matches(rgb0, rgb1, result.keypoints0, result.keypoints1, 1.0 - result.confidence, 0.5,
                 f"{args.image0.name} - {args.image1.name}", args.out, error_name="1 - confidence")
    return 0
