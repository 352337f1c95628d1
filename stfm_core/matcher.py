"""The public API: `Matcher` (a model plus its live settings) and `MatchResult`."""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np
import torch

from . import checkpoints
from .config import ModelConfig, preset
from .errors import InputError, MissingWeightsError
from .model import STFMNet
from .preprocess import check_depth, check_image, normalise_images, prepare
from .refine import apply_refine
from .settings import MatchSettings, resolve_threads

WEIGHTS_DIR = Path(__file__).parent / "weights"
EMBEDDED = {"student": "student_lite.pt", "teacher": "teacher_lite.pt"}


@dataclass
class MatchResult:
    """Matches of one pair, in pixels of the images as given (x right, y down).

    keypoints0 / keypoints1 (N, 2) float32: refined matches (image 0 at its coarse cell, image 1 refined by
    the fine level, then with the `refine` setting "ncc" by patch correlation, `stfm_core.refine`; with
    "corners" image 0's point moves to the strongest corner of its cell first, whole pixels);
    confidence (N,) float32: dual-softmax score; coarse_keypoints0/1 (N, 2): coarse cell corners;
    fine_std (N,) float32: spread of the fine heatmap (window units, lower = sharper).
    """

    keypoints0: np.ndarray
    keypoints1: np.ndarray
    confidence: np.ndarray
    coarse_keypoints0: np.ndarray
    coarse_keypoints1: np.ndarray
    fine_std: np.ndarray

    def __len__(self) -> int:
        return int(self.keypoints0.shape[0])


class _Setting:
    """A Matcher attribute that reads and writes one field of `Matcher.settings` (checked on write)."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, matcher: Optional["Matcher"], owner: type) -> Any:
        return self if matcher is None else getattr(matcher.settings, self.name)

    def __set__(self, matcher: "Matcher", value: Any) -> None:
        matcher.settings = matcher.settings.replace(**{self.name: value})


class Matcher:
    """3DG-STFM / LoFTR matcher for numpy images.

    `Matcher("lite" | "slim" | "full" | ModelConfig, **overrides)` builds an UNTRAINED model (for
    training and benchmarks); `Matcher.from_pretrained()` loads the embedded student. `overrides`
    are config fields or match settings (`Matcher.from_pretrained(threads=1, precision="bf16")`).
    `settings` (a `stfm_core.settings.MatchSettings`: `match_threshold`, `window_size`, `border_rm`,
    `max_matches`, `resize_long_side`, `max_pixels`, `precision`, `refine`, `threads`) applies to the next
    `match` call; each setting is also an attribute (`matcher.match_threshold = 0.3`), checked when it is set.
    `threads` is applied to torch's process-wide thread count at each `match` call (0 = auto, see
    `stfm_core.settings.resolve_threads`): a script that sets `torch.set_num_threads(n)` itself and
    wants it kept passes `threads=n`.

    Example::

        matcher = Matcher.from_pretrained()
        result = matcher.match(rgb0, rgb1)          # uint8 HxWx3 arrays
        print(len(result), result.keypoints0[:3])
    """

    def __init__(self, config: Union[str, ModelConfig] = "lite", *, device: Union[str, torch.device] = "cpu",
                 _model: Optional[STFMNet] = None, **overrides: Any) -> None:
        cfg = preset(config) if isinstance(config, str) else config
        cfg = cfg.replace(**overrides) if overrides else cfg
        if _model is None:
            warnings.warn(f"Matcher({config!r}) has random weights; use Matcher.from_pretrained() to match images",
                          stacklevel=2)
            _model = STFMNet(cfg)
        self.config = cfg
        self.model = _model.eval()
        self.device = torch.device(device)
        # channels_last: oneDNN convolutions run ~25% faster on it on CPU; the state dict is unchanged
        # (torch's stubs leave memory_format out of Module.to's overloads; Module.to takes it)
        self.model.to(self.device, memory_format=torch.channels_last)  # type: ignore[call-overload]
        self.settings = cfg.match

    @classmethod
    def from_pretrained(cls, name_or_path: Optional[Union[str, Path]] = None, *,
                        device: Union[str, torch.device] = "cpu", **overrides: Any) -> "Matcher":
        """None: the embedded student; "teacher": the embedded RGB-D teacher; else a checkpoint path
        (the project's, an official LoFTR / 3DG-STFM Lightning file, or a plain state dict)."""
        path = resolve_weights(name_or_path)
        loaded = checkpoints.load_checkpoint(path, **overrides)
        model = STFMNet(loaded.config)
        checkpoints.load_into(model, loaded.state_dict, path)
        return cls(loaded.config, device=device, _model=model)

    # -- settings ------------------------------------------------------------------------------------
    match_threshold = _Setting()
    window_size = _Setting()
    border_rm = _Setting()
    max_matches = _Setting()
    resize_long_side = _Setting()
    max_pixels = _Setting()
    precision = _Setting()
    refine = _Setting()
    threads = _Setting()

    def __setattr__(self, name: str, value: Any) -> None:
        if name == "settings" and not isinstance(value, MatchSettings):
            raise InputError(f"Matcher.settings takes a MatchSettings, got {type(value).__name__}")
        super().__setattr__(name, value)

    @property
    def is_teacher(self) -> bool:
        return self.config.is_teacher

    def to(self, device: Union[str, torch.device]) -> "Matcher":
        self.device = torch.device(device)
        self.model.to(self.device, memory_format=torch.channels_last)  # type: ignore[call-overload]  # as above
        return self

    # -- matching ------------------------------------------------------------------------------------
    def match(self, image0: np.ndarray, image1: np.ndarray, depth0: Optional[np.ndarray] = None,
              depth1: Optional[np.ndarray] = None) -> MatchResult:
        """Match two uint8 images (HxW grey or HxWx3 RGB, any sizes). Depth (HxW float metres) is
        required for the teacher and ignored by the student."""
        image0, image1 = check_image(image0, "image0"), check_image(image1, "image1")
        if self.is_teacher:
            if depth0 is None or depth1 is None:
                raise InputError("the RGB-D teacher needs depth0 and depth1 (HxW float metres)")
            depth0, depth1 = check_depth(depth0, image0, "depth0"), check_depth(depth1, image1, "depth1")
        else:
            depth0 = depth1 = None
        threads = resolve_threads(self.threads)
        if torch.get_num_threads() != threads:  # process-wide: torch has no per-call setting
            torch.set_num_threads(threads)
        p0 = prepare(image0, depth0, self.resize_long_side, self.device, max_pixels=self.max_pixels)
        p1 = prepare(image1, depth1, self.resize_long_side, self.device, max_pixels=self.max_pixels)
        mask0, mask1 = p0.mask, p1.mask
        if (mask0 is None) != (mask1 is None):  # masks come in pairs
            mask0 = mask0 if mask0 is not None else torch.ones_like(p0.rgb[:, 0], dtype=torch.bool)
            mask1 = mask1 if mask1 is not None else torch.ones_like(p1.rgb[:, 0], dtype=torch.bool)
        x0 = normalise_images(p0.rgb, self.config.in_channels, p0.depth).contiguous(memory_format=torch.channels_last)
        x1 = normalise_images(p1.rgb, self.config.in_channels, p1.depth).contiguous(memory_format=torch.channels_last)
        autocast = (torch.autocast(self.device.type, dtype=torch.bfloat16) if self.precision == "bf16"
                    else contextlib.nullcontext())
        with torch.inference_mode(), autocast:
            m = self.model(x0, x1, mask0, mask1, match_threshold=self.match_threshold, border_rm=self.border_rm,
                           window_size=self.window_size)
        conf = m.confidence
        order = torch.argsort(conf, descending=True)
        if self.max_matches is not None:
            order = order[: self.max_matches]
        s0 = torch.tensor(p0.scale, device=conf.device)
        s1 = torch.tensor(p1.scale, device=conf.device)

        def out(t: torch.Tensor) -> np.ndarray:
            return t[order].float().cpu().numpy().astype(np.float32)

        # in the images as given: full resolution, also where the network saw less
        refined = apply_refine(self.refine, image0, image1, out(m.keypoints0 * s0), out(m.keypoints1 * s1),
                               max(p0.scale))
        kept = refined.kept
        return MatchResult(refined.keypoints0[kept], refined.keypoints1[kept], out(conf)[kept],
                           out(m.keypoints0_c * s0)[kept], out(m.keypoints1_c * s1)[kept], out(m.expec_f[:, 2])[kept])

    def __repr__(self) -> str:
        return (f"Matcher(backbone={self.config.backbone}, in_channels={self.config.in_channels}, "
                f"block_dims={self.config.block_dims}, "
                f"coarse_layers={self.config.coarse_layers}, threshold={self.match_threshold}, "
                f"window={self.window_size}, device={self.device}, precision={self.precision})")


def resolve_weights(name_or_path: Optional[Union[str, Path]]) -> Path:
    """Embedded weight names -> files in stfm_core/weights; paths pass through."""
    name = "student" if name_or_path is None else str(name_or_path)
    if name in EMBEDDED:
        path = WEIGHTS_DIR / EMBEDDED[name]
        if not path.is_file():
            raise MissingWeightsError(f"no embedded {name} weights in this installation ({path} is missing); "
                                      "train them with `stfm train` or pass a checkpoint path")
        return path
    return Path(name).expanduser()


__all__ = ["Matcher", "MatchResult"]
