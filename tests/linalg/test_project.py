"""Pass 2 (btfdist.linalg.project) against float64 dense references: the projection, its error terms, the
TSQR of the projections, the exact finishing SVD and the sign rule (scikit-learn's svd_flip)."""

import numpy as np
import pytest
from sklearn.utils.extmath import svd_flip as sklearn_svd_flip

from _reference import matrix_with_spectrum, orthonormality_error, random_orthonormal, rounding_factor, tol
from btfdist.linalg import (block_eigenspace, error_terms, finish_pca, finish_projection, leading_basis, project,
                            project_and_measure, r_factor, reconstruct, rotate, stack_r)
from btfdist.linalg import empca
from btfdist.linalg._backend import svd_flip, to_numpy
from btfdist.linalg.project import RANK_TOL


def _f64(a):
    return to_numpy(a).astype(np.float64)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_project_is_the_centred_block_times_u(xp, rng, dtype):
    m, s, k = 30, 50, 4
    block = rng.standard_normal((m, s)).astype(dtype)
    mean = rng.standard_normal(m)
    U = random_orthonormal(rng, m, k)
    W = project(xp.asarray(block), xp.asarray(mean), xp.asarray(U))
    assert W.dtype == dtype and W.shape == (s, k)
    exact = (block.astype(np.float64) - mean[:, None]).T @ U
    bound = tol(dtype, rounding_factor(m, s)) * np.abs(block).max() * m
    assert np.abs(_f64(W) - exact).max() <= bound


def test_project_and_measure_equals_error_terms_of_the_reconstruction(xp, rng):
    m, s, k = 20, 9000, 3   # wider than SLAB: the slab loop is covered
    block = rng.standard_normal((m, s))
    mean = block.mean(axis=1)
    U = random_orthonormal(rng, m, k)
    W, terms = project_and_measure(xp.asarray(block), xp.asarray(mean), xp.asarray(U))
    np.testing.assert_allclose(_f64(W), (block - mean[:, None]).T @ U, rtol=0, atol=tol(np.float64, 100) * m)
    approx = mean[:, None] + U @ (U.T @ (block - mean[:, None]))
    ref = error_terms(block, approx, mean)
    assert (terms.n_columns, terms.n_rows) == (s, m)
    for name in ("sum_column_rmse", "residual_sq", "data_sq", "centred_sq", "peak"):
        assert getattr(terms, name) == pytest.approx(getattr(ref, name), rel=tol(np.float64, rounding_factor(m, s)))


@pytest.mark.parametrize("dtype, scale", [(np.float64, 1.0), (np.float32, 1.0), (np.float32, 1e-30),
                                          (np.float32, 1e30)])
@pytest.mark.parametrize("order", ["C", "F"])
def test_project_and_measure_by_row_slabs_or_column_slabs_is_the_reference(rng, dtype, scale, order, monkeypatch):
    """A C-ordered host block goes through two sweeps of 64-row slabs here (150 rows: a short last slab), an
    F-ordered one through column slabs: both give the float64 reference's W and error terms, at scales where
    float32 squares would underflow or overflow."""
    m, s, k = 150, 70, 4
    monkeypatch.setattr(empca, "SLAB_BYTES", 64 * 8 * s)
    assert empca.slab_rows(s) == 64
    base = rng.uniform(0.5, 1.5, m)[:, None] + random_orthonormal(rng, m, 6) @ rng.standard_normal((6, s))
    block = np.asarray(base * scale, dtype=dtype, order=order)
    exact = block.astype(np.float64)
    mean = exact.mean(axis=1)
    U = random_orthonormal(rng, m, k)
    W, terms, resid = project_and_measure(block, mean, U, return_residuals=True)
    ref_W = (exact - mean[:, None]).T @ U
    eps = tol(dtype, rounding_factor(m, s))
    np.testing.assert_allclose(W.astype(np.float64), ref_W, rtol=0, atol=eps * np.abs(ref_W).max())
    approx = mean[:, None] + U @ ref_W.T
    ref = error_terms(exact, approx, mean)
    # the residual in the block's dtype: off by its rounding relative to the centred columns it is taken from
    assert terms.residual_sq == pytest.approx(ref.residual_sq, rel=eps * ref.centred_sq / ref.residual_sq)
    np.testing.assert_allclose(resid, ((exact - approx) ** 2).sum(axis=0), rtol=eps * ref.centred_sq / ref.residual_sq)
    for name in ("data_sq", "centred_sq", "peak"):
        assert getattr(terms, name) == pytest.approx(getattr(ref, name), rel=eps), name


@pytest.mark.parametrize("scale", [1.0, 1e-30, 1e30])
def test_a_block_pass_1_centred_measures_as_the_raw_block(rng, scale, monkeypatch):
    """Pass 2 of a kept block takes the values pass 1 centred in place (``centred``), and a block read for
    pass 2 alone may be centred in place (``overwrite_block``): W, every error term and every residual are
    the raw block's bits; without ``overwrite_block`` neither block is changed."""
    m, s, k = 150, 70, 4
    monkeypatch.setattr(empca, "SLAB_BYTES", 64 * 8 * s)   # 64-row slabs and a short last one
    base = rng.uniform(0.5, 1.5, m)[:, None] + random_orthonormal(rng, m, 6) @ rng.standard_normal((6, s))
    raw = np.asarray(base * scale, dtype=np.float32)
    mean = raw.astype(np.float64).mean(axis=1) * (1 + 1e-3)   # the global mean: not this block's own
    U = random_orthonormal(rng, m, k)
    given = raw.copy()
    W, terms, resid = project_and_measure(raw, mean, U, return_residuals=True)
    np.testing.assert_array_equal(raw, given)
    centred = raw.copy()
    moments = empca.centre_rows(centred, out=centred)
    kept = centred.copy()
    W_c, terms_c, resid_c = project_and_measure(centred, mean, U, return_residuals=True, centred=moments)
    np.testing.assert_array_equal(centred, kept)
    owned = raw.copy()   # a block read for the task alone: left holding its centred values
    W_o, terms_o, resid_o = project_and_measure(owned, mean, U, return_residuals=True, overwrite_block=True)
    np.testing.assert_array_equal(owned, centred)
    for W_x, terms_x, resid_x in ((W_c, terms_c, resid_c), (W_o, terms_o, resid_o)):
        np.testing.assert_array_equal(W_x, W)
        np.testing.assert_array_equal(resid_x, resid)
        assert terms_x == terms


def test_centred_moments_are_refused_for_another_block(rng):
    block = rng.standard_normal((30, 20)).astype(np.float32)
    mean, U = np.zeros(30), random_orthonormal(rng, 30, 2)
    moments = empca.centre_rows(block.copy())
    with pytest.raises(ValueError, match="centred moments are for a whole, centred C-ordered float32 host block"):
        project_and_measure(block.astype(np.float64), mean, U, centred=moments)
    with pytest.raises(ValueError, match="centred moments"):
        project_and_measure(block[:20], mean[:20], U[:20], centred=moments)
    stopped = empca.RowMoments(moments.mean, moments.energy, moments.peak, "non-finite")
    with pytest.raises(ValueError, match="centred moments"):
        project_and_measure(block, mean, U, centred=stopped)


def test_stacked_r_factors_are_the_r_factor_of_the_stack(xp, rng):
    """TSQR: R of the stacked blocks has R^T R = W^T W, whatever the split."""
    parts = [rng.standard_normal((n, 5)) for n in (7, 2, 30, 5)]
    R = _f64(stack_r([r_factor(xp.asarray(p)) for p in parts]))
    W = np.vstack(parts)
    assert R.shape == (5, 5)
    np.testing.assert_allclose(R.T @ R, W.T @ W, rtol=0, atol=tol(np.float64, 100) * np.linalg.norm(W) ** 2)


def test_finish_projection_is_the_exact_svd_within_span_u(xp, rng):
    """U S V^T = U0 U0^T A exactly, with U, V orthonormal and S the singular values of W = A^T U0."""
    m, n, k = 40, 300, 5
    A, _, _, _, _ = matrix_with_spectrum(rng, m, n, [9.0, 5.0, 3.0, 2.0, 1.5, 1.0, 0.5])
    A = A - A.mean(axis=1, keepdims=True)
    U0 = random_orthonormal(rng, m, k)    # any orthonormal basis, not the singular one
    W = A.T @ U0
    final = finish_projection(xp.asarray(r_factor(W)), xp.asarray(U0), np.linalg.norm(A), np.float64)
    V = _f64(rotate(xp.asarray(W), final.rotation))
    U, S = _f64(final.U), _f64(final.S)
    np.testing.assert_allclose(S, np.linalg.svd(W, compute_uv=False), rtol=tol(np.float64, 100))
    assert orthonormality_error(U) <= tol(np.float64, 100) and orthonormality_error(V) <= tol(np.float64, 100)
    np.testing.assert_allclose((U * S) @ V.T, U0 @ (U0.T @ A), rtol=0, atol=tol(np.float64, 1e3) * np.linalg.norm(A))
    # deterministic signs: each U column's largest-magnitude entry is positive
    assert (U[np.argmax(np.abs(U), axis=0), np.arange(k)] > 0).all()


def test_rank_deficient_projection_gives_zeros_not_nan(xp, rng):
    m, n, k = 10, 40, 4
    A = np.outer(rng.standard_normal(m), rng.standard_normal(n))   # rank 1
    U0 = random_orthonormal(rng, m, k)
    W = A.T @ U0
    final = finish_projection(xp.asarray(r_factor(W)), xp.asarray(U0), np.linalg.norm(A), np.float64)
    S = _f64(final.S)
    assert S[0] > 0 and (S[1:] == 0).all()   # below RANK_TOL * eps * ||A||: exactly 0
    V = _f64(rotate(xp.asarray(W), final.rotation))
    assert np.isfinite(V).all() and (V[:, 1:] == 0).all()
    assert RANK_TOL * tol(np.float64) * np.linalg.norm(A) < S[0]


def test_finish_pca_from_a_merged_eigenspace_matches_the_dense_svd(xp, rng):
    """The whole method on one block, finished by finish_pca: the dense truncated SVD, to the gap's bound."""
    m, n, k = 25, 400, 3
    spectrum = [50.0, 20.0, 10.0, 1e-3, 5e-4]
    M, _, _, _, _ = matrix_with_spectrum(rng, m, n, spectrum, mean=rng.uniform(1, 2, m))
    space = block_eigenspace(xp.asarray(M), k, 15, 0, 0, oversample=0)
    basis = leading_basis(space, k)
    W = project(xp.asarray(M), space.mean, basis)
    final = finish_pca(space, basis, r_factor(W), M.dtype)
    ref_u, ref_s, ref_vt = np.linalg.svd(M - M.mean(axis=1, keepdims=True), full_matrices=False)
    ref_u, ref_vt = sklearn_svd_flip(ref_u[:, :k], ref_vt[:k])
    # Wedin: subspace error <= residual / gap; here residual ~ 1e-3 and gap ~ 10.
    bound = 2 * spectrum[3] / (spectrum[2] - spectrum[3])
    np.testing.assert_allclose(_f64(final.S), ref_s[:k], rtol=bound)
    assert np.abs(_f64(final.U) - ref_u).max() <= bound
    V = _f64(rotate(W, final.rotation))
    assert np.abs(V - ref_vt.T).max() <= bound
    # data_norm defaults to ||M||_F from the eigenspace: energy + n ||mean||^2
    explicit = finish_pca(space, basis, r_factor(W), M.dtype, data_norm=float(np.linalg.norm(M)))
    np.testing.assert_allclose(_f64(explicit.S), _f64(final.S), rtol=tol(np.float64, 10))
    # and the factors reconstruct the rank-k part of M about its mean
    approx = _f64(reconstruct(space.mean, final.U, final.S, rotate(W, final.rotation)))
    best = M.mean(axis=1, keepdims=True) + (ref_u * ref_s[:k]) @ ref_vt
    assert np.abs(approx - best).max() <= bound * spectrum[0]


@pytest.mark.parametrize("shape", [(6, 3), (50, 7), (4, 4)])
def test_svd_flip_is_scikit_learns_rule(xp, rng, shape):
    u = rng.standard_normal(shape)
    v = rng.standard_normal((shape[1], 9))
    got_u, got_v = svd_flip(xp.asarray(u), xp.asarray(v))
    ref_u, ref_v = sklearn_svd_flip(u.copy(), v.copy())
    assert type(got_u) is type(xp.asarray(u))   # stays in the input's namespace
    np.testing.assert_array_equal(_f64(got_u), ref_u)
    np.testing.assert_array_equal(_f64(got_v), ref_v)
    np.testing.assert_array_equal(_f64(svd_flip(xp.asarray(u))[0]), ref_u)
    assert svd_flip(xp.asarray(u))[1] is None


def test_svd_flip_breaks_ties_as_scikit_learn_and_keeps_a_zero_column(xp):
    u = np.array([[1.0, -2.0, 0.0], [-1.0, 2.0, 0.0], [0.5, 1.0, 0.0]])   # ties in columns 0 and 1; column 2 zero
    v = np.arange(12.0).reshape(3, 4)
    got_u, got_v = svd_flip(xp.asarray(u), xp.asarray(v))
    ref_u, ref_v = sklearn_svd_flip(u.copy(), v.copy())
    np.testing.assert_array_equal(_f64(got_u)[:, :2], ref_u[:, :2])   # the first of equal magnitudes decides
    np.testing.assert_array_equal(_f64(got_v)[:2], ref_v[:2])
    np.testing.assert_array_equal(_f64(got_u)[:, 2], 0.0)
    np.testing.assert_array_equal(_f64(got_v)[2], v[2])                 # kept (scikit-learn zeroes it)


def test_svd_flip_keeps_a_zero_column_and_its_row(xp):
    u = np.array([[0.0, -1.0], [0.0, 0.5]])
    v = np.array([[1.0, 2.0], [3.0, 4.0]])
    got_u, got_v = svd_flip(xp.asarray(u), xp.asarray(v))
    np.testing.assert_array_equal(_f64(got_u), [[0.0, 1.0], [0.0, -0.5]])
    np.testing.assert_array_equal(_f64(got_v), [[1.0, 2.0], [-3.0, -4.0]])   # row 0 kept, not zeroed
