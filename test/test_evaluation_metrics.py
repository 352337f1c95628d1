"""Known-answer tests of the evaluation protocols (pose, homography, WxBS correspondences)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stfm_core import geometry as G
from stfm_core.evaluation.estimators import OpenCVEstimator
from stfm_core.evaluation.plots import error_colormap
from stfm_core.evaluation.protocols import (
    CorrespondenceProtocol,
    HomographyProtocol,
    Matches,
    PosePairResult,
    PoseProtocol,
    epipolar_distance_px,
    resize_short_side,
)
from stfm_core.evaluation.runner import select_pairs
from stfm_core.evaluation.types import CorrespondenceGT, EvalPair, HomographyGT, PoseGT

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
BLANK = np.zeros((480, 640, 3), np.uint8)


def _rotation(axis: list[float], angle_deg: float) -> np.ndarray:
    rvec = np.asarray(axis, np.float64) / np.linalg.norm(axis) * np.deg2rad(angle_deg)
    return cv2.Rodrigues(rvec)[0]


def _pose_matches(T: np.ndarray, n: int = 300, seed: int = 0) -> Matches:
    """Exact projections of random points (in front of both cameras) under T (camera 0 -> 1)."""
    rng = np.random.default_rng(seed)
    X0 = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 9, n)], axis=1)
    X1 = X0 @ T[:3, :3].T + T[:3, 3]
    p0 = X0[:, :2] / X0[:, 2:] * 500 + [320, 240]
    p1 = X1[:, :2] / X1[:, 2:] * 500 + [320, 240]
    return Matches(p0, p1, np.ones(n), time_s=0.01)


def _pose_pair(T_gt: np.ndarray, name: str = "p") -> EvalPair:
    return EvalPair(name, BLANK, BLANK, PoseGT(K, K.copy(), T_gt))


def _true_pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(100 + seed)
    return G.make_se3(_rotation(rng.normal(size=3).tolist(), 10.0), rng.normal(size=3) * [0.6, 0.2, 0.2])


def test_perfect_matches_give_auc_100() -> None:
    protocol, estimator = PoseProtocol(), OpenCVEstimator()
    results = []
    for seed in range(3):
        T = _true_pose(seed)
        results.append(protocol.evaluate(_pose_pair(T), _pose_matches(T, seed=seed), estimator))
    summary = protocol.summarize(results)
    for key in ("auc@5", "auc@10", "auc@20"):
        assert summary[key] > 99.0
    assert summary["prec@0.0005"] == pytest.approx(100.0)
    assert summary["prec@0.0001"] == pytest.approx(100.0)
    assert summary["correct@0.0005"] == pytest.approx(300.0)
    assert summary["failures"] == 0 and summary["pairs"] == 3 and summary["matches"] == 300
    assert summary["time_ms"] == pytest.approx(10.0)


def test_shuffled_matches_give_auc_near_0() -> None:
    protocol, estimator = PoseProtocol(), OpenCVEstimator()
    rng = np.random.default_rng(7)
    results = []
    for seed in range(6):
        T = _true_pose(seed)
        m = _pose_matches(T, seed=seed)
        shuffled = Matches(m.kpts0, m.kpts1[rng.permutation(len(m))], m.confidence, m.time_s)
        results.append(protocol.evaluate(_pose_pair(T), shuffled, estimator))
    summary = protocol.summarize(results)
    assert summary["auc@5"] < 2.0 and summary["auc@20"] < 10.0
    assert summary["prec@0.0005"] < 15.0  # random points near an epipolar line by chance (~8 px band)


def test_known_rotation_error_lands_in_its_bucket() -> None:
    """Matches follow T_true; the GT has an extra 7 deg about the translation axis -> error 7 deg."""
    t = np.array([1.0, 0.0, 0.0])
    T_true = G.make_se3(_rotation([0, 1, 0], 5.0), t)
    # Rotating R about t keeps t's direction: only the rotation error (7 deg) remains.
    T_gt = G.make_se3(_rotation(t.tolist(), 7.0) @ T_true[:3, :3], t)
    protocol = PoseProtocol()
    result = protocol.evaluate(_pose_pair(T_gt), _pose_matches(T_true), OpenCVEstimator())
    assert result.err_R == pytest.approx(7.0, abs=0.05)
    assert result.err_t < 0.05
    summary = protocol.summarize([result])
    assert summary["auc@5"] == 0.0
    # One pair at error e: recall rises linearly 0 -> 1 on [0, e], so AUC@thr = (e / 2 + thr - e) / thr.
    assert summary["auc@10"] == pytest.approx(65.0, abs=0.5)
    assert summary["auc@20"] == pytest.approx(82.5, abs=0.3)


def test_pose_failure_counts_as_inf() -> None:
    protocol = PoseProtocol()
    T = _true_pose(0)
    result = protocol.evaluate(_pose_pair(T), Matches.empty(), OpenCVEstimator())
    assert result.pose_error == np.inf and result.precision[5e-4] == 0.0
    ok = PosePairResult("ok", 10, 0.0, 0.0, 0.0, 10, {5e-4: 1.0, 1e-4: 1.0}, {5e-4: 10, 1e-4: 10})
    summary = protocol.summarize([result, ok])
    assert summary["failures"] == 1 and summary["auc@5"] == pytest.approx(50.0)


def test_homography_protocol_resizes_and_scores_gt_as_perfect() -> None:
    H = np.array([[0.9, 0.05, 20.0], [-0.03, 1.05, 10.0], [1e-5, 2e-5, 1.0]])
    pair = EvalPair("h", np.zeros((640, 960, 3), np.uint8), np.zeros((600, 800, 3), np.uint8), HomographyGT(H))
    protocol = HomographyProtocol()
    prepared = protocol.prepare(pair)
    assert prepared.image0.shape[:2] == (480, 720) and prepared.image1.shape[:2] == (480, 640)
    H_s = prepared.gt.H_0to1  # type: ignore[union-attr]
    grid = np.stack(np.meshgrid(np.linspace(10, 700, 40), np.linspace(10, 470, 30)), -1).reshape(-1, 2)
    # The rescaled H agrees with H applied in the original resolution.
    expected = G.warp_points_homography(grid / 0.75, H) * [640 / 800, 480 / 600]
    assert np.allclose(G.warp_points_homography(grid, H_s), expected)
    matches = Matches(grid, G.warp_points_homography(grid, H_s), np.linspace(1, 0, len(grid)), 0.0)
    result = protocol.evaluate(prepared, matches, OpenCVEstimator())
    assert result.corner_error < 1e-3
    assert result.mma[1.0] == 1.0
    summary = protocol.summarize([result])
    assert summary["auc@3"] > 99.9 and summary["mma"] == pytest.approx(100.0)


def test_homography_corner_error_buckets() -> None:
    """A 4 px shift of every match gives a 4 px corner error: AUC@3 = 0, AUC@5 = 60, AUC@10 = 80."""
    pair = EvalPair("h", BLANK, BLANK, HomographyGT(np.eye(3)))
    grid = np.stack(np.meshgrid(np.linspace(0, 639, 20), np.linspace(0, 479, 15)), -1).reshape(-1, 2)
    matches = Matches(grid, grid + [4.0, 0.0], np.ones(len(grid)), 0.0)
    protocol = HomographyProtocol()
    result = protocol.evaluate(pair, matches, OpenCVEstimator())
    assert result.corner_error == pytest.approx(4.0, abs=1e-6)
    assert result.mma[4.0] == 0.0 and result.mma[5.0] == 1.0
    summary = protocol.summarize([result])
    assert summary["auc@3"] == 0.0
    assert summary["auc@5"] == pytest.approx(60.0, abs=1e-4)  # (4 / 2 + 1) / 5
    assert summary["auc@10"] == pytest.approx(80.0, abs=1e-4)  # (4 / 2 + 6) / 10
    # a pair matched in a view of the rotation / scale search is counted as such
    searched = protocol.evaluate(pair, Matches(grid, grid + [4.0, 0.0], np.ones(len(grid)), 0.0, searched=True),
                                 OpenCVEstimator())
    assert searched.searched and not result.searched
    assert summary["searched"] == 0 and protocol.summarize([result, searched])["searched"] == 1


def test_homography_top_1000_by_confidence() -> None:
    """1000 confident exact matches and 800 unconfident wrong ones: RANSAC only sees the good ones."""
    rng = np.random.default_rng(3)
    good = rng.uniform([0, 0], [639, 479], (1000, 2))
    bad0 = rng.uniform([0, 0], [639, 479], (800, 2))
    kpts0 = np.concatenate([bad0, good])
    kpts1 = np.concatenate([rng.uniform([0, 0], [639, 479], (800, 2)), good + [2.0, 1.0]])
    conf = np.concatenate([np.zeros(800), np.ones(1000)])
    H_gt = np.array([[1.0, 0, 2.0], [0, 1.0, 1.0], [0, 0, 1.0]])
    result = HomographyProtocol().evaluate(EvalPair("t", BLANK, BLANK, HomographyGT(H_gt)),
                                           Matches(kpts0, kpts1, conf, 0.0), OpenCVEstimator())
    assert result.corner_error < 1e-6
    assert result.mma[1.0] == pytest.approx(1000 / 1800)


def test_correspondence_protocol_perfect_and_empty() -> None:
    T = _true_pose(1)
    m = _pose_matches(T, n=200)
    gt = _pose_matches(T, n=50, seed=9)
    pair = EvalPair("w", BLANK, BLANK, CorrespondenceGT(gt.kpts0, gt.kpts1))
    protocol = CorrespondenceProtocol()
    perfect = protocol.evaluate(pair, m, OpenCVEstimator())
    assert perfect.median_gt_error < 0.5 and perfect.recall[1.0] > 0.95
    failed = protocol.evaluate(pair, Matches.empty(), OpenCVEstimator())
    assert failed.median_gt_error == np.inf and failed.recall[10.0] == 0.0
    summary = protocol.summarize([perfect, failed])
    assert 45.0 < summary["maa@10"] <= 50.0 and summary["failures"] == 1


def test_epipolar_distance_px_known_value() -> None:
    # Pure x translation between identical cameras: F ~ [e]x with horizontal epipolar lines.
    F = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    d = epipolar_distance_px(np.array([[10.0, 20.0]]), np.array([[50.0, 23.0]]), F)
    assert d[0] == pytest.approx(np.sqrt(2) * 3.0)


def test_resize_short_side() -> None:
    image, scale = resize_short_side(np.zeros((600, 1000, 3), np.uint8), 480)
    assert image.shape[:2] == (480, 800) and scale == (0.8, 0.8)


def test_error_colormap_green_yellow_red() -> None:
    colors = error_colormap(np.array([0.0, 1.0, 2.0, np.inf, np.nan]), threshold=1.0)
    assert np.allclose(colors, [[0, 1, 0], [1, 1, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0]])


def test_select_pairs_is_even_and_deterministic() -> None:
    assert select_pairs(10, None) == list(range(10))
    assert select_pairs(10, 3) == [0, 4, 9] or select_pairs(10, 3) == [0, 5, 9]
    assert select_pairs(10, 3) == select_pairs(10, 3)
    assert select_pairs(3, 10) == [0, 1, 2]
