"""The stopping rule's check from c x c matrices (issue 22): ``ritz_sine`` equals the subspace sine computed
from the m x w bases, and EM-PCA stops at the same iteration as with the old m-sized check."""

import numpy as np
import pytest

from _reference import matrix_with_spectrum, random_orthonormal
from btfdist.linalg import block_eigenspace, subspace_sine
from btfdist.linalg.empca import orthonormal_basis, random_start, ritz_sine


@pytest.mark.parametrize("m, c, w, angle_scale", [
    (200, 12, 8, 1.0),     # unrelated subspaces: sines near 1
    (200, 12, 8, 1e-2),    # nearby subspaces: a tolerance's range
    (500, 30, 20, 1e-5),   # tiny angles: ritz_sine resolves down to ~sqrt(eps) of the cosine
    (50, 10, 10, 0.3),     # the whole bases compared (w = c)
])
def test_ritz_sine_equals_the_sine_of_the_bases(rng, m, c, w, angle_scale):
    q0 = random_orthonormal(rng, m, c)
    q1 = np.linalg.qr(q0 + angle_scale * rng.standard_normal((m, c)))[0]
    a = random_orthonormal(rng, c, w)
    b = random_orthonormal(rng, c, w)
    b = np.linalg.qr(a + angle_scale * rng.standard_normal((c, w)))[0] if angle_scale < 1 else b
    exact = subspace_sine(q0 @ a, q1 @ b)
    cheap = ritz_sine(a, q0.T @ q1, b)
    # sqrt((1 - cos)(1 + cos)) loses absolute accuracy only near sin = 0: about sqrt(c * eps) there.
    assert abs(cheap - exact) <= 1e-12 + np.sqrt(c * np.finfo(float).eps) * 4


def _old_rule_iterations(block, k, iters, tol, oversample, seed=0, index=0):
    """The stopping rule as it was (Ritz bases of m x k formed, subspace_sine): iterations used."""
    a = block - block.mean(axis=1, keepdims=True)
    c = k + oversample
    q = orthonormal_basis(random_start(a.shape[0], c, seed, index, np))
    previous, used = None, 0
    while True:
        x = q.T @ a
        if used == iters:
            break
        qx, r = np.linalg.qr(x.T)
        ur, _, _ = np.linalg.svd(r.T)
        ritz = q @ ur[:, :k]
        if previous is not None and subspace_sine(previous, ritz) <= tol:
            break
        previous = ritz
        q = orthonormal_basis(a @ qx)
        used += 1
    return used


@pytest.mark.parametrize("gap, tol", [(1.5, 1e-3), (1.1, 1e-3), (1.5, 1e-6), (1.02, 1e-2)])
def test_stops_where_the_m_sized_check_stopped(rng, gap, tol):
    k, p, m, n = 6, 4, 120, 400
    spectrum = np.concatenate([np.geomspace(100, 100 / gap ** (k - 1), k), np.geomspace(100 / gap ** k, 1e-2, 40)])
    M, *_ = matrix_with_spectrum(rng, m, n, spectrum, mean=rng.uniform(1, 2, m))
    space = block_eigenspace(M, k, 40, 0, 0, oversample=p, tol=tol, solver="em")
    assert space.iterations == (_old_rule_iterations(M, k, 40, tol, p),)
    assert 1 <= space.iterations[0] < 40
