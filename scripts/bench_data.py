#!/usr/bin/env python3
"""Benchmark the synthetic pair generator on ONE core, and draw sample pairs for a human to check.

    python scripts/bench_data.py                         # pairs/s, procedural textures only
    python scripts/bench_data.py --texture-dir /work/shared/data/train-photos
    python scripts/bench_data.py --plot pairs.png        # also draw a few pairs (RGB + depth)
    python scripts/bench_data.py --passes 3              # on a busy machine: best of 3 per seed
    python scripts/bench_data.py --mix v2 --size 640 480 --texture-dir ../shared/data/train-photos
                                                         # the training mix v2, per family

Prints pairs/s beside the target (30 pairs/s at 320x240 on one core), and statistics of the pairs
(overlap, baseline, rotation, invalid depth) so their distribution can be checked as well.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy loads
    os.environ[_var] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stfm_core.data.sample import RGBDPair  # noqa: E402
from stfm_core.data.synthetic import TRAIN_SEEDS, SyntheticScenes, pair_overlap  # noqa: E402
from stfm_core.geometry import rotation_angle_deg  # noqa: E402

TARGET_PAIRS_PER_S = 30.0


def plot_pairs(pairs: list[RGBDPair], path: Path) -> None:
    """One row per pair: image0, depth0, image1, depth1 (invalid depth drawn black)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(pairs), 4, figsize=(13, 2.5 * len(pairs)), squeeze=False)
    for row, pair in zip(axes, pairs):
        overlap = pair_overlap(pair.depth0, pair.depth1, pair.K0, pair.K1, pair.T_0to1)
        baseline = np.linalg.norm(pair.T_0to1[:3, 3])
        angle = rotation_angle_deg(pair.T_0to1[:3, :3])
        vmax = max(pair.depth0.max(), pair.depth1.max())
        for ax, image, title in ((row[0], pair.image0, f"{pair.name} image0"), (row[2], pair.image1, "image1")):
            ax.imshow(image)
            ax.set_title(title, fontsize=8)
        for ax, depth, title in ((row[1], pair.depth0, "depth0 [m]"),
                                 (row[3], pair.depth1, f"depth1  overlap {overlap:.2f}  "
                                                       f"t {baseline:.2f} m  R {angle:.0f} deg")):
            shown = np.ma.masked_equal(depth, 0.0)
            cmap = matplotlib.colormaps["turbo"].copy()
            cmap.set_bad("black")
            im = ax.imshow(shown, cmap=cmap, vmin=0.0, vmax=vmax)
            ax.set_title(title, fontsize=8)
            fig.colorbar(im, ax=ax, fraction=0.035)
        for ax in row:
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def bench_mix(args: argparse.Namespace) -> int:
    """Pairs/s (CPU time, one thread) of each family of the training mix v2 and of the mix as a whole."""
    from stfm_core.data.mixture import TrainingMixture
    from stfm_core.training.trainer import sample_seed

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    mixture = TrainingMixture(tuple(args.size), str(args.texture_dir) if args.texture_dir else None, "v2")
    per_family: dict[str, list[float]] = {}
    pairs = []
    for index in tqdm(range(args.pairs), desc="rendering mix v2", unit="pair"):
        seed = sample_seed(index)
        family = mixture.family(seed)
        start = time.process_time()
        pairs.append(mixture.render_pair(seed))
        per_family.setdefault(family, []).append(time.process_time() - start)
    total = sum(sum(v) for v in per_family.values())
    print(f"mix v2 at {args.size[0]}x{args.size[1]}, 1 thread, CPU time (first pair of a family includes its "
          f"set-up): {len(pairs) / total:.1f} pairs/s, {1e3 * total / len(pairs):.0f} ms/pair")
    for family, times in sorted(per_family.items()):
        print(f"{family:>18}: {len(times):3d} pairs, median {1e3 * np.median(times):.0f} ms/pair")
    print(f"load average during the run: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    if args.plot is not None:
        plot_pairs(pairs[: args.plot_pairs], args.plot)
        print(f"wrote {args.plot}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=100, help="pairs to time")
    parser.add_argument("--passes", type=int, default=1, help="render every seed this often, keep the fastest")
    parser.add_argument("--size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    parser.add_argument("--texture-dir", type=Path, default=None, help="photos to use as extra textures")
    parser.add_argument("--first-seed", type=int, default=TRAIN_SEEDS[0])
    parser.add_argument("--plot", type=Path, default=None, help="write a picture of a few pairs here")
    parser.add_argument("--plot-pairs", type=int, default=6)
    parser.add_argument("--mix", choices=["rooms", "v2"], default="rooms",
                        help="rooms: the room generator alone (statistics below); v2: the training mix, per family")
    args = parser.parse_args(argv)
    if args.mix == "v2":
        return bench_mix(args)

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    scenes = SyntheticScenes(args.texture_dir, tuple(args.size))
    start = time.perf_counter()
    _ = scenes.atlas
    print(f"texture bank: {len(scenes.atlas)} textures, built in {time.perf_counter() - start:.2f} s "
          f"(once per process / DataLoader worker)")

    seeds = range(args.first_seed, args.first_seed + args.pairs)
    # Per seed the fastest of --passes renders: on a core shared with other jobs this filters out
    # the time lost to them (the work per seed is identical in every pass).
    best_cpu = np.full(len(seeds), np.inf)
    best_wall = np.full(len(seeds), np.inf)
    for run in range(args.passes):
        pairs = []
        for i, seed in enumerate(tqdm(seeds, desc=f"rendering (pass {run + 1}/{args.passes})", unit="pair")):
            start_wall, start_cpu = time.perf_counter(), time.process_time()
            pairs.append(scenes.render_pair(seed))
            best_wall[i] = min(best_wall[i], time.perf_counter() - start_wall)
            best_cpu[i] = min(best_cpu[i], time.process_time() - start_cpu)
    # CPU time is what one core delivers; wall time also counts waiting for a shared core.
    for label, seconds in (("CPU time", best_cpu.sum()), ("wall time", best_wall.sum())):
        rate = len(seeds) / seconds
        verdict = "meets" if rate >= TARGET_PAIRS_PER_S else "MISSES"
        print(f"{rate:.1f} pairs/s by {label} at {args.size[0]}x{args.size[1]} on 1 thread, best of {args.passes} "
              f"pass(es) (target {TARGET_PAIRS_PER_S:.0f} pairs/s: {verdict}); {1e3 / rate:.1f} ms/pair")
    print(f"load average during the run: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
          "(above ~1 per core, other jobs slow every figure down)")

    overlaps = np.array([scenes.pair_geometry(seed).overlap for seed in seeds])  # noise-free geometry
    baselines = np.array([np.linalg.norm(p.T_0to1[:3, 3]) for p in pairs])
    angles = np.array([rotation_angle_deg(p.T_0to1[:3, :3]) for p in pairs])
    invalid = np.array([np.mean(p.depth0 == 0) for p in pairs])
    for name, values, unit in (("overlap", overlaps, ""), ("baseline", baselines, " m"),
                               ("rotation", angles, " deg"), ("invalid depth", invalid, "")):
        q = np.percentile(values, [0, 10, 50, 90, 100])
        print(f"{name:>14}: min {q[0]:.2f}  p10 {q[1]:.2f}  median {q[2]:.2f}  p90 {q[3]:.2f}  max {q[4]:.2f}{unit}")
    print(f"pairs with overlap outside [0.4, 0.8]: {np.sum((overlaps < 0.4) | (overlaps > 0.8))} of {len(pairs)} "
          "(noise-free geometry; the plot's overlap uses the sensor depth, whose holes lower it)")

    if args.plot is not None:
        plot_pairs(pairs[: args.plot_pairs], args.plot)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
