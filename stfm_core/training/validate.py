"""Compare checkpoints on the held-out synthetic families: ``python -m stfm_core.training.validate``.

A module of its own (the functions are in `validation.py` and `sequence_validation.py`) so that
``python -m`` runs it without the package having imported it first.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional

import torch

from .. import checkpoints
from ..data.textures import photo_paths
from ..errors import StfmError
from ..model import STFMNet
from ..settings import REFINEMENTS
from .sequence_validation import SEQUENCE_FAMILIES, SEQUENCE_FRAMES, validate_sequences
from .validation import (
    EXTRA_FAMILIES,
    PROMOTION_MAX_LOSS,
    PROMOTION_SUITE,
    VALIDATION_FAMILIES,
    is_plane_family,
    validate,
)

# the label of a plane family's second row, scored as the real homography sets are (validation.validate)
HOMOGRAPHY_ROW = "H"


def main(argv: Optional[list[str]] = None) -> int:
    """Compare checkpoints on the held-out synthetic families (synthetic only: never the shared sets).

    python -m stfm_core.training.validate --checkpoint embedded=stfm_core/weights/student_lite.pt \
        --checkpoint new=runs/x/model.pt --suite --pairs 96 --texture-dir ../shared/data/train-photos
    """
    parser = argparse.ArgumentParser(prog="python -m stfm_core.training.validate", description=main.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", action="append", required=True, metavar="NAME=PATH")
    parser.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    parser.add_argument("--pairs", type=int, default=24, help="held-out seeds per pair family")
    parser.add_argument("--clips", type=int, default=24, help="held-out clips per sequence family")
    parser.add_argument("--clip-frames", type=int, default=SEQUENCE_FRAMES,
                        help="frames per clip (each through the front end)")
    parser.add_argument("--family", action="append", choices=VALIDATION_FAMILIES + EXTRA_FAMILIES + SEQUENCE_FAMILIES,
                        help="families to run (default: every pair family)")
    parser.add_argument("--texture-dir")
    parser.add_argument("--match-threshold", type=float,
                        help="theta_c for every checkpoint (default: each one's own setting)")
    parser.add_argument("--refine", choices=REFINEMENTS,
                        help="sub-pixel refinement for every checkpoint (default: each one's own setting)")
    parser.add_argument("--search-below", type=float,
                        help="rotation / scale search share for every checkpoint (default: each one's own setting)")
    parser.add_argument("--suite", action="store_true",
                        help="the promotion suite (every pair family at 640x480, streets and corridors also at "
                             "1008x304, then the clips through the front end) instead of --family / --size; the first "
                             "checkpoint is the baseline the others are judged against by the promotion rule")
    args = parser.parse_args(argv)
    if args.clips < 1 or args.clip_frames < 2 or args.pairs < 1:
        parser.error("--pairs and --clips must be at least 1, --clip-frames at least 2")
    if args.suite and args.family:
        parser.error("--suite runs its own families; leave out --family")
    runs = (list(PROMOTION_SUITE) if args.suite
            else [(family, args.size[0], args.size[1]) for family in args.family or VALIDATION_FAMILIES])
    if args.texture_dir is not None and not photo_paths(Path(args.texture_dir)):
        parser.error(f"--texture-dir {args.texture_dir}: no photos (.png / .jpg) there")
    if args.texture_dir is None and any(is_plane_family(family) for family, _, _ in runs):
        parser.error("the photo-plane family renders photos: give --texture-dir (e.g. ../shared/data/train-photos)")
    networks: list[tuple[str, STFMNet]] = []
    for spec in args.checkpoint:  # all loaded before the first (slow) family, so a bad path fails at once
        name, _, path = spec.partition("=")
        if not path:
            parser.error(f"--checkpoint wants NAME=PATH, got {spec!r}")
        if name in (known for known, _ in networks):
            parser.error(f"--checkpoint name {name!r} is given twice")
        try:
            overrides = {name: value for name, value in (("match_threshold", args.match_threshold),
                                                         ("refine", args.refine),
                                                         ("search_below", args.search_below)) if value is not None}
            loaded = checkpoints.load_checkpoint(path, **overrides)
            net = STFMNet(loaded.config)
            checkpoints.load_into(net, loaded.state_dict, path)
        except StfmError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        networks.append((name, net))
    # pair families: precision is the share of matches within 5e-4 epipolar distance; clips: the share of
    # VALID frames (AUC there is of the motions since the first frame of the front end's trajectory)
    print("| checkpoint | family | size | pairs / clips | AUC@5 | AUC@10 | AUC@20 | precision / valid % | matches | "
          "searched |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    auc10: dict[str, list[float]] = {}
    for name, net in networks:
        for family, width, height in runs:
            label = f"{name} {family} {width}x{height}"
            if family in SEQUENCE_FAMILIES:
                count = args.clips
                r = validate_sequences(net, count, width, height, args.texture_dir, family, progress=label,
                                       frames_per_clip=args.clip_frames)
                share = r["val_valid"]
            else:
                count = args.pairs
                r = validate(net, count, width, height, args.texture_dir, torch.device("cpu"), family, progress=label)
                share = r["val_precision"]
            auc10.setdefault(name, []).append(r["val_auc10"])
            searched = f"{r['val_searched']:.0f}" if "val_searched" in r else "-"  # clips: not counted
            print(f"| {name} | {family} | {width}x{height} | {count} | {r['val_auc5']:.1f} | "
                  f"{r['val_auc10']:.1f} | {r['val_auc20']:.1f} | {share:.1f} | {r['val_matches']:.0f} | "
                  f"{searched} |", flush=True)
            if "val_hauc5" in r:  # a plane family: its homography row, which the rule counts at 5 px
                auc10[name].append(r["val_hauc5"])
                print(f"| {name} | {family} {HOMOGRAPHY_ROW} | {width}x{height} | {count} | {r['val_hauc3']:.1f} | "
                      f"{r['val_hauc5']:.1f} | {r['val_hauc10']:.1f} | {share:.1f} | {r['val_matches']:.0f} | "
                      f"{searched} |", flush=True)
    if any(is_plane_family(family) for family, _, _ in runs):
        print(f"(rows `{HOMOGRAPHY_ROW}`: homography AUC of the mean corner error at 3 / 5 / 10 px in the three "
              "AUC columns; the others: pose AUC at 5 / 10 / 20 degrees)")
    if args.suite and len(networks) > 1:
        labels = [label for family, w, h in runs
                  for label in ([f"{family} {w}x{h}"] + ([f"{family} {HOMOGRAPHY_ROW} {w}x{h}"]
                                                        if is_plane_family(family) else []))]
        print(promotion_verdicts(auc10, labels))
    return 0


def promotion_verdicts(auc10: dict[str, list[float]], labels: list[str]) -> str:
    """The promotion rule per candidate against the first (baseline) checkpoint: nowhere more than
    PROMOTION_MAX_LOSS points behind at the middle AUC (pose 10 degrees, homography rows 5 px), and the
    mean of those over the suite beside the baseline's."""
    (base_name, base), *candidates = auc10.items()
    lines = [f"promotion rule: nowhere more than {PROMOTION_MAX_LOSS:g} points behind {base_name} at AUC@10 "
             "(homography rows: AUC@5 px)"]
    for name, values in candidates:
        deltas = [v - b for v, b in zip(values, base)]
        worst = min(range(len(deltas)), key=deltas.__getitem__)
        met = deltas[worst] >= -PROMOTION_MAX_LOSS
        lines.append(f"  {name}: {'met' if met else 'NOT met'} (worst {labels[worst]} {deltas[worst]:+.1f}); "
                     f"mean AUC@10 {sum(values) / len(values):.1f} against {sum(base) / len(base):.1f}")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
