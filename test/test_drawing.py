"""The one match drawing (stfm_core.drawing): images side by side, a line per match in its colour."""

from __future__ import annotations

import numpy as np

from stfm_core.drawing import match_canvas


def test_canvas_puts_the_images_side_by_side_and_draws_each_match_in_its_colour() -> None:
    image0 = np.full((40, 60, 3), 50, np.uint8)
    image1 = np.full((30, 50), 100, np.uint8)  # grey, and shorter: padded with black below
    kpts0 = np.array([[10.0, 10.0], [10.0, 30.0]])
    kpts1 = np.array([[40.0, 10.0], [40.0, 20.0]])
    colors = np.array([[255, 0, 0], [0, 255, 0]], np.uint8)
    canvas = match_canvas(image0, image1, kpts0, kpts1, colors)
    assert canvas.shape == (40, 110, 3) and canvas.dtype == np.uint8
    assert (canvas[35, 100] == 0).all() and (canvas[5, 100] == 100).all() and (canvas[5, 5] == 50).all()
    # match 0: a horizontal red line from (10, 10) to (60 + 40, 10); match 1 green, ending at (100, 20);
    # anti-aliased, so the colour is blended a little with the image under it
    def is_red(px: np.ndarray) -> bool:
        return px[0] > 200 and px[1] < 80 and px[2] < 80

    assert is_red(canvas[10, 30]) and is_red(canvas[10, 80]) and not is_red(canvas[15, 30])
    assert canvas[20, 99, 1] > 200 and canvas[20, 99, 0] < 80  # match 1 near its end in image 1
    untouched = match_canvas(image0, image1, kpts0[:0], kpts1[:0], colors[:0])
    assert (untouched[10, 30] == 50).all()
