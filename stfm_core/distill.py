"""The frozen RGB-D teacher, run at the student's coarse matches during distillation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor, nn

from .model import STFMNet


@dataclass
class TeacherOutputs:
    """Teacher predictions for one batch: sim (B, L, S) coarse logits (for MQD) and expec_f (M, 3) at the
    student's matches (for the attentive loss). Both carry no graph."""

    sim: Tensor
    expec_f: Tensor


class FrozenTeacher(nn.Module):
    """Wraps a trained teacher: parameters frozen, always in eval mode (BN uses its running statistics).

    The reference code called `.eval()` once and let Lightning switch the teacher back to training mode,
    so its BN statistics drifted during distillation; `train()` here never unfreezes it.
    """

    def __init__(self, teacher: STFMNet) -> None:
        super().__init__()
        if not teacher.config.is_teacher:
            raise ValueError("the teacher must take 4 input channels (RGB-D)")
        self.net = teacher
        for p in self.net.parameters():
            p.requires_grad_(False)
        self.net.eval()

    def train(self, mode: bool = True) -> "FrozenTeacher":
        super().train(False)
        return self

    @torch.no_grad()
    def forward(self, rgbd0: Tensor, rgbd1: Tensor, b_ids: Tensor, i_ids: Tensor, j_ids: Tensor, window_size: int,
                mask0: Optional[Tensor] = None, mask1: Optional[Tensor] = None) -> TeacherOutputs:
        """rgbd* (B, 4, H, W) normalised teacher input; ids (M,) the student's matches for the fine level."""
        feats = self.net.encode(rgbd0, rgbd1, mask0, mask1)
        scores = self.net.score(feats)
        return TeacherOutputs(scores.sim, self.net.refine(feats, b_ids, i_ids, j_ids, window_size))
