"""Training loop: a few real steps, exact resume, and DDP with two CPU processes (gloo)."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from stfm_core.checkpoints import INPUT_CONV, read_file
from stfm_core.errors import InputError
from stfm_core.preprocess import normalise_images
from stfm_core.training import TrainConfig, Trainer
from stfm_core.training.trainer import SeedDataset, StepSampler, lr_factor, sample_seed

SMALL = dict(model="lite", width=160, height=120, batch_size=1, val_pairs=0, workers=0, warmup_steps=1,
             precision="fp32", checkpoint_minutes=1e9)


def params(state: dict) -> dict[str, torch.Tensor]:
    return {k: v for k, v in state.items() if "running_" not in k and "num_batches" not in k}


def test_steps_change_the_weights_and_log(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    trainer = Trainer(TrainConfig(out_dir=str(tmp_path / "run"), max_steps=2, **SMALL))
    before = {k: v.clone() for k, v in trainer.net.state_dict().items()}
    trainer.run()
    after = trainer.net.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in params(before))
    log = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert log[0].startswith("step,") and len(log) >= 3
    saved = read_file(tmp_path / "run" / "model.pt")
    assert saved["meta"]["steps"] == 2 and saved["meta"]["pairs_seen"] == 2


def test_resume_is_exact(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    straight = Trainer(TrainConfig(out_dir=str(tmp_path / "a"), max_steps=3, **SMALL))
    straight.run()
    first = Trainer(TrainConfig(out_dir=str(tmp_path / "b"), max_steps=3, **SMALL))
    first.train_step([next(first.loader())])  # one step, then a checkpoint and a "crash"
    first.save()
    resumed = Trainer(TrainConfig(out_dir=str(tmp_path / "b"), max_steps=3, **SMALL))
    assert resumed.resume() and resumed.step == 1
    resumed.run()
    for k, v in params(straight.net.state_dict()).items():
        torch.testing.assert_close(resumed.net.state_dict()[k], v, rtol=0, atol=0, msg=k)


def test_sampler_splits_the_global_batch() -> None:
    one = StepSampler(0, batch=1, accumulate=2, rank=0, world=1)
    ranks = [StepSampler(0, batch=1, accumulate=1, rank=r, world=2) for r in (0, 1)]
    it = iter(one)
    single = [next(it) for _ in range(6)]
    its = [iter(s) for s in ranks]
    split = [next(its[i % 2]) for i in range(6)]
    assert single == split == list(range(6))
    assert len({sample_seed(i) for i in range(1000)}) == 1000


def test_schedule_warms_up_and_decays() -> None:
    assert lr_factor(0, 10, 100) == pytest.approx(0.1)
    assert lr_factor(10, 10, 100) == pytest.approx(1.0)
    assert lr_factor(100, 10, 100) == pytest.approx(0.05)


def test_photo_planes_mix(tmp_path: Path) -> None:
    import cv2
    import numpy as np
    rng = np.random.default_rng(0)
    for i in range(2):
        cv2.imwrite(str(tmp_path / f"p{i}.png"), (rng.random((120, 160, 3)) * 255).astype(np.uint8))
    ds = SeedDataset([(160, 120)], str(tmp_path), photo_fraction=0.5)
    names = [ds[i].name for i in range(12)]
    assert any(n.startswith("photo-plane") for n in names) and not all(n.startswith("photo-plane") for n in names)


def test_fine_tune_starts_from_init_weights_on_mix_v2(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    unimodal = dict(role="student", use_mqd=False, use_attentive=False, **SMALL)
    source = Trainer(TrainConfig(out_dir=str(tmp_path / "source"), max_steps=1, **unimodal))
    source.run()
    init = str(tmp_path / "source" / "model.pt")
    tuned = Trainer(TrainConfig(out_dir=str(tmp_path / "tuned"), max_steps=1, init_checkpoint=init, data_mix="v2",
                                **unimodal))
    for k, v in params(source.net.state_dict()).items():
        assert torch.equal(tuned.net.state_dict()[k], v), k
    tuned.run()
    meta = read_file(tmp_path / "tuned" / "model.pt")["meta"]
    assert meta["init"] == init and meta["data_mix"] == "v2" and meta["variant"] == "unimodal"
    assert any(not torch.equal(tuned.net.state_dict()[k], v) for k, v in params(source.net.state_dict()).items())


def test_teacher_starts_from_an_rgb_student_of_its_widths_and_learns_the_depth_channel(tmp_path: Path) -> None:
    """A teacher `--init` from an RGB student: every tensor is the student's, the depth kernel of the first
    convolution is zero (so it matches exactly as the student does), and training moves that kernel."""
    from stfm_core.model import STFMNet
    from stfm_core.preprocess import normalise_images
    torch.set_num_threads(1)
    Trainer(TrainConfig(out_dir=str(tmp_path / "student"), max_steps=1, role="student", use_mqd=False,
                        use_attentive=False, **SMALL)).run()
    student_path = tmp_path / "student" / "model.pt"
    teacher = Trainer(TrainConfig(out_dir=str(tmp_path / "teacher"), max_steps=1, role="teacher",
                                  init_checkpoint=str(student_path), **SMALL))
    student_state = read_file(student_path)["model"]
    teacher_state = teacher.net.state_dict()
    for k, v in student_state.items():
        if k == INPUT_CONV:
            assert torch.equal(teacher_state[k][:, :3], v) and not teacher_state[k][:, 3].any()
        else:
            assert torch.equal(teacher_state[k], v), k
    student = STFMNet(teacher.net.config.replace(in_channels=3))
    student.load_state_dict(student_state)
    student.eval()
    teacher.net.eval()
    generator = torch.Generator().manual_seed(3)
    rgb0, rgb1 = torch.rand(2, 1, 3, 120, 160, generator=generator)
    depth = 1 + 4 * torch.rand(1, 120, 160, generator=generator)
    with torch.no_grad():  # the coarse confidences (a tiny 1-step net has no match above threshold)
        plain = student.score(student.encode(normalise_images(rgb0, 3), normalise_images(rgb1, 3))).conf
        rgbd = teacher.net.score(teacher.net.encode(normalise_images(rgb0, 4, depth),
                                                    normalise_images(rgb1, 4, depth))).conf
    # equal up to float rounding (a 4-channel kernel, channels_last in the trainer)
    assert plain.shape == (1, 300, 300) and plain.max() > 0.5
    torch.testing.assert_close(rgbd, plain, rtol=0, atol=1e-4)
    teacher.run()
    assert teacher.net.state_dict()[INPUT_CONV][:, 3].abs().sum() > 0
    assert read_file(tmp_path / "teacher" / "model.pt")["config"]["in_channels"] == 4


def test_freeze_batchnorm_keeps_the_statistics_and_trains_the_rest(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    unimodal = dict(role="student", use_mqd=False, use_attentive=False, **SMALL)
    trainer = Trainer(TrainConfig(out_dir=str(tmp_path / "frozen"), max_steps=2, freeze_batchnorm=True, **unimodal))
    before = {k: v.clone() for k, v in trainer.net.state_dict().items()}
    trainer.run()
    after = trainer.net.state_dict()
    statistics = [k for k in before if "running_" in k or "num_batches" in k]
    assert statistics and all(torch.equal(before[k], after[k]) for k in statistics)
    assert any(not torch.equal(before[k], after[k]) for k in params(before))


def test_fine_only_keeps_the_coarse_matches_and_trains_their_refinement(tmp_path: Path) -> None:
    """--fine-only: every tensor that decides the coarse matches (statistics included) stays the init's, so
    the coarse matches of a pair are the same; the top-down branch and the fine level train."""
    torch.set_num_threads(1)
    unimodal = dict(role="student", use_mqd=False, use_attentive=False, **SMALL)
    Trainer(TrainConfig(out_dir=str(tmp_path / "source"), max_steps=1, **unimodal)).run()
    init = str(tmp_path / "source" / "model.pt")
    trainer = Trainer(TrainConfig(out_dir=str(tmp_path / "fine"), max_steps=2, init_checkpoint=init, fine_only=True,
                                  seed=5, **unimodal))
    net = trainer.net
    coarse_tensors = {id(t) for module in net.coarse_modules() for t in module.state_dict(keep_vars=True).values()}
    coarse = {k for k, t in net.state_dict(keep_vars=True).items() if id(t) in coarse_tensors}
    before = {k: v.clone() for k, v in net.state_dict().items()}
    pair = SeedDataset([(160, 120)], None)[3]

    def matches() -> object:
        net.eval()
        with torch.no_grad():
            x0, x1 = (normalise_images(torch.from_numpy(im).permute(2, 0, 1)[None].float() / 255, 3)
                      for im in (pair.image0, pair.image1))
            return net(x0, x1, match_threshold=0.0)
    first = matches()
    trainer.run()
    after = net.state_dict()
    assert any(k.startswith("backbone.layer3") for k in coarse) and any(k.startswith("loftr_coarse") for k in coarse)
    assert all(torch.equal(before[k], after[k]) for k in coarse)
    trained = [k for k in params(before) if k not in coarse]
    assert all(k.startswith(("backbone.layer1_outconv", "backbone.layer2_outconv", "fine_", "loftr_fine"))
               for k in trained)
    assert any(not torch.equal(before[k], after[k]) for k in trained)
    second = matches()
    assert len(first.confidence) > 0
    torch.testing.assert_close(second.confidence, first.confidence, rtol=0, atol=0)
    torch.testing.assert_close(second.keypoints1_c, first.keypoints1_c, rtol=0, atol=0)
    assert not torch.equal(second.keypoints1, first.keypoints1)
    with pytest.raises(InputError, match="--init"):
        Trainer(TrainConfig(out_dir=str(tmp_path / "none"), max_steps=1, fine_only=True, **unimodal))


def test_validate_command_compares_checkpoints_and_refuses_bad_ones(tmp_path: Path) -> None:
    """`python -m stfm_core.training.validate`: a table row per checkpoint and family; a missing or
    corrupt checkpoint is a message and exit code 2, without a traceback (or a runpy warning)."""
    torch.set_num_threads(1)
    Trainer(TrainConfig(out_dir=str(tmp_path / "run"), max_steps=1, role="student", use_mqd=False,
                        use_attentive=False, **SMALL)).run()
    (tmp_path / "corrupt.pt").write_bytes(b"not a checkpoint")
    command = [sys.executable, "-m", "stfm_core.training.validate", "--size", "160", "120", "--pairs", "1",
               "--family", "rooms_v1"]
    ok = subprocess.run([*command, "--checkpoint", f"tiny={tmp_path / 'run' / 'model.pt'}"], capture_output=True,
                        text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert "| tiny | rooms_v1 | 160x120 | 1 |" in ok.stdout and "Warning" not in ok.stderr
    # --match-threshold overrides every checkpoint's theta_c: at 0 each mutual nearest pair is a match
    every = subprocess.run([*command, "--checkpoint", f"tiny={tmp_path / 'run' / 'model.pt'}", "--match-threshold",
                            "0"], capture_output=True, text=True, timeout=300)
    assert every.returncode == 0, every.stderr
    assert float(every.stdout.strip().splitlines()[-1].strip("| ").split("|")[-2]) > 0  # the matches column
    out_of_range = subprocess.run([*command, "--checkpoint", f"tiny={tmp_path / 'run' / 'model.pt'}",
                                   "--match-threshold", "1.5"], capture_output=True, text=True, timeout=300)
    assert out_of_range.returncode == 2 and "match_threshold" in out_of_range.stderr
    assert "Traceback" not in out_of_range.stderr
    for bad in (tmp_path / "missing.pt", tmp_path / "corrupt.pt"):
        refused = subprocess.run([*command, "--checkpoint", f"x={bad}"], capture_output=True, text=True, timeout=300)
        assert refused.returncode == 2 and refused.stderr.startswith("error:") and "Traceback" not in refused.stderr
        assert refused.stdout == ""


def test_validation_scores_photo_planes_by_homography_where_pose_is_ambiguous(tmp_path: Path) -> None:
    """The embedded student on near-frontal photo planes: almost every match is right (epipolar precision),
    the homography from them is within a few pixels (the protocol of the real planar sets), while the pose
    AUC stays far lower: a plane's essential matrix has two solutions, which is why plane families get a
    homography row in the suite."""
    from stfm_core import checkpoints
    from stfm_core.model import STFMNet
    from stfm_core.training.promote import EMBEDDED_STUDENT
    from stfm_core.training.validation import validate
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    for k in range(2):  # smooth random colour fields, as in the suite's test below
        field = cv2.resize(rng.integers(0, 256, (24, 32, 3), dtype=np.uint8), (640, 480), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(tmp_path / f"{k}.png"), field)
    loaded = checkpoints.load_checkpoint(EMBEDDED_STUDENT)
    net = STFMNet(loaded.config)
    checkpoints.load_into(net, loaded.state_dict, EMBEDDED_STUDENT)
    r = validate(net, 3, 320, 240, str(tmp_path), torch.device("cpu"), "photo_planes_v1")
    assert r["val_precision"] > 90 and r["val_hauc5"] > 80
    assert r["val_hauc3"] <= r["val_hauc5"] <= r["val_hauc10"]
    assert r["val_auc10"] < r["val_hauc5"] - 30
    rooms = validate(net, 1, 320, 240, str(tmp_path), torch.device("cpu"), "rooms_v1")
    assert "val_hauc5" not in rooms  # no homography for a scene in depth


def test_promotion_suite_judges_candidates_against_the_first_checkpoint(tmp_path: Path) -> None:
    """`--suite`: every pair family at 640x480 (the photo planes also by the homography protocol) plus streets
    and corridors at 1008x304, the clips through the front end, and the rule's verdict for each candidate
    against the first checkpoint (nowhere more than 3 points behind at AUC@10, homography rows at 5 px)."""
    from stfm_core.training.validate import promotion_verdicts
    from stfm_core.training.validation import PROMOTION_SUITE
    verdicts = promotion_verdicts({"base": [50.0, 60.0], "close": [47.5, 70.0], "worse": [46.0, 90.0]},
                                  ["rooms 640x480", "street 1008x304"])
    assert "close: met (worst rooms 640x480 -2.5); mean AUC@10 58.8 against 55.0" in verdicts
    assert "worse: NOT met (worst rooms 640x480 -4.0)" in verdicts
    torch.set_num_threads(1)
    Trainer(TrainConfig(out_dir=str(tmp_path / "run"), max_steps=1, role="student", use_mqd=False,
                        use_attentive=False, **SMALL)).run()
    model = tmp_path / "run" / "model.pt"
    # without the rotation / scale search: a one-step model would search every pair (the search: test_search.py)
    command = [sys.executable, "-m", "stfm_core.training.validate", "--suite", "--pairs", "1", "--clips", "1",
               "--clip-frames", "3", "--search-below", "0", "--checkpoint", f"a={model}", "--checkpoint", f"b={model}"]
    no_photos = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert no_photos.returncode == 2 and "--texture-dir" in no_photos.stderr and "Traceback" not in no_photos.stderr
    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for k in range(2):  # smooth random colour fields: texture enough to match on
        field = cv2.resize(rng.integers(0, 256, (24, 32, 3), dtype=np.uint8), (640, 480), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(photos / f"{k}.png"), field)
    out = subprocess.run([*command, "--texture-dir", str(photos)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    rows = [line for line in out.stdout.splitlines() if line.startswith("| a |") or line.startswith("| b |")]
    # every entry of the suite a row, and the two photo-plane families a second one: the homography protocol
    assert len(rows) == 2 * (len(PROMOTION_SUITE) + 2) == 26
    assert "| a | street | 1008x304 | 1 |" in out.stdout
    for planes in ("photo_planes_v1", "photo_planes_wide"):
        row = next(line for line in rows if f"| a | {planes} H | 640x480 | 1 |" in line)
        h_auc3, h_auc5, h_auc10 = (float(x) for x in row.strip("| ").split("|")[4:7])
        assert 0 <= h_auc3 <= h_auc5 <= h_auc10 <= 100, row
    for clip in ("room_clip | 640x480", "street_drive | 1008x304", "corridor_walk | 1008x304"):
        row = next(line for line in rows if f"| a | {clip} | 1 |" in line)
        auc5, auc10, auc20, valid, matches = (float(x) for x in row.strip("| ").split("|")[4:9])
        assert 0 <= auc5 <= auc10 <= auc20 <= 100 and 0 <= valid <= 100 and matches >= 0, row
    assert "b: met (worst" in out.stdout and "+0.0)" in out.stdout  # the same weights: level everywhere
    twice = subprocess.run([sys.executable, "-m", "stfm_core.training.validate", "--suite", "--texture-dir",
                            str(photos), "--checkpoint", f"a={model}", "--checkpoint", f"a={model}"],
                           capture_output=True, text=True, timeout=300)
    assert twice.returncode == 2 and "given twice" in twice.stderr


def test_promote_keeps_the_history_of_every_stage(tmp_path: Path) -> None:
    from stfm_core.matcher import Matcher
    from stfm_core.training.promote import promote
    torch.set_num_threads(1)
    unimodal = dict(role="student", use_mqd=False, use_attentive=False, **SMALL)
    Trainer(TrainConfig(out_dir=str(tmp_path / "a"), max_steps=1, **unimodal)).run()
    dest = tmp_path / "embedded.pt"
    promote(tmp_path / "a" / "model.pt", dest)
    Trainer(TrainConfig(out_dir=str(tmp_path / "b"), max_steps=1, init_checkpoint=str(dest), **unimodal)).run()
    Trainer(TrainConfig(out_dir=str(tmp_path / "c"), max_steps=2, init_checkpoint=str(tmp_path / "b" / "model.pt"),
                        **unimodal)).run()
    meta = promote(tmp_path / "c" / "model.pt", dest)
    assert meta["cumulative"]["stages"] == 3 and meta["cumulative"]["steps"] == 4
    assert meta["cumulative"]["pairs_seen"] == 4 and len(meta["history"]) == 2
    saved = read_file(dest)
    assert saved["meta"]["cumulative"] == meta["cumulative"]
    matcher = Matcher.from_pretrained(dest)
    c = read_file(tmp_path / "c" / "model.pt")["model"]
    for k, v in matcher.model.state_dict().items():
        assert torch.equal(v, c[k]), k
    # A teacher made from the embedded student descends from it, not from the teacher file it replaces.
    teacher_dest = tmp_path / "teacher.pt"
    promote(tmp_path / "b" / "model.pt", teacher_dest)  # an unrelated earlier file there
    Trainer(TrainConfig(out_dir=str(tmp_path / "t"), max_steps=1, role="teacher", init_checkpoint=str(dest),
                        **SMALL)).run()
    teacher_meta = promote(tmp_path / "t" / "model.pt", teacher_dest)
    inits = [stage.get("init") for stage in teacher_meta["history"]]
    assert inits == [None, str(dest), str(tmp_path / "b" / "model.pt")] and teacher_meta["role"] == "teacher"
    assert teacher_meta["cumulative"]["steps"] == 4 + 1 and teacher_meta["cumulative"]["stages"] == 4


def test_average_of_a_start_and_its_fine_tunes_is_their_weighted_mean_and_promotes(tmp_path: Path) -> None:
    """`python -m stfm_core.training.average`: the weighted mean of every float tensor, the start's
    integer ones, the fine-tunes' steps in meta (so promote's cumulative table stays true); sources
    that do not share the start, or weights that do not sum to 1, are a message and exit code 2."""
    from stfm_core.training.average import main as average_main
    from stfm_core.training.promote import promote
    torch.set_num_threads(1)
    unimodal = dict(role="student", use_mqd=False, use_attentive=False, **SMALL)
    Trainer(TrainConfig(out_dir=str(tmp_path / "start"), max_steps=1, **unimodal)).run()
    start = tmp_path / "start" / "model.pt"
    for name, steps in (("a", 1), ("b", 2)):
        Trainer(TrainConfig(out_dir=str(tmp_path / name), max_steps=steps, init_checkpoint=str(start),
                            **unimodal)).run()
    out = tmp_path / "avg" / "model.pt"
    assert average_main(["--out", str(out), f"{start}=0.5", f"{tmp_path / 'a' / 'model.pt'}=0.25",
                         f"{tmp_path / 'b' / 'model.pt'}=0.25"]) == 0
    s, a, b = (read_file(p)["model"] for p in (start, tmp_path / "a" / "model.pt", tmp_path / "b" / "model.pt"))
    averaged = read_file(out)
    changed = 0
    for k, v in averaged["model"].items():
        expected = 0.5 * s[k].double() + 0.25 * a[k].double() + 0.25 * b[k].double()
        if v.is_floating_point():
            torch.testing.assert_close(v.double(), expected, rtol=1e-6, atol=1e-7, msg=k)
            changed += int(not torch.equal(v, s[k]))
        else:
            assert torch.equal(v, s[k]), k
    assert changed > 0
    meta = averaged["meta"]
    assert meta["variant"] == "weight average" and meta["steps"] == 3 and meta["pairs_seen"] == 3
    assert [entry["weight"] for entry in meta["averaged"]] == [0.5, 0.25, 0.25]
    assert promote(out, start)["cumulative"]["steps"] == 1 + 3  # the start's own step, then the two fine-tunes

    refused = subprocess.run([sys.executable, "-m", "stfm_core.training.average", "--out", str(tmp_path / "x.pt"),
                              f"{tmp_path / 'a' / 'model.pt'}=0.5", f"{tmp_path / 'b' / 'model.pt'}=0.5"],
                             capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "not a fine-tune of" in refused.stderr and "Traceback" not in refused.stderr
    bad_sum = subprocess.run([sys.executable, "-m", "stfm_core.training.average", "--out", str(tmp_path / "x.pt"),
                              f"{start}=0.5", f"{tmp_path / 'a' / 'model.pt'}=0.6"],
                             capture_output=True, text=True, timeout=120)
    assert bad_sum.returncode == 2 and "sum to 1" in bad_sum.stderr and not (tmp_path / "x.pt").exists()


def test_mix_v2_draws_the_new_families() -> None:
    mixed = SeedDataset([(96, 72), (128, 96)], None, mix="v2", batch_size=2)
    pairs = [mixed[i] for i in range(12)]
    assert any(p.name.startswith("street") for p in pairs) and any(p.name.startswith("synthetic") for p in pairs)
    assert [p.image0.shape[1] for p in pairs] == [96, 96, 128, 128] * 3, "one size per micro-batch, cycling"
    names = [SeedDataset([(96, 72)], None)[i].name for i in range(3)]
    assert names == [f"synthetic_{sample_seed(i)}" for i in range(3)]
    fresh = [SeedDataset([(96, 72)], None, first_sample=20_000)[i].name for i in range(3)]
    assert fresh == [f"synthetic_{sample_seed(20_000 + i)}" for i in range(3)], "a fine-tune's pairs start at K"
    assert not set(fresh) & {f"synthetic_{sample_seed(i)}" for i in range(20_000)}, "and none was seen before K"


def test_first_sample_flag_reaches_the_config_and_refuses_indices_outside_the_seed_space(
        capsys: pytest.CaptureFixture[str]) -> None:
    from stfm_core.training.cli import build_parser, config_from_args
    parser = build_parser()
    fresh = parser.parse_args(["student", "--out", "x", "--first-sample", "20000"])
    assert config_from_args(fresh).first_sample == 20_000
    assert config_from_args(parser.parse_args(["student", "--out", "x"])).first_sample == 0
    for bad in ("-1", "1000000", "ten"):
        with pytest.raises(SystemExit) as refused:
            parser.parse_args(["student", "--out", "x", "--first-sample", bad])
        assert refused.value.code == 2 and "--first-sample" in capsys.readouterr().err


def test_model_preset_follows_the_init_checkpoint_and_a_mismatch_is_exit_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Without --model a fine-tune builds the architecture of its --init (the embedded student is
    lite_xfeat); an explicit --model that does not fit, or a missing file, is a message and exit 2."""
    from stfm_core import checkpoints
    from stfm_core.config import LITE
    from stfm_core.model import STFMNet
    from stfm_core.training.cli import build_parser, config_from_args, main
    from stfm_core.training.promote import EMBEDDED_STUDENT
    lite = tmp_path / "lite.pt"
    checkpoints.save_model(lite, STFMNet(LITE).state_dict(), LITE, {"role": "student"})
    parser = build_parser()
    embedded = str(EMBEDDED_STUDENT)
    assert config_from_args(parser.parse_args(["student", "--out", "x"])).model == "lite"
    assert config_from_args(parser.parse_args(["student", "--out", "x", "--init", str(lite)])).model == "lite"
    assert config_from_args(parser.parse_args(["student", "--out", "x", "--init", embedded])).model == "lite_xfeat"
    assert config_from_args(parser.parse_args(["student", "--out", "x", "--model", "slim"])).model == "slim"
    from stfm_core.config import preset_name
    assert preset_name(LITE.replace(in_channels=4)) == "lite"  # a teacher at the lite widths
    assert preset_name(LITE.replace(block_dims=(24, 32, 64))) is None
    out = str(tmp_path / "run")
    assert main(["student", "--unimodal", "--out", out, "--model", "lite_xfeat", "--init", str(lite)]) == 2
    assert "does not fit the model" in capsys.readouterr().err
    assert main(["student", "--unimodal", "--out", out, "--init", str(tmp_path / "missing.pt")]) == 2
    assert "missing.pt" in capsys.readouterr().err
    assert not (tmp_path / "run" / "model.pt").exists()


DDP_SCRIPT = textwrap.dedent("""
    import sys, torch
    torch.set_num_threads(1)
    from stfm_core.training.trainer import TrainConfig, Trainer, init_distributed
    out, accumulate = sys.argv[1], int(sys.argv[2])
    device = init_distributed()
    cfg = TrainConfig(out_dir=out, max_steps=2, accumulate=accumulate, model="lite", width=160, height=120,
                      batch_size=1, val_pairs=0, workers=0, warmup_steps=1, precision="fp32", checkpoint_minutes=1e9)
    trainer = Trainer(cfg, device)
    trainer.run()
    torch.save(trainer.net.state_dict(), f"{out}/rank{trainer.rank}.pt")
""")


def test_ddp_two_processes_match_one_process(tmp_path: Path) -> None:
    script = tmp_path / "ddp_train.py"
    script.write_text(DDP_SCRIPT)
    ddp = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                          "--master_port", "29517", str(script), str(tmp_path / "ddp"), "1"],
                         capture_output=True, text=True, timeout=300)
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    single = subprocess.run([sys.executable, str(script), str(tmp_path / "single"), "2"], capture_output=True,
                            text=True, timeout=300)
    assert single.returncode == 0, single.stderr[-3000:]
    r0 = params(torch.load(tmp_path / "ddp" / "rank0.pt", weights_only=True))
    r1 = params(torch.load(tmp_path / "ddp" / "rank1.pt", weights_only=True))
    one = params(torch.load(tmp_path / "single" / "rank0.pt", weights_only=True))
    initial = params(Trainer(TrainConfig(out_dir=str(tmp_path / "init"), **SMALL)).net.state_dict())
    assert any(not torch.equal(initial[k], one[k]) for k in one)  # training moved the weights
    for k in r0:
        assert torch.equal(r0[k], r1[k]), f"ranks differ at {k}"
        torch.testing.assert_close(r0[k], one[k], rtol=1e-4, atol=1e-6, msg=k)


def test_clip_motions_are_scored_from_the_first_frame_so_a_bad_frame_spoils_the_rest() -> None:
    from stfm_core.geometry import se3_inverse
    from stfm_core.training.sequence_validation import motion_errors_since_start

    def pose(x: float, yaw_deg: float = 0.0) -> np.ndarray:
        T = np.eye(4)
        c, s = np.cos(np.deg2rad(yaw_deg)), np.sin(np.deg2rad(yaw_deg))
        T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        T[:3, 3] = [0.0, 0.0, x]
        return T

    gt = np.stack([pose(0.5 * i) for i in range(5)])
    assert np.array(motion_errors_since_start(gt, gt)) == pytest.approx(np.zeros((4, 2)), abs=1e-6)
    # a 10-degree turn at frame 2 that the trajectory integrates: frames 2, 3 and 4 all inherit it
    bad = gt.copy()
    kink = se3_inverse(gt[1]) @ pose(1.0, 10.0)
    for i in range(2, 5):
        bad[i] = gt[1] @ kink @ se3_inverse(gt[2]) @ gt[i]
    errors = np.array(motion_errors_since_start(bad, gt))
    assert errors[0] == pytest.approx([0.0, 0.0], abs=1e-6)
    assert errors[1:, 0] == pytest.approx([10.0] * 3, abs=1e-6)
    # no translation (a LOW_PARALLAX or LOST frame at the origin) is a failure, not a zero error
    still = gt.copy()
    still[3] = gt[0]
    assert motion_errors_since_start(still, gt)[2][1] == np.inf
