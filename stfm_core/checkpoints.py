"""Reading checkpoints: the project's own, official LoFTR / 3DG-STFM Lightning files, plain state dicts.

Everything goes through `torch.load(weights_only=True)`: a checkpoint can carry tensors and plain
containers, never code. The architecture is inferred from the tensor shapes, so a foreign checkpoint
needs no config file; what shapes cannot tell (`temp_bug_fix`, head counts) comes from the project's
own checkpoints or from the defaults of the released models.
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Union

import torch
from torch import Tensor

from .config import ModelConfig
from .errors import CheckpointError, StfmError

FORMAT = "stfm-checkpoint-v1"
_STRIP_PREFIXES = ("module.", "matcher.", "model.")


@dataclass
class LoadedCheckpoint:
    """A state dict ready for `STFMNet`, the config it implies, and where it came from."""

    state_dict: dict[str, Tensor]
    config: ModelConfig
    source: str  # "stfm", "lightning", "3dg-stfm-student", "state_dict"
    meta: dict[str, Any]


def save_model(path: Union[str, Path], state_dict: Mapping[str, Tensor], config: ModelConfig,
               meta: Optional[dict[str, Any]] = None) -> None:
    """Write the project's own inference checkpoint (weights, config, provenance), its folder made if
    missing; atomically (a temporary file, then a rename), so a crash never leaves half a file."""
    payload = {"format": FORMAT, "config": config.to_dict(), "model": {k: v.detach().cpu() for k, v in
                                                                          state_dict.items()},
               "meta": dict(meta or {})}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


Built = tuple[Mapping[str, Tensor], ModelConfig, dict[str, Any]]


def write_from_command(path: Union[str, Path], build: Callable[[], Built], done: Callable[[dict[str, Any]], str]
                       ) -> int:
    """The end of a command that makes a checkpoint: `build()` gives weights, config and meta, they are
    written to `path` and `done(meta)` printed; a user's mistake (a bad input checkpoint, an unwritable
    path) is a message and exit code 2 instead of a traceback. Returns the exit code."""
    try:
        state, config, meta = build()
        save_model(path, state, config, meta)
    except (StfmError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(done(meta))
    return 0


def read_file(path: Union[str, Path]) -> Any:
    """torch.load with weights_only=True and an error that says what is wrong with the file."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint not found: {path}")
    if not path.is_file():
        raise CheckpointError(f"checkpoint path is not a file: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for truncated / foreign files
        raise CheckpointError(f"cannot read checkpoint {path}: not a PyTorch checkpoint, truncated, or it holds "
                              f"objects other than tensors ({type(exc).__name__}: {str(exc).splitlines()[0][:200]})"
                              ) from exc


def load_checkpoint(path: Union[str, Path], **overrides: Any) -> LoadedCheckpoint:
    """Read any supported checkpoint and infer its config; `overrides` replace config fields or match
    settings."""
    raw = read_file(path)
    if not isinstance(raw, Mapping):
        raise CheckpointError(f"{path}: expected a dict of tensors, found {type(raw).__name__}")
    meta: dict[str, Any] = {}
    stored_config: Optional[dict[str, Any]] = None
    if raw.get("format") == FORMAT:
        source, state, stored_config, meta = "stfm", raw["model"], raw.get("config"), dict(raw.get("meta", {}))
    elif "state_dict" in raw and isinstance(raw["state_dict"], Mapping):
        state, source = raw["state_dict"], "lightning"
        if isinstance(raw.get("stfm_config"), Mapping):  # the project's training checkpoints
            source, stored_config = "stfm", raw["stfm_config"]
    elif "model" in raw and isinstance(raw["model"], Mapping) and isinstance(raw.get("config"), Mapping):
        state, stored_config, source = raw["model"], raw["config"], "stfm"
    else:
        state, source = raw, "state_dict"
    state = normalise_keys(state, path)
    if any(k.startswith("teacher.") for k in state):
        # 3DG-STFM student files also carry the frozen teacher they were distilled from.
        state = {k: v for k, v in state.items() if not k.startswith("teacher.")}
        source = "3dg-stfm-student"
    inferred = infer_config(state, path)
    if stored_config is not None:
        config = ModelConfig.from_dict({**stored_config, **_architecture(inferred)})
    else:
        # Shapes cannot tell the positional encoding; every released LoFTR / 3DG-STFM checkpoint but
        # LoFTR's indoor_ds_new uses the buggy one, so that is the default for foreign files. Match
        # settings: the defaults (stfm_core.settings).
        config = inferred.replace(temp_bug_fix=False)
    if overrides:
        config = config.replace(**overrides)
    return LoadedCheckpoint(state, config, source, meta)


def normalise_keys(state: Mapping[str, Any], path: Union[str, Path]) -> dict[str, Tensor]:
    """Drop the Lightning / DDP prefixes and anything that is not a network tensor."""
    out: dict[str, Tensor] = {}
    for key, value in state.items():
        if not isinstance(key, str) or not isinstance(value, Tensor):
            raise CheckpointError(f"{path}: entry {key!r} is not a named tensor")
        for prefix in _STRIP_PREFIXES:
            if key.startswith(prefix):
                key = key[len(prefix):]
                break
        out[key] = value
    return out


INPUT_CONV = "backbone.conv1.weight"
DEPTH_ENCODER = "backbone.depth_encoder."


def infer_config(state: Mapping[str, Tensor], path: Union[str, Path] = "<state dict>") -> ModelConfig:
    """Architecture from tensor shapes: input channels, widths, layer counts, fine fusion."""
    def shape(key: str) -> tuple[int, ...]:
        if key not in state:
            raise CheckpointError(f"{path}: not a LoFTR / 3DG-STFM checkpoint, key {key!r} is missing "
                                  f"(found e.g. {sorted(state)[:5]})")
        return tuple(state[key].shape)

    if "backbone.block_fusion.2.weight" in state:  # XFeat's CNN (stfm_core.model.xfeat): grey in, 3 taken
        # (and a depth channel where the teacher's depth encoder is there)
        backbone, in_channels = "xfeat", 4 if any(k.startswith(DEPTH_ENCODER) for k in state) else 3
        dims = (shape("backbone.layer1_outconv2.3.weight")[0], shape("backbone.layer1_outconv.weight")[0],
                shape("backbone.layer3_outconv.weight")[0])
        initial_dim = dims[0]
    else:
        backbone = "resnet_fpn"
        in_channels, initial_dim = shape("backbone.conv1.weight")[1], shape("backbone.conv1.weight")[0]
        dims = (shape("backbone.layer1.0.conv1.weight")[0], shape("backbone.layer2.0.conv1.weight")[0],
                shape("backbone.layer3.0.conv1.weight")[0])
    coarse = _count_layers(state, "loftr_coarse.layers.")
    fine = _count_layers(state, "loftr_fine.layers.")
    if coarse % 2 or fine % 2 or coarse == 0 or fine == 0:
        raise CheckpointError(f"{path}: expected pairs of self/cross layers, found {coarse} coarse and {fine} fine")
    d_coarse, d_fine = dims[2], dims[0]
    return ModelConfig(in_channels=in_channels, initial_dim=initial_dim, block_dims=dims, backbone=backbone,
                       coarse_layers=coarse // 2, fine_layers=fine // 2, coarse_nhead=_heads(d_coarse),
                       fine_nhead=_heads(d_fine),
                       concat_coarse_feat="fine_preprocess.merge_feat.weight" in state)


def _architecture(config: ModelConfig) -> dict[str, Any]:
    return {k: getattr(config, k) for k in ("in_channels", "initial_dim", "block_dims", "backbone",
                                            "coarse_layers", "fine_layers", "concat_coarse_feat")}


def _count_layers(state: Mapping[str, Tensor], prefix: str) -> int:
    ids = {int(m.group(1)) for k in state if (m := re.match(re.escape(prefix) + r"(\d+)\.", k))}
    return max(ids) + 1 if ids else 0


def _heads(d_model: int) -> int:
    # Head count is not in the weights; 8 is what every released model uses, narrower ones use fewer.
    for heads in (8, 4, 2, 1):
        if d_model % heads == 0 and d_model // heads >= 8:
            return heads
    return 1


def with_depth_input(state: Mapping[str, Tensor], teacher_state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """An RGB (3-channel) state dict made to fit the RGB-D teacher of the same widths, whose freshly built
    state dict is `teacher_state`: a ResNet-FPN's first convolution gets a zero kernel for the depth
    channel; an XFeat backbone gets the teacher's depth encoder as built (its output convolutions are zero).
    Either way the teacher starts as exactly the RGB network (same matches) and learns what depth adds (the
    paper's teacher and student share one architecture)."""
    out = dict(state)
    if INPUT_CONV not in state:
        added = {k: v for k, v in teacher_state.items() if k.startswith(DEPTH_ENCODER) and k not in state}
        if not added:
            raise CheckpointError("with_depth_input: neither a ResNet-FPN input convolution nor an XFeat depth "
                                  "encoder to add")
        out.update(added)
        return out
    weight = state[INPUT_CONV]
    if weight.shape[1] != 3:
        raise CheckpointError(f"with_depth_input wants an RGB checkpoint; its first convolution has "
                              f"{weight.shape[1]} input channels")
    out[INPUT_CONV] = torch.cat([weight, weight.new_zeros(weight.shape[0], 1, *weight.shape[2:])], dim=1)
    return out


def load_into(model: torch.nn.Module, state: Mapping[str, Tensor], path: Union[str, Path]) -> None:
    """Strict load that lists every missing, unexpected and mis-shaped key in one error."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = sorted(f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                   for k in set(own) & set(state) if own[k].shape != state[k].shape)
    if missing or unexpected or wrong:
        parts = []
        for title, items in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)):
            if items:
                shown = ", ".join(items[:12]) + (f", ... ({len(items)} in all)" if len(items) > 12 else "")
                parts.append(f"{title} keys: {shown}")
        raise CheckpointError(f"{path} does not fit the model: " + "; ".join(parts))
    model.load_state_dict(state, strict=True)
