"""`stfm eval` end to end on tiny rendered data sets written here (exact GT), with SIFT."""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from stfm_core import geometry as G
from stfm_core.evaluation.cli import main
from stfm_core.evaluation.estimators import OpenCVEstimator
from stfm_core.evaluation.methods import Method
from stfm_core.evaluation.readers import open_dataset
from stfm_core.evaluation.runner import run_dataset
from stfm_core.settings import add_setting_flags, settings_from_flags

SIZE = (640, 480)
K = np.array([[520.0, 0.0, 319.5], [0.0, 520.0, 239.5], [0.0, 0.0, 1.0]])


def _texture(seed: int, size: int = 1024) -> np.ndarray:
    """Multi-scale blurred noise: corner- and blob-rich, so SIFT finds plenty of features."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((size, size), np.float32)
    for sigma in (1.5, 4.0, 10.0):
        acc += cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32), (0, 0), sigma) * sigma
    acc = (acc - acc.min()) / (acc.max() - acc.min())
    gray = (acc * 255).astype(np.uint8)
    return np.stack([gray, np.roll(gray, 37, axis=0), np.roll(gray, 91, axis=1)], axis=-1)


def _render(T_0to1: np.ndarray, textures: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Camera with pose T_0to1 (world = camera 0) looking at a textured wall (z = 8 m) and a tilted
    board in front of it (through (0, 0, 4), |x|, |y| < 1.2 m). Inverse-warped, so GT is exact."""
    W, H = SIZE
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    R, t = T_0to1[:3, :3], T_0to1[:3, 3]
    centre = -R.T @ t
    dirs = rays @ R  # = (R' r) per pixel
    normal = np.array([0.3, 0.0, 1.0]) / np.linalg.norm([0.3, 0.0, 1.0])
    s_wall = (8.0 - centre[2]) / dirs[..., 2]
    s_board = (normal @ np.array([0.0, 0.0, 4.0]) - normal @ centre) / (dirs @ normal)
    board_hit = centre + s_board[..., None] * dirs
    on_board = ((s_board > 0) & (np.abs(board_hit[..., 0]) < 1.2) & (np.abs(board_hit[..., 1]) < 1.2)
                & (s_board < s_wall))
    hit = np.where(on_board[..., None], board_hit, centre + s_wall[..., None] * dirs)
    image = np.zeros((H, W, 3), np.uint8)
    for texture, mask, px_per_m in ((textures[0], ~on_board, 60.0), (textures[1], on_board, 200.0)):
        map_x = (hit[..., 0] * px_per_m + 512).astype(np.float32)
        map_y = (hit[..., 1] * px_per_m + 512).astype(np.float32)
        warped = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        image[mask] = warped[mask]
    return image


def _write_pose_set(root: Path) -> list[np.ndarray]:
    """Two pairs in SuperGlue's ScanNet pair-list format; returns their T_0to1."""
    textures = (_texture(1), _texture(2))
    root.mkdir(parents=True)
    lines, poses = [], []
    identity = np.eye(4)
    for i, (angle, t) in enumerate([(6.0, [-0.5, 0.05, 0.1]), (-4.0, [0.4, -0.1, 0.2])]):
        T = G.make_se3(cv2.Rodrigues(np.array([0.05, 1.0, 0.02]) * np.deg2rad(angle))[0], t)
        cv2.imwrite(str(root / f"p{i}_0.png"), _render(identity, textures)[..., ::-1])
        cv2.imwrite(str(root / f"p{i}_1.png"), _render(T, textures)[..., ::-1])
        numbers = " ".join(f"{x:.12g}" for x in np.concatenate([K.ravel(), K.ravel(), T.ravel()]))
        lines.append(f"p{i}_0.png p{i}_1.png 0 0 {numbers}")
        poses.append(T)
    (root / "scene_pairs_with_gt.txt").write_text("\n".join(lines) + "\n")
    return poses


def _write_homography_set(root: Path) -> None:
    """One Oxford-style sequence: img1 and two warps of it with their H1to{k}p."""
    seq = root / "wall"
    seq.mkdir(parents=True)
    img1 = _texture(3)[:600, :800]
    cv2.imwrite(str(seq / "img1.png"), img1[..., ::-1])
    for k, H in ((2, np.array([[0.9, 0.1, 30.0], [-0.05, 0.95, 20.0], [1e-4, 5e-5, 1.0]])),
                 (3, np.array([[1.1, -0.05, -20.0], [0.08, 1.0, 10.0], [-5e-5, 1e-4, 1.0]]))):
        cv2.imwrite(str(seq / f"img{k}.png"), cv2.warpPerspective(img1, H, (800, 600))[..., ::-1])
        (seq / f"H1to{k}p").write_text("\n".join(" ".join(f"{x:.12g}" for x in row) for row in H) + "\n")


@pytest.fixture(scope="module")
def shared_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("shared")
    _write_pose_set(root / "scene")
    _write_homography_set(root / "planar")
    (root / "train-photos").mkdir()
    cv2.imwrite(str(root / "train-photos" / "x.png"), np.zeros((8, 8, 3), np.uint8))
    (root / "photos-no-gt").mkdir()
    cv2.imwrite(str(root / "photos-no-gt" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    return root


def test_all_shared_with_sift(shared_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "eval"
    rc = main(["--all-shared", str(shared_root), "--method", "sift", "--out", str(out), "--no-progress"])
    assert rc == 0
    results = json.loads((out / "results.json").read_text())
    assert set(results) == {"scannet", "oxford-affine"}
    pose, homography = results["scannet"]["sift"], results["oxford-affine"]["sift"]
    assert pose["pairs"] == 2 and homography["pairs"] == 2
    assert pose["auc@20"] > 70.0 and pose["prec@0.0005"] > 80.0 and pose["failures"] == 0
    assert homography["auc@10"] > 90.0 and homography["mma@3"] > 80.0
    assert pose["matches"] > 100 and pose["time_ms"] > 0
    md = (out / "results.md").read_text()
    assert "## scannet" in md and "## oxford-affine" in md and "| sift |" in md
    info = json.loads((out / "run_info.json").read_text())
    assert "photos-no-gt" in info["skipped_datasets"] and "train-photos" not in info["skipped_datasets"]
    lines = (out / "per_pair.jsonl").read_text().splitlines()
    assert len(lines) == 4 and json.loads(lines[0])["method"] == "sift"
    for name in ("scannet", "oxford-affine"):
        figures = sorted(p.name for p in (out / "figures" / name).glob("*.png"))
        assert "recall_curves.png" in figures and any(f.startswith("sift_") for f in figures)
    assert "skipping photos-no-gt" in capsys.readouterr().err


def test_dataset_with_two_estimators_and_max_pairs(shared_root: Path, tmp_path: Path) -> None:
    pytest.importorskip("poselib")
    out = tmp_path / "eval"
    rc = main(["--dataset", "oxford-affine", "--root", str(shared_root / "planar"), "--method", "sift",
               "--estimator", "opencv", "--estimator", "poselib", "--max-pairs", "1", "--out", str(out),
               "--no-progress"])
    assert rc == 0
    results = json.loads((out / "results.json").read_text())["oxford-affine"]
    assert set(results) == {"sift+opencv", "sift+poselib"}
    assert all(r["pairs"] == 1 and r["auc@10"] > 90.0 for r in results.values())


def test_bad_arguments_fail_cleanly(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--dataset", "evd", "--out", str(tmp_path)]) == 2  # no --root
    assert main(["--dataset", "evd", "--root", str(tmp_path), "--method", "nope", "--out", str(tmp_path)]) == 2
    rc = main(["--dataset", "evd", "--root", str(tmp_path), "--method", "student",
               "--weights", str(tmp_path / "missing.ckpt"), "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "error" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # nothing half-written
    # A data set folder without the expected layout: clear error, exit 1, no crash.
    assert main(["--dataset", "evd", "--root", str(tmp_path), "--out", str(tmp_path / "o2"), "--no-progress"]) == 1


def test_learned_methods_via_matcher(shared_root: Path, tmp_path: Path) -> None:
    """The student path with an untrained lite Matcher, and a teacher skipped on a set without depth."""
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    from stfm_core import Matcher

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "random weights" warning, expected here
        student, teacher = Matcher("lite"), Matcher("lite", in_channels=4)
    student.resize_long_side = 160
    student.match_threshold = 0.0  # untrained: every mutual nearest neighbour, so there are matches to count
    methods = [Method("student", student), Method("teacher", teacher)]
    assert not methods[0].needs_depth and methods[1].needs_depth
    reader = open_dataset("scannet", shared_root / "scene")
    outcome = run_dataset(reader, methods, [OpenCVEstimator()], tmp_path, max_pairs=1, progress=False)
    assert outcome.outcomes["teacher"].skipped and not outcome.outcomes["teacher"].results
    student_results = outcome.outcomes["student"].results
    pair = reader.load(0)
    expected = len(student.match(pair.image0, pair.image1))  # what the student itself finds on that pair
    assert len(student_results) == 1 and student_results[0].num_matches == expected > 0
    assert set(outcome.summary()) == {"student"}
    assert not list((tmp_path / "figures" / "scannet").glob("teacher_*.png"))


def test_student_from_checkpoint_end_to_end(shared_root: Path, tmp_path: Path) -> None:
    """`--method student --weights CKPT`: a real checkpoint file (untrained lite weights) through the CLI."""
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    from stfm_core import Matcher
    from stfm_core.checkpoints import save_model

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        matcher = Matcher("lite")
    ckpt = tmp_path / "lite.ckpt"
    save_model(ckpt, matcher.model.state_dict(), matcher.config)
    out = tmp_path / "eval"
    rc = main(["--dataset", "oxford-affine", "--root", str(shared_root / "planar"), "--method", "student",
               "--method", "sift", "--weights", str(ckpt), "--resize-long-side", "160", "--max-pairs", "1",
               "--out", str(out), "--no-progress"])
    assert rc == 0
    results = json.loads((out / "results.json").read_text())["oxford-affine"]
    assert set(results) == {"student", "sift"} and results["student"]["pairs"] == 1
    info = json.loads((out / "run_info.json").read_text())
    assert info["weights"] == str(ckpt) and info["match_settings"] == {"resize_long_side": 160}
    # 0 is "no long-side cap" (as in ROS); the pixel cap is a setting like the others
    rc = main(["--dataset", "oxford-affine", "--root", str(shared_root / "planar"), "--method", "student",
               "--weights", str(ckpt), "--resize-long-side", "0", "--max-pixels", "20000", "--max-pairs", "1",
               "--out", str(tmp_path / "eval0"), "--no-progress"])
    assert rc == 0
    info = json.loads((tmp_path / "eval0" / "run_info.json").read_text())
    assert info["match_settings"] == {"resize_long_side": None, "max_pixels": 20000}


def test_vo_script_takes_the_shared_setting_flags(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """scripts/eval_vo.py reads stfm's match settings with the flags of `stfm eval` (0 = no long-side
    cap, as in ROS) and answers a user's mistake with a message and exit 2."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("eval_vo", Path(__file__).parents[1] / "scripts" / "eval_vo.py")
    assert spec is not None and spec.loader is not None
    eval_vo = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "eval_vo", eval_vo)  # its dataclasses look their module up there
    spec.loader.exec_module(eval_vo)
    for mistake in (["--resize-long-side", "5"], ["--methods", "nope"], ["--max-frames", "1"],
                    ["--weights", str(tmp_path / "missing.pt")]):
        with pytest.raises(SystemExit) as exited:
            eval_vo.main(["--data", str(tmp_path), "--methods", "stfm", *mistake])
        assert exited.value.code == 2, mistake
        err = capsys.readouterr().err
        assert "error:" in err and "Traceback" not in err
    parser = argparse.ArgumentParser()
    add_setting_flags(parser)
    given = settings_from_flags(parser.parse_args(["--resize-long-side", "0", "--max-pixels", "20000"]))
    matcher = eval_vo.make_matchers(["stfm"], None, given)["stfm"]
    assert matcher.resize_long_side is None and matcher.max_pixels == 20000
