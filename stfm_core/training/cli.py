"""`stfm train teacher|student ...`"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import Optional

from .. import checkpoints
from ..config import PRESETS, preset_name
from ..data.mixture import MIXES
from ..errors import InputError, StfmError
from .trainer import TRAIN_SEED_SPACE, TrainConfig, Trainer, init_distributed


def _size(text: str) -> tuple[int, int]:
    """'640x480' -> (640, 480)"""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 640x480, got {text!r}") from None
    if width < 64 or height < 64 or width % 8 or height % 8:
        raise argparse.ArgumentTypeError(f"size {text!r}: both sides must be >= 64 and multiples of 8")
    return width, height


def _sample_index(text: str) -> int:
    """'20000' -> 20000, a sample index of the training seed space"""
    try:
        index = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not 0 <= index < TRAIN_SEED_SPACE:
        raise argparse.ArgumentTypeError(f"{index} is outside 0 ... {TRAIN_SEED_SPACE - 1} (the training seeds)")
    return index


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="stfm train", description="Train the RGB-D teacher or the distilled RGB "
                                "student on synthetic RGB-D rooms. Launch with torchrun for several processes.")
    p.add_argument("role", choices=["teacher", "student"])
    p.add_argument("--out", required=True, help="run directory: last.ckpt (full state), model.pt, log.csv")
    p.add_argument("--teacher", help="teacher checkpoint for distillation (student)")
    p.add_argument("--init", help="fine-tune: start from this checkpoint (same architecture as --model; a teacher "
                   "may start from an RGB student of the same widths, starting with its matches: see --depth-only)")
    p.add_argument("--unimodal", action="store_true", help="student without teacher (ground truth only)")
    p.add_argument("--freeze-bn", action="store_true",
                   help="fine-tune: BatchNorm layers in eval mode (their statistics stay the --init weights')")
    p.add_argument("--no-att", action="store_true", help="student with MQD but without the attentive loss")
    p.add_argument("--freeze-pretrained", action="store_true",
                   help="lite_xfeat: keep XFeat's pretrained CNN as released (no gradient, BatchNorm in eval mode)")
    p.add_argument("--fine-only", action="store_true",
                   help="fine-tune the sub-pixel refinement only (top-down branch, fine windows, fine transformer); "
                   "what finds the coarse matches stays the --init weights'")
    p.add_argument("--depth-only", action="store_true",
                   help="teacher on XFeat's backbone (--model lite_xfeat, --init a student): train only its depth "
                   "encoder; the RGB network stays the --init weights'")
    p.add_argument("--model", choices=sorted(PRESETS),
                   help="architecture preset (default: the one --init was built as, else lite); lite_xfeat: "
                   "lite on XFeat's CNN (the embedded student's; from a lite student: python -m "
                   "stfm_core.training.xfeat_init)")
    p.add_argument("--steps", type=int, default=100_000, help="total optimiser steps (also the schedule length)")
    p.add_argument("--minutes", type=float, help="stop after this wall time (checkpoint written)")
    p.add_argument("--batch-size", type=int, default=4, help="pairs per process and accumulation step")
    p.add_argument("--accumulate", type=int, default=1)
    p.add_argument("--lr", type=float, help="peak learning rate (default: 6e-3 * sqrt(global batch / 64))")
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    p.add_argument("--size-cycle", nargs="+", default=(), metavar="WxH", type=_size,
                   help="multi-scale: micro-batch m is rendered at the (m mod n)-th size, e.g. 320x240 640x480")
    p.add_argument("--precision", choices=["bf16", "fp32"], default="bf16")
    p.add_argument("--texture-dir", help="folder of photos used as textures (optional)")
    p.add_argument("--photo-fraction", type=float, default=0.5,
                   help="share of photo-plane pairs (with --texture-dir, data mix v1)")
    p.add_argument("--data-mix", choices=MIXES, default="v1",
                   help="v1: rooms + photo planes; v2: adds rotation, scale, streets, corridors, appearance changes")
    p.add_argument("--val-every", type=int, default=500)
    p.add_argument("--val-pairs", type=int, default=48)
    p.add_argument("--checkpoint-minutes", type=float, default=3.0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--seed", type=int, default=66)
    p.add_argument("--first-sample", type=_sample_index, default=0, metavar="K",
                   help="sample k of the run is synthetic seed sample_seed(K + k): a fine-tune with K at or above "
                   "the pairs its --init has seen trains on pairs that model never saw (default 0)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.ckpt if it exists")
    return p


def model_preset(name: Optional[str], init: Optional[str]) -> str:
    """``--model``, else the preset whose architecture the ``--init`` checkpoint has, else lite."""
    if name is not None:
        return name
    if init is None:
        return "lite"
    name = preset_name(checkpoints.load_checkpoint(init).config)
    if name is None:
        raise InputError(f"{init} was built as none of the presets {sorted(PRESETS)}; pass --model")
    return name


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    model = model_preset(args.model, args.init)
    return TrainConfig(role=args.role, model=model, out_dir=args.out, teacher_checkpoint=args.teacher,
                       init_checkpoint=args.init, freeze_batchnorm=args.freeze_bn,
                       freeze_pretrained=args.freeze_pretrained, fine_only=args.fine_only,
                       depth_only=args.depth_only,
                       use_mqd=not args.unimodal, use_attentive=not (args.unimodal or args.no_att),
                       batch_size=args.batch_size, accumulate=args.accumulate, width=args.size[0],
                       height=args.size[1], lr=args.lr, warmup_steps=args.warmup, max_steps=args.steps,
                       max_minutes=args.minutes, precision=args.precision, checkpoint_minutes=args.checkpoint_minutes,
                       val_every=args.val_every, val_pairs=args.val_pairs, texture_dir=args.texture_dir,
                       photo_fraction=args.photo_fraction,
                       data_mix=args.data_mix, size_cycle=tuple(args.size_cycle),
                       workers=args.workers, seed=args.seed, first_sample=args.first_sample)


def main(argv: Optional[list[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    device = init_distributed()
    try:  # a checkpoint that is missing, corrupt or of another architecture: a message, not a traceback
        cfg = config_from_args(args)
        trainer = Trainer(cfg, device)
    except StfmError as exc:
        print(f"stfm train: error: {exc}", file=sys.stderr)
        return 2
    if args.resume and trainer.resume():
        print(f"resumed {cfg.out_dir} at step {trainer.step}")
    model = trainer.run()
    if trainer.rank == 0:
        print(f"wrote {model} after {trainer.step} steps ({trainer.pairs_seen} pairs); config: "
              f"{dataclasses.asdict(cfg)}")
    return 0
