"""ResNet-FPN 8/2: 1/8 coarse and 1/2 fine feature maps (LoFTR's backbone, any input channel count).

Attribute names follow the released checkpoints (`conv1`, `layer1` ... `layer1_outconv2`) so their
state dicts load without renaming.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

BLOCK_CELLS = 8  # side of a top-down block, in coarse cells (32 px of the fine map, 16 of the 1/4 map)
# Above this share of blocks the halos of the blocks cost more than the skipped blocks save: go dense.
DENSE_ABOVE = 0.7


def conv1x1(in_planes: int, out_planes: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_planes, out_planes, kernel_size=1, stride=stride, padding=0, bias=False)


def conv3x3(in_planes: int, out_planes: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_planes, out_planes, kernel_size=3, stride=stride, padding=1, bias=False)


def conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d, x: Tensor) -> Tensor:
    """bn(conv(x)). In eval mode one convolution with the BatchNorm folded into its weights and bias:
    the same numbers, one pass less over the map (the fold itself costs next to nothing)."""
    if bn.training or bn.running_mean is None or bn.running_var is None:
        return bn(conv(x))  # batch statistics (training, or no running ones kept): nothing to fold
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    return F.conv2d(x, conv.weight * scale[:, None, None, None], bn.bias - bn.running_mean * scale, conv.stride,
                    conv.padding)


def _leading_conv_bn(convs: nn.Sequential) -> tuple[nn.Conv2d, nn.BatchNorm2d]:
    """The convolution and BatchNorm `convs` starts with (nn.Sequential's items are typed as Module)."""
    return cast(nn.Conv2d, convs[0]), cast(nn.BatchNorm2d, convs[1])


class BasicBlock(nn.Module):
    """conv3x3-BN-ReLU-conv3x3-BN plus a (projected when strided) shortcut, then ReLU."""

    def __init__(self, in_planes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = conv3x3(in_planes, planes, stride)
        self.conv2 = conv3x3(planes, planes)
        self.bn1 = nn.BatchNorm2d(planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None if stride == 1 else nn.Sequential(conv1x1(in_planes, planes, stride),
                                                                 nn.BatchNorm2d(planes))

    def forward(self, x: Tensor) -> Tensor:
        y = self.relu(conv_bn(self.conv1, self.bn1, x))
        y = conv_bn(self.conv2, self.bn2, y)
        if self.downsample is not None:
            x = conv_bn(*_leading_conv_bn(self.downsample), x)
        return self.relu(x + y)


class Pyramid(NamedTuple):
    """Bottom-up activations the top-down (fine) branch starts from.

    half (B, d1, H/2, W/2): layer1 output; quarter (B, d2, H/4, W/4): layer2 output;
    coarse (B, d3, H/8, W/8): the coarse feature map (layer3 through its 1x1 head).
    """

    half: Tensor
    quarter: Tensor
    coarse: Tensor

    def chunk(self) -> tuple["Pyramid", "Pyramid"]:
        """Split a pyramid of 2B images into the first B and the last B."""
        (h0, h1), (q0, q1), (c0, c1) = self.half.chunk(2), self.quarter.chunk(2), self.coarse.chunk(2)
        return Pyramid(h0, q0, c0), Pyramid(h1, q1, c1)


class TopDownFPN(nn.Module):
    """The top-down (fine) branch shared by the backbones: from a Pyramid to the fine map
    (B, block_dims[0], H/2, W/2). Subclasses build the bottom-up part and call `_build_top_down` with the
    channel counts of their Pyramid's half and quarter maps (`bias`: whether the 1x1 convolutions that read
    them have one; LoFTR's do not)."""

    def _build_top_down(self, half_in: int, quarter_in: int, block_dims: tuple[int, int, int],
                        bias: bool = False) -> None:
        d1, d2, d3 = block_dims
        self.layer2_outconv = nn.Conv2d(quarter_in, d3, 1, bias=bias)
        self.layer2_outconv2 = nn.Sequential(conv3x3(d3, d3), nn.BatchNorm2d(d3), nn.LeakyReLU(), conv3x3(d3, d2))
        self.layer1_outconv = nn.Conv2d(half_in, d2, 1, bias=bias)
        self.layer1_outconv2 = nn.Sequential(conv3x3(d2, d2), nn.BatchNorm2d(d2), nn.LeakyReLU(), conv3x3(d2, d1))

    TOP_DOWN = ("layer2_outconv", "layer2_outconv2", "layer1_outconv", "layer1_outconv2")

    def bottom_up_modules(self) -> list[nn.Module]:
        """The layers of `bottom_up` (everything but the top-down branch): all the coarse map depends on."""
        return [module for name, module in self.named_children() if name not in self.TOP_DOWN]

    def bottom_up(self, x: Tensor) -> Pyramid:
        raise NotImplementedError

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Dense coarse and fine maps (see the class docstring)."""
        pyramid = self.bottom_up(x)
        return pyramid.coarse, self.top_down(pyramid)

    def top_down(self, pyramid: Pyramid, blocks: Optional[Tensor] = None) -> Tensor:
        """Fine map (B, d1, H/2, W/2) from a Pyramid.

        blocks (B, ceil(h/BLOCK_CELLS), ceil(w/BLOCK_CELLS)) bool over the coarse grid (h, w) = (H/8, W/8):
        the map is computed only inside the True blocks (exactly as the dense map there) and is zero
        elsewhere; None computes it everywhere. Half of the backbone's work is this branch and only the
        fine windows at the matches read it, so at inference it is computed where they lie. Blocks need
        eval mode: in training BatchNorm takes its statistics over the whole map.
        """
        up2 = self.layer2_outconv(pyramid.quarter) + _upsample2x(pyramid.coarse)
        if blocks is None or blocks.float().mean() > DENSE_ABOVE:
            x2_out = _conv_pair(self.layer2_outconv2, up2)
            return _conv_pair(self.layer1_outconv2, self.layer1_outconv(pyramid.half) + _upsample2x(x2_out))
        if self.training:
            raise RuntimeError("top_down with blocks needs eval mode (BatchNorm statistics are per map)")
        # The 1/2-map blocks read the 1/4 map through a bilinear upsampling: up to 2 rows and columns into
        # the neighbouring 1/4 blocks, so those are computed too.
        quarter_blocks = F.max_pool2d(blocks[:, None].float(), 3, stride=1, padding=1)[:, 0] > 0
        if quarter_blocks.float().mean() > DENSE_ABOVE:
            x2_out = _conv_pair(self.layer2_outconv2, up2)
        else:
            x2_out = _conv_pair_in_blocks(self.layer2_outconv2, up2, quarter_blocks, 2 * BLOCK_CELLS)
        up1 = self.layer1_outconv(pyramid.half) + _upsample2x(x2_out)
        return _conv_pair_in_blocks(self.layer1_outconv2, up1, blocks, 4 * BLOCK_CELLS)


class ResNetFPN(TopDownFPN):
    """(B, in_channels, H, W) -> coarse (B, block_dims[2], H/8, W/8), fine (B, block_dims[0], H/2, W/2).

    H and W must be multiples of 8.
    """

    def __init__(self, in_channels: int, initial_dim: int, block_dims: tuple[int, int, int]) -> None:
        super().__init__()
        d1, d2, d3 = block_dims
        self.conv1 = nn.Conv2d(in_channels, initial_dim, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(initial_dim)
        self.relu = nn.ReLU(inplace=True)
        self.layer1 = nn.Sequential(BasicBlock(initial_dim, d1, 1), BasicBlock(d1, d1, 1))  # 1/2
        self.layer2 = nn.Sequential(BasicBlock(d1, d2, 2), BasicBlock(d2, d2, 1))  # 1/4
        self.layer3 = nn.Sequential(BasicBlock(d2, d3, 2), BasicBlock(d3, d3, 1))  # 1/8
        self.layer3_outconv = conv1x1(d3, d3)
        self._build_top_down(d1, d2, block_dims)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)

    def bottom_up(self, x: Tensor) -> Pyramid:
        """(B, in_channels, H, W) -> the Pyramid; this alone gives the coarse map."""
        x1 = self.layer1(self.relu(conv_bn(self.conv1, self.bn1, x)))
        x2 = self.layer2(x1)
        return Pyramid(x1, x2, self.layer3_outconv(self.layer3(x2)))


def _conv_pair(convs: nn.Sequential, x: Tensor) -> Tensor:
    """`convs` (conv3x3, BN, activation, conv3x3) on x, the BatchNorm folded in eval mode."""
    return convs[3](convs[2](conv_bn(*_leading_conv_bn(convs), x)))


def _conv_pair_in_blocks(convs: nn.Sequential, x: Tensor, blocks: Tensor, size: int) -> Tensor:
    """`convs` (conv3x3, BN, activation, conv3x3, all zero-padded) applied to x (B, C, H, W) only inside the
    True blocks (B, nby, nbx) of size x size pixels; zero elsewhere.

    Each block is cut out with a 2-pixel halo (what two 3x3 convolutions read), so its centre is exact.
    The intermediate map is zeroed outside the image, where the dense convolution sees zero padding.
    """
    b, c, h, w = x.shape
    nby, nbx = blocks.shape[1:]
    halo = 2
    padded = F.pad(x, (halo, nbx * size - w + halo, halo, nby * size - h + halo))
    bi, by, bx = torch.nonzero(blocks, as_tuple=True)
    crops = padded.unfold(2, size + 2 * halo, size).unfold(3, size + 2 * halo, size)[bi, :, by, bx]
    crops = crops.contiguous(memory_format=torch.channels_last)  # (N, C, size + 4, size + 4)
    offsets = torch.arange(size + 2 * halo, device=x.device) - halo
    ys = by[:, None] * size + offsets[None]  # (N, size + 4) image rows of each crop
    xs = bx[:, None] * size + offsets[None]
    inside = ((ys >= 0) & (ys < h))[:, :, None] & ((xs >= 0) & (xs < w))[:, None, :]
    inside = inside[:, None].to(x.dtype)
    mid = convs[2](conv_bn(*_leading_conv_bn(convs), crops)) * inside
    out = convs[3](mid)[:, :, halo:halo + size, halo:halo + size]
    dense = x.new_zeros((b, out.shape[1], nby, size, nbx, size))
    dense[bi, :, by, :, bx, :] = out
    return dense.view(b, out.shape[1], nby * size, nbx * size)[:, :, :h, :w].contiguous(
        memory_format=torch.channels_last)


def windows_to_blocks(b_ids: Tensor, cell_ids: Tensor, shape_c: tuple[int, int], batch: int, stride: int,
                      window_size: int) -> Tensor:
    """Blocks of the fine map (B, ceil(h/BLOCK_CELLS), ceil(w/BLOCK_CELLS)) that the w x w windows at the
    given cells (M,) of a coarse grid (h, w) touch; `stride` fine pixels per cell."""
    h, w = shape_c
    size = stride * BLOCK_CELLS
    blocks = torch.zeros((batch, -(-h // BLOCK_CELLS), -(-w // BLOCK_CELLS)), dtype=torch.bool,
                         device=cell_ids.device)
    r = window_size // 2
    cx = (cell_ids % w) * stride
    cy = torch.div(cell_ids, w, rounding_mode="floor") * stride
    for dy in (-r, r):  # a window spans at most two blocks each way: its corners find them all
        for dx in (-r, r):
            y = (cy + dy).clamp(0, h * stride - 1) // size
            x = (cx + dx).clamp(0, w * stride - 1) // size
            blocks[b_ids, y, x] = True
    return blocks


def _upsample2x(x: Tensor) -> Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)
