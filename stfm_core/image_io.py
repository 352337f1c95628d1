"""Reading image files: the one reader every entry point uses (match CLI, evaluation readers,
training data)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import InputError


def read_rgb(path: Path) -> np.ndarray:
    """Image file -> uint8 (H, W, 3) RGB (grayscale files are replicated to 3 channels); raises
    InputError when the file is missing or not an image OpenCV can decode."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"cannot read image {path}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
