"""Batching (collate_pairs) and the ScanNet / MegaDepth readers, on tiny fixtures written here in
exactly the files' formats (npz, jpg, 16-bit png, txt, pickled dict, h5)."""
from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch

from stfm_core.data.megadepth import MegaDepthPairs, minmax_normalise_pair
from stfm_core.data.sample import PairBatch, RGBDPair, collate_pairs
from stfm_core.data.scannet import ScanNetPairs
from stfm_core.data.synthetic import SyntheticScenes
from stfm_core.data.synthetic_scene import SyntheticConfig
from stfm_core.errors import InputError
from stfm_core.geometry import make_se3, se3_inverse


def _rotation(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    rvec = (axis * np.deg2rad(angle_deg)).reshape(3, 1)
    return cv2.Rodrigues(rvec)[0]


def _pair(h: int = 12, w: int = 16, name: str = "p", mask: bool = False) -> RGBDPair:
    rng = np.random.default_rng(len(name))
    T = make_se3(_rotation([0, 1, 0], 10), [0.2, 0.0, 0.05])
    return RGBDPair(
        image0=rng.integers(0, 256, (h, w, 3), dtype=np.uint8), image1=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        depth0=rng.uniform(0.5, 3, (h, w)).astype(np.float32), depth1=rng.uniform(0.5, 3, (h, w)).astype(np.float32),
        K0=np.array([[20.0, 0, 7.5], [0, 20, 5.5], [0, 0, 1]]), K1=np.array([[21.0, 0, 7.5], [0, 21, 5.5], [0, 0, 1]]),
        T_0to1=T, name=name,
        mask0=np.ones((h, w), bool) if mask else None, mask1=np.ones((h, w), bool) if mask else None,
        scale0=np.array([2.0, 2.5]) if mask else None, scale1=np.array([2.0, 2.5]) if mask else None,
    )


# ---------------------------------------------------------------------------------------------
# collate_pairs


def test_collate_pairs_makes_float_tensors_in_the_contract_layout() -> None:
    pairs = [_pair(name="a"), _pair(name="bb")]
    batch = collate_pairs(pairs)
    assert isinstance(batch, PairBatch) and len(batch) == 2
    assert batch.image0.shape == (2, 3, 12, 16) and batch.image0.dtype == torch.float32
    assert 0.0 <= batch.image0.min() and batch.image1.max() <= 1.0
    np.testing.assert_allclose(batch.image0[1].permute(1, 2, 0).numpy() * 255, pairs[1].image0, atol=1e-3)
    assert batch.depth1.shape == (2, 12, 16) and batch.depth1.dtype == torch.float32
    for name in ("K0", "K1", "T_0to1", "T_1to0"):
        assert getattr(batch, name).dtype == torch.float32
    torch.testing.assert_close(batch.T_1to0 @ batch.T_0to1, torch.eye(4).expand(2, 4, 4), atol=1e-6, rtol=0)
    assert batch.names == ["a", "bb"]
    assert batch.mask0 is None and batch.scale1 is None
    moved = batch.to("cpu")
    assert isinstance(moved, PairBatch) and torch.equal(moved.depth0, batch.depth0) and moved.names == batch.names


def test_collate_pairs_fills_masks_and_scales_of_unpadded_pairs() -> None:
    batch = collate_pairs([_pair(mask=True), _pair(name="plain")])
    assert batch.mask0.dtype == torch.bool and batch.mask0.shape == (2, 12, 16) and batch.mask0.all()
    torch.testing.assert_close(batch.scale0, torch.tensor([[2.0, 2.5], [1.0, 1.0]]))


def test_collate_pairs_rejects_mixed_sizes_and_bad_pairs() -> None:
    with pytest.raises(InputError, match="image0"):
        collate_pairs([_pair(), _pair(h=8)])
    with pytest.raises(InputError):
        collate_pairs([])
    good = _pair()
    with pytest.raises(InputError, match="depth0"):
        RGBDPair(good.image0, good.image1, good.depth0[:-1], good.depth1, good.K0, good.K1, good.T_0to1, "bad")
    with pytest.raises(InputError, match="image1"):
        RGBDPair(good.image0, good.image1.astype(np.float32), good.depth0, good.depth1, good.K0, good.K1,
                 good.T_0to1, "bad")


# ---------------------------------------------------------------------------------------------
# ScanNet

SCENE = "scene0007_01"
K_SCANNET = np.array([[577.6, 0.0, 318.9], [0.0, 578.7, 242.7], [0.0, 0.0, 1.0]])


def _write_scannet_frame(root: Path, frame: int, rgb: np.ndarray, depth_m: np.ndarray, pose_c2w: np.ndarray) -> None:
    folder = root / SCENE
    for sub in ("color", "depth", "pose"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(folder / "color" / f"{frame}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert cv2.imwrite(str(folder / "depth" / f"{frame}.png"), np.round(depth_m * 1000).astype(np.uint16))
    np.savetxt(folder / "pose" / f"{frame}.txt", pose_c2w)


def _write_index(path: Path, frames: list[tuple[int, int]], scores: list[float] | None) -> Path:
    names = np.array([[7, 1, a, b] for a, b in frames], dtype=np.uint16)
    arrays = {"name": names} if scores is None else {"name": names, "score": np.array(scores, np.float16)}
    np.savez(path, **arrays)
    return path


@pytest.fixture()
def scannet(tmp_path: Path) -> dict:
    """Three frames of one scene at ScanNet's resolutions, with a known relative pose 10 -> 20."""
    root = tmp_path / "scannet" / "train"
    pose10 = make_se3(_rotation([0.3, 1, 0.2], 40), [1.5, 2.0, 1.3])
    T_10to20 = make_se3(_rotation([0, 1, 0.1], 12), [0.3, -0.05, 0.1])
    pose20 = pose10 @ se3_inverse(T_10to20)  # since T_0to1 = inv(P1_c2w) P0_c2w
    depth = (1.0 + np.arange(640)[None, :] * 0.004 + np.arange(480)[:, None] * 0.001) * np.ones((480, 640))
    depth[:20, :20] = 0.0  # no measurement
    rgb = np.zeros((968, 1296, 3), np.uint8)
    rgb[:, :648] = (200, 30, 40)  # red left half, blue right half
    rgb[:, 648:] = (20, 40, 210)
    for frame, pose in ((10, pose10), (20, pose20), (30, pose10)):
        _write_scannet_frame(root, frame, rgb, depth, pose)
    intrinsics = tmp_path / "intrinsics.npz"
    np.savez(intrinsics, **{SCENE: K_SCANNET.reshape(9)})
    index = _write_index(tmp_path / f"{SCENE}.npz", [(10, 20), (20, 30), (10, 30)], [0.5, 0.2, 0.9])
    return dict(root=root, intrinsics=intrinsics, index=index, T_10to20=T_10to20, pose10=pose10, pose20=pose20,
                depth=depth)


def test_scannet_reads_images_depth_intrinsics_and_relative_pose(scannet: dict) -> None:
    dataset = ScanNetPairs(scannet["root"], scannet["index"], scannet["intrinsics"], min_overlap=0.4)
    assert len(dataset) == 2, "the pair with score 0.2 is dropped"
    pair = dataset[0]
    assert pair.name == f"{SCENE}:10-20"
    assert pair.image0.shape == (480, 640, 3) and pair.image0.dtype == np.uint8
    np.testing.assert_allclose(pair.image0[240, 100], (200, 30, 40), atol=6)  # RGB order, not BGR
    np.testing.assert_allclose(pair.image0[240, 600], (20, 40, 210), atol=6)
    assert pair.depth0.dtype == np.float32
    np.testing.assert_allclose(pair.depth0, np.round(scannet["depth"] * 1000) / 1000, atol=1e-6)
    assert (pair.depth0[:20, :20] == 0).all()
    np.testing.assert_allclose(pair.K0, K_SCANNET)
    np.testing.assert_allclose(pair.T_0to1, scannet["T_10to20"], atol=1e-12)
    # The same world point, expressed in both cameras, is related by T_0to1.
    X_world = np.array([2.0, 3.0, 0.5, 1.0])
    X0 = se3_inverse(scannet["pose10"]) @ X_world
    X1 = se3_inverse(scannet["pose20"]) @ X_world
    np.testing.assert_allclose(pair.T_0to1 @ X0, X1, atol=1e-12)
    assert pair.mask0 is None and pair.scale0 is None


def test_scannet_test_index_without_scores_keeps_every_pair(scannet: dict, tmp_path: Path) -> None:
    index = _write_index(tmp_path / "test.npz", [(10, 20), (20, 30)], None)
    assert len(ScanNetPairs(scannet["root"], [index], scannet["intrinsics"])) == 2


def test_scannet_smaller_output_size_scales_k_and_depth(scannet: dict) -> None:
    dataset = ScanNetPairs(scannet["root"], scannet["index"], scannet["intrinsics"], image_size=(320, 240))
    pair = dataset[0]
    assert pair.image0.shape == (240, 320, 3) and pair.depth0.shape == (240, 320)
    assert pair.K0[0, 0] == pytest.approx(K_SCANNET[0, 0] / 2)
    assert pair.K0[0, 2] == pytest.approx((K_SCANNET[0, 2] + 0.5) / 2 - 0.5)


def test_scannet_bad_inputs_raise_clear_errors(scannet: dict, tmp_path: Path) -> None:
    np.savetxt(scannet["root"] / SCENE / "pose" / "30.txt", np.full((4, 4), -np.inf))
    dataset = ScanNetPairs(scannet["root"], scannet["index"], scannet["intrinsics"])
    with pytest.raises(InputError, match="30.txt"):
        dataset[1]
    other = tmp_path / "other.npz"
    np.savez(other, scene0001_00=K_SCANNET)
    with pytest.raises(InputError, match=SCENE):
        ScanNetPairs(scannet["root"], scannet["index"], other)


def test_scannet_export_of_a_synthetic_pair_reads_back_exactly(tmp_path: Path) -> None:
    """The renderer's own pair, written as ScanNet files (c2w poses, mm depth) and read back."""
    clean = SyntheticConfig(photometric=False, sensor_noise=False)
    pair = SyntheticScenes(size=(640, 480), config=clean).render_pair(1)
    pose0 = make_se3(_rotation([1, 2, 3], 70), [3.0, 1.0, 1.2])
    pose1 = pose0 @ se3_inverse(pair.T_0to1)
    root = tmp_path / "export"
    _write_scannet_frame(root, 0, pair.image0, pair.depth0, pose0)
    _write_scannet_frame(root, 1, pair.image1, pair.depth1, pose1)
    np.savez(tmp_path / "K.npz", **{SCENE: pair.K0})
    loaded = ScanNetPairs(root, _write_index(tmp_path / "i.npz", [(0, 1)], [0.6]), tmp_path / "K.npz")[0]
    np.testing.assert_allclose(loaded.T_0to1, pair.T_0to1, atol=1e-9)
    np.testing.assert_allclose(loaded.depth1, pair.depth1, atol=5e-4)
    np.testing.assert_allclose(loaded.K1, pair.K1)
    assert np.abs(loaded.image0.astype(int) - pair.image0).mean() < 3, "only JPEG loss"


# ---------------------------------------------------------------------------------------------
# MegaDepth

W_ORIG, H_ORIG = 408, 300  # long side 408 -> 160, short 300 -> 117.6 -> 118 -> floored to 112


def _write_megadepth(tmp_path: Path, as_npz_archive: bool = False) -> dict:
    root = tmp_path / "megadepth" / "train"
    rng = np.random.default_rng(0)
    K = np.array([[350.0, 0, 203.5], [0, 352.0, 149.5], [0, 0, 1]])
    poses = [make_se3(_rotation([0.1, 1, 0], 5.0 * i), [0.4 * i, 0.1, -0.2 * i]) for i in range(3)]  # world-to-camera
    image_paths, depth_paths = [], []
    for i in range(3):
        rgb = np.zeros((H_ORIG, W_ORIG, 3), np.uint8)
        rgb[:, : W_ORIG // 2] = (220, 20, 20)
        rgb[:, W_ORIG // 2:] = (20, 20, 220)
        depth = np.zeros((500, 500), np.float32)  # padded beyond the image like LoFTR's h5 files
        depth[:H_ORIG, : W_ORIG // 2] = 2.0 + i
        depth[:H_ORIG, W_ORIG // 2: W_ORIG] = 7.0 + i
        depth[:10] = 0.0  # sky
        image_rel = f"Undistorted_SfM/0015/images/{i}.jpg"
        depth_rel = f"phoenix/S6/zl548/MegaDepth_v1/0015/dense0/depths/{i}.h5"
        (root / image_rel).parent.mkdir(parents=True, exist_ok=True)
        (root / depth_rel).parent.mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(root / image_rel), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        with h5py.File(root / depth_rel, "w") as f:
            f.create_dataset("depth", data=depth)
        image_paths.append(image_rel)
        depth_paths.append(depth_rel)
    info = {
        "image_paths": np.array(image_paths + [None], dtype=object),
        "depth_paths": np.array(depth_paths + [None], dtype=object),
        "intrinsics": np.stack([K] * 4),
        "poses": np.stack(poses + [np.eye(4)]),
        "pair_infos": [((0, 1), 0.45, np.zeros((0, 2))), ((1, 2), 0.05, np.zeros((0, 2))),
                       ((0, 2), 0.3, np.zeros((0, 2)))],
    }
    path = tmp_path / "0015_0.1_0.3.npz"
    if as_npz_archive:
        pair_infos = np.empty(len(info["pair_infos"]), dtype=object)
        pair_infos[:] = info["pair_infos"]
        with open(path, "wb") as f:
            np.savez(f, **{**info, "pair_infos": pair_infos})
    else:
        with open(path, "wb") as f:
            pickle.dump(info, f)
    return dict(root=root, info=path, K=K, poses=poses, rng=rng)


def test_megadepth_resizes_pads_and_keeps_geometry_aligned(tmp_path: Path) -> None:
    fixture = _write_megadepth(tmp_path)
    dataset = MegaDepthPairs(fixture["root"], fixture["info"], min_overlap=0.1, long_side=160)
    assert len(dataset) == 2, "the pair with overlap 0.05 is dropped"
    pair = dataset[0]
    assert pair.name == "0015_0.1_0.3:0-1"
    assert pair.image0.shape == (160, 160, 3) and pair.depth0.shape == (160, 160)
    assert pair.mask0.shape == (160, 160) and pair.mask0[:112, :160].all() and not pair.mask0[112:].any()
    assert (pair.image0[112:] == 0).all() and (pair.depth0[112:] == 0).all()
    np.testing.assert_allclose(pair.scale0, [W_ORIG / 160, H_ORIG / 112])
    # K follows the resize (pixel centres at integers).
    sx, sy = 160 / W_ORIG, 112 / H_ORIG
    K = fixture["K"]
    np.testing.assert_allclose(pair.K0, [[K[0, 0] * sx, 0, (K[0, 2] + 0.5) * sx - 0.5],
                                         [0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5], [0, 0, 1]])
    # T_0to1 from world-to-camera poses: X1 = P1 P0^-1 X0.
    np.testing.assert_allclose(pair.T_0to1, fixture["poses"][1] @ se3_inverse(fixture["poses"][0]), atol=1e-12)
    # Depth is aligned with the RGB it belongs to (red half at depth 2, blue half at depth 7).
    red = (pair.image0[..., 0] > 150) & (pair.depth0 > 0)
    blue = (pair.image0[..., 2] > 150) & (pair.depth0 > 0)
    assert red.sum() > 3000 and blue.sum() > 3000
    assert np.mean(pair.depth0[red] == 2.0) > 0.98 and np.mean(pair.depth0[blue] == 7.0) > 0.98
    assert (pair.depth0[:3, :] == 0).all(), "sky stays invalid"


def test_megadepth_batches_with_masks_and_scales(tmp_path: Path) -> None:
    fixture = _write_megadepth(tmp_path)
    batch = collate_pairs([p for p in MegaDepthPairs(fixture["root"], fixture["info"], long_side=160)])
    assert batch.image0.shape == (3, 3, 160, 160) and batch.mask1.shape == (3, 160, 160)
    assert batch.scale0.shape == (3, 2) and batch.scale0.dtype == torch.float32


def test_megadepth_reads_npz_archives_and_rejects_bad_scene_infos(tmp_path: Path) -> None:
    fixture = _write_megadepth(tmp_path, as_npz_archive=True)
    assert len(MegaDepthPairs(fixture["root"], [fixture["info"]], min_overlap=0.1, long_side=160)) == 2
    bad = tmp_path / "bad.npz"
    with open(bad, "wb") as f:
        pickle.dump({"image_paths": []}, f)
    with pytest.raises(InputError, match="pair_infos"):
        MegaDepthPairs(fixture["root"], bad)


def test_minmax_normalise_pair_scales_both_maps_jointly() -> None:
    d0 = np.array([[0.0, 10.0], [20.0, 30.0]], np.float32)
    d1 = np.array([[5.0, 40.0], [0.0, 20.0]], np.float32)
    n0, n1 = minmax_normalise_pair(d0, d1)
    np.testing.assert_allclose(n0, d0 / 40.0)
    np.testing.assert_allclose(n1, d1 / 40.0)
    t0 = torch.stack([torch.from_numpy(d0), torch.from_numpy(d0 + 1.0)])
    t1 = torch.stack([torch.from_numpy(d1), torch.full((2, 2), 3.0)])
    b0, b1 = minmax_normalise_pair(t0, t1)
    torch.testing.assert_close(b0[0], torch.from_numpy(d0 / 40.0))
    torch.testing.assert_close(b1[1], torch.full((2, 2), 2.0 / 30.0))  # pair 2: min 1, max 31
    z0, z1 = minmax_normalise_pair(np.full((2, 2), 3.0), np.full((2, 2), 3.0))
    assert (z0 == 0).all() and (z1 == 0).all()
