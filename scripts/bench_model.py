#!/usr/bin/env python3
"""Model speed, this implementation beside kornia's LoFTR with the same weights, in one run.

Prints ms/pair (median of --repeats after a warm-up) for
  * `full` (LoFTR size, 1-channel so kornia can run the same weights) at 640x480, ours vs kornia;
  * `lite` student (3-channel) at 320x240, ours in fp32 and bf16, vs kornia built with the lite widths;
and the targets: full <= 0.6x kornia, lite >= 10 pairs/s. Both networks get the same normalised
tensors; the Matcher's numpy pre/post-processing is timed separately (`matcher.match`).

    .venv/bin/python scripts/bench_model.py [--threads 2] [--repeats 7]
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


def kornia_twin(matcher: Matcher):
    """A kornia LoFTR with the widths of `matcher` and its weights."""
    from kornia.feature.loftr import LoFTR
    from kornia.feature.loftr.loftr import default_cfg
    c = matcher.config
    cfg = {**default_cfg, "resnetfpn": {"initial_dim": c.initial_dim, "block_dims": list(c.block_dims)},
           "coarse": {**default_cfg["coarse"], "d_model": c.d_coarse, "d_ffn": c.d_coarse, "nhead": c.coarse_nhead,
                      "layer_names": ["self", "cross"] * c.coarse_layers, "temp_bug_fix": c.temp_bug_fix},
           "match_coarse": {**default_cfg["match_coarse"], "thr": c.match_threshold, "border_rm": c.border_rm},
           "fine": {**default_cfg["fine"], "d_model": c.d_fine, "d_ffn": c.d_fine, "nhead": c.fine_nhead,
                    "layer_names": ["self", "cross"] * c.fine_layers}}
    model = LoFTR(pretrained=None, config=cfg)
    if c.in_channels != 1:
        model.backbone.conv1 = torch.nn.Conv2d(c.in_channels, c.initial_dim, 7, 2, 3, bias=False)
    model.load_state_dict({k: v.clone() for k, v in matcher.model.state_dict().items()})
    return model.eval()


def timed(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--skip-full", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    print(f"torch {torch.__version__}, {args.threads} threads, median of {args.repeats}")
    rows = []
    cases = [("lite", 3, (240, 320))] + ([] if args.skip_full else [("full", 1, (480, 640))])
    for name, channels, (h, w) in cases:
        matcher = Matcher(preset(name), in_channels=channels, resize_long_side=None)
        ref = kornia_twin(matcher)
        x0 = torch.rand(1, channels, h, w)
        x1 = torch.roll(x0, shifts=(3, 5), dims=(2, 3))
        ours_in = (x0.contiguous(memory_format=torch.channels_last), x1.contiguous(memory_format=torch.channels_last))
        with torch.inference_mode():
            t_ours = timed(lambda: matcher.model(*ours_in), args.repeats)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                t_bf16 = timed(lambda: matcher.model(*ours_in), args.repeats)
            t_kornia = timed(lambda: ref({"image0": x0, "image1": x1}), args.repeats)
        img = (rng.random((h, w, 3)) * 255).astype(np.uint8)
        t_api = timed(lambda: matcher.match(img, img), args.repeats)
        rows.append((name, f"{w}x{h}", t_ours, t_bf16, t_kornia, t_api))
    print(f"{'model':6s} {'size':8s} {'ours fp32':>10s} {'ours bf16':>10s} {'kornia':>10s} {'ratio':>6s} "
          f"{'Matcher.match':>14s} {'pairs/s':>8s}")
    for name, size, t_ours, t_bf16, t_kornia, t_api in rows:
        print(f"{name:6s} {size:8s} {t_ours:8.1f}ms {t_bf16:8.1f}ms {t_kornia:8.1f}ms {t_ours / t_kornia:6.2f} "
              f"{t_api:12.1f}ms {1000 / t_api:8.1f}")
    print("targets: full ours/kornia <= 0.60; lite Matcher.match >= 10 pairs/s at 320x240 (fp32)")


if __name__ == "__main__":
    main()
