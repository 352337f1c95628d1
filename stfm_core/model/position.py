"""2-D sine positional encoding of the coarse features."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class SinePositionEncoding(nn.Module):
    """Adds LoFTR's 2-D sine encoding: channels 4k..4k+3 = sin(x w_k), cos(x w_k), sin(y w_k), cos(y w_k).

    Positions count from 1. `temp_bug_fix=False` reproduces the frequencies of the released LoFTR and
    3DG-STFM checkpoints: there `-log(1e4) / d // 2` parses as `(-log(1e4) / d) // 2 == -1`, so
    w_k = exp(-2k) instead of 1e4^(-2k/(d/2)) (zju3dv/LoFTR#41). The table is built for the size asked
    and cached, so there is no fixed maximum image size.
    """

    def __init__(self, d_model: int, temp_bug_fix: bool = True) -> None:
        super().__init__()
        self.d_model = d_model
        self.temp_bug_fix = temp_bug_fix
        self._cache: dict[tuple[int, int, torch.device, torch.dtype], Tensor] = {}

    def frequencies(self) -> Tensor:
        steps = torch.arange(0, self.d_model // 2, 2).float()
        if self.temp_bug_fix:
            return torch.exp(steps * (-math.log(10000.0) / (self.d_model // 2)))
        return torch.exp(steps * (-math.log(10000.0) / self.d_model // 2))

    def table(self, h: int, w: int, device: torch.device, dtype: torch.dtype) -> Tensor:
        """(d_model, h, w) encoding."""
        key = (h, w, device, dtype)
        pe = self._cache.get(key)
        if pe is None:
            div = self.frequencies()[:, None, None]
            y = torch.arange(1, h + 1, dtype=torch.float32)[None, :, None].expand(1, h, w)
            x = torch.arange(1, w + 1, dtype=torch.float32)[None, None, :].expand(1, h, w)
            pe = torch.zeros(self.d_model, h, w)
            pe[0::4] = torch.sin(x * div)
            pe[1::4] = torch.cos(x * div)
            pe[2::4] = torch.sin(y * div)
            pe[3::4] = torch.cos(y * div)
            pe = pe.to(device=device, dtype=dtype)
            if len(self._cache) > 16:
                self._cache.clear()
            self._cache[key] = pe
        return pe

    def forward(self, x: Tensor) -> Tensor:
        """(B, C, H, W) -> (B, C, H, W)."""
        return x + self.table(x.shape[2], x.shape[3], x.device, x.dtype)[None]
