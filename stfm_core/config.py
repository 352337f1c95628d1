"""Model configuration: one small dataclass, three presets.

`full` is LoFTR / 3DG-STFM as released (ResNet-FPN 128/196/256, L_c = 4, L_f = 1); `slim` halves the
coarse transformer (the paper's compression model); `lite` is the CPU default, narrow enough that the
student matches 320x240 pairs at >= 10 pairs/s on two cores.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Optional

from .errors import InputError


@dataclass(frozen=True)
class ModelConfig:
    """Architecture and default matching settings of one model.

    Architecture fields (fixed once a model is built): `in_channels` (1 grey = LoFTR, 3 RGB = student,
    4 RGB-D = teacher), `initial_dim` and `block_dims` (backbone widths; the coarse transformer works at
    `block_dims[2]` channels and the fine one at `block_dims[0]`), layer counts and head counts,
    `temp_bug_fix` (False reproduces the positional encoding the released checkpoints were trained with),
    `concat_coarse_feat`.

    Matching settings (defaults; a live `Matcher` may change them between calls): `match_threshold`
    (theta_c), `border_rm` (coarse cells ignored at the border), `dsmax_temperature` (tau of the dual
    softmax), `window_size` (w of the fine window: odd, 3..9), `resize_long_side` (None keeps the input
    size), `max_matches` (None keeps all).
    """

    in_channels: int = 3
    initial_dim: int = 128
    block_dims: tuple[int, int, int] = (128, 196, 256)
    coarse_layers: int = 4
    coarse_nhead: int = 8
    fine_layers: int = 1
    fine_nhead: int = 8
    temp_bug_fix: bool = True
    concat_coarse_feat: bool = True
    match_threshold: float = 0.2
    border_rm: int = 2
    dsmax_temperature: float = 0.1
    window_size: int = 5
    resize_long_side: Optional[int] = 640
    max_matches: Optional[int] = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "block_dims", tuple(int(d) for d in self.block_dims))
        if self.in_channels not in (1, 3, 4):
            raise InputError(f"in_channels must be 1, 3 or 4, got {self.in_channels}")
        if len(self.block_dims) != 3:
            raise InputError(f"block_dims needs three widths, got {self.block_dims}")
        if self.initial_dim != self.block_dims[0]:
            raise InputError("initial_dim must equal block_dims[0] (layer1 has no projection)")
        for name, dim, heads in (("coarse", self.d_coarse, self.coarse_nhead),
                                 ("fine", self.d_fine, self.fine_nhead)):
            if dim % heads:
                raise InputError(f"{name} width {dim} is not divisible by {heads} heads")
        validate_match_settings(self.match_threshold, self.border_rm, self.window_size,
                                self.resize_long_side, self.max_matches)

    @property
    def d_coarse(self) -> int:
        """Channels of the 1/8 features and the coarse transformer."""
        return self.block_dims[2]

    @property
    def d_fine(self) -> int:
        """Channels of the 1/2 features and the fine transformer."""
        return self.block_dims[0]

    @property
    def is_teacher(self) -> bool:
        return self.in_channels == 4

    def replace(self, **overrides: Any) -> "ModelConfig":
        """A copy with some fields changed; unknown names are an error, not ignored."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise InputError(f"unknown config field(s) {unknown}; known: {sorted(known)}")
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["block_dims"] = list(self.block_dims)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: (tuple(v) if k == "block_dims" else v) for k, v in d.items() if k in known})


def validate_match_settings(match_threshold: float, border_rm: int, window_size: int,
                            resize_long_side: Optional[int], max_matches: Optional[int]) -> None:
    """Raise InputError naming the first setting out of range."""
    if not 0.0 <= float(match_threshold) <= 1.0:
        raise InputError(f"match_threshold must be in [0, 1], got {match_threshold}")
    if int(border_rm) != border_rm or border_rm < 0:
        raise InputError(f"border_rm must be a non-negative integer, got {border_rm}")
    if int(window_size) != window_size or window_size % 2 == 0 or not 3 <= window_size <= 9:
        raise InputError(f"window_size must be odd and in 3..9, got {window_size}")
    if resize_long_side is not None and (int(resize_long_side) != resize_long_side or resize_long_side < 64
                                         or resize_long_side > 2048):
        raise InputError(f"resize_long_side must be None or an integer in 64..2048, got {resize_long_side}")
    if max_matches is not None and (int(max_matches) != max_matches or max_matches < 1):
        raise InputError(f"max_matches must be None or a positive integer, got {max_matches}")


FULL = ModelConfig()
SLIM = ModelConfig(coarse_layers=2)
# Widths chosen by timing (scripts/bench_model.py): 32/64/128 ran at 6.6 pairs/s in fp32; 24/32/96 leaves
# margin over 10. The embedded teacher keeps 32/64/128 (its checkpoint carries its own config):
# distillation only needs its coarse scores and fine expectations, which do not depend on widths.
LITE = ModelConfig(initial_dim=24, block_dims=(24, 32, 96), coarse_layers=2, coarse_nhead=8,
                   fine_layers=1, fine_nhead=4, resize_long_side=320)

PRESETS: dict[str, ModelConfig] = {"full": FULL, "slim": SLIM, "lite": LITE}


def preset(name: str) -> ModelConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise InputError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
