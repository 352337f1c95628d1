"""The rotation and scale search (stfm_core.search, `search_below`): views map back exactly, and a pair
turned beyond the training range is matched once the search is on."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stfm_core.evaluation.estimators import OpenCVEstimator
from stfm_core.search import FIRST_STAGE, HYPOTHESES, Hypothesis, consistent_matches, make_view, second_stage


@pytest.mark.parametrize("turn", [0, 45, 90, 135, 180, 225, 270, 315])
@pytest.mark.parametrize("size", [(40, 30), (20, 15)])
def test_a_view_shows_the_image_where_to_image_says(turn: int, size: tuple[int, int]) -> None:
    rng = np.random.default_rng(turn)
    # smooth content, so that bilinear sampling at a 45-degree view's pixel positions is comparable
    image = cv2.resize((rng.random((6, 8, 3)) * 255).astype(np.uint8), (40, 30), interpolation=cv2.INTER_CUBIC)
    depth = rng.uniform(1, 5, (30, 40)).astype(np.float32)
    view = make_view(image, size, turn, depth)
    ys, xs = np.mgrid[0:view.image.shape[0], 0:view.image.shape[1]]
    at = view.to_image(np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32))
    scale = np.array([40 / size[0], 30 / size[1]])
    # inside the image (a cell's width from its border, where resizing and turning both interpolate)
    inside = np.all((at >= scale) & (at <= np.array([39, 29]) - scale), axis=1)
    assert inside.mean() > (0.3 if turn % 90 else 0.6)
    resized = cv2.resize(image, size, interpolation=cv2.INTER_AREA if size[0] < 40 else cv2.INTER_LINEAR)
    back = (at[inside] / scale).astype(np.float32)  # the same points in the resized image
    sampled = cv2.remap(resized.astype(np.float32), back[:, 0:1], back[:, 1:2], cv2.INTER_LINEAR)[:, 0]
    shown = view.image.reshape(-1, 3)[inside].astype(np.float32)
    assert np.abs(shown - sampled).mean() < 2.0
    # the canvas holds the whole image: the centres of the resized image's corner pixels lie in the view
    last = (np.array(size) - 1) * scale
    corners = np.array([[0, 0], [last[0], 0], [0, last[1]], last], np.float64)
    in_view = corners @ view.affine[:, :2].T + view.affine[:, 2]
    assert np.all(in_view >= -1e-6) and np.all(in_view <= np.array(view.image.shape[1::-1]) - 1 + 1e-6)
    assert view.depth is not None and view.depth.shape == view.image.shape[:2]
    if turn % 90 == 0:  # exact turns: the depth's values are moved, not mixed
        assert set(np.unique(view.depth)) <= set(np.unique(cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)))


def test_matches_on_a_few_grid_rows_have_no_geometry_instead_of_an_opencv_error() -> None:
    """13 matches a held-out synthetic room gave in one of the search's views: image 0's points on three
    rows of the coarse grid, where every sample of OpenCV's USAC is degenerate and findFundamentalMat
    raises (it stopped `Matcher.match`); the search counts them as no consistent match, the evaluation's
    fundamental matrix as none found."""
    kpts0 = np.array([[240, 272], [256, 272], [240, 256], [304, 272], [256, 256], [304, 256], [288, 272],
                      [224, 272], [224, 256], [256, 240], [288, 256], [240, 240], [272, 240]], np.float64)
    kpts1 = np.array([[449.97, 378.07], [479.42, 375.72], [450.99, 347.45], [547.63, 377.32], [485.39, 351.84],
                      [542.59, 352.88], [520.47, 375.80], [418.30, 376.73], [415.16, 345.22], [481.23, 315.62],
                      [519.56, 357.97], [448.70, 314.25], [511.68, 317.89]], np.float64)
    with pytest.raises(cv2.error):  # what OpenCV does with them (if it stops raising, the guard is moot)
        cv2.findFundamentalMat(kpts0, kpts1, cv2.USAC_DEFAULT, 2.0, 0.999, 1000)
    assert consistent_matches(kpts0, kpts1, 2.0) == 0
    assert OpenCVEstimator().fundamental(kpts0, kpts1) is None


def test_hypotheses_cover_every_turn_and_zoom_once() -> None:
    keys = {(h.turn_deg, h.shrink) for h in HYPOTHESES}
    assert len(keys) == len(HYPOTHESES) == 23 and (0, None) not in keys  # the first pass is the identity
    assert {turn for turn, _ in keys} == set(range(0, 360, 45))
    # two stages: each turn alone and each zoom alone, then the winning turn with each zoom
    assert len(FIRST_STAGE) == 9 and {(h.turn_deg, h.shrink) for h in FIRST_STAGE} == {
        *((turn, None) for turn in range(45, 360, 45)), (0, "image0"), (0, "image1")}
    assert {(h.turn_deg, h.shrink) for h in second_stage(Hypothesis(90, None))} == {(90, "image0"), (90, "image1")}
    assert second_stage(Hypothesis(0, "image1")) == ()


def test_a_turned_pair_is_matched_with_the_search(embedded_student, rendered_pair) -> None:
    image0 = rendered_pair.image0
    h, w = image0.shape[:2]
    # turned by 120 degrees and shown at 0.8: beyond the +-30 degrees of training
    A = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), 120, 0.8)
    A[:, 2] += 40
    image1 = cv2.warpAffine(image0, A, (w + 80, h + 80), flags=cv2.INTER_LINEAR)

    def correct(result) -> np.ndarray:
        return np.linalg.norm(result.keypoints1 - (result.keypoints0 @ A[:, :2].T + A[:, 2]), axis=1) < 3

    assert embedded_student.search_below == 0.1  # the default
    try:
        embedded_student.search_below = 0.0  # no search
        plain = embedded_student.match(image0, image1)
        embedded_student.search_below = 1.0  # search whatever the first pass found
        searched = embedded_student.match(image0, image1)
    finally:
        embedded_student.search_below = 0.1
    assert plain.searched is None
    # image 1 was turned 120 degrees counter-clockwise: the view turns it back by the nearest multiple of 45
    assert searched.searched is not None and searched.searched.turn_deg in (225, 270)
    assert len(plain) < 150 and correct(plain).mean() < 0.2, "measured: 57 matches, none within 3 px"
    assert len(searched) > 2 * len(plain), "measured: 367 matches"
    assert correct(searched).mean() > 0.75, "measured: 87 % within 3 px"


def test_a_pair_matched_as_given_keeps_its_matches(embedded_student, rendered_pair) -> None:
    """Even searched (search_below 1: always), an upright pair keeps the first pass: no view has twice
    its consistent matches (SEARCH_MARGIN)."""
    try:
        embedded_student.search_below = 0.0
        plain = embedded_student.match(rendered_pair.image0, rendered_pair.image1)
        embedded_student.search_below = 1.0
        searched = embedded_student.match(rendered_pair.image0, rendered_pair.image1)
    finally:
        embedded_student.search_below = 0.1
    assert searched.searched is None and len(plain) > 100
    np.testing.assert_array_equal(searched.keypoints1, plain.keypoints1)


def test_stfm_match_says_which_view_the_matches_come_from(rendered_pair, tmp_path, capsys) -> None:
    from stfm_core import match_cli
    paths = [tmp_path / "a.png", tmp_path / "b.png"]
    for path, image in zip(paths, (rendered_pair.image0, np.rot90(rendered_pair.image0))):
        assert cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR))
    assert match_cli.main([str(paths[0]), str(paths[1]), "--out", str(tmp_path / "m.png")]) == 0
    # np.rot90 turns image 1 a quarter counter-clockwise: the view turns it back by 270 degrees
    assert "(found with image 1 turned 270 degrees)" in capsys.readouterr().out


def test_the_front_end_pipeline_notes_a_searched_match(embedded_student, rendered_pair) -> None:
    """What the front-end node counts in /diagnostics (searched_total): whether a frame's matches came from
    a searched view."""
    from stfm_ros.frontend_pipeline import _TimedMatcher
    timed = _TimedMatcher(embedded_student)
    timed.match(rendered_pair.image0, rendered_pair.image1)
    assert not timed.searched and timed.seconds > 0
    timed.match(rendered_pair.image0, np.ascontiguousarray(np.rot90(rendered_pair.image0)))
    assert timed.searched
