"""stfm-replay and `stfm match` where the output cannot be written (a folder that is read-only,
missing and not creatable, a full disk) or the device does not exist: one clear message, exit
code 2, no traceback, nothing left behind, and the output checked before the model loads."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_replay import FRAMES, SIZE, STEREO_ARGS, write_bag

from stfm_core import match_cli
from stfm_core.data.sequence import render_sequence
from stfm_ros.replay import main

REPO = Path(__file__).resolve().parents[1]
ROOT = os.geteuid() == 0  # permission bits do not stop root: chmod-based read-only folders do not apply


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    return write_bag(tmp_path_factory.mktemp("bags") / "sample", render_sequence(seed=3, n_frames=FRAMES, size=SIZE))


@pytest.fixture
def bad_weights(tmp_path) -> Path:
    """A file that is no checkpoint: an error about it means the model was loaded before the output was checked."""
    path = tmp_path / "weights.pt"
    path.write_bytes(b"not a checkpoint")
    return path


def unwritable_location(kind: str, tmp_path: Path) -> Path:
    """An OUT_BAG path whose folder cannot be written or created, as ``kind`` says."""
    if kind == "read_only_folder":
        if ROOT:
            pytest.skip("root writes into read-only folders; /sys and under_a_file cover the case")
        folder = tmp_path / "read_only"
        folder.mkdir()
        folder.chmod(0o555)
        return folder / "out"
    if kind == "under_a_file":  # a missing folder that cannot be created: its parent is a file
        (tmp_path / "a_file").write_text("")
        return tmp_path / "a_file" / "sub" / "out"
    if not Path("/sys").is_dir():
        pytest.skip("no /sys")
    return Path("/sys/stfm_test_no_such_folder/out")  # sysfs refuses new folders, root included


def entries(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir()}


@pytest.mark.parametrize("kind", ["read_only_folder", "under_a_file", "sysfs"])
def test_an_unwritable_output_location_is_refused_before_the_model_loads(kind, bag, bad_weights, tmp_path, capsys):
    out = unwritable_location(kind, tmp_path)
    before = entries(tmp_path)
    code = main([str(bag), str(out), *STEREO_ARGS, "--weights", str(bad_weights), "-q"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith(f"stfm-replay: error: cannot write {out}") and len(err.strip().splitlines()) == 1, err
    assert "checkpoint" not in err  # the output failed first: the model was never loaded
    assert not out.exists() and entries(tmp_path) == before
    if kind == "read_only_folder":
        assert entries(out.parent) == set()


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_a_full_disk_while_writing_is_an_error_that_leaves_nothing(storage, bag, lite_checkpoint, tmp_path):
    """The file size limit (RLIMIT_FSIZE, SIGXFSZ ignored) fails writes as a full disk does:
    EFBIG from the mcap writer, sqlite3.OperationalError 'database or disk is full' from sqlite."""
    out_dir = tmp_path / "outputs"
    out_dir.mkdir()
    out = out_dir / "new" / "out"  # a folder the replay creates, and removes again
    limit = 64 * 1024  # the copied 160x120 images alone are ~460 kB
    script = (f"import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
              f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit})); "
              f"from stfm_ros.replay import main; sys.exit(main(sys.argv[1:]))")
    argv = [str(bag), str(out), *STEREO_ARGS, "--weights", str(lite_checkpoint), "--storage", storage,
            "--copy-inputs", "-q", "-p", "resize_long_side=160", "--threads", "1"]
    proc = subprocess.run([sys.executable, "-c", script, *argv], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    reason = "no space left" if storage == "mcap" else "the sqlite3 storage failed to write (disk I/O error"
    assert f"stfm-replay: error: cannot write {out}: {reason}" in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert entries(out_dir) == set()  # no bag, no staging folder


@pytest.mark.skipif(torch.cuda.is_available(), reason="this torch has CUDA")
def test_device_cuda_without_cuda_is_refused(bag, tmp_path, capsys):
    out = tmp_path / "out"
    code = main([str(bag), str(out), *STEREO_ARGS, "--device", "cuda", "-q"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("stfm-replay: error: --device cuda: CUDA is not available"), err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


# ------------------------------------------------------------------------------------- stfm match


@pytest.fixture(scope="module")
def image_files(tmp_path_factory) -> tuple[Path, Path]:
    import cv2

    frames = render_sequence(seed=3, n_frames=2, size=(320, 240))
    folder = tmp_path_factory.mktemp("images")
    paths = (folder / "a.png", folder / "b.png")
    for path, frame in zip(paths, frames):
        cv2.imwrite(str(path), np.ascontiguousarray(frame.left[..., ::-1]))
    return paths


@pytest.mark.parametrize("kind", ["read_only_folder", "under_a_file", "sysfs", "a_folder"])
def test_match_out_that_cannot_be_written_is_refused_before_the_model_loads(kind, image_files, bad_weights, tmp_path,
                                                                            capsys):
    if kind == "a_folder":
        out = tmp_path / "folder"
        out.mkdir()
    else:
        out = unwritable_location(kind, tmp_path).with_suffix(".png")
    before = entries(tmp_path)
    code = match_cli.main([str(image_files[0]), str(image_files[1]), "--weights", str(bad_weights),
                           "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("stfm match: error:") and "--out" in err, err
    assert len(err.strip().splitlines()) == 1 and "checkpoint" not in err
    assert entries(tmp_path) == before


def test_match_writes_the_picture(image_files, lite_checkpoint, tmp_path, capsys):
    out = tmp_path / "new" / "pair.png"
    assert match_cli.main([str(image_files[0]), str(image_files[1]), "--weights", str(lite_checkpoint),
                           "--match-threshold", "0", "--max-matches", "7", "--threads", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert out.stat().st_size > 0 and f"picture: {out}" in printed, printed
    assert re.match(r"7 matches, \d refined at full resolution in \d+ ms", printed), printed


def test_match_takes_a_matcher_name(image_files, tmp_path, capsys):
    out = tmp_path / "orb.png"
    assert match_cli.main([str(image_files[0]), str(image_files[1]), "--weights", "orb", "--out", str(out)]) == 0
    assert out.stat().st_size > 0 and int(capsys.readouterr().out.split()[0]) > 10  # 19 on these frames


@pytest.mark.parametrize("args, words", [
    (["--window-size", "4"], "window_size must be in 3..9 in steps of 2"),
    (["--weights", "sift", "--match-threshold", "0.3"], "sift takes no setting among ['match_threshold']"),
    (["--weights", "superglue"], "'superglue' is neither a matcher (student, teacher, sift, orb"),
])
def test_match_refuses_a_bad_setting_with_one_line(args, words, image_files, tmp_path, capsys):
    code = match_cli.main([str(image_files[0]), str(image_files[1]), *args, "--out", str(tmp_path / "m.png")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("stfm match: error:") and words in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "m.png").exists()
