"""Each data-set reader on a tiny fixture written here, with a known answer (pose, H, K, depth)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from stfm_core import geometry as G
from stfm_core.evaluation.readers import DatasetError, detect_dataset, open_dataset
from stfm_core.evaluation.types import CorrespondenceGT, HomographyGT, PoseGT

SHARED = Path("/work/shared/data")


def _write_image(path: Path, width: int = 64, height: int = 48, value: int = 128) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    image = np.full((height, width, 3), value, np.uint8)
    image[: height // 2, : width // 2] = (255, 0, 0)  # red top-left in RGB (written as BGR)
    assert cv2.imwrite(str(path), image[..., ::-1])


def _write_depth(path: Path, value: int, width: int = 64, height: int = 48) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.full((height, width), value, np.uint16))


def _numbers(values: np.ndarray) -> str:
    return " ".join(f"{v:.10g}" for v in np.ravel(values))


def test_scannet_pairs_txt(tmp_path: Path) -> None:
    _write_image(tmp_path / "images" / "a.jpg", 320, 240)
    _write_image(tmp_path / "images" / "b.jpg", 320, 240)
    K = np.array([[300.0, 0, 160], [0, 310.0, 120], [0, 0, 1]])
    T = G.make_se3(G.quaternion_to_rotation([0.1, 0.2, 0.0, 0.97]), [0.3, -0.1, 0.2])
    (tmp_path / "scannet_sample_pairs_with_gt.txt").write_text(
        f"a.jpg b.jpg 0 0 {_numbers(K)} {_numbers(K)} {_numbers(T)}\n"
    )
    assert detect_dataset(tmp_path) == "scannet"
    reader = open_dataset("scannet", tmp_path)
    assert len(reader) == 1
    pair = reader.load(0)
    assert pair.image0.shape == (480, 640, 3)  # the protocol's 640x480
    assert np.abs(pair.image0[10, 10].astype(int) - [255, 0, 0]).max() <= 3  # RGB order (JPEG)
    assert isinstance(pair.gt, PoseGT)
    assert np.allclose(pair.gt.K0, [[600, 0, 320], [0, 620, 240], [0, 0, 1]])
    assert np.allclose(pair.gt.T_0to1, T, atol=1e-9)
    assert not pair.has_depth


def test_scannet_pairs_txt_rejects_bad_lines(tmp_path: Path) -> None:
    (tmp_path / "x_pairs_with_gt.txt").write_text("a.jpg b.jpg 0 0 1 2 3\n")
    with pytest.raises(DatasetError, match="38 fields"):
        open_dataset("scannet", tmp_path)


def test_scannet_1500_npz_loftr_layout(tmp_path: Path) -> None:
    T = G.make_se3(G.quaternion_to_rotation([0.0, 0.3, 0.0, 0.95]), [1.0, 0.0, 0.5])
    np.savez(tmp_path / "test.npz", name=np.array([[707, 0, 15, 585], [708, 0, 1, 2]], np.uint16),
             rel_pose=np.stack([T[:3].ravel(), T[:3].ravel()]))
    K = np.array([[575.0, 0, 320], [0, 578.0, 240], [0, 0, 1]])
    np.savez(tmp_path / "intrinsics.npz", scene0707_00=K, scene0708_00=K)
    for frame in (15, 585):  # only the first pair has images
        _write_image(tmp_path / "scene0707_00" / "color" / f"{frame}.jpg", 1296, 968)
        _write_depth(tmp_path / "scene0707_00" / "depth" / f"{frame}.png", 2500, 640, 480)
    reader = open_dataset("scannet-1500", tmp_path)
    assert len(reader) == 1 and reader.missing == 1
    pair = reader.load(0)
    assert pair.name == "scene0707_00_15_585"
    assert pair.image0.shape == (480, 640, 3)
    assert np.allclose(pair.gt.K0, K)  # type: ignore[union-attr]  (npz K is already 640x480)
    assert np.allclose(pair.gt.T_0to1, T)  # type: ignore[union-attr]
    assert pair.depth0 is not None and np.allclose(pair.depth0, 2.5)


def test_tum_rgbd(tmp_path: Path) -> None:
    seq = tmp_path / "fr3_test"
    # Three frames at 10 Hz; frame 2 has no GT within 20 ms and is dropped.
    for stamp in ("100.000000", "100.100000", "100.200000"):
        _write_image(seq / "rgb" / f"{stamp}.png", 64, 48)
    for stamp in ("100.005000", "100.104000"):
        _write_depth(seq / "depth" / f"{stamp}.png", 5000)
    # camera-to-world poses: camera 1 is 1 m further along world x and turned 90 deg about z.
    q90z = [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]
    (seq / "groundtruth.txt").write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        "100.001 0 0 0 0 0 0 1\n"
        f"100.101 1 0 0 {' '.join(map(str, q90z))}\n"
        "100.250 5 5 5 0 0 0 1\n"
    )
    (tmp_path / "fr2_nogt" / "rgb").mkdir(parents=True)  # a sequence without GT is left out
    assert detect_dataset(tmp_path) == "tum-rgbd"
    reader = open_dataset("tum-rgbd", tmp_path)
    assert reader.pair_names == ["fr3_test/100.000000_100.100000"]
    pair = reader.load(0)
    gt = pair.gt
    assert isinstance(gt, PoseGT)
    # X_w = R1 X_c1 + [1,0,0] and X_w = X_c0  =>  X_c1 = R1' (X_c0 - [1,0,0]).
    R1 = G.quaternion_to_rotation(q90z)
    assert np.allclose(gt.T_0to1[:3, :3], R1.T)
    assert np.allclose(gt.T_0to1[:3, 3], -R1.T @ [1.0, 0.0, 0.0])
    assert np.allclose(gt.K0, [[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]])
    assert pair.depth0 is not None and np.allclose(pair.depth0, 1.0)  # 5000 / 5000
    assert np.array_equal(pair.image0[:24, :32], np.broadcast_to([255, 0, 0], (24, 32, 3)))  # fr3: no distortion


def test_tum_undistorts_fr1(tmp_path: Path) -> None:
    seq = tmp_path / "rgbd_dataset_freiburg1_xyz"
    for stamp in ("1.0", "1.1"):
        _write_image(seq / "rgb" / f"{stamp}.png", 640, 480)
    (seq / "groundtruth.txt").write_text("1.0 0 0 0 0 0 0 1\n1.1 0.1 0 0 0 0 0 1\n")
    pair = open_dataset("tum-rgbd", seq).load(0)
    assert pair.image0.shape == (480, 640, 3)
    assert tuple(pair.image0[0, 0]) == (0, 0, 0)  # barrel distortion removed: the corner is outside the source
    assert not pair.has_depth


def test_kitti_without_calib_uses_sequence_p0(tmp_path: Path) -> None:
    seq = tmp_path / "seq00_clip"
    lines = []
    for frame in range(12):
        T_w_c = G.make_se3(np.eye(3), [0.0, 0.0, float(frame)])  # 1 m forward per frame
        lines.append(_numbers(T_w_c[:3]))
        if frame >= 2:
            _write_image(seq / "image_0" / f"{frame:06d}.png")
    (seq / "poses_00.txt").write_text("\n".join(lines) + "\n")
    assert detect_dataset(tmp_path) == "kitti"
    reader = open_dataset("kitti", tmp_path)
    assert reader.pair_names == ["seq00_clip/000002_000007"]  # frames 2..11, (i, i+5), stride 5
    gt = reader.load(0).gt
    assert isinstance(gt, PoseGT)
    assert np.allclose(gt.T_0to1[:3, 3], [0.0, 0.0, -5.0])
    assert np.allclose(gt.K0, [[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1]])


def test_kitti_calib_file(tmp_path: Path) -> None:
    seq = tmp_path / "sequences" / "05"
    for frame in range(6):
        _write_image(seq / "image_0" / f"{frame:06d}.png")
    (seq / "calib.txt").write_text("P0: 700 0 600 0 0 701 180 0 0 0 1 0\nP1: 700 0 600 -380 0 701 180 0 0 0 1 0\n")
    (tmp_path / "poses").mkdir()
    (tmp_path / "poses" / "05.txt").write_text("\n".join(_numbers(np.eye(4)[:3]) for _ in range(6)) + "\n")
    gt = open_dataset("kitti", tmp_path).load(0).gt
    assert np.allclose(gt.K0, [[700, 0, 600], [0, 701, 180], [0, 0, 1]])  # type: ignore[union-attr]


def test_middlebury_par(tmp_path: Path) -> None:
    K = np.array([[1520.4, 0, 302.3], [0, 1525.9, 246.9], [0, 0, 1]])
    R1 = G.quaternion_to_rotation([0.0, 0.1, 0.0, 0.995])
    lines = ["3", f"v1.png {_numbers(K)} {_numbers(np.eye(3))} 0 0 0",
             f"v2.png {_numbers(K)} {_numbers(R1)} 0.1 0 0",
             f"v3.png {_numbers(K)} {_numbers(np.eye(3))} 0 0 0"]  # v3 not on disk
    (tmp_path / "temple_par.txt").write_text("\n".join(lines) + "\n")
    _write_image(tmp_path / "v1.png")
    _write_image(tmp_path / "v2.png")
    assert detect_dataset(tmp_path) == "middlebury"
    reader = open_dataset("middlebury", tmp_path)
    assert reader.pair_names == ["v1_v2"]
    gt = reader.load(0).gt
    # world-to-camera: T_c0 = I, so T_0to1 = T_c1.
    assert np.allclose(gt.T_0to1, G.make_se3(R1, [0.1, 0, 0]))  # type: ignore[union-attr]
    assert np.allclose(gt.K1, K)  # type: ignore[union-attr]


def test_redwood_log(tmp_path: Path) -> None:
    camera = {"width": 64, "height": 48, "intrinsic_matrix": [525.0, 0, 0, 0, 526.0, 0, 31.5, 23.5, 1]}
    (tmp_path / "camera_primesense.json").write_text(json.dumps(camera))
    poses = [G.make_se3(np.eye(3), [0.0, 0.0, 0.0]), G.make_se3(np.eye(3), [0.0, 0.5, 0.0])]
    log = "".join(f"{i} {i} 2\n" + "\n".join(_numbers(row) for row in T) + "\n" for i, T in enumerate(poses))
    (tmp_path / "trajectory.log").write_text(log)
    match = ""
    for i in range(2):
        _write_image(tmp_path / "color" / f"{i:05d}.jpg")
        _write_depth(tmp_path / "depth" / f"{i:05d}.png", 1500)
        match += f"depth/{i:05d}.png color/{i:05d}.jpg\n"
    (tmp_path / "rgbd.match").write_text(match)
    assert detect_dataset(tmp_path) == "redwood"
    pair = open_dataset("redwood", tmp_path).load(0)
    assert np.allclose(pair.gt.K0, [[525, 0, 31.5], [0, 526, 23.5], [0, 0, 1]])  # type: ignore[union-attr]
    assert np.allclose(pair.gt.T_0to1[:3, 3], [0.0, -0.5, 0.0])  # type: ignore[union-attr]
    assert pair.depth1 is not None and np.allclose(pair.depth1, 1.5)


def test_oxford_and_hpatches_sequences(tmp_path: Path) -> None:
    H = np.array([[1.1, 0.01, 5.0], [0.02, 0.9, -3.0], [1e-4, 0, 1.0]])
    oxford = tmp_path / "graf"
    for k in (1, 2, 3):
        _write_image(oxford / f"img{k}.png")
    (oxford / "H1to2p").write_text("\n".join(_numbers(r) for r in H) + "\n")
    (oxford / "H1to3p").write_text("\n".join(_numbers(r) for r in 2 * H) + "\n")
    hpatches = tmp_path / "v_wall"
    for k in (1, 2):
        _write_image(hpatches / f"{k}.ppm")
    (hpatches / "H_1_2").write_text("\n".join(_numbers(r) for r in H) + "\n")
    excluded = tmp_path / "v_talent"  # one of LoFTR's 8 left-out sequences
    for k in (1, 2):
        _write_image(excluded / f"{k}.ppm")
    (excluded / "H_1_2").write_text("\n".join(_numbers(r) for r in H) + "\n")
    assert detect_dataset(tmp_path) == "oxford-affine"
    reader = open_dataset("hpatches", tmp_path)
    assert reader.pair_names == ["graf/img1_img2", "graf/img1_img3", "v_wall/1_2"]
    for i, scale in ((0, 1.0), (1, 2.0), (2, 1.0)):
        gt = reader.load(i).gt
        assert isinstance(gt, HomographyGT) and np.allclose(gt.H_0to1, scale * H)


def test_evd(tmp_path: Path) -> None:
    H = np.array([[0.5, 0.0, 10.0], [0.0, 0.5, 20.0], [0.0, 0.0, 1.0]])
    _write_image(tmp_path / "1" / "cat.png", 60, 100)
    _write_image(tmp_path / "2" / "cat.png", 100, 56)
    (tmp_path / "h").mkdir()
    (tmp_path / "h" / "cat.txt").write_text("\n".join(_numbers(r) for r in H) + "\n")
    assert detect_dataset(tmp_path) == "evd"
    pair = open_dataset("evd", tmp_path).load(0)
    assert pair.image0.shape == (100, 60, 3) and pair.image1.shape == (56, 100, 3)
    assert np.allclose(pair.gt.H_0to1, H)  # type: ignore[union-attr]


def test_wxbs(tmp_path: Path) -> None:
    scene = tmp_path / "WGBS" / "church"
    _write_image(scene / "01.png")
    _write_image(scene / "02.jpg")
    corrs = np.arange(40, dtype=np.float64).reshape(10, 4)
    np.savetxt(scene / "corrs.txt", corrs)
    assert detect_dataset(tmp_path) == "wxbs"
    reader = open_dataset("wxbs", tmp_path)
    assert reader.pair_names == ["WGBS/church"]
    gt = reader.load(0).gt
    assert isinstance(gt, CorrespondenceGT)
    assert np.allclose(gt.points0, corrs[:, :2]) and np.allclose(gt.points1, corrs[:, 2:])


def test_unknown_and_empty(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="unknown data set"):
        open_dataset("nope", tmp_path)
    with pytest.raises(DatasetError):
        open_dataset("evd", tmp_path)
    assert detect_dataset(tmp_path) is None


def test_synthetic_split_reader() -> None:
    pytest.importorskip("stfm_core.data.synthetic")
    reader = open_dataset("synthetic", None)
    assert len(reader) > 0
    pair = reader.load(0)
    assert isinstance(pair.gt, PoseGT) and pair.gt.T_0to1.shape == (4, 4)
    assert pair.image0.dtype == np.uint8 and pair.image0.ndim == 3


@pytest.mark.skipif(not SHARED.is_dir(), reason="shared data not present")
def test_shared_sets_are_detected() -> None:
    expected = {"evd": "evd", "kitti-odometry": "kitti", "middlebury-templering": "middlebury",
                "open3d-redwood-sample-synthetic": "redwood", "oxford-affine": "oxford-affine",
                "scannet-samples": "scannet", "tum-rgbd": "tum-rgbd", "wxbs-v1.1-subset": "wxbs"}
    for folder, name in expected.items():
        if (SHARED / folder).is_dir():
            assert detect_dataset(SHARED / folder) == name
    if (SHARED / "demo-pairs").is_dir():
        assert detect_dataset(SHARED / "demo-pairs") is None  # no ground truth
