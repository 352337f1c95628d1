"""Pictures of an evaluation: matches coloured by GT error, and recall (AUC) curves. Agg backend."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from stfm_core.evaluation.protocols import recall_curve  # noqa: E402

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
) -> Path:
    """Side-by-side pair with match lines coloured by ``errors`` (N,) against ``threshold``.

    At most MAX_DRAWN_MATCHES lines (an evenly spaced subset) are drawn; the title carries the
    share of all matches under the threshold.
    """
    h0, w0 = image0.shape[:2]
    h1, w1 = image1.shape[:2]
    canvas = np.full((max(h0, h1), w0 + w1, 3), 255, np.uint8)
    canvas[:h0, :w0] = image0 if image0.ndim == 3 else image0[..., None]
    canvas[:h1, w0:] = image1 if image1.ndim == 3 else image1[..., None]
    fig, ax = plt.subplots(figsize=(12, 12 * canvas.shape[0] / canvas.shape[1] + 0.6), dpi=100)
    ax.imshow(canvas)
    ax.set_axis_off()
    good = float(np.mean(errors < threshold)) if len(errors) else 0.0
    if len(kpts0):
        keep = np.unique(np.linspace(0, len(kpts0) - 1, min(len(kpts0), MAX_DRAWN_MATCHES)).astype(int))
        colors = error_colormap(errors[keep], threshold)
        for (x0, y0), (x1, y1), color in zip(kpts0[keep], kpts1[keep], colors):
            ax.plot([x0, x1 + w0], [y0, y1], color=color, linewidth=0.7, alpha=0.8)
        ax.scatter(kpts0[keep, 0], kpts0[keep, 1], c=colors, s=2)
        ax.scatter(kpts1[keep, 0] + w0, kpts1[keep, 1], c=colors, s=2)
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
