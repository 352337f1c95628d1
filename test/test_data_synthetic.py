"""Synthetic RGB-D pairs and sequences: determinism, format, overlap and geometric consistency."""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from stfm_core.data.sample import PairBatch, RGBDPair, collate_pairs
from stfm_core.data.sequence import StereoFrame, render_sequence
from stfm_core.data.synthetic import (
    TRAIN_SEEDS,
    VALIDATION_SEEDS,
    SyntheticPairDataset,
    SyntheticScenes,
    look_at,
    pair_overlap,
)
from stfm_core.data.synthetic_render import cast_rays
from stfm_core.data.synthetic_scene import Faces, PinholeView, SyntheticConfig
from stfm_core.data.textures import TextureKind
from stfm_core.geometry import rotation_angle_deg, se3_inverse

EXACT = SyntheticConfig(photometric=False, sensor_noise=False, depth_noise=False)
SEEDS = (0, 1, 2, 3, 4, 5)


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)
    cv2.setNumThreads(1)


@pytest.fixture(scope="module")
def exact_pairs() -> list[RGBDPair]:
    """Pairs without any noise or photometric change, for exact geometry checks."""
    scenes = SyntheticScenes(config=EXACT)
    return [scenes.render_pair(seed) for seed in SEEDS]


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples at (x, y) inside [0, W-1) x [0, H-1), and the (N, 4, ...) corner values."""
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    wx, wy = x - x0, y - y0
    corners = np.stack([image[y0, x0], image[y0, x0 + 1], image[y0 + 1, x0], image[y0 + 1, x0 + 1]], axis=1)
    weights = np.stack([(1 - wx) * (1 - wy), wx * (1 - wy), (1 - wx) * wy, wx * wy], axis=1)
    if image.ndim == 3:
        weights = weights[..., None]
    return (corners * weights).sum(axis=1), corners


@dataclass
class Reprojection:
    """Random valid pixels of view 0 warped into view 1, kept where they land inside view 1 on
    smooth valid depth (so the interpolated depth belongs to one surface)."""

    rel_error: np.ndarray  # (N,) (depth1 at the landing point - z in camera 1) / z
    colour0: np.ndarray  # (N, 3) float, image0 at the pixel
    colour1: np.ndarray  # (N, 3) float, image1 bilinear at the landing point

    @property
    def occluded(self) -> np.ndarray:
        return self.rel_error < -0.02  # view 1 sees something in front of the point

    @property
    def see_through(self) -> np.ndarray:
        return self.rel_error > 0.02  # view 1 sees past the point: impossible if consistent


def reproject(depth0: np.ndarray, depth1: np.ndarray, K0: np.ndarray, K1: np.ndarray, T_0to1: np.ndarray,
              image0: np.ndarray, image1: np.ndarray, n: int = 4000, seed: int = 0) -> Reprojection:
    rng = np.random.default_rng(seed)
    ys, xs = np.nonzero(depth0 > 0)
    pick = rng.choice(len(xs), size=min(n, len(xs)), replace=False)
    xs, ys = xs[pick], ys[pick]
    z0 = depth0[ys, xs].astype(np.float64)
    X0 = np.stack([(xs - K0[0, 2]) / K0[0, 0] * z0, (ys - K0[1, 2]) / K0[1, 1] * z0, z0], axis=1)
    X1 = X0 @ T_0to1[:3, :3].T + T_0to1[:3, 3]
    z1 = X1[:, 2]
    x1 = K1[0, 0] * X1[:, 0] / z1 + K1[0, 2]
    y1 = K1[1, 1] * X1[:, 1] / z1 + K1[1, 2]
    height, width = depth1.shape
    inside = (z1 > 0.05) & (x1 >= 1) & (x1 < width - 2) & (y1 >= 1) & (y1 < height - 2)
    xs, ys, x1, y1, z1 = xs[inside], ys[inside], x1[inside], y1[inside], z1[inside]
    # Inverse depth is affine on a plane: its bilinear interpolation is exact when the four
    # neighbours lie on one plane (i00 + i11 == i01 + i10), which also rules out depth edges.
    with np.errstate(divide="ignore"):
        inverse_depth1 = np.where(depth1 > 0, 1.0 / depth1.astype(np.float64), 0.0)
    inverse, corners = _bilinear(inverse_depth1, x1, y1)
    planar = np.abs(corners[:, 0] + corners[:, 3] - corners[:, 1] - corners[:, 2]) < 1e-4 * corners.mean(axis=1)
    smooth = (corners.min(axis=1) > 0) & (corners.max(axis=1) < 1.2 * corners.min(axis=1)) & planar
    inverse = inverse[smooth]
    colour1, _ = _bilinear(image1.astype(np.float64), x1[smooth], y1[smooth])
    return Reprojection(
        rel_error=(1.0 / inverse - z1[smooth]) / z1[smooth],
        colour0=image0[ys[smooth], xs[smooth]].astype(np.float64),
        colour1=colour1,
    )


def _pair_reprojection(pair: RGBDPair) -> Reprojection:
    return reproject(pair.depth0, pair.depth1, pair.K0, pair.K1, pair.T_0to1, pair.image0, pair.image1)


# ---------------------------------------------------------------------------------------------


def test_same_seed_same_pair_and_different_seeds_differ() -> None:
    a, b = SyntheticScenes().render_pair(7), SyntheticScenes().render_pair(7)
    for field in fields(RGBDPair):
        va, vb = getattr(a, field.name), getattr(b, field.name)
        if isinstance(va, np.ndarray):
            np.testing.assert_array_equal(va, vb, err_msg=field.name)
    c = SyntheticScenes().render_pair(8)
    assert not np.array_equal(a.image0, c.image0)
    assert not np.array_equal(a.depth0, c.depth0)
    assert not np.allclose(a.T_0to1, c.T_0to1)


def test_validation_seeds_are_held_out_of_training() -> None:
    assert len(VALIDATION_SEEDS) == 200 and len(TRAIN_SEEDS) == 10**6
    assert not any(seed in TRAIN_SEEDS for seed in VALIDATION_SEEDS)


def test_pair_format() -> None:
    pair = SyntheticScenes(size=(160, 120)).render_pair(3)
    for image in (pair.image0, pair.image1):
        assert image.shape == (120, 160, 3) and image.dtype == np.uint8
    for depth in (pair.depth0, pair.depth1):
        assert depth.shape == (120, 160) and depth.dtype == np.float32
        assert np.isfinite(depth).all() and (depth >= 0).all()
        assert 0.0 < np.mean(depth == 0) < 0.5, "the sensor model leaves some holes, not mostly holes"
        assert depth.max() < 10.0
    for K in (pair.K0, pair.K1):
        assert K.shape == (3, 3) and K.dtype == np.float64
        hfov = np.rad2deg(2 * np.arctan(80 / K[0, 0]))
        assert 55 < hfov < 65
    R = pair.T_0to1[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(pair.T_1to0 @ pair.T_0to1, np.eye(4), atol=1e-9)
    assert pair.mask0 is None and pair.scale0 is None
    assert pair.name == "synthetic_3"


def test_camera_pairs_overlap_like_scannet(exact_pairs: list[RGBDPair]) -> None:
    for pair in exact_pairs:
        overlap = pair_overlap(pair.depth0, pair.depth1, pair.K0, pair.K1, pair.T_0to1)
        assert 0.4 <= overlap <= 0.8, (pair.name, overlap)
        assert 0.1 <= np.linalg.norm(pair.T_0to1[:3, 3]) <= 1.0
        assert rotation_angle_deg(pair.T_0to1[:3, :3]) <= 30.0


def test_depth_agrees_with_pose_and_intrinsics(exact_pairs: list[RGBDPair]) -> None:
    for pair in exact_pairs:
        warp = _pair_reprojection(pair)
        visible = ~warp.occluded
        assert len(warp.rel_error) > 500 and visible.mean() > 0.3, pair.name
        # Only points grazing an object's outline (between pixel centres) may land just beside it.
        assert warp.see_through.mean() < 0.003, (pair.name, np.sort(warp.rel_error)[-5:])
        assert np.median(np.abs(warp.rel_error[visible])) < 1e-4, "exact geometry should agree to float precision"


def test_reprojection_check_detects_a_wrong_pose(exact_pairs: list[RGBDPair]) -> None:
    pair = exact_pairs[0]
    wrong = pair.T_0to1.copy()
    wrong[:3, 3] += [0.05, 0.0, 0.0]
    warp = reproject(pair.depth0, pair.depth1, pair.K0, pair.K1, wrong, pair.image0, pair.image1)
    assert np.median(np.abs(warp.rel_error[~warp.occluded])) > 1e-3


def test_colours_agree_without_photometric_changes(exact_pairs: list[RGBDPair]) -> None:
    for pair in exact_pairs:
        warp = _pair_reprojection(pair)
        visible = ~warp.occluded
        difference = np.abs(warp.colour0[visible] - warp.colour1[visible]).mean(axis=1)
        shuffled = np.abs(warp.colour0[visible] - np.roll(warp.colour1[visible], 1, axis=0)).mean(axis=1)
        assert np.median(difference) < 3.0, pair.name
        assert np.mean(difference) < 6.0, pair.name
        assert np.median(shuffled) > 3 * np.median(difference) + 2.0, "the check must be able to fail"


def test_photometric_changes_and_noise_change_the_images() -> None:
    exact, real = SyntheticScenes(config=EXACT).render_pair(2), SyntheticScenes().render_pair(2)
    np.testing.assert_array_equal(exact.T_0to1, real.T_0to1)  # same cameras...
    assert np.abs(exact.image0.astype(int) - real.image0).mean() > 2.0  # ...different pictures
    noisy_valid = (real.depth0 > 0)
    rel = np.abs(real.depth0[noisy_valid] - exact.depth0[noisy_valid]) / exact.depth0[noisy_valid]
    assert 0 < np.median(rel) < 0.01, "depth noise is small but present"


def test_depth_is_z_depth_not_ray_length() -> None:
    """A camera facing a wall square-on sees one constant depth (ray length would grow 20% to
    the corners of a 60 degree view)."""
    scene = SyntheticScenes(config=EXACT).pair_geometry(0).scene
    room_only = replace(scene, boxes=(), faces=Faces(**{f.name: getattr(scene.faces, f.name)[:6]
                                                         for f in fields(Faces)}))
    lx, ly, _ = scene.room_size
    eye = np.array([lx - 1.2, ly / 2, 1.5])
    T = look_at(eye, eye + [1.0, 0.0, 0.0], roll=0.0)
    K = np.array([[160 / np.tan(np.deg2rad(30)), 0, 159.5], [0, 160 / np.tan(np.deg2rad(30)), 119.5], [0, 0, 1]])
    hits = cast_rays(room_only, PinholeView(K, T, (320, 240)))
    assert (hits.face == 1).all(), "the wall x = Lx fills the view"
    np.testing.assert_allclose(hits.depth, 1.2, rtol=1e-5)


def _write_photo(path: Path, colour: tuple[int, int, int]) -> None:
    image = np.zeros((300, 400, 3), np.uint8)
    image[:] = colour
    image[::20] = 255 - np.array(colour)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image)


def test_photo_textures_are_used_only_when_a_folder_is_given(tmp_path: Path) -> None:
    _write_photo(tmp_path / "photos" / "a" / "one.jpg", (30, 200, 40))
    _write_photo(tmp_path / "photos" / "b" / "two.png", (200, 30, 160))
    (tmp_path / "photos" / "notes.txt").write_text("not an image")
    with_photos = SyntheticScenes(tmp_path / "photos", size=(160, 120))
    without = SyntheticScenes(size=(160, 120))
    assert with_photos.atlas.kinds.count(TextureKind.PHOTO) == 2
    assert TextureKind.PHOTO not in without.atlas.kinds

    def photo_pixels(scenes: SyntheticScenes, seed: int) -> int:
        geometry = scenes.pair_geometry(seed)
        hits = cast_rays(geometry.scene, PinholeView(geometry.K, geometry.T_world_cam0, scenes.size))
        kinds = np.array([scenes.atlas.kinds[t] == TextureKind.PHOTO for t in geometry.scene.faces.texture])
        return int(kinds[hits.face].sum())

    assert sum(photo_pixels(with_photos, seed) for seed in range(12)) > 0
    assert sum(photo_pixels(without, seed) for seed in range(12)) == 0


def test_empty_texture_folder_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no"):
        _ = SyntheticScenes(tmp_path).atlas


def test_dataset_in_dataloader_workers_matches_direct_rendering() -> None:
    seeds = list(VALIDATION_SEEDS[:4])
    dataset = SyntheticPairDataset(seeds, size=(160, 120))
    loader = torch.utils.data.DataLoader(dataset, batch_size=2, num_workers=2, collate_fn=collate_pairs)
    batches = list(loader)
    assert len(batches) == 2 and all(isinstance(b, PairBatch) for b in batches)
    batch = batches[0]
    assert batch.image0.shape == (2, 3, 120, 160) and batch.depth0.shape == (2, 120, 160)
    direct = SyntheticScenes(size=(160, 120)).render_pair(seeds[1])
    np.testing.assert_array_equal(batch.image1[1].mul(255).round().byte().permute(1, 2, 0).numpy(), direct.image1)
    np.testing.assert_array_equal(batch.depth0[1].numpy(), direct.depth0)
    assert batch.names == [f"synthetic_{seeds[0]}", f"synthetic_{seeds[1]}"]


# ---------------------------------------------------------------------------------------------
# Sequences


@pytest.fixture(scope="module")
def exact_sequence() -> list[StereoFrame]:
    return render_sequence(4, 6, size=(160, 120), stereo_baseline=0.1, config=EXACT)


def test_sequence_is_smooth_and_stereo_rig_is_fixed(exact_sequence: list[StereoFrame]) -> None:
    frames = exact_sequence
    assert len(frames) == 6
    assert [f.stamp_s for f in frames] == pytest.approx([i / 30.0 for i in range(6)])
    for a, b in zip(frames[:-1], frames[1:]):
        motion = se3_inverse(b.T_world_left) @ a.T_world_left
        assert 0.01 <= np.linalg.norm(motion[:3, 3]) <= 0.06
        assert rotation_angle_deg(motion[:3, :3]) <= 4.0
        np.testing.assert_array_equal(a.K, b.K)
    rig = np.eye(4)
    rig[0, 3] = 0.1  # right camera 10 cm along the left camera's x axis
    for frame in frames:
        np.testing.assert_array_equal(frame.T_left_right, rig)
        assert frame.left.shape == (120, 160, 3) and frame.left.dtype == np.uint8
        assert frame.right_depth.shape == (120, 160) and frame.right_depth.dtype == np.float32


def test_sequence_poses_agree_with_its_depth(exact_sequence: list[StereoFrame]) -> None:
    frames = exact_sequence
    checks = [(frames[0].left_depth, frames[0].right_depth, se3_inverse(frames[0].T_left_right),
               frames[0].left, frames[0].right)]
    for a, b in zip(frames[:-1], frames[1:]):
        checks.append((a.left_depth, b.left_depth, se3_inverse(b.T_world_left) @ a.T_world_left, a.left, b.left))
    for depth0, depth1, T_0to1, image0, image1 in checks:
        warp = reproject(depth0, depth1, frames[0].K, frames[0].K, T_0to1, image0, image1)
        visible = ~warp.occluded
        assert visible.mean() > 0.8, "consecutive frames see almost the same"
        assert warp.see_through.mean() < 0.002
        assert np.median(np.abs(warp.rel_error[visible])) < 1e-4


def test_sequence_is_deterministic_and_noisy_by_default() -> None:
    a = render_sequence(9, 2, size=(96, 72))
    b = render_sequence(9, 2, size=(96, 72))
    np.testing.assert_array_equal(a[1].left, b[1].left)
    np.testing.assert_array_equal(a[1].T_world_left, b[1].T_world_left)
    assert (a[0].left_depth == 0).any(), "sensor holes by default"
    assert not np.array_equal(a[0].left, a[1].left)


def test_orbit_is_the_rigs_left_camera(exact_sequence: list[StereoFrame]) -> None:
    """render_orbit (the suite's room clips) renders the left camera only: the same path, K and, without
    sensor noise, the same images and depth as render_sequence's left camera."""
    from stfm_core.data.sequence import render_orbit
    orbit = render_orbit(4, 6, size=(160, 120), config=EXACT)
    assert len(orbit) == len(exact_sequence)
    for mono, stereo in zip(orbit, exact_sequence):
        assert mono.stamp_s == stereo.stamp_s
        np.testing.assert_array_equal(mono.T_world_camera, stereo.T_world_left)
        np.testing.assert_array_equal(mono.K, stereo.K)
        np.testing.assert_array_equal(mono.image, stereo.left)
        np.testing.assert_array_equal(mono.depth, stereo.left_depth)


def test_drives_move_forward_smoothly_with_exact_depth() -> None:
    """render_drive (the promotion suite's street and corridor clips): constant forward speed at 10 Hz,
    the heading weaving a little, and depth that reprojects each frame onto the next."""
    from stfm_core.data.sequence import render_drive
    from stfm_core.data.street import CORRIDOR, STREET
    for preset, (slowest, fastest) in ((STREET, (0.6, 1.4)), (CORRIDOR, (0.1, 0.3))):
        frames = render_drive(2, 5, size=(160, 64), preset=preset, photometric=False)
        assert [f.stamp_s for f in frames] == pytest.approx([i / 10.0 for i in range(5)])
        steps = []
        for a, b in zip(frames[:-1], frames[1:]):
            T_0to1 = se3_inverse(b.T_world_camera) @ a.T_world_camera
            t = T_0to1[:3, 3]
            assert t[2] < 0 and abs(t[2]) > 5 * np.hypot(t[0], t[1]), "the camera moves along its optical axis"
            assert rotation_angle_deg(T_0to1[:3, :3]) < 2.0
            steps.append(np.linalg.norm(t))
            warp = reproject(a.depth, b.depth, a.K, b.K, T_0to1, a.image, b.image)
            visible = ~warp.occluded
            assert visible.mean() > 0.5 and warp.see_through.mean() < 0.01, preset.name
            assert np.median(np.abs(warp.rel_error[visible])) < 1e-4
        assert slowest <= min(steps) and max(steps) <= fastest and np.ptp(steps) < 0.01 * fastest
        assert frames[0].image.shape == (64, 160, 3) and frames[0].depth.dtype == np.float32
    again = render_drive(2, 2, size=(96, 48))
    np.testing.assert_array_equal(again[1].image, render_drive(2, 2, size=(96, 48))[1].image)


# ---------------------------------------------------------------------------------------------
# Families of the native-resolution mix (data/mixture.py): exact ground truth for each


def _photo_dir(tmp_path: Path) -> Path:
    """Two smooth random photos: coarse enough that minified views still agree pixel by pixel."""
    rng = np.random.default_rng(0)
    for name in ("a.png", "b.png"):
        image = (rng.random((6, 8, 3)) * 255).astype(np.uint8)
        image = cv2.resize(image, (400, 300), interpolation=cv2.INTER_CUBIC)
        assert cv2.imwrite(str(tmp_path / name), image)
    return tmp_path


def _depth_warp(pair: RGBDPair) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 2) pixels of image 0 with depth, where depth and pose carry them in image 1, and whether they land
    there. Depth is float32: metres to ~1e-7 relative, a few 1e-5 px after the warp for the points that land
    in image 1 (one that projects near view 1's horizon loses that relative precision far outside)."""
    ys, xs = np.nonzero(pair.depth0 > 0)
    z = pair.depth0[ys, xs].astype(np.float64)
    K = pair.K0
    X0 = np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], axis=1)
    p1 = (X0 @ pair.T_0to1[:3, :3].T + pair.T_0to1[:3, 3]) @ pair.K1.T
    by_depth = p1[:, :2] / p1[:, 2:]
    h, w = pair.depth1.shape
    inside = (p1[:, 2] > 0) & np.all((by_depth > -1) & (by_depth < [w, h]), axis=1)
    return np.stack([xs, ys], axis=1).astype(np.float64), by_depth, inside


@pytest.mark.parametrize("kind, roll_above, scale_below, scale_above",
                         [("wide", 15, 0.75, 1.35), ("turned", 90, 0.6, 1.7)])
def test_wide_photo_planes_are_exact_homographies_with_scale_and_rotation(
        tmp_path: Path, kind: str, roll_above: float, scale_below: float, scale_above: float) -> None:
    from stfm_core.data.photo_planes import PhotoPlanes
    planes = PhotoPlanes(_photo_dir(tmp_path), size=(160, 120), photometric=False)
    rolls, scales = [], []
    for seed in range(8):
        pair = planes.render_pair(seed, kind)
        H0, H1 = planes.homographies(seed, kind)
        points0, by_depth, inside = _depth_warp(pair)
        h = np.concatenate([points0, np.ones((len(points0), 1))], axis=1) @ (H1 @ np.linalg.inv(H0)).T
        by_homography = h[:, :2] / h[:, 2:]
        assert inside.sum() > 200 and np.abs(by_depth - by_homography)[inside].max() < 1e-3, pair.name
        warp = _pair_reprojection(pair)
        assert len(warp.rel_error) > 200 and np.median(np.abs(warp.rel_error)) < 1e-4
        difference = np.abs(warp.colour0 - warp.colour1).mean(axis=1)
        shuffled = np.abs(warp.colour0 - np.roll(warp.colour1, 7, axis=0)).mean(axis=1)
        assert np.median(difference) < 4.0 and np.median(shuffled) > 3 * np.median(difference), pair.name
        R = pair.T_0to1[:3, :3]
        rolls.append(np.rad2deg(np.arctan2(R[1, 0], R[0, 0])))  # rotation about the optical axis
        depth_ratio = np.median(pair.depth0[pair.depth0 > 0]) / np.median(pair.depth1[pair.depth1 > 0])
        scales.append(depth_ratio)
    assert max(np.abs(rolls)) > roll_above, "in-plane rotations: up to 30 degrees (wide), any (turned)"
    assert min(scales) < scale_below and max(scales) > scale_above, "scale changes: 0.5-2x (wide), 1/3-3x (turned)"


def test_street_pairs_move_forward_with_exact_depth_to_80_m() -> None:
    from stfm_core.data.street import STREET, StreetScenes
    scenes = StreetScenes(size=(160, 120), preset=STREET, photometric=False)
    far = []
    for seed in range(4):
        pair = scenes.render_pair(seed)
        t = pair.T_0to1[:3, 3]
        assert abs(t[2]) > 0.4 and abs(t[2]) > 2 * abs(t[0]), "motion along the optical axis"
        valid = pair.depth0[pair.depth0 > 0]
        assert 0.5 < len(valid) / pair.depth0.size < 0.99, "sky and the far end have no depth"
        assert valid.max() <= 80.0 and valid.min() > 0.5
        far.append(np.percentile(valid, 95))
        warp = _pair_reprojection(pair)
        visible = ~warp.occluded
        assert visible.mean() > 0.5 and warp.see_through.mean() < 0.01, pair.name
        assert np.median(np.abs(warp.rel_error[visible])) < 1e-4
        difference = np.abs(warp.colour0[visible] - warp.colour1[visible]).mean(axis=1)
        assert np.median(difference) < 6.0, pair.name
    assert max(far) > 30.0, "depth reaches tens of metres"


def test_corridor_pairs_have_exact_depth() -> None:
    from stfm_core.data.street import CORRIDOR, StreetScenes
    pair = StreetScenes(size=(160, 120), preset=CORRIDOR, photometric=False).render_pair(3)
    warp = _pair_reprojection(pair)
    visible = ~warp.occluded
    assert np.median(np.abs(warp.rel_error[visible])) < 1e-4 and warp.see_through.mean() < 0.01


@pytest.mark.parametrize("family", ["photo_planes_v1", "photo_planes", "photo_planes_wide"])
def test_mixture_plane_homography_is_the_rendered_pairs_warp(tmp_path: Path, family: str) -> None:
    """The validation's homography rows score against TrainingMixture.plane_homography: it must be the
    warp of exactly the pair render_family draws (appearance changes included, which move no pixel)."""
    from stfm_core.data.mixture import TrainingMixture
    from stfm_core.geometry import warp_points_homography
    mixture = TrainingMixture((160, 120), str(_photo_dir(tmp_path)), "v2")
    for seed in (1_000_000, 1_000_003):
        pair = mixture.render_family(family, seed)
        points0, by_depth, inside = _depth_warp(pair)
        by_homography = warp_points_homography(points0, mixture.plane_homography(family, seed))
        assert inside.sum() > 200 and np.abs(by_depth - by_homography)[inside].max() < 1e-3, pair.name
    with pytest.raises(ValueError, match="photo-plane"):
        mixture.plane_homography("street", 1_000_000)


def test_rooms_with_in_plane_rotation_keep_exact_geometry() -> None:
    config = replace(EXACT, in_plane_rotation_deg=30.0, max_rotation_deg=55.0)
    scenes = SyntheticScenes(size=(160, 120), config=config)
    rolls = []
    for seed in range(4):
        pair = scenes.render_pair(seed)
        warp = _pair_reprojection(pair)
        visible = ~warp.occluded
        assert np.median(np.abs(warp.rel_error[visible])) < 1e-4, pair.name
        R = pair.T_0to1[:3, :3]
        rolls.append(abs(np.rad2deg(np.arctan2(R[1, 0], R[0, 0]))))
    assert max(rolls) > 8.0
    # the default config keeps drawing the pairs it always drew
    np.testing.assert_array_equal(SyntheticScenes(size=(160, 120)).render_pair(5).T_0to1,
                                  SyntheticScenes(size=(160, 120), config=SyntheticConfig()).render_pair(5).T_0to1)


def test_appearance_changes_keep_geometry_and_change_pixels(tmp_path: Path) -> None:
    from stfm_core.data.appearance import change_appearance, colour_transfer
    from stfm_core.data.mixture import FAMILIES, TrainingMixture
    image = SyntheticScenes(size=(160, 120)).render_pair(1).image0
    changed = [change_appearance(image, np.random.default_rng(s), [np.full((8, 8, 3), (20, 40, 200), np.uint8)])
               for s in range(6)]
    assert all(c.shape == image.shape and c.dtype == np.uint8 for c in changed)
    assert np.mean([np.abs(c.astype(int) - image).mean() for c in changed]) > 10
    blue = colour_transfer(image, np.full((8, 8, 3), (20, 40, 200), np.uint8), 1.0)
    assert blue[..., 2].mean() > blue[..., 0].mean() + 0.1, "takes the reference's colours"
    mixture = TrainingMixture((160, 120), str(_photo_dir(tmp_path)), "v2")
    seen = {mixture.family(s) for s in range(1000)}
    assert seen == set(FAMILIES)
    a, b = mixture.render_pair(357), mixture.render_pair(357)  # deterministic by seed
    np.testing.assert_array_equal(a.image1, b.image1)
    np.testing.assert_array_equal(a.depth0, b.depth0)
    both = TrainingMixture((160, 120), str(tmp_path), "v1+v2")
    assert {both.family(s) for s in range(0, 1000, 2)} == {"rooms_v1", "photo_planes_v1"}
    assert {both.family(s) for s in range(1, 1000, 2)} == set(FAMILIES)
    no_photos = TrainingMixture((160, 120), None, "v2")
    assert {no_photos.family(s) for s in range(1000)} == {"rooms", "street", "corridor"}
