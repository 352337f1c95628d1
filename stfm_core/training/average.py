"""Weight-space average of fine-tunes that start from the same weights (WiSE-FT).

    python -m stfm_core.training.average --out runs/wise/model.pt \\
        stfm_core/weights/student_lite.pt=0.5 runs/ft_s6/model.pt=0.5

A fine-tune trades some of what its initial weights did well for what the new data asks; averaging
the two in weight space (Wortsman et al., "Robust fine-tuning of zero-shot models", CVPR 2022) keeps
much of both, because a short fine-tune stays in the same basin as its start. The first source is
the shared start; every other must be a run whose ``meta.init`` is that file. Floating tensors are
averaged with the given weights (they must sum to 1); integer ones (BatchNorm batch counters) are the
first source's. The result is an ordinary checkpoint: ``meta.averaged`` lists the sources, and its
steps, pairs and wall time are the fine-tunes' (the start's own are in its history), so
``stfm_core.training.promote`` keeps the model card's cumulative table true. As every candidate, it is
chosen on the held-out synthetic validation only (never on ../shared/data).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Optional, Sequence

import torch
from torch import Tensor

from .. import checkpoints
from ..config import ModelConfig
from ..errors import CheckpointError

WEIGHT_SUM_TOLERANCE = 1e-6


def average(sources: Sequence[tuple[Path, float]]) -> tuple[dict[str, Tensor], ModelConfig, dict[str, Any]]:
    """State dict, config and meta of ``sum_k w_k * weights_k`` for ``sources`` [(path, w_k)]: the
    first is the shared initial weights, the others fine-tunes of it; raises CheckpointError."""
    if len(sources) < 2:
        raise CheckpointError("averaging needs at least two checkpoints: the start and a fine-tune of it")
    if any(w < 0 for _, w in sources) or abs(sum(w for _, w in sources) - 1.0) > WEIGHT_SUM_TOLERANCE:
        raise CheckpointError(f"the weights must be >= 0 and sum to 1, got {[w for _, w in sources]}")
    start_path = Path(sources[0][0])
    loaded = [checkpoints.load_checkpoint(path) for path, _ in sources]
    start = loaded[0]
    for (path, _), ckpt in zip(sources[1:], loaded[1:]):
        init = ckpt.meta.get("init")
        if not init or not Path(init).exists() or Path(init).resolve() != start_path.resolve():
            raise CheckpointError(f"{path} is not a fine-tune of {start_path} (its meta.init is {init!r}); "
                                  "only runs from the same start can be averaged")
        if ckpt.config.to_dict() != start.config.to_dict() or ckpt.state_dict.keys() != start.state_dict.keys():
            raise CheckpointError(f"{path} has another architecture than {start_path}")
    state: dict[str, Tensor] = {}
    for key, first in start.state_dict.items():
        if not first.is_floating_point():
            state[key] = first.clone()
            continue
        total = torch.zeros_like(first, dtype=torch.float64)
        for (path, w), ckpt in zip(sources, loaded):
            tensor = ckpt.state_dict[key]
            if tensor.shape != first.shape:
                raise CheckpointError(f"{path}: {key} has shape {tuple(tensor.shape)}, not {tuple(first.shape)}")
            total += w * tensor.double()
        state[key] = total.to(first.dtype)
    tunes = [ckpt.meta for ckpt in loaded[1:]]
    meta: dict[str, Any] = {
        "role": start.meta.get("role", "student"),
        "variant": "weight average",
        "init": str(start_path),
        "averaged": [{"path": str(path), "weight": float(w), "variant": ckpt.meta.get("variant")}
                     for (path, w), ckpt in zip(sources, loaded)],
        "steps": sum(int(m.get("steps", 0)) for m in tunes),
        "pairs_seen": sum(int(m.get("pairs_seen", 0)) for m in tunes),
        "wall_time_s": sum(float(m.get("wall_time_s", 0.0)) for m in tunes),
    }
    return state, start.config, meta


def _source(text: str) -> tuple[Path, float]:
    path, sep, weight = text.rpartition("=")
    try:
        if not sep or not path:
            raise ValueError
        return Path(path), float(weight)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected PATH=WEIGHT, got {text!r}") from None


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m stfm_core.training.average", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sources", nargs="+", type=_source, help="PATH=WEIGHT, the shared start first")
    parser.add_argument("--out", type=Path, required=True, help="the averaged model.pt to write")
    args = parser.parse_args(argv)
    return checkpoints.write_from_command(args.out, lambda: average(args.sources), lambda meta: (
        f"wrote {args.out}: {', '.join(f'{s[0]} x {s[1]:g}' for s in args.sources)}"))


if __name__ == "__main__":
    raise SystemExit(main())
