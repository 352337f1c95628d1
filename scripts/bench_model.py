#!/usr/bin/env python3
"""Model speed, this implementation beside kornia's LoFTR with the same weights, in one run.

Prints ms/pair (median of --repeats after a warm-up) and the match counts for
  * `full` (LoFTR size, 1-channel so kornia runs the same seeded random weights) at 640x480 on a
    held-out synthetic pair, at the default threshold (random weights: next to no
    matches, so no fine level) and at a threshold that keeps every mutual nearest pair (a match in
    almost every cell: the fine level everywhere, the worst case for this implementation, which
    computes the fine map only around the matches);
  * `lite`: the embedded student at 320x240 on held-out synthetic pairs, ours in fp32 and bf16 vs
    kornia built with the lite widths and the same trained weights, and the whole `Matcher.match`
    call (numpy in, pixels out) in pairs/s.
Targets (issue 2): full ours/kornia <= 0.6; lite Matcher.match >= 10 pairs/s at 320x240, fp32.

    .venv/bin/python scripts/bench_model.py [--threads 2] [--repeats 5] [--skip-full]
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import numpy as np
import torch

from stfm_core import Matcher
from stfm_core.config import preset
from stfm_core.preprocess import normalise_images

EVERY_MUTUAL = 1e-6  # below any dual-softmax score of a mutual nearest pair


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
    if c.in_channels != 1:
        model.backbone.conv1 = torch.nn.Conv2d(c.in_channels, c.initial_dim, 7, 2, 3, bias=False)
    model.load_state_dict({k: v.clone() for k, v in matcher.model.state_dict().items()})
    return model.eval()


def timed(fn, repeats: int) -> float:
    """Median ms of `repeats` calls after one warm-up."""
    return interleaved({"fn": fn}, repeats)[0]["fn"]


def interleaved(fns: dict, repeats: int) -> tuple[dict, dict]:
    """Each function once as a warm-up, then `repeats` rounds calling each in turn, so that the machine's
    drift hits all of them alike. -> (median ms per name, last result per name)."""
    out = {name: fn() for name, fn in fns.items()}
    times: dict = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            out[name] = fn()
            times[name].append(1000 * (time.perf_counter() - t))
    return {name: statistics.median(v) for name, v in times.items()}, out


def network_inputs(matcher: Matcher, image0: np.ndarray, image1: np.ndarray):
    c = matcher.config.in_channels
    return tuple(normalise_images(torch.from_numpy(im).permute(2, 0, 1)[None].float() / 255, c)
                 for im in (image0, image1))


def compare(matcher: Matcher, pairs, threshold: float, repeats: int) -> dict:
    """ours fp32 / bf16 and kornia on the same network inputs, interleaved: median ms over the pairs,
    mean matches."""
    ref = kornia_twin(matcher, threshold)

    def bf16(*x):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return matcher.model(*x, match_threshold=threshold)

    rows: dict = {"ours fp32": [], "ours bf16": [], "kornia": []}
    counts: dict = {k: [] for k in rows}
    for image0, image1 in pairs:
        x0, x1 = network_inputs(matcher, image0, image1)
        ours = tuple(x.contiguous(memory_format=torch.channels_last) for x in (x0, x1))
        with torch.inference_mode():
            ms, out = interleaved({"ours fp32": lambda: matcher.model(*ours, match_threshold=threshold),
                                   "ours bf16": lambda: bf16(*ours),
                                   "kornia": lambda: ref({"image0": x0, "image1": x1})}, repeats)
        for name in rows:
            rows[name].append(ms[name])
            counts[name].append(len(out[name]["keypoints0"]) if name == "kornia" else out[name].b_ids.numel())
    return {k: (statistics.median(v), statistics.mean(counts[k])) for k, v in rows.items()}


def report(title: str, result: dict) -> float:
    kornia = result["kornia"][0]
    print(title)
    for name, (ms, n) in result.items():
        print(f"  {name:10s} {ms:8.1f} ms/pair  {ms / kornia:5.2f}x kornia  {n:7.0f} matches")
    return result["ours fp32"][0] / kornia


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--pairs", type=int, default=4, help="held-out synthetic pairs for the lite student")
    ap.add_argument("--skip-full", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")
    print(f"torch {torch.__version__}, {args.threads} threads, median of {args.repeats} after a warm-up, "
          "ours and kornia interleaved")

    from stfm_core.data.synthetic import VALIDATION_SEEDS, SyntheticScenes
    scenes = SyntheticScenes(size=(320, 240))
    pairs = [(p.image0, p.image1) for p in map(scenes.render_pair, list(VALIDATION_SEEDS)[:args.pairs])]
    student = Matcher.from_pretrained()
    lite = compare(student, pairs, student.config.match_threshold, args.repeats)
    report(f"lite student 320x240, {args.pairs} held-out synthetic pairs, threshold "
           f"{student.config.match_threshold}", lite)
    api = [timed(lambda: student.match(a, b), args.repeats) for a, b in pairs]
    api_ms = statistics.median(api)
    print(f"  Matcher.match (numpy in, pixels out): {api_ms:.1f} ms = {1000 / api_ms:.1f} pairs/s (fp32)")
    student.precision = "bf16"
    api_bf16 = statistics.median([timed(lambda: student.match(a, b), args.repeats) for a, b in pairs])
    print(f"  Matcher.match, precision='bf16': {api_bf16:.1f} ms = {1000 / api_bf16:.1f} pairs/s")

    ratios = {}
    if not args.skip_full:
        torch.manual_seed(0)
        full = Matcher(preset("full"), in_channels=1, resize_long_side=None)
        big = SyntheticScenes(size=(640, 480)).render_pair(VALIDATION_SEEDS[0])
        pair = [(big.image0, big.image1)]
        for label, thr in (("default threshold", full.config.match_threshold),
                           ("every mutual nearest pair", EVERY_MUTUAL)):
            ratios[label] = report(f"full 640x480, seeded random weights, {label} ({thr:g})",
                                   compare(full, pair, thr, args.repeats))
    print("targets: lite Matcher.match >= 10 pairs/s fp32: "
          f"{'met' if api_ms <= 100 else 'NOT met'} ({1000 / api_ms:.1f})")
    for label, ratio in ratios.items():
        print(f"         full ours/kornia <= 0.60 fp32, {label}: {'met' if ratio <= 0.6 else 'NOT met'} ({ratio:.2f})")


if __name__ == "__main__":
    main()
