"""The assembled network: images in, coarse and fine matches out, every step callable on its own.

The trainer calls the steps one by one (it needs the coarse scores for the losses and inserts ground
truth matches before the fine level); inference calls `forward`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..config import ModelConfig
from .attention import FeatureTransformer
from .backbone import Pyramid, ResNetFPN, TopDownFPN, windows_to_blocks
from .coarse import CoarseMatches, CoarseScores, cell_keypoints, dual_softmax, select_matches, streamed_matches
from .fine import FineWindows, expectation
from .position import SinePositionEncoding
from .xfeat import XFeatFPN

COARSE_SCALE = 8  # coarse map = 1/8 of the input
FINE_SCALE = 2  # fine map = 1/2 of the input


@dataclass
class CoarseFeatures:
    """Transformed coarse features of one batch of pairs, and what their fine maps are made from.

    feat_c0 (B, L, Cc), feat_c1 (B, S, Cc); pyramids: the backbone's Pyramid of each image, or a single
    one of 2B images (image 0 batch, then image 1 batch) when both have one size, so that the fine maps
    are computed in one call, where they are needed (`STFMNet.fine_maps`);
    shape0_c = (H0/8, W0/8), shape1_c; mask0_c (B, L) / mask1_c (B, S) bool or None (True = valid cell).
    """

    feat_c0: Tensor
    feat_c1: Tensor
    pyramids: tuple[Pyramid, ...]
    shape0_c: tuple[int, int]
    shape1_c: tuple[int, int]
    mask0_c: Optional[Tensor]
    mask1_c: Optional[Tensor]


@dataclass
class NetworkMatches:
    """The network's matches of a batch, in network-input pixels (tensors; Matcher turns them into a
    MatchResult per pair, in image pixels). All (M,) or (M, k).

    b_ids, i_ids, j_ids: batch index and coarse cells; confidence: dual-softmax score;
    keypoints0_c / keypoints1_c: cell corners; keypoints0 = keypoints0_c; keypoints1: refined;
    expec_f (M, 3): fine offset in window coordinates and its std; scores: the dense coarse scores, or None
    when the coarse matches were streamed (the default at inference: the (B, L, S) matrix is never built).
    """

    b_ids: Tensor
    i_ids: Tensor
    j_ids: Tensor
    confidence: Tensor
    keypoints0_c: Tensor
    keypoints1_c: Tensor
    keypoints0: Tensor
    keypoints1: Tensor
    expec_f: Tensor
    scores: Optional[CoarseScores]


class STFMNet(nn.Module):
    """LoFTR / 3DG-STFM matcher network. Submodule names are those of the released checkpoints."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone: TopDownFPN = (
            XFeatFPN(config.block_dims, depth_input=config.in_channels == 4) if config.backbone == "xfeat" else
            ResNetFPN(config.in_channels, config.initial_dim, config.block_dims))
        self.pos_encoding = SinePositionEncoding(config.d_coarse, config.temp_bug_fix)
        self.loftr_coarse = FeatureTransformer(config.d_coarse, config.coarse_nhead,
                                               ["self", "cross"] * config.coarse_layers)
        self.fine_preprocess = FineWindows(config.d_coarse, config.d_fine, config.concat_coarse_feat)
        self.loftr_fine = FeatureTransformer(config.d_fine, config.fine_nhead, ["self", "cross"] * config.fine_layers)

    def coarse_modules(self) -> list[nn.Module]:
        """What decides the coarse matches: the backbone's bottom-up and the coarse transformer (the
        fine map's top-down branch, the fine windows and the fine transformer only refine them)."""
        return [*self.backbone.bottom_up_modules(), self.pos_encoding, self.loftr_coarse]

    def encode(self, image0: Tensor, image1: Tensor, mask0: Optional[Tensor] = None,
               mask1: Optional[Tensor] = None) -> CoarseFeatures:
        """image* (B, in_channels, H*, W*) normalised, H and W multiples of 8; mask* (B, H*, W*) bool
        (True = real pixel, for padded inputs) -> CoarseFeatures."""
        for name, image in (("image0", image0), ("image1", image1)):
            if image.shape[1] != self.config.in_channels:
                raise ValueError(f"{name} has {image.shape[1]} channels, the model takes {self.config.in_channels}")
            if image.shape[2] % COARSE_SCALE or image.shape[3] % COARSE_SCALE:
                raise ValueError(f"{name} is {tuple(image.shape[2:])}: height and width must be multiples of 8")
        if image0.shape == image1.shape:  # one backbone call for both: half the launches
            pyramids: tuple[Pyramid, ...] = (self.backbone.bottom_up(torch.cat([image0, image1], dim=0)),)
            c0, c1 = pyramids[0].coarse.chunk(2)
        else:
            pyramids = (self.backbone.bottom_up(image0), self.backbone.bottom_up(image1))
            c0, c1 = pyramids[0].coarse, pyramids[1].coarse
        shape0_c, shape1_c = (c0.shape[2], c0.shape[3]), (c1.shape[2], c1.shape[3])
        feat_c0 = self.pos_encoding(c0).flatten(2).transpose(1, 2)
        feat_c1 = self.pos_encoding(c1).flatten(2).transpose(1, 2)
        mask0_c = _coarse_mask(mask0, shape0_c)
        mask1_c = _coarse_mask(mask1, shape1_c)
        feat_c0, feat_c1 = self.loftr_coarse(feat_c0, feat_c1, mask0_c, mask1_c)
        return CoarseFeatures(feat_c0, feat_c1, pyramids, shape0_c, shape1_c, mask0_c, mask1_c)

    def score(self, feats: CoarseFeatures) -> CoarseScores:
        return dual_softmax(feats.feat_c0, feats.feat_c1, self.config.dsmax_temperature, feats.mask0_c,
                            feats.mask1_c)

    def fine_maps(self, feats: CoarseFeatures, b_ids: Tensor, i_ids: Tensor, j_ids: Tensor,
                  window_size: int) -> tuple[Tensor, Tensor]:
        """Fine maps feat_f0 (B, Cf, H0/2, W0/2), feat_f1 (B, Cf, H1/2, W1/2) for windows at the matches (M,).

        In eval mode only the blocks the windows touch are computed (the rest is zero); in training the
        whole maps, since BatchNorm then takes its statistics over them.
        """
        b = feats.feat_c0.shape[0]
        stride = COARSE_SCALE // FINE_SCALE
        if self.training:
            blocks0 = blocks1 = None
        else:
            blocks0 = windows_to_blocks(b_ids, i_ids, feats.shape0_c, b, stride, window_size)
            blocks1 = windows_to_blocks(b_ids, j_ids, feats.shape1_c, b, stride, window_size)
        if len(feats.pyramids) == 1:
            blocks = None if blocks0 is None or blocks1 is None else torch.cat([blocks0, blocks1])
            feat_f0, feat_f1 = self.backbone.top_down(feats.pyramids[0], blocks).chunk(2)
            return feat_f0, feat_f1
        return (self.backbone.top_down(feats.pyramids[0], blocks0),
                self.backbone.top_down(feats.pyramids[1], blocks1))

    def refine(self, feats: CoarseFeatures, b_ids: Tensor, i_ids: Tensor, j_ids: Tensor,
               window_size: int) -> Tensor:
        """Fine expectation at the given coarse matches (M,) -> expec_f (M, 3)."""
        if b_ids.numel() == 0:
            return feats.feat_c0.new_zeros((0, 3), dtype=torch.float32)
        feat_f0, feat_f1 = self.fine_maps(feats, b_ids, i_ids, j_ids, window_size)
        stride = COARSE_SCALE // FINE_SCALE
        # Always fp32: in bf16 the backward of the 25-way heatmap expectation was off by 1e4 (gradient norm
        # 469 vs 0.01 in fp32 for the same batch), which drowned the coarse losses; the fine level is cheap.
        with torch.autocast(feat_f0.device.type, enabled=False):
            win0, win1 = self.fine_preprocess(feat_f0.float(), feat_f1.float(), feats.feat_c0.float(),
                                              feats.feat_c1.float(), b_ids, i_ids, j_ids, feats.shape0_c[1],
                                              feats.shape1_c[1], stride, window_size)
            win0, win1 = self.loftr_fine(win0, win1)
            return expectation(win0, win1)

    def forward(self, image0: Tensor, image1: Tensor, mask0: Optional[Tensor] = None, mask1: Optional[Tensor] = None,
                *, match_threshold: Optional[float] = None, border_rm: Optional[int] = None,
                window_size: Optional[int] = None, dense_coarse: bool = False) -> NetworkMatches:
        """Images (B, C, H, W) -> NetworkMatches. Settings default to the config's.

        The coarse matches are streamed (`streamed_matches`: memory O(N x tile) instead of the N x N
        dual-softmax matrix); `dense_coarse=True` builds the matrix as training does and returns it in
        `NetworkMatches.scores` (the same matches; kept for tests and the benchmark's baseline).
        """
        cfg = self.config
        threshold = cfg.match_threshold if match_threshold is None else match_threshold
        border = cfg.border_rm if border_rm is None else border_rm
        window = cfg.window_size if window_size is None else window_size
        feats = self.encode(image0, image1, mask0, mask1)
        scores: Optional[CoarseScores] = None
        if dense_coarse:
            scores = self.score(feats)
            coarse = select_matches(scores.conf, threshold, border, feats.shape0_c, feats.shape1_c, feats.mask0_c,
                                    feats.mask1_c)
        else:
            coarse = streamed_matches(feats.feat_c0, feats.feat_c1, cfg.dsmax_temperature, threshold, border,
                                      feats.shape0_c, feats.shape1_c, feats.mask0_c, feats.mask1_c)
        expec_f = self.refine(feats, coarse.b_ids, coarse.i_ids, coarse.j_ids, window)
        return assemble_matches(coarse, expec_f, scores, feats, window)


def assemble_matches(coarse: CoarseMatches, expec_f: Tensor, scores: Optional[CoarseScores], feats: CoarseFeatures,
                     window_size: int) -> NetworkMatches:
    """Pixel coordinates of coarse matches and their fine refinement (network-input pixels)."""
    kpts0_c = cell_keypoints(coarse.i_ids, feats.shape0_c[1], COARSE_SCALE)
    kpts1_c = cell_keypoints(coarse.j_ids, feats.shape1_c[1], COARSE_SCALE)
    kpts1_f = kpts1_c + expec_f[:, :2].float() * (window_size // 2) * FINE_SCALE
    return NetworkMatches(coarse.b_ids, coarse.i_ids, coarse.j_ids, coarse.confidence.float(), kpts0_c, kpts1_c,
                          kpts0_c, kpts1_f, expec_f, scores)


def _coarse_mask(mask: Optional[Tensor], shape_c: tuple[int, int]) -> Optional[Tensor]:
    """(B, H, W) pixel mask -> (B, h*w) cell mask, nearest sampling as the reference code does."""
    if mask is None:
        return None
    cells = F.interpolate(mask[:, None].float(), size=shape_c, mode="nearest")[:, 0] > 0.5
    return cells.flatten(1)
