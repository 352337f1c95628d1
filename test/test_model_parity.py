"""Parity with a peer: kornia's LoFTR and this model, same seeded random weights, same images.

The weights travel as a Lightning-style checkpoint (`state_dict`, `matcher.` prefix) through
`Matcher.from_pretrained(path)`, the way users load the official files.
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from stfm_core import Matcher
from stfm_core.preprocess import normalise_images

kornia_loftr = pytest.importorskip("kornia.feature.loftr")

THRESHOLD = 1e-6  # random weights give flat scores: low enough that matches exist


def textured_pair(h: int = 240, w: int = 320, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A photo-like RGB image (multi-scale noise, shapes), its view under a homography, and a depth map."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    for cells in (4, 12, 40, 120):
        noise = rng.random((cells * h // w + 1, cells, 3)).astype(np.float32)
        img += cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC) / 4
    for _ in range(12):
        colour = rng.random(3).tolist()
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.circle(img, centre, int(rng.integers(5, 30)), colour, -1)
    img = np.clip(img * 255, 0, 255).astype(np.uint8)
    H = np.array([[0.95, 0.05, 8.0], [-0.04, 0.97, 5.0], [1e-4, -5e-5, 1.0]])
    warped = cv2.warpPerspective(img, H, (w, h), borderMode=cv2.BORDER_REFLECT)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    depth = (2.0 + 0.004 * xx + 0.002 * yy).astype(np.float32)
    return img, warped, depth


def _input(img: np.ndarray, in_channels: int, depth: np.ndarray) -> torch.Tensor:
    """The network input the Matcher builds from a uint8 image: grey in [0, 1] or normalised RGB(-D)."""
    if in_channels == 1 and img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    rgb = torch.from_numpy(np.ascontiguousarray(np.atleast_3d(img))).permute(2, 0, 1)[None].float() / 255
    if in_channels == 1:
        return rgb
    return normalise_images(rgb, in_channels, torch.from_numpy(depth)[None])


def kornia_model(in_channels: int, temp_bug_fix: bool, seed: int) -> nn.Module:
    torch.manual_seed(seed)
    cfg = {**kornia_loftr.loftr.default_cfg}
    cfg["coarse"] = {**cfg["coarse"], "temp_bug_fix": temp_bug_fix}
    cfg["match_coarse"] = {**cfg["match_coarse"], "thr": THRESHOLD}
    model = kornia_loftr.LoFTR(pretrained=None, config=cfg)
    if in_channels != 1:  # widen the first convolution the way 3DG-STFM does
        model.backbone.conv1 = nn.Conv2d(in_channels, 128, kernel_size=7, stride=2, padding=3, bias=False)
        nn.init.kaiming_normal_(model.backbone.conv1.weight, mode="fan_out", nonlinearity="relu")
    with torch.no_grad():
        # Calibrate BN statistics on real-looking images (a random network with unit BN statistics gives
        # nearly constant features, hence hardly any matches), and keep each attention layer near its
        # residual with small norm2 gains so that random layers do not blur all cells alike.
        rgb0, rgb1, depth = textured_pair(seed=seed + 100)
        calib = torch.cat([_input(rgb0, in_channels, depth), _input(rgb1, in_channels, depth)])
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.momentum = None
        model.backbone.train()
        model.backbone(calib)
        for name, p in model.named_parameters():
            if name.endswith("norm2.weight"):
                p.uniform_(0.05, 0.15)
    return model.eval()


def compare(ours_k0: np.ndarray, ours_k1: np.ndarray, ref_k0: np.ndarray, ref_k1: np.ndarray) -> float:
    """Fraction of reference matches found at the same coarse cell with the fine point within 0.01 px."""
    index = {tuple(np.round(p).astype(int)): i for i, p in enumerate(ours_k0)}
    found = 0
    for p0, p1 in zip(ref_k0, ref_k1):
        i = index.get(tuple(np.round(p0).astype(int)))
        if i is not None and np.abs(ours_k1[i] - p1).max() < 0.01:
            found += 1
    return found / max(len(ref_k0), 1)


@pytest.mark.parametrize("temp_bug_fix", [True, False])
@pytest.mark.parametrize("in_channels", [1, 3, 4])
def test_matches_kornia(tmp_path, in_channels: int, temp_bug_fix: bool) -> None:
    torch.set_num_threads(2)
    ref = kornia_model(in_channels, temp_bug_fix, seed=in_channels)
    ckpt = tmp_path / "loftr_like.ckpt"
    torch.save({"epoch": 0, "state_dict": {f"matcher.{k}": v for k, v in ref.state_dict().items()}}, ckpt)

    # refine off: kornia's LoFTR ends at the fine level, the correlation step after it is the project's own
    matcher = Matcher.from_pretrained(ckpt, temp_bug_fix=temp_bug_fix, resize_long_side=None,
                                      match_threshold=THRESHOLD, border_rm=2, refine="off")
    assert matcher.config.in_channels == in_channels

    rgb0, rgb1, depth = textured_pair()
    if in_channels == 1:  # grey uint8 input: both sides see exactly the same intensities
        rgb0, rgb1 = cv2.cvtColor(rgb0, cv2.COLOR_RGB2GRAY), cv2.cvtColor(rgb1, cv2.COLOR_RGB2GRAY)
    depth_args = (depth, depth) if in_channels == 4 else (None, None)
    ours = matcher.match(rgb0, rgb1, *depth_args)

    captured = {}
    hook = ref.coarse_matching.register_forward_hook(lambda mod, args, out: captured.update(args[2]))
    x0, x1 = _input(rgb0, in_channels, depth), _input(rgb1, in_channels, depth)
    with torch.inference_mode():
        out = ref({"image0": x0, "image1": x1})
        feats = matcher.model.encode(x0, x1)
        conf = matcher.model.score(feats).conf
        streamed = matcher.model(x0, x1, match_threshold=THRESHOLD, border_rm=2)
        dense = matcher.model(x0, x1, match_threshold=THRESHOLD, border_rm=2, dense_coarse=True)
    hook.remove()
    ref_k0, ref_k1 = out["keypoints0"].numpy(), out["keypoints1"].numpy()
    assert len(ref_k0) >= 3, f"kornia found only {len(ref_k0)} matches; the test needs more to mean anything"
    # the whole confidence matrix agrees, not only the few matches random weights give
    assert torch.allclose(conf, captured["conf_matrix"], atol=1e-5, rtol=1e-3)
    # Matcher.match streams the coarse matching (no N x N matrix): it finds kornia's matches, and the
    # dense path (training's) gives the very same ones
    assert compare(ours.keypoints0, ours.keypoints1, ref_k0, ref_k1) >= 0.99
    assert compare(streamed.keypoints0.numpy(), streamed.keypoints1.numpy(), ref_k0, ref_k1) >= 0.99
    assert torch.equal(streamed.i_ids, dense.i_ids) and torch.equal(streamed.j_ids, dense.j_ids)
    assert abs(len(ours) - len(ref_k0)) <= 0.01 * len(ref_k0) + 1

    # Random weights give few confident matches, so check the fine stage at 300 random cell pairs too.
    gen = torch.Generator().manual_seed(0)
    n_cells = feats.feat_c0.shape[1]
    ids = {"b_ids": torch.zeros(300, dtype=torch.long), "i_ids": torch.randint(0, n_cells, (300,), generator=gen),
           "j_ids": torch.randint(0, n_cells, (300,), generator=gen)}
    w_c = feats.shape0_c[1]
    data = {**ids, "stride_c": 8, "stride_f": 2, "mconf": torch.ones(300),
            "mkpts0_c": torch.stack([ids["i_ids"] % w_c, ids["i_ids"] // w_c], 1).float() * 8,
            "mkpts1_c": torch.stack([ids["j_ids"] % w_c, ids["j_ids"] // w_c], 1).float() * 8}
    with torch.inference_mode():
        fine0, fine1 = ref.extract_features(x0)["fine"], ref.extract_features(x1)["fine"]
        win0, win1 = ref.fine_preprocess(fine0, fine1, feats.feat_c0, feats.feat_c1, data)
        ref.fine_matching(*ref.loftr_fine(win0, win1), data)
        expec_f = matcher.model.refine(feats, ids["b_ids"], ids["i_ids"], ids["j_ids"], window_size=5)
    assert (expec_f[:, :2] - data["expec_f"][:, :2]).abs().max() < 1e-4  # window units (x4 px)
    assert torch.allclose(expec_f[:, 2], data["expec_f"][:, 2], rtol=1e-2, atol=1e-3)  # sqrt of small variances
    assert ((data["mkpts1_c"] + expec_f[:, :2] * 4) - data["mkpts1_f"]).abs().max() < 0.01


def test_wrong_checkpoint_is_one_clear_error(tmp_path) -> None:
    ref = kornia_model(1, False, seed=0)
    state = {f"matcher.{k}": v for k, v in ref.state_dict().items()}
    del state["matcher.loftr_fine.layers.0.merge.weight"]
    state["matcher.extra.weight"] = torch.zeros(1)
    ckpt = tmp_path / "broken.ckpt"
    torch.save({"state_dict": state}, ckpt)
    from stfm_core.errors import CheckpointError
    with pytest.raises(CheckpointError, match=r"missing keys: loftr_fine\.layers\.0\.merge\.weight.*unexpected keys: "
                                              r"extra\.weight"):
        Matcher.from_pretrained(ckpt)


warnings.filterwarnings("ignore", category=UserWarning)
