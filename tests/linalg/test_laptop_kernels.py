"""The kernels issue 20 made faster, against exact references: CholeskyQR2 bases (and the Householder fallback
where the input is ill conditioned), sums of squares, column norms and max |x| without temporaries."""

from __future__ import annotations

import numpy as np
import pytest

from btfdist.linalg.empca import column_sums_of_squares, orthonormal_basis, peak_magnitude, sum_of_squares

EPS = np.finfo(np.float64).eps


def _with_condition(rng, m, c, cond):
    """m x c with singular values logspaced from 1 to 1/cond, random singular vectors (exactly known)."""
    u, _ = np.linalg.qr(rng.standard_normal((m, c)))
    v, _ = np.linalg.qr(rng.standard_normal((c, c)))
    return (u * np.logspace(0, -np.log10(cond), c)) @ v.T


@pytest.mark.parametrize("cond", [1.0, 1e2, 1e3, 9e3,   # CholeskyQR2 territory
                                  2e4, 1e6, 1e10, 1e15])  # Householder fallback (estimate above the limit)
@pytest.mark.parametrize("m, c", [(19683, 52), (300, 24), (52, 52)])
def test_orthonormal_basis_is_orthonormal_and_spans_the_input(m, c, cond):
    rng = np.random.default_rng(int(cond) % 97 + m)
    a = _with_condition(rng, m, c, cond)
    q = orthonormal_basis(a)
    assert q.shape == (m, c) and q.dtype == np.float64
    # Householder and CholeskyQR2 both reach O(eps) orthogonality, a few eps per column
    assert np.abs(q.T @ q - np.eye(c)).max() <= 20 * c * EPS
    # the span: the residual of a's projection is at rounding level relative to ||a||_2 = 1 (times cond's
    # share for the fallback: columns below eps * cond are rounding noise in a either way)
    assert np.linalg.norm(a - q @ (q.T @ a), 2) <= 50 * np.sqrt(m * c) * EPS


def test_orthonormal_basis_of_rank_deficient_and_zero_inputs_is_never_nan():
    rng = np.random.default_rng(3)
    low = rng.standard_normal((500, 5)) @ rng.standard_normal((5, 20))   # rank 5 of 20 columns
    for a in (low, np.zeros((500, 20)), np.ones((500, 20))):
        q = orthonormal_basis(a)
        assert np.isfinite(q).all()
        assert np.abs(q.T @ q - np.eye(20)).max() <= 1e-12
        assert np.linalg.norm(a - q @ (q.T @ a)) <= 1e-12 * max(1.0, np.linalg.norm(a))


def test_orthonormal_basis_takes_float32_input_and_returns_float64():
    a = np.random.default_rng(4).standard_normal((1000, 30)).astype(np.float32)
    q = orthonormal_basis(a)
    assert q.dtype == np.float64 and np.abs(q.T @ q - np.eye(30)).max() <= 1e-13


@pytest.mark.parametrize("shape", [(19683, 333), (7, 5000), (1, 1), (40, 0)])
def test_sums_of_squares_and_peak_against_float64(shape):
    rng = np.random.default_rng(5)
    a = (rng.standard_normal(shape) * 10 + 3).astype(np.float32)
    ref = a.astype(np.float64)
    exact_cols = np.sum(ref * ref, axis=0)
    # float64 accumulation of exactly representable products (a float32 squared is exact in float64):
    # relative error at most the number of terms times eps64
    cols = column_sums_of_squares(a)
    assert cols.dtype == np.float64 and cols.shape == (shape[1],)
    np.testing.assert_allclose(cols, exact_cols, rtol=max(shape[0], 1) * EPS, atol=0)
    total = float(sum_of_squares(a))
    assert abs(total - exact_cols.sum()) <= max(a.size, 1) * EPS * exact_cols.sum()
    assert peak_magnitude(a) == (float(np.abs(ref).max()) if a.size else 0.0)
    assert peak_magnitude(-np.abs(a)) == (float(np.abs(ref).max()) if a.size else 0.0)
