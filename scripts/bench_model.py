#!/usr/bin/env python3
"""Model speed and memory on a real pair, each figure beside its baseline from the same run (issue 11).

Input: the Middlebury templeRing pair (views 13 and 14, read with cv2, scaled to 640x480).
Rows:
  * lite (the embedded student), `Matcher.match` (numpy in, pixels out) at 640x480, default threshold:
    pairs/s in fp32 and bf16 with the streamed coarse matching, and the dense coarse matching (the N x N
    dual-softmax matrix, the pre-issue-11 path) as the baseline; fp32 with the other thread count
    (2 when auto gives 1); fp32 without the sub-pixel refinement (`refine` off: what it costs) and with
    `refine` corners; fp32 without the rotation / scale search (`search_below` 0: what its check costs a
    pair that matches), and image 1 turned by 120 degrees with and without it (what a searched pair costs);
  * full (LoFTR size, grey, seeded random weights) vs kornia's LoFTR with the same weights at 640x480 and
    threshold 0 (every mutual nearest pair goes through the fine stage), interleaved against drift;
  * full at 1600x1200 (streamed) and at 1280x960 (dense = baseline, and streamed), each in a fresh
    subprocess: peak RSS (resource.getrusage ru_maxrss) and ms per megapixel;
  * with --profile: the top operators of one lite fp32 `Matcher.match` (torch.profiler);
  * with --flops: the arithmetic of one lite fp32 `Matcher.match` (torch's FlopCounterMode: the backbone by
    its convolutions, the transformers by module, the coarse similarity as the rest), the rate in GFLOP/s
    the 3 pairs/s target needs and the rate the fp32 row above achieved.
Targets: lite >= 3 pairs/s fp32 and >= 5 bf16; full ours <= 0.5x kornia; 1600x1200 peak RSS < 4 GB and
ms/MP not above the dense path's at 1280x960. Timings are medians after a warm-up; on a shared machine
they are pessimistic.

    .venv/bin/python scripts/bench_model.py [--threads 0] [--repeats 5] [--profile] [--flops] [--skip-full]
        [--skip-memory]
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import resource
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Callable, TypeVar

import cv2
import numpy as np
import torch

from stfm_core import Matcher
from stfm_core.config import preset
from stfm_core.settings import resolve_threads

ROOT = Path(__file__).resolve().parents[1]
PAIR = [ROOT.parent / "shared" / "data" / "middlebury-templering" / f"templeR{n:04d}.png" for n in (13, 14)]
GiB = 1024**3
Result = TypeVar("Result")


def load_pair(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """The Middlebury pair as uint8 RGB at width x height."""
    images = []
    for path in PAIR:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            sys.exit(f"cannot read {path}: this benchmark needs ../shared/data/middlebury-templering")
        images.append(cv2.cvtColor(cv2.resize(bgr, (width, height), interpolation=cv2.INTER_AREA
                                               if width <= bgr.shape[1] else cv2.INTER_LINEAR), cv2.COLOR_BGR2RGB))
    return images[0], images[1]


@contextlib.contextmanager
def dense_coarse(matcher: Matcher):
    """Benchmark-only: `Matcher.match` with the dense N x N coarse matching (the baseline)."""
    net = matcher.model
    net.forward = functools.partial(type(net).forward, net, dense_coarse=True)
    try:
        yield
    finally:
        del net.forward


def interleaved(fns: dict[str, Callable[[], Result]], repeats: int) -> tuple[dict[str, float], dict[str, Result]]:
    """Each function once as a warm-up, then `repeats` rounds calling each in turn, so that the machine's
    drift hits all alike. -> (median ms per name, last result per name)."""
    out = {name: fn() for name, fn in fns.items()}
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            out[name] = fn()
            times[name].append(1000 * (time.perf_counter() - t))
    return {name: statistics.median(v) for name, v in times.items()}, out


def verdict(ok: bool) -> str:
    return "met" if ok else "NOT met"


def bench_lite(repeats: int, threads: int) -> tuple[dict, Matcher, tuple[np.ndarray, np.ndarray]]:
    student = Matcher.from_pretrained()
    student.resize_long_side = 640
    a, b = load_pair(640, 480)

    # image 1 turned by 120 degrees (on a canvas that holds it): beyond training, what the search is for
    turn = cv2.getRotationMatrix2D((319.5, 239.5), 120, 1.0)
    turn[:, 2] += (400 - 320, 400 - 240)
    turned = cv2.warpAffine(b, turn, (800, 800), flags=cv2.INTER_LINEAR)

    def run(precision: str, dense: bool = False, n_threads: int = threads, refine: str = "ncc",
            search_below: float = 0.1, image1: np.ndarray = b):
        def call():
            student.threads, student.precision = n_threads, precision  # Matcher.match applies both
            student.refine, student.search_below = refine, search_below
            with dense_coarse(student) if dense else contextlib.nullcontext():
                return student.match(a, image1)
        return call

    other = 2 if resolve_threads(threads) == 1 else 1
    fns = {"fp32": run("fp32"), "bf16": run("bf16"), "fp32 dense (baseline)": run("fp32", True),
           "bf16 dense (baseline)": run("bf16", True), f"fp32 {other} thread(s)": run("fp32", n_threads=other),
           "fp32 refine off": run("fp32", refine="off"), "fp32 refine corners": run("fp32", refine="corners"),
           "fp32 search off": run("fp32", search_below=0.0),
           "fp32 turned 120, search": run("fp32", image1=turned),
           "fp32 turned 120, no search": run("fp32", search_below=0.0, image1=turned)}
    ms, out = interleaved(fns, repeats)
    student.threads, student.precision, student.refine, student.search_below = threads, "fp32", "ncc", 0.1
    print(f"lite student, Matcher.match, Middlebury pair 640x480, threshold {student.match_threshold}")
    for name in fns:
        view = "" if out[name].searched is None else f"  (searched: turned {out[name].searched.turn_deg} deg)"
        print(f"  {name:27s} {ms[name]:8.1f} ms = {1000 / ms[name]:5.2f} pairs/s  {len(out[name]):6d} matches{view}")
    for precision in ("fp32", "bf16"):
        same = same_matches(out[precision], out[f"{precision} dense (baseline)"])
        print(f"  streamed == dense matches ({precision}): {same}")
    return ms, student, (a, b)


def same_matches(r0, r1) -> bool:
    """The same matches up to order (`Matcher.match` sorts by confidence; equal ones may swap)."""
    if len(r0) != len(r1):
        return False
    o0, o1 = (np.lexsort(r.keypoints0.T) for r in (r0, r1))
    return bool(np.array_equal(r0.keypoints0[o0], r1.keypoints0[o1])
                and np.allclose(r0.keypoints1[o0], r1.keypoints1[o1], atol=1e-3))


def kornia_twin(matcher: Matcher, threshold: float):
    """A kornia LoFTR with the widths of `matcher`, its weights and the given threshold."""
    from kornia.feature.loftr import LoFTR
    from kornia.feature.loftr.loftr import default_cfg
    c = matcher.config
    cfg = {**default_cfg, "resnetfpn": {"initial_dim": c.initial_dim, "block_dims": list(c.block_dims)},
           "coarse": {**default_cfg["coarse"], "d_model": c.d_coarse, "d_ffn": c.d_coarse, "nhead": c.coarse_nhead,
                      "layer_names": ["self", "cross"] * c.coarse_layers, "temp_bug_fix": c.temp_bug_fix},
           "match_coarse": {**default_cfg["match_coarse"], "thr": threshold, "border_rm": c.border_rm},
           "fine": {**default_cfg["fine"], "d_model": c.d_fine, "d_ffn": c.d_fine, "nhead": c.fine_nhead,
                    "layer_names": ["self", "cross"] * c.fine_layers}}
    model = LoFTR(pretrained=None, config=cfg)
    model.load_state_dict({k: v.clone() for k, v in matcher.model.state_dict().items()})
    return model.eval()


def bench_full_vs_kornia(repeats: int, threads: int) -> float:
    torch.manual_seed(0)
    full = Matcher(preset("full"), in_channels=1, resize_long_side=None, match_threshold=0.0, threads=threads)
    ref = kornia_twin(full, 0.0)
    a, b = (cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in load_pair(640, 480))
    x0, x1 = (torch.from_numpy(im)[None, None].float() / 255 for im in (a, b))

    def kornia():
        with torch.inference_mode():
            return ref({"image0": x0, "image1": x1})

    ms, out = interleaved({"ours fp32": lambda: full.match(a, b), "kornia fp32": kornia}, repeats)
    ratio = ms["ours fp32"] / ms["kornia fp32"]
    print("full, seeded random weights, Middlebury pair 640x480 grey, threshold 0 (every mutual pair refined)")
    print(f"  ours fp32   {ms['ours fp32']:8.1f} ms/pair  {len(out['ours fp32']):6d} matches  {ratio:.2f}x kornia")
    print(f"  kornia fp32 {ms['kornia fp32']:8.1f} ms/pair  {len(out['kornia fp32']['keypoints0']):6d} matches")
    return ratio


def child(width: int, height: int, dense: bool, threads: int) -> None:
    """One full-config match at width x height in this fresh process; prints JSON (ms, matches, peak RSS)."""
    warnings.simplefilter("ignore")
    torch.manual_seed(0)
    full = Matcher(preset("full"), in_channels=1, resize_long_side=None, threads=threads)
    a, b = (cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in load_pair(width, height))
    with dense_coarse(full) if dense else contextlib.nullcontext():
        t = time.perf_counter()
        n = len(full.match(a, b))
        ms = 1000 * (time.perf_counter() - t)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux
    print(json.dumps({"ms": ms, "matches": n, "peak_rss": rss}))


def run_child(width: int, height: int, dense: bool, threads: int) -> dict:
    cmd = [sys.executable, __file__, "--child", str(width), str(height), "--threads", str(threads)]
    out = subprocess.run(cmd + (["--dense"] if dense else []), capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_memory(threads: int) -> tuple[bool, bool]:
    rows = {"1600x1200 streamed": (1600, 1200, False), "1280x960 streamed": (1280, 960, False),
            "1280x960 dense (baseline)": (1280, 960, True)}
    print("full, seeded random weights, default threshold, Middlebury pair scaled up, one match per fresh process")
    res = {}
    for name, (w, h, dense) in rows.items():
        r = res[name] = run_child(w, h, dense, threads)
        r["ms_per_mp"] = r["ms"] / (w * h / 1e6)
        print(f"  {name:26s} peak RSS {r['peak_rss'] / GiB:5.2f} GiB  {r['ms']:8.0f} ms = "
              f"{r['ms_per_mp']:6.0f} ms/MP  {r['matches']:5d} matches")
    big, base = res["1600x1200 streamed"], res["1280x960 dense (baseline)"]
    return big["peak_rss"] < 4 * GiB, big["ms_per_mp"] <= base["ms_per_mp"]


def profile(student: Matcher, pair: tuple[np.ndarray, np.ndarray], top: int = 15) -> None:
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile
    student.match(*pair)
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        student.match(*pair)
    print(f"profile of one lite fp32 Matcher.match at 640x480 (top {top} by self CPU time)")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=top))


def flop_count(student: Matcher, pair: tuple[np.ndarray, np.ndarray], fp32_ms: float) -> None:
    from torch.utils.flop_counter import FlopCounterMode
    counter = FlopCounterMode(display=False, depth=3)
    with counter:
        student.match(*pair)
    total = counter.get_total_flops()
    print(f"arithmetic of one lite fp32 Matcher.match at 640x480: {total / 1e9:.1f} GFLOP "
          "(matmul and convolution FLOPs, 2 per multiply-add)")
    counts = counter.get_flop_counts()
    # the backbone is the only user of convolutions; the module tracker leaves some of its layers out of
    # its own entry, so it is counted by operator
    backbone = sum(flops for op, flops in counts["Global"].items() if "convolution" in str(op))
    parts = {"backbone (ResNet-FPN, both images)": backbone}
    for name in ("STFMNet.loftr_coarse", "STFMNet.fine_preprocess", "STFMNet.loftr_fine"):
        parts[name] = sum(counts.get(name, {}).values())
    parts["the rest (coarse similarity, streamed)"] = total - sum(parts.values())
    for name, flops in sorted(parts.items(), key=lambda kv: -kv[1]):
        print(f"  {name:40s} {flops / 1e9:6.2f} GFLOP")
    print(f"  3 pairs/s needs {3 * total / 1e9:.0f} GFLOP/s; the fp32 row above ran at "
          f"{total / 1e6 / fp32_ms:.0f} GFLOP/s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=0,
                    help="torch threads (0 = the Matcher's auto: one per core less one); a row with the other count")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--profile", action="store_true", help="print the top operators of one lite match")
    ap.add_argument("--flops", action="store_true", help="count the arithmetic of one lite match")
    ap.add_argument("--skip-full", action="store_true", help="skip full vs kornia")
    ap.add_argument("--skip-memory", action="store_true", help="skip the high-resolution subprocess rows")
    ap.add_argument("--child", nargs=2, type=int, metavar=("W", "H"), help=argparse.SUPPRESS)
    ap.add_argument("--dense", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(resolve_threads(args.threads))
    if args.child:
        return child(*args.child, args.dense, args.threads)
    warnings.simplefilter("ignore")
    print(f"torch {torch.__version__}, {resolve_threads(args.threads)} thread(s), median of {args.repeats} "
          "after a warm-up, rows interleaved")
    lite_ms, student, pair = bench_lite(args.repeats, args.threads)
    if args.profile:
        profile(student, pair)
    if args.flops:
        flop_count(student, pair, lite_ms["fp32"])
    ratio = None if args.skip_full else bench_full_vs_kornia(args.repeats, args.threads)
    memory = None if args.skip_memory else bench_memory(args.threads)
    print("targets")
    for name, need in (("fp32", 3.0), ("bf16", 5.0)):
        rate, base = 1000 / lite_ms[name], 1000 / lite_ms[f"{name} dense (baseline)"]
        print(f"  lite {name} >= {need:g} pairs/s: {verdict(rate >= need)} ({rate:.2f}; dense baseline {base:.2f})")
    if ratio is not None:
        print(f"  full ours <= 0.5x kornia fp32 at threshold 0: {verdict(ratio <= 0.5)} ({ratio:.2f}x)")
    if memory is not None:
        print(f"  full 1600x1200 peak RSS < 4 GiB: {verdict(memory[0])}")
        print(f"  full 1600x1200 ms/MP <= dense 1280x960 ms/MP: {verdict(memory[1])}")


if __name__ == "__main__":
    main()
