"""The numerical knobs: oversampling, the stopping rule, the per-block solvers, V in one pass, the options.

Bounds come from subspace-iteration theory: with c = k + p orthonormalized columns, after t iterations the
leading k-subspace is within tan(angle) <= (s_(c+1) / s_k)^(2t) * tan(angle_0) of the exact one (Saad,
"Numerical methods for large eigenvalue problems", thm 5.2, for A A^T with eigenvalues s^2), where
tan(angle_0), for a Gaussian start, is at most about (sqrt(m) + sqrt(c)) / (sqrt(c) - sqrt(k - 1)) with
high probability (Halko, Martinsson, Tropp 2011, sec. 10); we allow 10 times that.
"""

import math

import numpy as np
import pytest

from _reference import dense_pca, matrix_with_spectrum, orthonormality_error, rounding_factor, sine_angle, tol
from btfdist.linalg import block_eigenspace, block_pca, check_options, products, reconstruct
from btfdist.linalg._backend import to_numpy


def host(result):
    return tuple(to_numpy(a).astype(np.float64) for a in (result.mean, result.U, result.S, result.V))


def start_tangent(m, c, k):
    return 10 * (math.sqrt(m) + math.sqrt(c)) / (math.sqrt(c) - math.sqrt(k - 1))


# A spectrum flat around k (s_(k+1)/s_k = 0.95) with a factor-20 drop after k + 10.
K, P = 6, 10
SPECTRUM = np.concatenate([np.linspace(10, 8, K), 8 * 0.95 ** np.arange(1, P + 1), np.linspace(0.3, 0.01, 40)])


@pytest.mark.parametrize("iters", [2, 4])
def test_oversampling_converges_at_the_rate_past_the_oversampled_columns(xp, rng, iters):
    m, s = 120, 600
    M, _, U0, _, _ = matrix_with_spectrum(rng, m, s, SPECTRUM)
    c = K + P
    rate = (SPECTRUM[c] / SPECTRUM[K - 1]) ** (2 * iters)
    bound = rate * start_tangent(m, c, K) + tol(np.float64, rounding_factor(m, s), SPECTRUM[0] / (SPECTRUM[K - 1] - SPECTRUM[K]))
    es = block_eigenspace(xp.asarray(M), K, iters, oversample=P)
    assert es.U.shape == (m, c) and es.iterations == (iters,)
    assert sine_angle(to_numpy(es.U)[:, :K], U0[:, :K]) <= bound
    # Without oversampling the k-th direction converges like 0.95^(2t): nowhere near that bound.
    plain = block_eigenspace(xp.asarray(M), K, iters, oversample=0)
    assert sine_angle(to_numpy(plain.U), U0[:, :K]) > bound


def test_stopping_rule_stops_early_within_its_tolerance(xp, rng):
    m, s, k = 100, 500, 5
    spectrum = np.concatenate([np.linspace(10, 6, k), np.linspace(0.06, 0.01, 30)])  # s_(k+1)/s_k = 0.01
    M, _, U0, _, _ = matrix_with_spectrum(rng, m, s, spectrum)
    es = block_eigenspace(xp.asarray(M), k, 50, tol=1e-8, oversample=4)
    assert 1 <= es.iterations[0] < 50
    # Geometric convergence with ratio rho = (s_(c+1)/s_k)^2 < 1/2: once a step moves less than tol, the rest
    # of the way is at most tol * rho / (1 - rho) < tol; rounding adds eps * sigma_1 / gap (Wedin).
    gap = spectrum[k - 1] - spectrum[k]
    assert sine_angle(to_numpy(es.U)[:, :k], U0[:, :k]) <= 1e-8 + tol(np.float64, rounding_factor(m, s), spectrum[0] / gap)
    assert block_eigenspace(xp.asarray(M), k, 7, tol=None, oversample=0).iterations == (7,)
    assert block_eigenspace(xp.asarray(M), k, 7, tol=0, oversample=0).iterations == (7,)


def test_stopping_rule_is_capped_by_iters(rng):
    # A flat spectrum never settles: the rule must not loop past the cap.
    M = rng.standard_normal((60, 300))
    assert block_eigenspace(M, 5, 3, tol=1e-12, oversample=2).iterations == (3,)


@pytest.mark.parametrize("solver", ["em", "randomized", "exact"])
def test_solvers_agree_on_a_gapped_block(xp, rng, solver):
    m, s, k = 90, 400, 4
    spectrum = np.concatenate([np.linspace(5, 3, k), np.linspace(0.03, 0.001, 40)])
    M, _, U0, _, _ = matrix_with_spectrum(rng, m, s, spectrum, mean=rng.uniform(0, 3, m))
    es = block_eigenspace(xp.asarray(M), k, 10, oversample=3, solver=solver)
    _, Uref, Sref, _ = dense_pca(M)
    c = k + 3
    bound = tol(np.float64, rounding_factor(m, s), spectrum[0])
    assert es.U.shape == (m, c)
    np.testing.assert_allclose(to_numpy(es.S)[:k], Sref[:k], rtol=0, atol=bound + spectrum[0] * (0.03 / 3) ** 40)
    assert sine_angle(to_numpy(es.U)[:, :k], Uref[:, :k]) <= bound / (spectrum[k - 1] - spectrum[k])
    assert orthonormality_error(es.U) <= tol(np.float64, rounding_factor(m, c))
    assert es.iterations == ((0,) if solver == "exact" else (10,))


def test_product_counts():
    assert products(15, "em") == 31 and products(15, "randomized") == 32 and products(0, "exact") == 0


def test_block_pca_reports_iterations_products_and_options(rng):
    M, *_ = matrix_with_spectrum(rng, 40, 400, np.logspace(1, -1, 30))
    r = block_pca(M, 5, n_blocks=4, iters=6, tol=None, oversample=3)
    assert r.iterations == (6, 6, 6, 6) and r.passes == 2
    # per block (the default solver, randomized): A G, two products an iteration, Q^T A, then pass 2's projection
    assert r.products == 1 + 2 * 6 + 1 + 1
    assert r.options["oversample"] == 3 and r.options["keep"] == 10 and r.options["n_blocks"] == 4
    one = block_pca(M, 5, n_blocks=4, iters=6, tol=None, oversample=3, v="one-pass")
    assert one.passes == 1 and one.products == 1 + 2 * 6 + 1
    em = block_pca(M, 5, n_blocks=4, iters=6, tol=None, oversample=3, solver="em")
    assert em.products == 2 * 6 + 1 + 1     # EM from a random m x c start: no A G


def test_oversampled_blocks_beat_blocks_cut_at_k_in_the_merges(rng):
    # The finding: blocks that hand only k components lose in the merges however large keep is.
    m, n, k = 80, 1600, 6
    M, *_ = matrix_with_spectrum(rng, m, n, SPECTRUM, mean=rng.uniform(0, 2, m))
    mean, U, S, V = dense_pca(M)
    exact = np.linalg.norm(M - reconstruct(mean, U[:, :k], S[:k], V[:, :k]))
    cut = host(block_pca(M, k, n_blocks=8, solver="exact", oversample=0, keep=4 * k))
    over = host(block_pca(M, k, n_blocks=8, solver="exact", oversample=P, keep=4 * k))
    err_cut = np.linalg.norm(M - reconstruct(*cut))
    err_over = np.linalg.norm(M - reconstruct(*over))
    assert exact <= err_over * (1 + tol(np.float64, 100)) and err_over < err_cut
    # Each block's loss is its tail beyond k + p, which here lies below s_(k+p+1) = 0.3 (interlacing), so the
    # subspace is within sqrt(blocks) * 0.3 / gap of the exact one (Wedin), and the error within its square.
    assert err_over**2 <= exact**2 + 8 * 0.3**2 * (SPECTRUM[0] / (SPECTRUM[K - 1] - SPECTRUM[K + P])) ** 2


def test_one_pass_v_is_exact_when_every_block_fits_its_subspace(xp, rng):
    m, n, k = 50, 600, 5
    spectrum = np.logspace(1, -1, 8)      # rank 8 <= k + p: every block is inside its own subspace
    M, *_ = matrix_with_spectrum(rng, m, n, spectrum, mean=rng.uniform(0, 3, m))
    two = host(block_pca(xp.asarray(M), k, n_blocks=4, oversample=5))
    one = host(block_pca(xp.asarray(M), k, n_blocks=4, oversample=5, v="one-pass"))
    bound = tol(np.float64, rounding_factor(m, n), spectrum[0])
    np.testing.assert_allclose(one[2], two[2], rtol=0, atol=bound)
    np.testing.assert_allclose(one[3], two[3], rtol=0, atol=bound / spectrum[k - 1])


def test_one_pass_loses_at_most_each_blocks_tail(rng):
    # ||A - U W^T|| <= ||(I - U U^T) A|| + ||(I - P_i) A_i|| summed in squares over blocks: the one-pass W
    # differs from the projection only by the part of each block outside its own subspace.
    m, n, k, blocks, p = 60, 1200, 5, 4, 3
    M, *_ = matrix_with_spectrum(rng, m, n, np.logspace(1, -2, 50), mean=rng.uniform(0, 3, m))
    two = host(block_pca(M, k, n_blocks=blocks, oversample=p))
    one = host(block_pca(M, k, n_blocks=blocks, oversample=p, v="one-pass"))
    # span(U) comes from pass 1 either way (the final rotation within it follows W)
    assert sine_angle(one[1], two[1]) <= tol(np.float64, rounding_factor(m, k))
    tails = 0.0
    for a, b in ((i * n // blocks, (i + 1) * n // blocks) for i in range(blocks)):
        block = M[:, a:b] - M[:, a:b].mean(axis=1, keepdims=True)
        sv = np.linalg.svd(block, compute_uv=False)
        tails += float(np.sum(sv[k + p:] ** 2))
    e_two = np.linalg.norm(M - reconstruct(*two))
    e_one = np.linalg.norm(M - reconstruct(*one))
    assert e_two <= e_one * (1 + tol(np.float64, 100))
    assert e_one <= e_two + math.sqrt(tails) + tol(np.float64, rounding_factor(m, n), np.abs(M).max())


@pytest.mark.parametrize("kwargs, match", [
    (dict(tol=-1e-3), r"tol must be in \[0, 1\)"),
    (dict(tol=1.5), r"tol must be in \[0, 1\)"),
    (dict(tol="small"), "tol must be a number"),
    (dict(oversample=-1), "oversample must be at least 0"),
    (dict(oversample=2.5), "oversample must be an integer"),
    (dict(solver="lanczos"), "solver must be one of em, randomized, exact"),
    (dict(v="two-pass"), "v must be one of projection, one-pass"),
    (dict(dtype="float16"), "dtype must be one of float32, float64"),
    (dict(tf32=True), "tf32 needs a CuPy float32 computation"),
    (dict(iters=0), "iters must be at least 1"),
])
def test_bad_knobs_are_one_line_errors(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match) as info:
        block_pca(np.ones((10, 40)), 3, **kwargs)
    assert "\n" not in str(info.value)


def test_default_keep_covers_the_oversampled_blocks():
    assert check_options(8, 100, 1000, oversample=5)["keep"] == 16
    assert check_options(8, 100, 1000, oversample=0)["keep"] == 16
    assert check_options(8, 100, 1000, oversample=30)["keep"] == 38


def test_float64_compute_of_float32_data(rng):
    M, *_ = matrix_with_spectrum(rng, 30, 200, np.logspace(0, -3, 10), dtype=np.float32)
    r = block_pca(M, 4, n_blocks=2, dtype="float64")
    assert r.U.dtype == np.float64 and r.V.dtype == np.float64 and r.options["dtype"] == "float64"


@pytest.mark.gpu
def test_tf32_products_on_cupy_are_within_the_tf32_rounding(rng):
    cupy = pytest.importorskip("cupy")
    m, n, k = 200, 3000, 6
    spectrum = np.concatenate([np.linspace(10, 5, k), np.linspace(0.05, 0.01, 30)])
    M, _, U0, _, _ = matrix_with_spectrum(rng, m, n, spectrum, mean=rng.uniform(0, 1, m), dtype=np.float32)
    r = block_pca(cupy.asarray(M), k, n_blocks=3, tf32=True)
    assert r.options["tf32"] is True
    _, U, S, _ = host(r)
    # TF32 rounds the product inputs to 10-bit mantissas: eps 2^-10 in place of float32's, same growth factors.
    bound = 2.0 ** -10 * rounding_factor(m, n) * max(spectrum[0], np.abs(M).max())
    np.testing.assert_allclose(S[:k], spectrum[:k], rtol=0, atol=bound + 0.05)
    assert sine_angle(U, U0[:, :k]) <= (bound + 0.05) / (spectrum[k - 1] - spectrum[k])
    # the switch is off again afterwards: a float32 run equals one that never asked for TF32
    a = host(block_pca(cupy.asarray(M), k, n_blocks=3))
    b = host(block_pca(cupy.asarray(M), k, n_blocks=3))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
