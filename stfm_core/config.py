"""Model configuration: one small dataclass, three presets.

`full` is LoFTR / 3DG-STFM as released (ResNet-FPN 128/196/256, L_c = 4, L_f = 1); `slim` halves the
coarse transformer (the paper's compression model); `lite` is the CPU default, narrow enough that the
student matches 320x240 pairs at >= 10 pairs/s on two cores.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping, Optional

from .errors import InputError
from .settings import SETTINGS, MatchSettings

BACKBONES = ("resnet_fpn", "xfeat")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of one model, and the matching settings it is used with by default.

    Architecture fields (fixed once a model is built): `in_channels` (1 grey = LoFTR, 3 RGB = student,
    4 RGB-D = teacher), `initial_dim` and `block_dims` (backbone widths; the coarse transformer works at
    `block_dims[2]` channels and the fine one at `block_dims[0]`), layer counts and head counts,
    `temp_bug_fix` (False reproduces the positional encoding the released checkpoints were trained with),
    `concat_coarse_feat`, `dsmax_temperature` (tau of the dual softmax the model was trained with),
    `backbone`: "resnet_fpn" (LoFTR's) or "xfeat" (XFeat's pretrained CNN bottom-up, stfm_core.model.xfeat;
    `initial_dim` unused; RGB-D through its depth encoder).

    `match`: the `MatchSettings` a `Matcher` of this model starts with (stfm_core.settings defines them,
    their ranges and defaults); `replace` and `from_dict` take their names too. The network and the
    trainer read `match_threshold`, `border_rm` and `window_size` through the properties below.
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
    dsmax_temperature: float = 0.1
    backbone: str = "resnet_fpn"
    match: MatchSettings = MatchSettings()

    def __post_init__(self) -> None:
        object.__setattr__(self, "block_dims", tuple(int(d) for d in self.block_dims))
        if self.in_channels not in (1, 3, 4):
            raise InputError(f"in_channels must be 1, 3 or 4, got {self.in_channels}")
        if self.backbone not in BACKBONES:
            raise InputError(f"backbone must be one of {BACKBONES}, got {self.backbone!r}")
        if len(self.block_dims) != 3:
            raise InputError(f"block_dims needs three widths, got {self.block_dims}")
        if self.initial_dim != self.block_dims[0]:
            raise InputError("initial_dim must equal block_dims[0] (layer1 has no projection)")
        for name, dim, heads in (("coarse", self.d_coarse, self.coarse_nhead),
                                 ("fine", self.d_fine, self.fine_nhead)):
            if dim % heads:
                raise InputError(f"{name} width {dim} is not divisible by {heads} heads")
        if not isinstance(self.match, MatchSettings):
            raise InputError(f"match must be MatchSettings, got {type(self.match).__name__}")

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

    @property
    def match_threshold(self) -> float:
        return self.match.match_threshold

    @property
    def border_rm(self) -> int:
        return self.match.border_rm

    @property
    def window_size(self) -> int:
        return self.match.window_size

    def replace(self, **overrides: Any) -> "ModelConfig":
        """A copy with some fields or match settings changed; unknown names are an error, not ignored."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - known - set(SETTINGS))
        if unknown:
            raise InputError(f"unknown config field(s) {unknown}; known: {sorted(known)} and the match "
                             f"settings {list(SETTINGS)}")
        settings = {k: overrides.pop(k) for k in list(overrides) if k in SETTINGS}
        if settings:
            overrides["match"] = overrides.get("match", self.match).replace(**settings)
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["block_dims"] = list(self.block_dims)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ModelConfig":
        """The inverse of to_dict; unknown keys are ignored. Configs stored before MatchSettings existed
        hold the settings as top-level keys: those are read, except `resize_long_side`, which was the
        speed default of the time (320 for lite) rather than a property of the weights, so that such a
        checkpoint matches at today's default resolution. For the same reason the `resize_long_side`
        of a config stored before `max_pixels` existed (640, the default then) is not read either."""
        known = {f.name for f in dataclasses.fields(cls)} - {"match"}
        fields_: dict[str, Any] = {k: (tuple(v) if k == "block_dims" else v) for k, v in d.items() if k in known}
        if isinstance(d.get("match"), Mapping):
            stored = d["match"]
            match = MatchSettings.from_dict(stored if "max_pixels" in stored
                                            else {k: v for k, v in stored.items() if k != "resize_long_side"})
        else:
            match = MatchSettings.from_dict({k: v for k, v in d.items() if k != "resize_long_side"})
        return cls(**fields_, match=match)


FULL = ModelConfig()
SLIM = ModelConfig(coarse_layers=2)
# Widths chosen by timing (scripts/bench_model.py): 32/64/128 ran at 6.6 pairs/s in fp32; 24/32/96 leaves
# margin over 10 (distillation only needs a teacher's coarse scores and fine expectations, which do not depend
# on widths; the embedded teacher is lite_xfeat with a depth encoder, its checkpoint carries its config).
LITE = ModelConfig(initial_dim=24, block_dims=(24, 32, 96), coarse_layers=2, coarse_nhead=8,
                   fine_layers=1, fine_nhead=4)

# The lite widths on XFeat's pretrained CNN: the lite student's top-down, transformers and fine stage fit it
# unchanged (stfm_core.training.xfeat_init builds it from them); with in_channels=4, the embedded teacher.
LITE_XFEAT = dataclasses.replace(LITE, backbone="xfeat")

PRESETS: dict[str, ModelConfig] = {"full": FULL, "slim": SLIM, "lite": LITE, "lite_xfeat": LITE_XFEAT}


def preset_name(config: ModelConfig) -> Optional[str]:
    """The preset ``config`` was built as (any input channels and matching settings), or None."""
    for name, candidate in PRESETS.items():
        if dataclasses.replace(config, in_channels=candidate.in_channels, match=candidate.match) == candidate:
            return name
    return None


def preset(name: str) -> ModelConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise InputError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
