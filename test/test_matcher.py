"""The public API: inputs, live settings, coordinates back in image pixels, checkpoints, precision."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from stfm_core import CheckpointError, InputError, Matcher, MissingWeightsError
from stfm_core.checkpoints import save_model
from stfm_core.config import preset
from stfm_core.matcher import WEIGHTS_DIR, resolve_weights

warnings.filterwarnings("ignore", message=r"Matcher\(.*random weights")


@pytest.fixture
def untrained() -> Matcher:
    """A fresh untrained lite matcher per test (the tests change its settings; none sees another's)."""
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "random weights": known, test_untrained_says_so checks it
        return Matcher("lite", match_threshold=0.0)


def image(h: int = 120, w: int = 160, seed: int = 0) -> np.ndarray:
    return (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8)


def test_untrained_says_so() -> None:
    with pytest.warns(UserWarning, match="random weights"):
        Matcher("lite")


def test_bad_inputs_are_clear_errors(untrained: Matcher) -> None:
    good = image()
    with pytest.raises(InputError, match="uint8"):
        untrained.match(good.astype(np.float32), good)
    with pytest.raises(InputError, match="HxW or HxWx3"):
        untrained.match(good[..., :2], good)
    with pytest.raises(InputError, match="at least 8x8"):
        untrained.match(good[:4, :4], good)
    with pytest.raises(InputError, match="numpy array"):
        untrained.match("image.png", good)  # type: ignore[arg-type]


def test_teacher_needs_depth_of_the_right_shape() -> None:
    teacher = Matcher("lite", in_channels=4, match_threshold=0.0)
    rgb = image()
    with pytest.raises(InputError, match="needs depth0 and depth1"):
        teacher.match(rgb, rgb)
    with pytest.raises(InputError, match="depth0 is 10x10 but its image is 160x120"):
        teacher.match(rgb, rgb, np.ones((10, 10), np.float32), np.ones((120, 160), np.float32))
    depth = np.full((120, 160), 2.0, np.float32)
    depth[0, 0] = np.nan  # NaN and inf count as invalid (as 0 does), not as an error
    depth[1, 1] = np.inf
    invalid_as_zero = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    result, expected = teacher.match(rgb, rgb, depth, depth), teacher.match(rgb, rgb, invalid_as_zero, invalid_as_zero)
    assert len(result) > 0 and np.isfinite(result.keypoints1).all()
    np.testing.assert_array_equal(result.keypoints0, expected.keypoints0)
    np.testing.assert_array_equal(result.keypoints1, expected.keypoints1)


def test_live_settings_validate_and_apply(untrained: Matcher) -> None:
    rgb = image(seed=1)
    many = len(untrained.match(rgb, rgb))
    untrained.max_matches = 5
    assert len(untrained.match(rgb, rgb)) == min(5, many)
    untrained.max_matches = None
    assert len(untrained.match(rgb, rgb)) == many  # None: no limit again
    for name, bad in (("window_size", 4), ("window_size", 11), ("match_threshold", 1.5), ("border_rm", -1),
                      ("resize_long_side", 10), ("precision", "fp16")):
        with pytest.raises(InputError):
            setattr(untrained, name, bad)
    untrained.window_size = 7
    assert len(untrained.match(rgb, rgb)) == many  # the window refines, it does not select


def test_different_sizes_and_coordinates_in_image_pixels(untrained: Matcher) -> None:
    rgb = image(240, 320, seed=2)
    untrained.resize_long_side = 160
    result = untrained.match(rgb, rgb[:200, :300])  # different sizes, both resized, one padded
    assert result.keypoints0.dtype == np.float32 and result.keypoints0.shape[1] == 2
    assert len(result) > 0
    assert result.keypoints0[:, 0].max() <= 320 and result.keypoints0[:, 1].max() <= 240
    # coarse cells of image 0 lie on the 8-px grid of the resized image, scaled back by 2
    assert np.allclose(result.coarse_keypoints0 % 16, 0)


def test_missing_embedded_weights_or_file_is_clear(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr("stfm_core.matcher.WEIGHTS_DIR", tmp_path)
    with pytest.raises(MissingWeightsError, match="no embedded student weights"):
        resolve_weights(None)
    with pytest.raises(CheckpointError, match="not found"):
        Matcher.from_pretrained(tmp_path / "nope.ckpt")
    bad = tmp_path / "truncated.pt"
    torch.save({"state_dict": {"a": torch.zeros(3)}}, bad)
    bad.write_bytes(bad.read_bytes()[:40])
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        Matcher.from_pretrained(bad)
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        Matcher.from_pretrained(text)


def test_own_checkpoint_round_trip_keeps_config(tmp_path, untrained: Matcher) -> None:
    path = tmp_path / "model.pt"
    save_model(path, untrained.model.state_dict(), untrained.config.replace(border_rm=1), {"steps": 3})
    loaded = Matcher.from_pretrained(path, match_threshold=0.0)
    assert loaded.config.border_rm == 1 and loaded.config.block_dims == preset("lite").block_dims
    rgb = image(seed=3)
    untrained.border_rm = 1  # the saved config's value: the two must then match alike
    a, b = untrained.match(rgb, rgb), loaded.match(rgb, rgb)
    np.testing.assert_allclose(a.keypoints1, b.keypoints1, atol=1e-5)


def test_plain_state_dict_infers_architecture(tmp_path) -> None:
    net = Matcher("slim", in_channels=4).model
    path = tmp_path / "plain.pt"
    torch.save(net.state_dict(), path)
    loaded = Matcher.from_pretrained(path)
    assert loaded.is_teacher and loaded.config.coarse_layers == 2 and loaded.config.temp_bug_fix is False


@pytest.mark.skipif(not (WEIGHTS_DIR / "student_lite.pt").exists(), reason="embedded weights not trained yet")
def test_bf16_keeps_the_matches() -> None:
    from stfm_core.data.synthetic import VALIDATION_SEEDS, SyntheticScenes
    pair = SyntheticScenes(size=(320, 240)).render_pair(VALIDATION_SEEDS[0])
    matcher = Matcher.from_pretrained()
    fp32 = matcher.match(pair.image0, pair.image1)
    matcher.precision = "bf16"
    bf16 = matcher.match(pair.image0, pair.image1)
    assert len(fp32) > 20
    index = {tuple(p): i for i, p in enumerate(np.round(bf16.keypoints0).astype(int))}
    same = [index.get(tuple(p)) for p in np.round(fp32.keypoints0).astype(int)]
    kept = [(i, j) for i, j in enumerate(same) if j is not None]
    assert len(kept) >= 0.8 * len(fp32)
    dist = np.linalg.norm(fp32.keypoints1[[i for i, _ in kept]] - bf16.keypoints1[[j for _, j in kept]], axis=1)
    assert np.median(dist) < 0.5


def test_precise_matches_are_the_refined_ones_when_enough_are() -> None:
    from stfm_core.matcher import precise_matches

    refined = np.array([True, False, True, False])
    np.testing.assert_array_equal(precise_matches(refined, 4, 0.3), refined)
    np.testing.assert_array_equal(precise_matches(refined, 4, 0.6), np.ones(4, bool))  # too few: all
    np.testing.assert_array_equal(precise_matches(refined, 4, 1.0), np.ones(4, bool))
    np.testing.assert_array_equal(precise_matches(np.ones(4, bool), 4, 1.0), np.ones(4, bool))
    np.testing.assert_array_equal(precise_matches(None, 3), np.ones(3, bool))  # nothing said: all
    np.testing.assert_array_equal(precise_matches(refined, 5), np.ones(5, bool))  # not these matches' flags
    assert precise_matches(np.zeros(0, bool), 0).shape == (0,)
