"""block_pca end to end against float64 dense SVDs, at ordinary settings and at the extremes."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from _reference import (dense_pca, matrix_with_spectrum, orthonormality_error, random_orthonormal, rounding_factor,
                        seed_block_pca, sine_angle, tol)
from btfdist.linalg import abrdf_rmse, block_pca, column_blocks, reconstruct
from btfdist.linalg._backend import to_numpy
from btfdist.linalg.project import RANK_TOL


def host(result):
    return tuple(to_numpy(a).astype(np.float64) for a in (result.mean, result.U, result.S, result.V))


def check_exact_low_rank(M, spectrum, U0, result, dtype):
    """The checks every exactly-low-rank case must pass, with tolerances from eps and the spectrum."""
    m, n = M.shape
    mean, U, S, V = host(result)
    k = U.shape[1]
    r = spectrum.size
    scale = max(spectrum[0], np.abs(M).max())
    bound = tol(dtype, rounding_factor(m, n), scale)          # ||E||_2 for rounding M and the products
    np.testing.assert_allclose(S[: min(r, k)], spectrum[: min(r, k)], rtol=0, atol=bound)
    assert np.all(S[r:] <= bound)
    assert np.all(np.diff(S) <= 0)
    assert orthonormality_error(U) <= tol(dtype, rounding_factor(m, k))
    nonzero = S > 0
    assert orthonormality_error(V[:, nonzero]) <= tol(dtype, rounding_factor(n, k), scale / S[nonzero].min())
    assert np.all(V[:, ~nonzero] == 0)
    j = min(r, k)
    gap = spectrum[j - 1] - (spectrum[j] if j < r else 0.0)
    assert sine_angle(U[:, :j], U0[:, :j]) <= bound / gap
    resid = np.abs(M.astype(np.float64) - reconstruct(mean, U, S, V)).max()
    assert resid <= bound + (spectrum[k] if k < r else 0.0) * 1.0001


# Shapes and splits; each row is one situation the issue names.
CASES = [
    # m,   n,    k,  r, n_blocks, block_cols
    (60,  500,   8,  5, 4,    None),   # m < n, rank < k
    (300, 80,    6,  6, 3,    None),   # m > n
    (40,  400,   1,  1, 5,    None),   # k = 1
    (50,  333,   5,  4, None, 100),    # n not divisible by the block width
    (45,  210,  12,  8, 30,   None),   # blocks (7 columns) narrower than k
    (30,  90,   30, 20, 2,    None),   # k = min(m, n)
]


@pytest.mark.parametrize("m, n, k, r, n_blocks, block_cols", CASES)
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_prescribed_spectra(xp, rng, m, n, k, r, n_blocks, block_cols, dtype):
    spectrum = np.logspace(1, -1, r)
    M, mu, U0, _, _ = matrix_with_spectrum(rng, m, n, spectrum, mean=rng.uniform(0, 4, m), dtype=dtype)
    result = block_pca(xp.asarray(M), k, n_blocks=n_blocks, block_cols=block_cols)
    for a in (result.mean, result.U, result.S, result.V):
        assert a.dtype == dtype
    assert result.U.shape == (m, k) and result.V.shape == (n, k) and result.S.shape == (k,)
    check_exact_low_rank(M, spectrum, U0, result, dtype)


def test_abrdf_rmse_within_the_seed_bound_at_defaults(rng):
    # A slowly decaying spectrum (1/i) plus noise: the hard case for 15 EM iterations.
    m, n, k = 400, 6000, 20
    spectrum = 100.0 / np.arange(1, m)
    M, *_ = matrix_with_spectrum(rng, m, n, spectrum, mean=rng.uniform(0.5, 2, m))
    M = (M + 0.02 * rng.standard_normal((m, n))).astype(np.float32)
    mean, U, S, V = dense_pca(M)
    exact = abrdf_rmse(M, reconstruct(mean, U[:, :k], S[:k], V[:, :k]))
    for n_blocks in (1, 4):
        got = abrdf_rmse(M, reconstruct(*host(block_pca(M, k, n_blocks=n_blocks))))
        assert exact <= got * (1 + tol(np.float32, 100)), "no rank-k approximation beats the SVD"
        assert got <= exact * 1.0011


def test_agrees_with_the_seed_papers_global_mean_variant(rng):
    m, n, k, n_blocks = 80, 1200, 6, 5
    spectrum = np.concatenate([np.linspace(20, 10, k), np.linspace(1e-3, 1e-4, 30)])
    M, *_ = matrix_with_spectrum(rng, m, n, spectrum, mean=rng.uniform(0, 50, m))
    _, U_d, S_d, _ = dense_pca(M)
    seed = seed_block_pca(M, k, n_blocks=n_blocks)
    ours = host(block_pca(M, k, n_blocks=n_blocks))
    np.testing.assert_allclose(ours[0], seed[0], rtol=tol(np.float64, 64))
    # Truncating every block at k drops at most sqrt(blocks) * sigma_{k+1} (interlacing): by Wedin both
    # subspaces are within that over the gap of the dense one, and S within sigma_1 times its square.
    ratio = math.sqrt(n_blocks) * spectrum[k] / (spectrum[k - 1] - spectrum[k])
    rounding = tol(np.float64, rounding_factor(m, n), spectrum[0])
    for mean, U, S, V in (seed, ours):
        assert sine_angle(U, U_d[:, :k]) <= ratio + rounding
        np.testing.assert_allclose(S, S_d[:k], rtol=0, atol=spectrum[0] * ratio**2 + rounding)


@pytest.mark.parametrize("n_blocks, block_cols", [(1, None), (2, None), (5, None), (None, 37), (None, 256)])
def test_result_does_not_depend_on_the_split(rng, n_blocks, block_cols):
    m, n, k = 70, 512, 7
    spectrum = np.concatenate([np.linspace(9, 4, k), 0.05 * np.linspace(1, 0.1, 40)])
    M, *_ = matrix_with_spectrum(rng, m, n, spectrum, mean=rng.uniform(0, 5, m))
    ref = host(block_pca(M, k, n_blocks=1))
    got = host(block_pca(M, k, n_blocks=n_blocks, block_cols=block_cols))
    # Blocks truncate at k: the tail (<= 0.05) bounds the difference, divided by the gap at k.
    gap = spectrum[k - 1] - spectrum[k]
    assert sine_angle(got[1], ref[1]) <= 0.05 / gap
    np.testing.assert_allclose(got[2], ref[2], rtol=0, atol=0.05**2 / gap + tol(np.float64, 1e3, spectrum[0]))
    # Signs are deterministic, so V agrees column by column too.
    np.testing.assert_allclose(got[3], ref[3], rtol=0, atol=0.05 / gap)


def test_reruns_are_identical(xp, rng):
    M = xp.asarray(rng.standard_normal((64, 300)).astype(np.float32))
    a = host(block_pca(M, 5, n_blocks=3, seed=11))
    b = host(block_pca(M, 5, n_blocks=3, seed=11))
    for x, y in zip(a, b):
        assert np.array_equal(x, y)


def test_sequential_merge_equals_tree(rng):
    M, *_ = matrix_with_spectrum(rng, 40, 700, np.logspace(0, -1, 6), mean=np.arange(40.0))
    t = host(block_pca(M, 6, n_blocks=7, merge="tree"))
    s = host(block_pca(M, 6, n_blocks=7, merge="sequential"))
    w = host(block_pca(M, 6, n_blocks=7, split_every=3))
    for other in (s, w):
        np.testing.assert_allclose(other[2], t[2], rtol=0, atol=tol(np.float64, rounding_factor(40, 700)))
        assert sine_angle(other[1], t[1]) <= tol(np.float64, rounding_factor(40, 700), 10)


# ---- extremes --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype, condition", [(np.float64, 1e12), (np.float64, 1e8), (np.float32, 1e6),
                                              (np.float32, 1e3)])
def test_ill_conditioned(xp, rng, dtype, condition):
    m, n, k = 80, 600, 10
    spectrum = np.logspace(0, -math.log10(condition), k)
    M, mu, U0, _, _ = matrix_with_spectrum(rng, m, n, spectrum, dtype=dtype)
    result = block_pca(xp.asarray(M), k, n_blocks=3)
    mean, U, S, V = host(result)
    bound = tol(dtype, rounding_factor(m, n), spectrum[0])
    # Singular values: absolute accuracy ||E|| (Weyl); the smallest may be zeroed when below it.
    np.testing.assert_allclose(S, spectrum, rtol=0, atol=bound)
    # Each leading subspace with a relative gap is determined to ||E|| / gap (Wedin).
    for j in range(1, k):
        gap = spectrum[j - 1] - spectrum[j]
        if bound / gap < 0.1:
            assert sine_angle(U[:, :j], U0[:, :j]) <= bound / gap
    assert orthonormality_error(U) <= tol(dtype, rounding_factor(m, k))
    assert np.abs(M - reconstruct(mean, U, S, V)).max() <= bound


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_rank_deficient_gives_true_components_and_zeros(xp, rng, dtype):
    m, n, k, r = 60, 400, 10, 3
    spectrum = np.array([5.0, 2.0, 1.0])
    M, mu, U0, _, _ = matrix_with_spectrum(rng, m, n, spectrum, mean=rng.uniform(1, 2, m), dtype=dtype)
    result = block_pca(xp.asarray(M), k, n_blocks=4)
    mean, U, S, V = host(result)
    assert np.all(np.isfinite(U)) and np.all(np.isfinite(V)) and np.all(np.isfinite(S))
    assert np.all(S[r:] == 0), "components beyond the rank are exactly zero"
    check_exact_low_rank(M, spectrum, U0, result, dtype)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_zero_matrix_and_constant_columns(xp, rng, dtype):
    for M in (np.zeros((30, 100), dtype), np.repeat(rng.uniform(1, 9, (30, 1)), 100, axis=1).astype(dtype)):
        mean, U, S, V = host(block_pca(xp.asarray(M), 4, n_blocks=3))
        assert np.all(S == 0) and np.all(V == 0)
        assert orthonormality_error(U) <= tol(dtype, rounding_factor(30, 4))
        np.testing.assert_allclose(mean, M.astype(np.float64).mean(axis=1), rtol=tol(dtype, 8))


@pytest.mark.parametrize("scale", [1e-6, 1e-3, 1e3, 1e6])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_scale_invariance(xp, rng, scale, dtype):
    spectrum = np.logspace(1, -1, 8)
    M, *_ = matrix_with_spectrum(rng, 50, 300, spectrum, mean=rng.uniform(0, 3, 50), dtype=dtype)
    base = host(block_pca(xp.asarray(M), 5, n_blocks=3))
    scaled = host(block_pca(xp.asarray((M * dtype(scale)).astype(dtype)), 5, n_blocks=3))
    # Scaling by a power of ten is not exact in binary: c*M is M perturbed by eps relative, so the results
    # agree to ||E|| (values) and ||E|| / gap (vectors, Wedin), in units of the unscaled data.
    bound = tol(dtype, rounding_factor(50, 300), spectrum[0])
    gap = np.min(-np.diff(spectrum[:6]))
    np.testing.assert_allclose(scaled[0] / scale, base[0], rtol=0, atol=bound)
    np.testing.assert_allclose(scaled[2] / scale, base[2], rtol=0, atol=bound)
    np.testing.assert_allclose(scaled[1], base[1], rtol=0, atol=bound / gap)
    np.testing.assert_allclose(scaled[3], base[3], rtol=0, atol=bound / gap)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_input_raises_naming_the_place(xp, bad):
    M = np.ones((10, 50))
    M[3, 27] = bad
    with pytest.raises(ValueError, match=r"block 2 contains 1 non-finite value\(s\).* at row 3, column 27"):
        block_pca(xp.asarray(M), 2, block_cols=10)


@pytest.mark.parametrize("kwargs, match", [
    (dict(k=0), "at least 1"),
    (dict(k=11), r"larger than min\(m, n\)"),
    (dict(k=2.5), "integer"),
    (dict(k=3, keep=2), "at least k"),
    (dict(k=3, merge="zigzag"), "merge must be"),
    (dict(k=3, split_every=1), "split_every"),
    (dict(k=3, n_blocks=0), "n_blocks"),
    (dict(k=3, block_cols=-4), "block_cols"),
    (dict(k=3, n_blocks=2, block_cols=4), "not both"),
])
def test_bad_options(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        block_pca(np.ones((10, 40)), **kwargs)


def test_column_blocks_cover_exactly():
    assert column_blocks(10, n_blocks=3) == [(0, 3), (3, 7), (7, 10)]
    assert column_blocks(10, block_cols=4) == [(0, 4), (4, 8), (8, 10)]


def check_low_rank_case(m, n, r, k, n_blocks, seed):
    """block_pca of an exactly rank-r m x n matrix: orthonormal U, the spectrum and the matrix recovered."""
    rng = np.random.default_rng(seed)
    spectrum = np.sort(rng.uniform(0.5, 3.0, r))[::-1]
    M, mu, U0, _, _ = matrix_with_spectrum(rng, m, n, spectrum, mean=rng.uniform(-2, 2, m))
    result = block_pca(M, k, n_blocks=n_blocks)
    mean, U, S, V = host(result)
    # Each merge level multiplies an orthonormal [U_a Q] by the orthogonal U_K of a small SVD and so adds
    # rounding of the size of one product (eps * rounding_factor); the levels of the binary tree and the
    # final rotation by Z add up.
    levels = 1 + math.ceil(math.log2(n_blocks))
    assert orthonormality_error(U) <= tol(np.float64, rounding_factor(m, k), levels)
    bound = tol(np.float64, rounding_factor(m, n), 3 * max(1, n))
    np.testing.assert_allclose(S[:r], spectrum, rtol=0, atol=bound)
    assert np.abs(M - reconstruct(mean, U, S, V)).max() <= bound


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(m=st.integers(2, 40), n=st.integers(2, 120), data=st.data())
def test_property_low_rank_shapes(m, n, data):
    r = data.draw(st.integers(1, min(m, n) - 1), label="rank")
    k = data.draw(st.integers(r, min(m, n)), label="k")
    n_blocks = data.draw(st.integers(1, n), label="n_blocks")
    check_low_rank_case(m, n, r, k, n_blocks, data.draw(st.integers(0, 2**32 - 1), label="seed"))


# Draws of the property test above that failed with a fresh Hypothesis database (k = min(m, n), several
# blocks, rank below k: the merged U has fewer than k columns and is completed to k).
@pytest.mark.parametrize("m, n, r, k, n_blocks, seed", [
    (32, 38, 14, 32, 15, 1125911916),
    (32, 82, 4, 32, 10, 1496780030),
    (9, 60, 3, 9, 40, 3165988171),
])
def test_low_rank_regressions(m, n, r, k, n_blocks, seed):
    check_low_rank_case(m, n, r, k, n_blocks, seed)


@pytest.mark.parametrize("m", [4, 9, 17, 32, 47])
def test_leading_basis_completion_is_orthonormal_when_k_equals_m(rng, m):
    # Completing c orthonormal columns to all m: the completion is square, the case where orthonormalizing a
    # projected random draw amplified its leftover overlap with U by the draw's condition number (unbounded).
    from btfdist.linalg import leading_basis
    from btfdist.linalg.eigenspace import Eigenspace

    for c in range(1, m):
        u = random_orthonormal(rng, m, c)
        for seed in range(4):
            full = leading_basis(Eigenspace(n=1, mean=np.zeros(m), U=u, S=np.ones(c), energy=1.0), m, seed)
            assert full.shape == (m, m)
            assert np.array_equal(full[:, :c], u), "the merged columns are kept as they are"
            assert orthonormality_error(full) <= tol(np.float64, rounding_factor(m, m))


@pytest.mark.parametrize("iters", [0, -1])
def test_iters_must_be_at_least_one(rng, iters):
    M = rng.standard_normal((20, 60))
    with pytest.raises(ValueError, match=r"iters must be at least 1.*random start"):
        block_pca(M, 3, iters=iters)
    from btfdist.estimator import BlockPCA

    with pytest.raises(ValueError, match="iters"):
        BlockPCA(n_components=3, iters=iters).fit(M.T)


# ---- more extremes (issue 11): each with its bound, under the new defaults and every solver ------------------

SOLVERS = ["em", "randomized", "exact"]


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("dtype, condition", [(np.float64, 1.0), (np.float64, 1e4), (np.float64, 1e12),
                                              (np.float32, 1.0), (np.float32, 1e6)])
def test_condition_numbers_for_every_solver(rng, solver, dtype, condition):
    # Rank k exactly, singular values from 1 down to 1/condition: within ||E|| of each (Weyl), no NaN.
    m, n, k = 60, 480, 8
    spectrum = np.logspace(0, -math.log10(condition), k) if condition > 1 else np.ones(k)
    M, *_ = matrix_with_spectrum(rng, m, n, spectrum, mean=rng.uniform(0, 1, m), dtype=dtype)
    mean, U, S, V = host(block_pca(M, k, n_blocks=3, solver=solver))
    assert np.all(np.isfinite(U)) and np.all(np.isfinite(S)) and np.all(np.isfinite(V))
    bound = tol(dtype, rounding_factor(m, n), max(spectrum[0], np.abs(M).max()))
    # Values below RANK_TOL * eps * ||M||_F are not determined by the stored data (Weyl, with
    # ||E||_2 <= eps/2 ||M||_F) and are reported as exactly 0 (finish_projection).
    undetermined = RANK_TOL * tol(dtype) * np.linalg.norm(M.astype(np.float64))
    for got, want in zip(S, spectrum):
        assert abs(got - want) <= bound or (got == 0 and want <= undetermined + bound)
    zeroed = spectrum[S == 0].sum()
    assert np.abs(M - reconstruct(mean, U, S, V)).max() <= bound + zeroed


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_repeated_singular_values_beyond_k(xp, rng, dtype):
    # s_1 = ... = s_r = 2 with r > k: no k-subspace is preferred, but every one inside span(U0) is optimal.
    # The merged U lies in span(U0) (every block's columns do), so U^T A has all singular values 2 and the
    # residual is (r - k) * 4 in squares, to rounding.
    m, n, k, r = 50, 400, 4, 12
    M, _, U0, _, _ = matrix_with_spectrum(rng, m, n, np.full(r, 2.0), mean=rng.uniform(0, 1, m), dtype=dtype)
    mean, U, S, V = host(block_pca(xp.asarray(M), k, n_blocks=4))
    bound = tol(dtype, rounding_factor(m, n), 2.0 * math.sqrt(r))
    np.testing.assert_allclose(S, 2.0, rtol=0, atol=bound)
    assert sine_angle(U0, U) <= bound / 2.0 * 10
    resid = np.linalg.norm(M.astype(np.float64) - reconstruct(mean, U, S, V)) ** 2
    assert abs(resid - (r - k) * 4.0) <= 2 * math.sqrt(r) * 2.0 * bound * math.sqrt(n)


def test_clustered_singular_values_split_at_a_gap(rng):
    # Clusters {5, 5(1-1e-9), 5(1-2e-9)} and {2, 2(1-1e-9)}, then a gap to 0.1: the 5-dimensional leading
    # subspace is determined (gap 1.9) although no single vector of a cluster is.
    m, n, k = 70, 500, 5
    spectrum = np.array([5, 5 * (1 - 1e-9), 5 * (1 - 2e-9), 2, 2 * (1 - 1e-9), 0.1, 0.05])
    M, _, U0, _, _ = matrix_with_spectrum(rng, m, n, spectrum)
    mean, U, S, V = host(block_pca(M, k, n_blocks=3))
    bound = tol(np.float64, rounding_factor(m, n), 5.0)
    np.testing.assert_allclose(S, spectrum[:k], rtol=0, atol=bound)
    assert sine_angle(U, U0[:, :k]) <= bound / 1.9
    assert sine_angle(U[:, :3], U0[:, :3]) <= bound / 3.0


@pytest.mark.parametrize("k, oversample, width", [(6, 10, 10), (6, 10, 16), (6, 0, 6), (12, 4, 8)])
def test_k_plus_oversample_at_or_above_the_block_width(rng, k, oversample, width):
    # Such blocks are taken exactly (dense SVD of the block): then only the merges truncate, at keep.
    m, n, r = 40, 160, 5
    spectrum = np.logspace(1, -1, r)
    M, mu, U0, _, _ = matrix_with_spectrum(rng, m, n, spectrum, mean=rng.uniform(0, 4, m))
    result = block_pca(M, k, block_cols=width, oversample=oversample)
    assert all(i == 0 for i in result.iterations)
    check_exact_low_rank(M, spectrum, U0, result, np.float64)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_single_column_blocks(rng, dtype):
    # Every block is one column: its eigenspace is empty of scatter (S = 0) and only the merges' mean terms
    # carry the data. The result is still exact for low-rank data.
    m, n, k, r = 30, 40, 3, 3
    spectrum = np.array([4.0, 2.0, 1.0])
    M, mu, U0, _, _ = matrix_with_spectrum(rng, m, n, spectrum, mean=rng.uniform(1, 2, m), dtype=dtype)
    result = block_pca(M, k, block_cols=1)
    assert len(result.iterations) == n
    check_exact_low_rank(M, spectrum, U0, result, dtype)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_zero_and_constant_blocks_among_data(xp, rng, dtype):
    # Blocks of zeros and of one repeated column next to low-rank blocks: the centred matrix has rank at most
    # r + 2 (the zero and constant columns add two directions), so k = r + 2 reconstructs it to rounding.
    m, r = 40, 3
    low, *_ = matrix_with_spectrum(rng, m, 200, np.array([3.0, 2.0, 1.0]), mean=rng.uniform(1, 2, m))
    M = np.concatenate([np.zeros((m, 50)), np.repeat(rng.uniform(0, 5, (m, 1)), 50, axis=1), low], axis=1).astype(dtype)
    mean, U, S, V = host(block_pca(xp.asarray(M), r + 2, block_cols=50))
    assert np.all(np.isfinite(S)) and np.all(np.isfinite(V))
    ref_mean, _, ref_S, _ = dense_pca(M)
    bound = tol(dtype, rounding_factor(*M.shape), np.abs(M).max())
    np.testing.assert_allclose(S, ref_S[: r + 2], rtol=0, atol=bound)
    assert np.abs(M.astype(np.float64) - reconstruct(mean, U, S, V)).max() <= bound


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_block_means_that_differ_by_1e6(xp, rng, dtype):
    # Each block is shifted by +-1e6 along its own direction: the centred matrix gains one direction per block
    # beyond the first, with singular values ~1e6 * sqrt(block size), which the merges' mean terms must carry.
    m, n, blocks, r = 30, 400, 4, 3
    low, *_ = matrix_with_spectrum(rng, m, n, np.array([3.0, 2.0, 1.0]))
    shifts = rng.standard_normal((m, blocks))
    offsets = np.repeat(shifts * np.array([0, 1e6, -1e6, 1e6]), n // blocks, axis=1)
    M = (low + offsets).astype(dtype)
    k = r + blocks - 1
    mean, U, S, V = host(block_pca(xp.asarray(M), k, n_blocks=blocks))
    ref_mean, _, ref_S, _ = dense_pca(M)
    bound = tol(dtype, rounding_factor(m, n), np.abs(M).max())
    np.testing.assert_allclose(mean, ref_mean, rtol=0, atol=bound)
    np.testing.assert_allclose(S, ref_S[:k], rtol=0, atol=bound * math.sqrt(n))
    assert np.abs(M.astype(np.float64) - reconstruct(mean, U, S, V)).max() <= bound * math.sqrt(n)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_hdr_values_from_1e_minus_6_to_1e6(rng, dtype):
    # Radiance spanning 12 decades (a rank-2 product of positive factors): the error is absolute, at most
    # ||E|| ~ eps |M|_max, so the darkest texels keep no relative accuracy in linear space; in the log(x + 1e-5)
    # mapping that Bonn's tools use the same compression keeps every value to eps * |log M|_max, relatively.
    m, n = 40, 300
    rows = np.exp(rng.uniform(np.log(1e-3), np.log(1e3), m))
    cols = np.exp(rng.uniform(np.log(1e-3), np.log(1e3), n))
    M = (np.outer(rows, cols) + 1e-3 * np.outer(rows, cols[::-1])).astype(dtype)
    assert M.min() >= 1e-6 * 0.99 and M.max() <= 1e6 * 1.01
    mean, U, S, V = host(block_pca(M, 3, n_blocks=3))
    assert np.all(np.isfinite(U)) and np.all(np.isfinite(V))
    bound = tol(dtype, rounding_factor(m, n), np.abs(M).max())
    assert np.abs(M - reconstruct(mean, U, S, V)).max() <= bound
    L = np.log(M.astype(np.float64) + 1e-5).astype(dtype)
    k = min(m, 20)
    lm, lu, ls, lv = host(block_pca(L, k, n_blocks=3))
    _, _, ref_S, _ = dense_pca(L)
    resid = np.abs(L - reconstruct(lm, lu, ls, lv)).max()
    assert np.all(np.isfinite(resid))
    # the log mapping's rank-k error is at most the exact truncation's tail plus rounding
    assert resid <= math.sqrt(np.sum(ref_S[k:] ** 2)) + tol(dtype, rounding_factor(m, n), np.abs(L).max())


def test_float16_storage_is_refused_in_memory_with_the_fix():
    # float16 is a storage format: the kernels compute in float32/float64 and say how to convert.
    with pytest.raises(TypeError, match=r"float16.*astype\(numpy.float32\)"):
        block_pca(np.ones((10, 40), dtype=np.float16), 2)
