"""block_eigenspace against float64 dense SVDs of matrices with prescribed spectra."""

import numpy as np
import pytest

from _reference import dense_pca, matrix_with_spectrum, orthonormality_error, rounding_factor, sine_angle, tol
from btfdist.linalg import block_eigenspace
from btfdist.linalg._backend import to_numpy


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_low_rank_block_is_recovered_exactly(xp, rng, dtype):
    # Rank 6 < k = 8: one EM step already spans the column space, so only rounding remains.
    m, s, k = 120, 300, 8
    spectrum = np.logspace(0, -2, 6)
    M, mu, U0, _, _ = matrix_with_spectrum(rng, m, s, spectrum, mean=rng.uniform(1, 2, m), dtype=dtype)
    es = block_eigenspace(xp.asarray(M), k, oversample=0, iters=15)
    assert es.n == s and es.U.shape == (m, k) and es.S.shape == (k,)
    assert es.U.dtype == np.float64
    S = to_numpy(es.S)
    # Rounding M to dtype perturbs it by ~eps |M|: Weyl bounds the singular values by that, absolutely.
    bound = tol(dtype, rounding_factor(m, s), condition=np.abs(M).max() / spectrum[0])
    np.testing.assert_allclose(S[:6], spectrum, rtol=0, atol=bound * spectrum[0])
    assert np.all(S[6:] <= bound * spectrum[0])
    # Wedin: sin(angle) <= ||E|| / sigma_r for the whole rank-6 subspace.
    assert sine_angle(to_numpy(es.U), U0) <= bound * spectrum[0] / spectrum[-1]
    assert orthonormality_error(es.U) <= tol(np.float64, rounding_factor(m, k))
    np.testing.assert_allclose(to_numpy(es.mean), M.astype(np.float64).mean(axis=1), rtol=tol(dtype, 4))
    centred = M.astype(np.float64) - M.astype(np.float64).mean(axis=1, keepdims=True)
    np.testing.assert_allclose(float(es.energy), (centred**2).sum(), rtol=tol(dtype, rounding_factor(m, s)))


def test_converges_to_top_k_with_a_spectral_gap(xp, rng):
    # sigma_{k+1} / sigma_k = 0.1: 15 iterations shrink the unwanted part by 0.1**30, far below eps.
    m, s, k = 150, 400, 5
    spectrum = np.concatenate([np.linspace(10, 5, k), np.linspace(0.5, 0.1, 20)])
    M, _, U0, _, _ = matrix_with_spectrum(rng, m, s, spectrum)
    es = block_eigenspace(xp.asarray(M), k, oversample=0, iters=15)
    _, Uref, Sref, _ = dense_pca(M)
    np.testing.assert_allclose(to_numpy(es.S), Sref[:k], rtol=tol(np.float64, rounding_factor(m, s), 10))
    gap = spectrum[k - 1] - spectrum[k]
    assert sine_angle(to_numpy(es.U), Uref[:, :k]) <= tol(np.float64, rounding_factor(m, s), spectrum[0] / gap)


def test_block_narrower_than_k_is_exact(xp, rng):
    m, s, k = 50, 6, 10
    M = rng.standard_normal((m, s)) + 3.0
    es = block_eigenspace(xp.asarray(M), k, oversample=0, iters=15)
    _, Uref, Sref, _ = dense_pca(M)
    assert es.U.shape == (m, s)
    np.testing.assert_allclose(to_numpy(es.S), Sref, atol=tol(np.float64, rounding_factor(m, s), Sref[0]))
    # Centring a block of s columns leaves rank s - 1.
    assert float(to_numpy(es.S)[-1]) <= tol(np.float64, rounding_factor(m, s), Sref[0])


@pytest.mark.parametrize("make", [
    lambda rng, m, s: np.zeros((m, s)),                                   # the zero matrix
    lambda rng, m, s: np.repeat(rng.uniform(0, 5, (m, 1)), s, axis=1),    # constant columns
])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_degenerate_blocks_give_zeros_not_nan(xp, rng, make, dtype):
    m, s, k = 40, 90, 4
    M = make(rng, m, s).astype(dtype)
    es = block_eigenspace(xp.asarray(M), k, oversample=0, iters=15)
    S, U = to_numpy(es.S), to_numpy(es.U)
    assert np.all(np.isfinite(S)) and np.all(np.isfinite(U))
    assert np.all(S <= tol(dtype, rounding_factor(m, s), max(1.0, np.abs(M).max())))
    assert orthonormality_error(U) <= tol(np.float64, rounding_factor(m, k))


def test_same_seed_same_bits_other_seed_same_subspace(xp, rng):
    M = xp.asarray(rng.standard_normal((80, 200)).astype(np.float32))
    a = block_eigenspace(M, 6, seed=3, block_index=2, oversample=0, iters=15)
    b = block_eigenspace(M, 6, seed=3, block_index=2, oversample=0, iters=15)
    c = block_eigenspace(M, 6, seed=4, block_index=2, oversample=0, iters=15)
    assert np.array_equal(to_numpy(a.U), to_numpy(b.U)) and np.array_equal(to_numpy(a.S), to_numpy(b.S))
    assert not np.array_equal(to_numpy(a.U), to_numpy(c.U))


def test_input_is_not_modified(xp, rng):
    M = xp.asarray(rng.standard_normal((30, 70)))
    before = to_numpy(M).copy()
    block_eigenspace(M, 3, oversample=0, iters=15)
    assert np.array_equal(to_numpy(M), before)


@pytest.mark.parametrize("bad, kind", [(np.nan, "NaN"), (np.inf, r"\+Inf"), (-np.inf, "-Inf")])
def test_non_finite_input_names_block_and_position(xp, rng, bad, kind):
    M = rng.standard_normal((20, 30))
    M[7, 11] = bad
    M[9, 12] = bad
    with pytest.raises(ValueError, match=rf"block 4 contains 2 non-finite value\(s\); the first is {kind} "
                                         r"at row 7, column 111"):
        block_eigenspace(xp.asarray(M), 3, block_index=4, column_offset=100, oversample=0, iters=15)


@pytest.mark.parametrize("dtype", [np.int64, np.complex128, np.float16, bool])
def test_non_float_dtypes_are_refused(dtype):
    with pytest.raises(TypeError, match="float32 or float64"):
        block_eigenspace(np.ones((5, 7), dtype=dtype), 2)
