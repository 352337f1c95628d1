"""One training step as a module, so DDP sees a single forward: images in, loss terms out."""

from __future__ import annotations

from typing import Optional

import torch
from torch import nn

from ..data.sample import PairBatch
from ..distill import FrozenTeacher
from ..losses import LossTerms, LossWeights, coarse_pair_weight, student_loss, teacher_loss
from ..model import STFMNet
from ..model.coarse import select_matches
from ..model.network import COARSE_SCALE
from ..preprocess import normalise_images
from ..supervision import coarse_supervision, fine_supervision, sample_training_matches


class TrainingStep(nn.Module):
    """Supervised (teacher / unimodal student) or distilled (student + frozen teacher) loss of a batch.

    Coarse matches for the fine level follow LoFTR's training recipe: the network's own mutual-nearest
    matches above threshold, subsampled, padded with random ground-truth matches (at least
    `pad_min`), at most `coarse_percent` of the candidate cells.
    """

    def __init__(self, net: STFMNet, teacher: Optional[FrozenTeacher] = None, *, use_mqd: bool = True,
                 use_attentive: bool = True, weights: LossWeights = LossWeights(), mqd_temperature: float = 2.0,
                 coarse_percent: float = 0.2, pad_min: int = 200, sparse_supervision: bool = False) -> None:
        super().__init__()
        self.net = net
        self.teacher = teacher
        self.use_mqd = use_mqd and teacher is not None
        self.use_attentive = use_attentive and teacher is not None
        self.weights = weights
        self.mqd_temperature = mqd_temperature
        self.coarse_percent = coarse_percent
        self.pad_min = pad_min
        self.sparse = sparse_supervision
        self.generator = torch.Generator()

    def forward(self, batch: PairBatch) -> LossTerms:
        cfg = self.net.config
        x0 = normalise_images(batch.image0, cfg.in_channels, batch.depth0).contiguous(memory_format=torch.channels_last)
        x1 = normalise_images(batch.image1, cfg.in_channels, batch.depth1).contiguous(memory_format=torch.channels_last)
        feats = self.net.encode(x0, x1, batch.mask0, batch.mask1)
        scores = self.net.score(feats)
        b = x0.shape[0]
        m0 = None if feats.mask0_c is None else feats.mask0_c.view(b, *feats.shape0_c)
        m1 = None if feats.mask1_c is None else feats.mask1_c.view(b, *feats.shape1_c)
        # Geometry needs fp32 (bf16 misplaces pixels). Every loader gives depth and K in the pixels of the
        # network input (MegaDepth's resize is applied to K and depth too), so no scale factors here.
        with torch.autocast(x0.device.type, enabled=False):
            sup = coarse_supervision(batch.depth0, batch.depth1, batch.K0, batch.K1, batch.T_0to1, batch.T_1to0,
                                     feats.shape0_c, feats.shape1_c, scale=COARSE_SCALE, mask0=m0, mask1=m1)
        pred = select_matches(scores.conf.detach().float(), cfg.match_threshold, cfg.border_rm, feats.shape0_c,
                              feats.shape1_c, feats.mask0_c, feats.mask1_c)
        cells = min(feats.feat_c0.shape[1], feats.feat_c1.shape[1]) * b
        chosen = sample_training_matches(pred.b_ids, pred.i_ids, pred.j_ids, sup,
                                         num_max=max(int(cells * self.coarse_percent), self.pad_min + 1),
                                         pad_min=self.pad_min, generator=self.generator)
        window = cfg.window_size
        expec_f = self.net.refine(feats, chosen.b_ids, chosen.i_ids, chosen.j_ids, window)
        with torch.autocast(x0.device.type, enabled=False):
            expec_f_gt = fine_supervision(sup, chosen.b_ids, chosen.i_ids, chosen.j_ids, window, 2)
        weight = (None if feats.mask0_c is None or feats.mask1_c is None
                  else coarse_pair_weight(feats.mask0_c, feats.mask1_c))
        if self.teacher is None:
            return teacher_loss(scores.conf, sup.conf_matrix_gt, expec_f, expec_f_gt, weights=self.weights,
                                coarse_weight=weight, sparse=self.sparse)
        t0 = normalise_images(batch.image0, 4, batch.depth0).contiguous(memory_format=torch.channels_last)
        t1 = normalise_images(batch.image1, 4, batch.depth1).contiguous(memory_format=torch.channels_last)
        taught = self.teacher(t0, t1, chosen.b_ids, chosen.i_ids, chosen.j_ids, window, batch.mask0, batch.mask1)
        return student_loss(scores.conf, sup.conf_matrix_gt, expec_f, expec_f_gt, scores.sim, taught.sim,
                            taught.expec_f, weights=self.weights, coarse_weight=weight, use_mqd=self.use_mqd,
                            use_attentive=self.use_attentive, temperature=self.mqd_temperature, sparse=self.sparse)
