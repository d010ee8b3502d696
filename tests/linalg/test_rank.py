"""Errors of every prefix, and rank estimates, against direct float64 computation on known spectra."""

import math

import numpy as np
import pytest

from _reference import dense_pca, matrix_with_spectrum, rounding_factor, tol
from btfdist.linalg.rank import (estimate_rank, frobenius_prefix, pick_rank, prefix_column_residuals,
                                 prefix_column_residuals_projected, prefix_sum_rmse)


def direct_prefix(M, mean, U, W):
    """||M_j - mean - U[:, :k'] W[:k', j]||^2 for every k', one reconstruction per prefix."""
    return np.stack([np.sum(np.square(M - mean[:, None] - U[:, :p] @ W[:p]), axis=0) for p in range(U.shape[1] + 1)])


@pytest.mark.parametrize("orthonormal", [True, False])
def test_prefix_column_residuals_equal_direct_reconstruction(rng, xp, orthonormal):
    m, n, k = 30, 50, 6
    M, *_ = matrix_with_spectrum(rng, m, n, np.logspace(1, -2, 12), mean=rng.uniform(1, 2, m))
    mean, U, S, V = dense_pca(M)
    U, W = U[:, :k], (S[:k, None] * V[:, :k].T)
    if not orthonormal:   # an imported factorization need not have orthonormal columns
        U = U @ (np.eye(k) + 0.3 * rng.standard_normal((k, k)))
        W = np.linalg.solve(U.T @ U, U.T @ (M - mean[:, None]))
    expected = direct_prefix(M, mean, U, W)
    resid = M - mean[:, None] - U @ W
    got = prefix_column_residuals(xp.asarray(resid), xp.asarray(U), xp.asarray(W))
    got = got.get() if hasattr(got, "get") else got
    scale = np.max(np.sum(np.square(M - mean[:, None]), axis=0))
    assert np.max(np.abs(got - expected)) <= tol(np.float64, rounding_factor(m, n) * k) * scale


def test_projected_prefix_is_residual_plus_trailing_squares(rng):
    m, n, k = 25, 40, 5
    M, *_ = matrix_with_spectrum(rng, m, n, np.logspace(1, -1, 10))
    mean, U, S, V = dense_pca(M)
    U, W = U[:, :k], S[:k, None] * V[:, :k].T
    resid_sq = np.sum(np.square(M - mean[:, None] - U @ W), axis=0)
    got = prefix_column_residuals_projected(resid_sq, W)
    expected = direct_prefix(M, mean, U, W)
    scale = np.max(np.sum(np.square(M - mean[:, None]), axis=0))
    assert np.max(np.abs(got - expected)) <= tol(np.float64, rounding_factor(m, n) * k) * scale
    # Frobenius form: residual at k plus trailing s_j^2 (exact SVD, so the residual is the tail beyond k).
    frob = frobenius_prefix(float(resid_sq.sum()), S[:k])
    assert np.allclose(frob, expected.sum(axis=1), rtol=tol(np.float64, rounding_factor(m, n) * k))
    # ABRDF RMSE per prefix: the mean over columns of the per-column RMS.
    rmse = prefix_sum_rmse(got, m) / n
    assert np.allclose(rmse, np.mean(np.sqrt(expected / m), axis=1), rtol=1e-12)
    assert np.all(np.diff(rmse) <= 0)   # more components never raise the error (the residuals are nested)


def test_estimate_rank_on_a_known_spectrum():
    # Exact spectrum of M - mean: s = 2^-i, i = 0..9, energy = sum s^2; no truncation error in the spectrum.
    s = 2.0 ** -np.arange(10)
    energy = float(np.sum(s**2))
    m, n = 20, 30
    for k in range(10):
        rms = math.sqrt(np.sum(s[k:] ** 2) / (m * n))
        # Just above the error of rank k: k; just below: k + 1 (the gaps are factors of 2, far above 1e-9).
        assert estimate_rank(s, energy, m, n, target_rmse=rms * (1 + 1e-9)) == k
        if k < 9:
            assert estimate_rank(s, energy, m, n, target_rmse=rms * (1 - 1e-9)) == k + 1
        frac = float(np.sum(s[:k] ** 2) / energy)
        assert estimate_rank(s, energy, m, n, energy_fraction=frac * (1 - 1e-9)) == k
    # Only the first 4 values known and a target the rest of the spectrum needs: no rank in range.
    assert estimate_rank(s[:4], energy, m, n, target_rmse=1e-9) is None
    with pytest.raises(ValueError, match="exactly one"):
        estimate_rank(s, energy, m, n)


def test_pick_rank():
    assert pick_rank([3.0, 2.0, 1.0], 2.0) == 1
    assert pick_rank([3.0, 2.0, 1.0], 0.5) is None
    assert pick_rank([0.1, 0.5, 0.9999], 0.999, at_least=True) == 2
