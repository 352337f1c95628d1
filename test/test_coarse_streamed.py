"""Streamed coarse matching (`streamed_matches`, the inference path) gives the dense path's matches.

Dense = `select_matches(dual_softmax(...).conf)`, what training uses. Same (b, i, j) index pairs in the
same order and confidence within 1e-5, on random features, on the embedded student's features of a real
(rendered) pair, over sizes that are not multiples of the tile, batches of two and padding masks.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stfm_core import Matcher
from stfm_core.data.synthetic import VALIDATION_SEEDS, SyntheticScenes
from stfm_core.model.coarse import dual_softmax, select_matches, streamed_matches
from stfm_core.preprocess import normalise_images

TEMPERATURE = 0.1


def assert_same_matches(feat0: torch.Tensor, feat1: torch.Tensor, threshold: float, shape0: tuple[int, int],
                        shape1: tuple[int, int], mask0=None, mask1=None, tile: int = 64, border_rm: int = 2) -> int:
    """Dense and streamed matches of the features agree; -> the number of matches."""
    conf = dual_softmax(feat0, feat1, TEMPERATURE, mask0, mask1).conf
    dense = select_matches(conf, threshold, border_rm, shape0, shape1, mask0, mask1)
    streamed = streamed_matches(feat0, feat1, TEMPERATURE, threshold, border_rm, shape0, shape1, mask0, mask1,
                                tile=tile)
    for name in ("b_ids", "i_ids", "j_ids"):
        assert torch.equal(getattr(dense, name), getattr(streamed, name)), name
    assert torch.allclose(dense.confidence, streamed.confidence, rtol=0, atol=1e-5)
    return dense.b_ids.numel()


def related_features(batch: int, n0: int, n1: int, channels: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit-variance features (as after the transformer's LayerNorm) where half the cells of image 1 are
    noisy copies of cells of image 0, so that there are confident, ambiguous and unmatched cells."""
    gen = torch.Generator().manual_seed(seed)
    feat0 = torch.randn(batch, n0, channels, generator=gen)
    feat1 = torch.randn(batch, n1, channels, generator=gen)
    k = min(n0, n1) // 2
    src = torch.randperm(n0, generator=gen)[:k]
    noise = torch.rand(batch, k, 1, generator=gen) * 1.5  # from near copies to barely related
    feat1[:, :k] = feat0[:, src] + noise * torch.randn(batch, k, channels, generator=gen)
    return feat0, feat1


@pytest.mark.parametrize("batch, shape0, shape1, tile", [
    (1, (30, 40), (30, 40), 64),  # 1200 cells, 19 tiles, the last one partial
    (2, (13, 17), (11, 19), 16),  # odd sizes, L != S, batch 2
    (1, (24, 32), (24, 32), 768),  # one tile, not a multiple of it
    (2, (12, 9), (12, 9), 5),  # tile not dividing anything
])
@pytest.mark.parametrize("threshold", [0.0, 0.2])
def test_random_features(batch: int, shape0, shape1, tile: int, threshold: float) -> None:
    feat0, feat1 = related_features(batch, shape0[0] * shape0[1], shape1[0] * shape1[1], 64, seed=tile)
    n = assert_same_matches(feat0, feat1, threshold, shape0, shape1, tile=tile)
    assert n >= 5 * batch  # the case means something


def test_large_similarities_and_unrelated_rows() -> None:
    """Features 3x larger (|s| up to ~90, rows tens of units apart) and a block of rows that match nothing."""
    feat0, feat1 = related_features(1, 600, 600, 96, seed=3)
    feat0, feat1 = 3 * feat0, 3 * feat1
    feat0[:, 100:150] *= 0.01  # rows whose similarities are all near 0, far below the largest
    assert assert_same_matches(feat0, feat1, 0.0, (20, 30), (20, 30)) > 50


@pytest.mark.parametrize("threshold", [0.0, 0.2])
def test_padding_masks(threshold: float) -> None:
    """Padded cells (as `Matcher` pads pairs of different sizes) never match and do not count."""
    shape = (18, 24)
    feat0, feat1 = related_features(2, 18 * 24, 18 * 24, 48, seed=7)
    mask0 = torch.ones(2, *shape, dtype=torch.bool)
    mask1 = torch.ones(2, *shape, dtype=torch.bool)
    mask0[0, :, 19:] = False  # image 0 of sample 0 is narrower
    mask1[1, 13:, :] = False  # image 1 of sample 1 is shorter
    mask1[0, :, 21:] = False
    n = assert_same_matches(feat0, feat1, threshold, shape, shape, mask0.flatten(1), mask1.flatten(1), tile=50)
    assert n > 20


@pytest.fixture(scope="module")
def student_features():
    """The embedded student's coarse features of a rendered held-out pair at 640x480 (4800 cells)."""
    torch.set_num_threads(2)
    matcher = Matcher.from_pretrained()
    pair = SyntheticScenes(size=(640, 480)).render_pair(VALIDATION_SEEDS[3])
    x0, x1 = (normalise_images(torch.from_numpy(np.ascontiguousarray(im)).permute(2, 0, 1)[None].float() / 255,
                               matcher.config.in_channels) for im in (pair.image0, pair.image1))
    with torch.inference_mode():
        feats = matcher.model.encode(x0, x1)
    return matcher, x0, x1, feats


@pytest.mark.parametrize("threshold", [0.0, 0.2])
def test_student_features(student_features, threshold: float) -> None:
    matcher, _, _, feats = student_features
    n = assert_same_matches(feats.feat_c0, feats.feat_c1, threshold, feats.shape0_c, feats.shape1_c,
                            border_rm=matcher.config.border_rm)
    assert n > 200


def test_network_forward_streamed_equals_dense(student_features) -> None:
    """The whole inference call: the same keypoints with either coarse path; only dense returns scores."""
    matcher, x0, x1, _ = student_features
    with torch.inference_mode():
        streamed = matcher.model(x0, x1)
        dense = matcher.model(x0, x1, dense_coarse=True)
    assert streamed.scores is None and dense.scores is not None
    assert torch.equal(streamed.i_ids, dense.i_ids) and torch.equal(streamed.j_ids, dense.j_ids)
    assert torch.equal(streamed.keypoints1, dense.keypoints1)
    assert torch.allclose(streamed.confidence, dense.confidence, rtol=0, atol=1e-5)


def test_bf16_autocast_matches_in_fp32(student_features) -> None:
    """Under bf16 autocast the streamed pass still runs in fp32 on the (bf16-made) features."""
    _, _, _, feats = student_features
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = streamed_matches(feats.feat_c0.bfloat16(), feats.feat_c1.bfloat16(), TEMPERATURE, 0.2, 2,
                               feats.shape0_c, feats.shape1_c)
    assert out.confidence.dtype == torch.float32
    ref = streamed_matches(feats.feat_c0.bfloat16().float(), feats.feat_c1.bfloat16().float(), TEMPERATURE, 0.2, 2,
                           feats.shape0_c, feats.shape1_c)
    assert torch.equal(out.i_ids, ref.i_ids) and torch.equal(out.j_ids, ref.j_ids)
