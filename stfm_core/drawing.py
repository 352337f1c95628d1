"""Match pictures without matplotlib: two images side by side with a line per match. The one
drawing of matches: the node's debug image, `stfm match`, the evaluation figures and the demo
all use it (the evaluation and the demo add a title with matplotlib, see evaluation/plots.py)."""

from __future__ import annotations

import cv2
import numpy as np


def as_rgb(image: np.ndarray) -> np.ndarray:
    """(H, W) grey or (H, W, 3) RGB uint8 -> (H, W, 3) RGB uint8."""
    return np.repeat(image[..., None], 3, axis=2) if image.ndim == 2 else image


def match_canvas(image0: np.ndarray, image1: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray,
                 colors: np.ndarray) -> np.ndarray:
    """image0 | image1 side by side, (max(H0, H1), W0 + W1, 3) uint8 RGB (black where the shorter
    image leaves room), with one anti-aliased line per match from kpts0 (N, 2) in image 0 to
    kpts1 (N, 2) in image 1 (pixels, x right, y down) in colors (N, 3) uint8 RGB."""
    image0, image1 = as_rgb(image0), as_rgb(image1)
    (h0, w0), (h1, w1) = image0.shape[:2], image1.shape[:2]
    canvas = np.zeros((max(h0, h1), w0 + w1, 3), np.uint8)
    canvas[:h0, :w0] = image0
    canvas[:h1, w0:] = image1
    for (x0, y0), (x1, y1), color in zip(np.asarray(kpts0, np.float64), np.asarray(kpts1, np.float64),
                                         np.asarray(colors, np.uint8)):
        rgb = tuple(int(c) for c in color)
        p0, p1 = (int(round(x0)), int(round(y0))), (int(round(x1)) + w0, int(round(y1)))
        cv2.line(canvas, p0, p1, rgb, 1, cv2.LINE_AA)
    return canvas
