"""Compare checkpoints on the held-out synthetic families: ``python -m stfm_core.training.validate``.

A module of its own (the functions are in `validation.py`) so that ``python -m`` runs it without the
package having imported it first.
"""

from __future__ import annotations

import argparse
import sys
from typing import Optional

import torch

from .. import checkpoints
from ..errors import StfmError
from ..model import STFMNet
from .validation import VALIDATION_FAMILIES, validate


def main(argv: Optional[list[str]] = None) -> int:
    """Compare checkpoints on the held-out synthetic families (synthetic only: never the shared sets).

    python -m stfm_core.training.validate --checkpoint old=stfm_core/weights/student_lite.pt \
        --checkpoint new=runs/x/model.pt --size 640 480 --pairs 24 --texture-dir ../shared/data/train-photos
    """
    parser = argparse.ArgumentParser(prog="python -m stfm_core.training.validate", description=main.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", action="append", required=True, metavar="NAME=PATH")
    parser.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    parser.add_argument("--pairs", type=int, default=24, help="held-out seeds per family")
    parser.add_argument("--family", action="append", choices=VALIDATION_FAMILIES,
                        help="families to run (default: all)")
    parser.add_argument("--texture-dir")
    parser.add_argument("--match-threshold", type=float,
                        help="theta_c for every checkpoint (default: each one's own setting)")
    args = parser.parse_args(argv)
    families = args.family or list(VALIDATION_FAMILIES)
    networks = []
    for spec in args.checkpoint:  # all loaded before the first (slow) family, so a bad path fails at once
        name, _, path = spec.partition("=")
        if not path:
            parser.error(f"--checkpoint wants NAME=PATH, got {spec!r}")
        try:
            overrides = {} if args.match_threshold is None else {"match_threshold": args.match_threshold}
            loaded = checkpoints.load_checkpoint(path, **overrides)
            net = STFMNet(loaded.config)
            checkpoints.load_into(net, loaded.state_dict, path)
        except StfmError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        networks.append((name, net))
    print("| checkpoint | family | pairs | AUC@5 | AUC@10 | AUC@20 | precision | matches |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for name, net in networks:
        for family in families:
            r = validate(net, args.pairs, args.size[0], args.size[1], args.texture_dir, torch.device("cpu"), family,
                         progress=f"{name} {family}")
            print(f"| {name} | {family} | {args.pairs} | {r['val_auc5']:.1f} | {r['val_auc10']:.1f} | "
                  f"{r['val_auc20']:.1f} | {r['val_precision']:.1f} | {r['val_matches']:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
