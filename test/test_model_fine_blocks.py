"""The fine map computed only in the blocks the match windows touch equals the dense map there."""

from __future__ import annotations

import pytest
import torch

from stfm_core.model.backbone import BLOCK_CELLS, ResNetFPN, windows_to_blocks
from stfm_core.model.fine import gather_windows


def trained_looking_backbone(in_channels: int, dims: tuple[int, int, int], size: tuple[int, int]) -> ResNetFPN:
    """Random weights with BatchNorm statistics that are not the identity (one training-mode pass)."""
    torch.manual_seed(0)
    backbone = ResNetFPN(in_channels, dims[0], dims)
    backbone.train()
    with torch.no_grad():
        backbone(torch.randn(2, in_channels, *size))
    return backbone.eval()


@pytest.mark.parametrize("size", [(240, 320), (200, 296), (64, 504)])  # blocks cut by the image edge too
@pytest.mark.parametrize("window_size", [3, 5, 9])
def test_block_fine_map_equals_dense_in_windows(size, window_size) -> None:
    backbone = trained_looking_backbone(3, (16, 24, 32), size)
    x = torch.randn(2, 3, *size)
    h_c, w_c = size[0] // 8, size[1] // 8
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        pyramid = backbone.bottom_up(x)
        dense = backbone.top_down(pyramid)
        for count in (1, 6, 30):
            b_ids = torch.randint(0, 2, (count,), generator=g)
            cells = torch.randint(0, h_c * w_c, (count,), generator=g)
            blocks = windows_to_blocks(b_ids, cells, (h_c, w_c), 2, 4, window_size)
            assert blocks.shape == (2, -(-h_c // BLOCK_CELLS), -(-w_c // BLOCK_CELLS))
            sparse = backbone.top_down(pyramid, blocks)
            assert sparse.shape == dense.shape
            want = gather_windows(dense, b_ids, cells, w_c, 4, window_size)
            got = gather_windows(sparse, b_ids, cells, w_c, 4, window_size)
            assert torch.allclose(got, want, atol=1e-4, rtol=1e-4), (got - want).abs().max()
            if blocks.float().mean() < 0.5:  # the point of it: most of the map was never computed
                assert (sparse == 0).float().mean() > 0.3


def test_windows_to_blocks_marks_every_touched_block() -> None:
    # cell (x=7, y=0) of a 16x16 grid: its 5-wide window spans fine columns 26..30, inside block 0;
    # cell x=8 starts at fine column 30, so its window reaches back into block 0 and forward into block 1.
    blocks = windows_to_blocks(torch.tensor([0, 0]), torch.tensor([7, 8]), (16, 16), 1, 4, 5)
    assert blocks[0, 0].tolist() == [True, True]
    assert not blocks[0, 1].any()
    only_seven = windows_to_blocks(torch.tensor([0]), torch.tensor([7]), (16, 16), 1, 4, 3)
    assert only_seven[0, 0].tolist() == [True, False]


def test_blocks_need_eval_mode() -> None:
    backbone = trained_looking_backbone(1, (8, 8, 16), (64, 128))
    backbone.train()
    pyramid = backbone.bottom_up(torch.randn(1, 1, 64, 128))  # coarse grid 8 x 16: blocks 1 x 2
    with pytest.raises(RuntimeError, match="eval mode"):
        backbone.top_down(pyramid, torch.tensor([[[True, False]]]))
