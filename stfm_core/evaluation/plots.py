"""Pictures of an evaluation: matches coloured by GT error, and recall (AUC) curves. Agg backend."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from stfm_core.drawing import match_canvas
from stfm_core.errors import import_optional
from stfm_core.evaluation.protocols import recall_curve

# matplotlib is an extra (.[eval]): the node's lean install leaves it out
import_optional("matplotlib", "pip install .[eval]", "the evaluation's figures").use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

MAX_DRAWN_MATCHES = 400


def error_colormap(errors: np.ndarray, threshold: float) -> np.ndarray:
    """(N,) errors -> (N, 3) RGB in [0, 1]: green at 0, yellow at threshold, red from 2x threshold.

    The colouring of LoFTR's / 3DG-STFM's match figures.
    """
    x = 1.0 - np.clip(np.nan_to_num(errors, nan=np.inf) / (2.0 * threshold), 0.0, 1.0)
    return np.clip(np.stack([2.0 - 2.0 * x, 2.0 * x, np.zeros_like(x)], axis=-1), 0.0, 1.0)


def draw_matches(
    image0: np.ndarray,
    image1: np.ndarray,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    errors: np.ndarray,
    threshold: float,
    title: str,
    path: Path,
    error_name: str = "error",
    colors: Optional[np.ndarray] = None,
) -> Path:
    """Side-by-side pair (stfm_core.drawing.match_canvas) with match lines coloured by ``errors``
    (N,) against ``threshold`` (error_colormap), or by ``colors`` (N, 3) uint8 RGB where given,
    saved as a titled figure at ``path``.

    At most MAX_DRAWN_MATCHES lines (an evenly spaced subset) are drawn; the title carries the
    share of all matches under the threshold.
    """
    keep = np.unique(np.linspace(0, len(kpts0) - 1, min(len(kpts0), MAX_DRAWN_MATCHES)).astype(int))
    if colors is None:
        colors = np.round(255 * error_colormap(errors[keep], threshold)).astype(np.uint8) if len(keep) else \
            np.zeros((0, 3), np.uint8)
    else:
        colors = np.asarray(colors, np.uint8)[keep]
    canvas = match_canvas(image0, image1, np.asarray(kpts0)[keep], np.asarray(kpts1)[keep], colors)
    fig, ax = plt.subplots(figsize=(12, 12 * canvas.shape[0] / canvas.shape[1] + 0.6), dpi=100)
    ax.imshow(canvas)
    ax.set_axis_off()
    good = float(np.mean(errors < threshold)) if len(errors) else 0.0
    ax.set_title(f"{title}\n{len(kpts0)} matches, {100 * good:.1f}% with {error_name} < {threshold:g}", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def draw_recall_curves(
    curves: dict[str, Sequence[float]],
    max_error: float,
    thresholds: Sequence[float],
    xlabel: str,
    title: str,
    path: Path,
) -> Path:
    """Cumulative recall of per-pair errors per method; the AUC thresholds as vertical lines."""
    fig, ax = plt.subplots(figsize=(6, 4.2), dpi=100)
    for method, errors in curves.items():
        x, recall = recall_curve(errors, max_error)
        ax.plot(x, 100 * recall, label=method, linewidth=1.8)
    for t in thresholds:
        ax.axvline(t, color="0.7", linestyle="--", linewidth=0.8)
    ax.set_xlim(0, max_error)
    ax.set_ylim(0, 100)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("pairs with error <= x [%]")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    if curves:
        ax.legend(loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
