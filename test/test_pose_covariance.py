"""Known-answer tests for the noise model of stfm_core.pose.parameter_covariance: independent
per-match noise plus an error shared by the matches of one cell."""

from __future__ import annotations

import numpy as np
import pytest

from stfm_core import pose as P


def _grid_keypoints(per_side: int, repeats: int = 1) -> np.ndarray:
    """(per_side^2 * repeats, 2) pixels on a regular grid over 640x480, each repeated."""
    xs, ys = np.meshgrid(np.linspace(0, 639, per_side), np.linspace(0, 479, per_side))
    return np.repeat(np.stack([xs.ravel(), ys.ravel()], axis=1), repeats, axis=0)


def _cells(keypoints: np.ndarray) -> np.ndarray:
    """(M,) cell index of each keypoint, binned as parameter_covariance bins them."""
    cell = max(np.ptp(keypoints[:, 0]), np.ptp(keypoints[:, 1])) / P.SHARED_ERROR_CELLS
    ix = np.floor((keypoints - keypoints.min(axis=0)) / cell).astype(int)
    return np.unique(ix[:, 0] * (P.SHARED_ERROR_CELLS + 1) + ix[:, 1], return_inverse=True)[1].ravel()


def test_without_shared_error_it_is_the_textbook_covariance() -> None:
    rng = np.random.default_rng(0)
    J = rng.normal(size=(300, 5))
    keypoints = rng.uniform(0, 640, size=(300, 2))
    np.testing.assert_allclose(P.parameter_covariance(J, keypoints, 0.49, 0.0), 0.49 * np.linalg.inv(J.T @ J),
                               rtol=1e-10)


@pytest.mark.parametrize("residual_dim", [1, 2])
def test_predicts_the_spread_of_a_least_squares_fit(residual_dim: int) -> None:
    """Monte Carlo: residuals = independent noise (0.6 px) + one error per cell (1.5 px, per
    axis); the spread of the least-squares parameters over 4000 draws matches the prediction."""
    rng = np.random.default_rng(1)
    keypoints = _grid_keypoints(60)  # 3600 matches, ~1-2 per cell of 16 px
    keypoints = np.concatenate([keypoints, keypoints + 3.0])  # two matches in most cells
    m = len(keypoints)
    # a smooth Jacobian (like a pose's): polynomial in the normalised position
    x, y = (keypoints[:, 0] - 320) / 320, (keypoints[:, 1] - 240) / 320
    basis = np.stack([np.ones(m), x, y, x * y, x**2], axis=1)
    J = basis if residual_dim == 1 else np.stack([basis, np.roll(basis, 1, axis=1) * 0.7], axis=1)
    rows = J if J.ndim == 3 else J[:, None, :]
    H_inv = np.linalg.inv(np.einsum("mki,mkj->ij", rows, rows))
    cells = _cells(keypoints)
    sigma, c = 0.6, 1.5
    estimates = []
    for _ in range(4000):
        shared = rng.normal(0, c, size=(cells.max() + 1, residual_dim))[cells]
        noise = (rng.normal(0, sigma, size=(m, residual_dim)) + shared)
        estimates.append(H_inv @ np.einsum("mki,mk->i", rows, noise))
    empirical = np.cov(np.array(estimates).T)
    predicted = P.parameter_covariance(J, keypoints, sigma**2, c)
    ratio = np.diag(empirical) / np.diag(predicted)
    assert np.all((ratio > 0.9) & (ratio < 1.1)), ratio
    # the shared part dominates: the independent-noise covariance alone is far too small
    assert np.all(np.diag(predicted) > 3 * np.diag(P.parameter_covariance(J, keypoints, sigma**2, 0.0)))


def test_the_shared_error_does_not_average_out_within_a_cell() -> None:
    """Four matches at each position instead of one: the independent part shrinks 4x, the shared
    part (same cells) does not, so the covariance shrinks far less than 4x."""
    rng = np.random.default_rng(2)
    once, four_times = _grid_keypoints(30), _grid_keypoints(30, repeats=4)
    basis_once = rng.normal(size=(len(once), 5))
    basis_four = np.repeat(basis_once, 4, axis=0)
    single = P.parameter_covariance(basis_once, once, 0.5, 1.0)
    dense = P.parameter_covariance(basis_four, four_times, 0.5, 1.0)
    shrink = np.diag(single) / np.diag(dense)
    assert np.all(shrink < 1.5), shrink
    independent = np.diag(P.parameter_covariance(basis_once, once, 0.5, 0.0)) / np.diag(
        P.parameter_covariance(basis_four, four_times, 0.5, 0.0))
    np.testing.assert_allclose(independent, 4.0, rtol=1e-9)
