#!/usr/bin/env python3
"""Torch threads under contention: `Matcher.match` at 640x480 with 1 and 2 threads, with and without
a competing busy process, printed beside each other.

The pair is the Middlebury temple (views 13 and 14 of ../shared/data/middlebury-templering, 640x480,
real images) through the embedded student at the default settings. "Competitor" is one extra process
spinning `while True: pass` (one core busy), started for its block and stopped after it. Blocks
alternate (idle, busy, idle, busy, ...) and within a block the thread counts alternate pair by pair,
so that the machine's drift hits every figure alike. What "idle" means depends on the machine:
anything else running (a training run, other people's tests) loads it too, and the script prints
the load average beside the figures so that it can be said.

    .venv/bin/python scripts/bench_threads.py [--rounds 2] [--pairs 3] [--threads 1 2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from stfm_core import Matcher
from stfm_core.matchers import load_matcher
from stfm_core.settings import resolve_threads

PAIR = ("templeR0013.png", "templeR0014.png")
DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "middlebury-templering"


def load_pair(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """The two views as 640x480 RGB uint8 (they are 640x480 already; resized if a copy is not)."""
    images = []
    for name in PAIR:
        bgr = cv2.imread(str(folder / name), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SystemExit(f"bench_threads: cannot read {folder / name}")
        images.append(cv2.cvtColor(cv2.resize(bgr, (640, 480), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB))
    return images[0], images[1]


def competitor() -> subprocess.Popen:
    """One process keeping one core busy."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the middlebury-templering folder")
    ap.add_argument("--rounds", type=int, default=2, help="idle/busy block pairs (default 2)")
    ap.add_argument("--pairs", type=int, default=3, help="pairs per thread count per block (default 3)")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts to compare")
    args = ap.parse_args()
    image0, image1 = load_pair(args.data)
    matcher = load_matcher()  # the embedded student
    assert isinstance(matcher, Matcher)  # the stfm model: its `threads` setting is what is measured
    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs, auto threads here = {resolve_threads(0)}; "
          f"Matcher.match at 640x480 (resize_long_side {matcher.settings.resize_long_side}), "
          f"{matcher.settings.precision}, {args.rounds} x {args.pairs} pairs per cell")
    times: dict[tuple[bool, int], list[float]] = {(busy, n): [] for busy in (False, True) for n in args.threads}
    loads: dict[bool, list[float]] = {False: [], True: []}
    matches = 0
    for _ in range(args.rounds):
        for busy in (False, True):
            spinner = competitor() if busy else None
            try:
                time.sleep(0.5)  # let the competitor get going
                for n in args.threads:  # warm-up at this thread count (thread pool start, caches)
                    matcher.threads = n
                    matcher.match(image0, image1)
                for _ in range(args.pairs):
                    for n in args.threads:
                        matcher.threads = n
                        start = time.perf_counter()
                        matches = len(matcher.match(image0, image1))
                        times[(busy, n)].append((time.perf_counter() - start) * 1e3)
                loads[busy].append(os.getloadavg()[0])
                print(f"  block {'busy' if busy else 'idle'}: " + ", ".join(
                    f"{n} thread(s) {statistics.median(times[(busy, n)][-args.pairs:]):.0f} ms" for n in args.threads)
                    + f"; load {loads[busy][-1]:.1f}", flush=True)
            finally:
                if spinner is not None:
                    spinner.kill()
                    spinner.wait()
    print(f"{matches} matches a pair; ms/pair, median (min..max) of {args.rounds * args.pairs}")
    print(f"{'threads':>8} | {'no competitor':>22} | {'one core busy':>22} | busy/idle")
    for n in args.threads:
        cells = []
        for busy in (False, True):
            t = times[(busy, n)]
            cells.append(f"{statistics.median(t):7.0f} ({min(t):.0f}..{max(t):.0f})")
        ratio = statistics.median(times[(True, n)]) / statistics.median(times[(False, n)])
        print(f"{n:>8} | {cells[0]:>22} | {cells[1]:>22} | {ratio:.2f}x")
    print(f"1-min load average at the end of each block: idle {', '.join(f'{x:.1f}' for x in loads[False])}; "
          f"busy {', '.join(f'{x:.1f}' for x in loads[True])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
