"""The live match settings: one definition (stfm_core.settings), checked the same way wherever they
are set, the working-resolution cap, old checkpoints, threads."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from stfm_core import InputError, Matcher
from stfm_core.config import ModelConfig, preset
from stfm_core.preprocess import network_size
from stfm_core.settings import DEFAULTS, SETTINGS, MatchSettings, check_setting, resolve_threads

pytestmark = pytest.mark.filterwarnings(r"ignore:Matcher\(.*random weights")


def test_defaults_are_the_documented_ones() -> None:
    assert DEFAULTS == MatchSettings(match_threshold=0.2, window_size=5, border_rm=2, max_matches=None,
                                     resize_long_side=None, max_pixels=640 * 480, precision="fp32", refine="ncc",
                                     search_below=0.1, threads=0)
    assert preset("lite").match == preset("full").match == DEFAULTS  # no preset has its own resolution
    assert list(SETTINGS) == ["match_threshold", "window_size", "border_rm", "max_matches", "resize_long_side",
                              "max_pixels", "precision", "refine", "search_below", "threads"]
    assert all(spec.doc for spec in SETTINGS.values())


@pytest.mark.parametrize("name, value, words", [
    ("match_threshold", 1.5, "match_threshold must be in 0..1"),
    ("match_threshold", True, "takes a number"),
    ("match_threshold", "0.3", "takes a number"),
    ("window_size", 4, "3..9 in steps of 2"),
    ("window_size", 5.0, "takes an integer"),
    ("border_rm", -1, "border_rm must be in 0..16"),
    ("max_matches", 0, "or None: all"),
    ("resize_long_side", 40, "resize_long_side must be in 64..2048"),
    ("precision", "fp16", "one of fp32, bf16"),
    ("refine", "lk", "one of ncc, corners, off"),
    ("search_below", 1.5, "search_below must be in 0..1"),
    ("threads", -1, "threads must be in 0..256"),
    ("match_threshold", None, "cannot be None"),
    ("speed", 1, "unknown match setting"),
])
def test_bad_values_name_the_setting_and_its_range(name: str, value: Any, words: str) -> None:
    with pytest.raises(InputError, match=words):
        check_setting(name, value)
    if name in SETTINGS:
        with pytest.raises(InputError, match=words):
            MatchSettings(**{name: value})


def test_ints_are_taken_for_floats_and_optional_ints_take_none() -> None:
    settings = MatchSettings(match_threshold=1, max_matches=None, resize_long_side=None)
    assert settings.match_threshold == 1.0 and isinstance(settings.match_threshold, float)
    assert check_setting("window_size", np.int64(7)) == 7  # numpy integers are integers
    assert settings.replace(border_rm=0).border_rm == 0
    with pytest.raises(InputError, match="unknown match setting"):
        settings.replace(threshold=0.3)


def test_working_resolution_is_a_cap_never_an_upscale() -> None:
    assert network_size(1280, 960, 640) == (640, 480, 640, 480)
    assert network_size(640, 480, 640) == (640, 480, 640, 480)
    assert network_size(320, 240, 640) == (320, 240, 320, 240)  # not upscaled
    assert network_size(1000, 300, 640) == (640, 192, 640, 192)
    assert network_size(1281, 700, None) == (1281, 700, 1288, 704)  # own size, padded to multiples of 8
    assert network_size(100, 60, 64) == (64, 38, 64, 40)
    # the pixel cap (the default: a 640x480 frame's work for any camera format), the tighter cap wins
    vga = 640 * 480
    assert network_size(640, 480, None, vga) == (640, 480, 640, 480)
    assert network_size(1280, 960, None, vga) == (640, 480, 640, 480)
    assert network_size(1241, 376, None, vga) == (1006, 305, 1008, 312)  # KITTI: 2.5x the pixels of 640x194
    assert network_size(1241, 376, 640, vga) == (640, 194, 640, 200)
    assert network_size(320, 240, None, vga) == (320, 240, 320, 240)  # not upscaled
    w, h, _, _ = network_size(900, 600, None, vga)
    assert w * h <= vga and abs(w / h - 1.5) < 0.01


def test_matcher_settings_object_and_attributes_are_one_thing() -> None:
    matcher = Matcher("lite", threads=1, match_threshold=0.0)
    assert matcher.settings == DEFAULTS.replace(threads=1, match_threshold=0.0)
    matcher.match_threshold = 0.3
    assert matcher.settings.match_threshold == 0.3 and matcher.match_threshold == 0.3
    with pytest.raises(InputError, match="window_size"):
        matcher.window_size = 4
    assert matcher.window_size == 5  # a rejected value changes nothing
    with pytest.raises(InputError, match="takes a MatchSettings"):
        matcher.settings = {"match_threshold": 0.1}  # type: ignore[assignment]
    matcher.settings = MatchSettings(resize_long_side=None)
    assert matcher.resize_long_side is None and matcher.match_threshold == 0.2


def test_config_routes_setting_overrides_and_reads_old_flat_configs() -> None:
    config = preset("lite").replace(border_rm=1, coarse_layers=1)
    assert config.match.border_rm == 1 and config.border_rm == 1 and config.coarse_layers == 1
    with pytest.raises(InputError, match="unknown config field"):
        preset("lite").replace(thresold=0.1)
    assert ModelConfig.from_dict(config.to_dict()) == config
    # What checkpoints stored before MatchSettings (the embedded student's config, verbatim but border_rm)
    old = {"in_channels": 3, "initial_dim": 24, "block_dims": [24, 32, 96], "coarse_layers": 2, "coarse_nhead": 8,
           "fine_layers": 1, "fine_nhead": 4, "temp_bug_fix": True, "concat_coarse_feat": True,
           "match_threshold": 0.2, "border_rm": 1, "dsmax_temperature": 0.1, "window_size": 5,
           "resize_long_side": 320, "max_matches": None}
    loaded = ModelConfig.from_dict(old)
    assert loaded.block_dims == (24, 32, 96) and loaded.match.border_rm == 1
    assert loaded.match.resize_long_side is None  # the old speed default is not a property of the weights
    # a config stored before max_pixels existed: its resize_long_side (640, the default then) is not read
    before_pixels = {**old, "match": {**DEFAULTS.to_dict(), "resize_long_side": 640, "border_rm": 1}}
    del before_pixels["match"]["max_pixels"]
    loaded = ModelConfig.from_dict(before_pixels)
    assert loaded.match == DEFAULTS.replace(border_rm=1)
    stored = ModelConfig.from_dict({**old, "match": DEFAULTS.replace(resize_long_side=800).to_dict()})
    assert stored.match.resize_long_side == 800  # one stored with the pixel cap keeps its own


def test_old_checkpoint_loads_with_todays_default_resolution(tmp_path) -> None:
    torch.manual_seed(0)
    net = Matcher("lite").model
    config = preset("lite").to_dict()
    flat = {**{k: v for k, v in config.items() if k != "match"}, **config["match"], "resize_long_side": 320,
            "border_rm": 1}
    del flat["precision"], flat["threads"]  # not stored then
    path = tmp_path / "old.pt"
    torch.save({"format": "stfm-checkpoint-v1", "config": flat, "model": net.state_dict(), "meta": {}}, path)
    matcher = Matcher.from_pretrained(path, threads=1)
    assert matcher.settings == DEFAULTS.replace(border_rm=1, threads=1)


def test_threads_auto_and_explicit() -> None:
    assert resolve_threads(3) == 3
    assert 1 <= resolve_threads(0) <= 4
    previous = torch.get_num_threads()
    try:
        matcher = Matcher("lite", threads=1, match_threshold=0.0)
        rgb = (np.random.default_rng(0).random((64, 80, 3)) * 255).astype(np.uint8)
        torch.set_num_threads(2)
        matcher.match(rgb, rgb)
        assert torch.get_num_threads() == 1  # the setting, not whatever the process had
    finally:
        torch.set_num_threads(previous)
