"""The public API: `Matcher` (a model plus its live settings) and `MatchResult`."""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np
import torch

from . import checkpoints, search
from .config import ModelConfig, preset
from .errors import InputError, MissingWeightsError
from .model import STFMNet
from .model.network import COARSE_SCALE
from .preprocess import check_depth, check_image, network_size, normalise_images, prepare
from .refine import apply_refine
from .search import SEARCH_MARGIN, SEARCH_RESOLUTION, Hypothesis, View, consistent_matches, make_view, search_size
from .settings import MatchSettings, resolve_threads

WEIGHTS_DIR = Path(__file__).parent / "weights"
EMBEDDED = {"student": "student_lite.pt", "teacher": "teacher_lite.pt"}


# The share of a pair's matches that must be refined for the refined ones alone to carry its geometry
# (`precise_matches`); below it the pair correlates poorly throughout (e.g. a strong change of light).
REFINED_ONLY_SHARE = 0.3


def precise_matches(refined: Optional[np.ndarray], count: int, share: float = REFINED_ONLY_SHARE) -> np.ndarray:
    """(count,) bool: the matches a pose is estimated from. The refined ones (``MatchResult.refined``,
    (count,) bool: as precise as SIFT's, the others 2-3x less) when they are at least ``share`` of
    all (1: only when all are, i.e. always all); all when there is no such flag (None, or another
    length) or too few are refined."""
    if refined is None or np.shape(refined) != (count,):
        return np.ones(count, bool)
    refined = np.asarray(refined, bool)
    return refined.copy() if count and refined.sum() >= share * count else np.ones(count, bool)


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
    # the view of the rotation / scale search the matches were found in (`stfm_core.search`); None: the
    # images as given (always, with search_below 0)
    searched: Optional[Hypothesis] = None
    # (N,) bool: image 1's point was placed by the patch correlation at full resolution (`refine` ncc or
    # corners; as precise as SIFT's, the others 2-3x less: stfm_core.refine); None: not refined
    refined: Optional[np.ndarray] = None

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
    `max_matches`, `resize_long_side`, `max_pixels`, `precision`, `refine`, `search_below`, `threads`)
    applies to the next `match` call; each setting is also an attribute (`matcher.match_threshold = 0.3`),
    checked when it is set.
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
    search_below = _Setting()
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
        sizes = [network_size(image.shape[1], image.shape[0], self.resize_long_side, self.max_pixels)[:2]
                 for image in (image0, image1)]
        views = (make_view(image0, sizes[0], depth=depth0), make_view(image1, sizes[1], depth=depth1))
        found = self._network_matches(*views)
        if self.search_below > 0.0:
            found = self._search(found, image0, image1, depth0, depth1, sizes)
        refined = apply_refine(self.refine, image0, image1, found.keypoints0, found.keypoints1,
                               max(image0.shape[1] / sizes[0][0], image0.shape[0] / sizes[0][1]))
        kept = refined.kept
        return MatchResult(refined.keypoints0[kept], refined.keypoints1[kept], found.confidence[kept],
                           found.coarse_keypoints0[kept], found.coarse_keypoints1[kept], found.fine_std[kept],
                           found.searched, None if self.refine == "off" else refined.moved[kept])

    def _search(self, first: MatchResult, image0: np.ndarray, image1: np.ndarray,
                depth0: Optional[np.ndarray], depth1: Optional[np.ndarray],
                sizes: list[tuple[int, int]]) -> MatchResult:
        """The rotation and scale search of `stfm_core.search` after the first pass (`first`, at the working
        `sizes`) if that has fewer consistent matches than `search_below` of image 0's coarse cells:
        the hypotheses (in two stages, `search.FIRST_STAGE` and `search.second_stage`) at SEARCH_RESOLUTION
        of the working sizes, then the most consistent one at the working sizes, returned if it has more
        than SEARCH_MARGIN times the consistent matches of `first`."""
        # one pixel of the working resolution (of SEARCH_RESOLUTION's, in the low-resolution passes) for every
        # pass: a shrunk view's coarser pixels would otherwise admit more scattered matches as consistent
        pixel = max(image0.shape[1] / sizes[0][0], image1.shape[1] / sizes[1][0])

        def consistent(result: MatchResult, resolution: float) -> int:
            return consistent_matches(result.keypoints0, result.keypoints1, pixel / resolution)

        score = consistent(first, 1.0)
        if score >= self.search_below * sizes[0][0] * sizes[0][1] / COARSE_SCALE**2:
            return first

        def views_of(hypothesis: Hypothesis, resolution: float) -> tuple[View, View]:
            shrink0, shrink1 = hypothesis.scales()
            return (make_view(image0, search_size(sizes[0], shrink0 * resolution), depth=depth0),
                    make_view(image1, search_size(sizes[1], shrink1 * resolution), hypothesis.turn_deg, depth1))

        def best_of(hypotheses: tuple[Hypothesis, ...]) -> tuple[int, Hypothesis]:
            scores = [consistent(self._network_matches(*views_of(h, SEARCH_RESOLUTION)), SEARCH_RESOLUTION)
                      for h in hypotheses]
            return max(zip(scores, hypotheses), key=lambda scored: scored[0])  # ties: the first

        best = best_of(search.FIRST_STAGE)
        then = search.second_stage(best[1])
        if then:
            best = max(best, best_of(then), key=lambda scored: scored[0])
        found = self._network_matches(*views_of(best[1], 1.0))
        if consistent(found, 1.0) <= SEARCH_MARGIN * score:
            return first
        found.searched = best[1]
        return found

    def _network_matches(self, view0: View, view1: View) -> MatchResult:
        """The network's matches between two views as they are (strongest first, at most max_matches), in
        pixels of the images as given; `refine` not applied."""
        p0 = prepare(view0.image, view0.depth, None, self.device)
        p1 = prepare(view1.image, view1.depth, None, self.device)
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
        order = torch.argsort(m.confidence, descending=True)
        if self.max_matches is not None:
            order = order[: self.max_matches]

        def out(t: torch.Tensor) -> np.ndarray:
            return t[order].float().cpu().numpy().astype(np.float32)

        return MatchResult(view0.to_image(out(m.keypoints0)), view1.to_image(out(m.keypoints1)), out(m.confidence),
                           view0.to_image(out(m.keypoints0_c)), view1.to_image(out(m.keypoints1_c)),
                           out(m.expec_f[:, 2]))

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
