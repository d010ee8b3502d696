"""merge() against the dense SVD of the union; the tree against the sequential order."""

import numpy as np
import pytest

from _reference import dense_pca, matrix_with_spectrum, orthonormality_error, rounding_factor, sine_angle, tol
from btfdist.linalg import Eigenspace, block_eigenspace, merge, merge_all, tree_reduce
from btfdist.linalg._backend import to_numpy


def exact_eigenspace(xp, M):
    """Eigenspace from a dense float64 SVD (no EM), to test merge() alone."""
    mean, U, S, _ = dense_pca(M)
    energy = ((M - mean[:, None]) ** 2).sum()
    return Eigenspace(n=M.shape[1], mean=xp.asarray(mean), U=xp.asarray(U), S=xp.asarray(S),
                      energy=xp.asarray(energy))


def test_merge_of_blocks_with_very_different_means_is_the_union(xp, rng):
    # Two full-rank blocks with means 1e3 apart: the merge must carry the mean-correction direction.
    m = 40
    A = rng.standard_normal((m, 25)) + 1000.0 * rng.standard_normal((m, 1))
    B = rng.standard_normal((m, 31)) - 1000.0 * rng.standard_normal((m, 1))
    merged = merge(exact_eigenspace(xp, A), exact_eigenspace(xp, B))
    both = np.hstack([A, B])
    mean, U, S, _ = dense_pca(both)
    np.testing.assert_allclose(to_numpy(merged.mean), mean, rtol=0, atol=tol(np.float64, 16, 1000))
    atol = tol(np.float64, rounding_factor(m, 56), S[0])
    np.testing.assert_allclose(to_numpy(merged.S)[: S.size], S, rtol=0, atol=atol)
    np.testing.assert_allclose(float(merged.energy), (S**2).sum(), rtol=tol(np.float64, rounding_factor(m, 56)))
    assert merged.n == 56
    # Every direction with a gap to the next one is determined (Wedin): check the leading 10.
    gap = S[9] - S[10]
    assert sine_angle(to_numpy(merged.U)[:, :10], U[:, :10]) <= tol(np.float64, rounding_factor(m, 56),
                                                                        S[0] / gap)
    assert orthonormality_error(merged.U) <= tol(np.float64, rounding_factor(m, 56))


def test_merging_the_same_subspace_keeps_u_orthonormal(xp, rng):
    # U_b lies in span(U_a): H is pure rounding and must be dropped, not normalized into garbage.
    m, r = 60, 5
    M, _, _, _, _ = matrix_with_spectrum(rng, m, 200, np.linspace(3, 1, r), mean=np.ones(m))
    a = block_eigenspace(xp.asarray(M[:, :100]), r, oversample=0)
    b = block_eigenspace(xp.asarray(M[:, 100:]), r, oversample=0)
    merged = merge(a, b)
    assert orthonormality_error(merged.U) <= tol(np.float64, rounding_factor(m, 2 * r))
    _, Uref, Sref, _ = dense_pca(M)
    np.testing.assert_allclose(to_numpy(merged.S)[:r], Sref[:r], rtol=tol(np.float64, rounding_factor(m, 200), 10))


def test_keep_truncates(xp, rng):
    a = exact_eigenspace(xp, rng.standard_normal((30, 12)))
    b = exact_eigenspace(xp, rng.standard_normal((30, 9)))
    out = merge(a, b, keep=7)
    assert out.U.shape == (30, 7) and out.S.shape == (7,)
    full = merge(a, b)
    np.testing.assert_allclose(to_numpy(out.S), to_numpy(full.S)[:7], rtol=tol(np.float64, 100))


@pytest.mark.parametrize("n_items, split_every, expected", [
    (1, 2, "a"),
    (2, 2, "(ab)"),
    (3, 2, "((ab)c)"),              # the odd item passes up unchanged and joins at the next level
    (7, 2, "(((ab)(cd))((ef)g))"),
    (7, 3, "((abc)(def)g)"),
    (4, 4, "(abcd)"),
])
def test_tree_shape(n_items, split_every, expected):
    items = list("abcdefg"[:n_items])
    assert tree_reduce(items, lambda group: "(" + "".join(group) + ")", split_every) == expected


def test_tree_rejects_bad_split():
    with pytest.raises(ValueError, match="split_every"):
        tree_reduce(["a", "b"], "".join, 1)


@pytest.mark.parametrize("n_blocks", [1, 2, 3, 7])
def test_tree_equals_sequential(xp, rng, n_blocks):
    # Exactly rank 6 <= keep: every truncation is exact, so any order gives the dense answer.
    m, n, k = 50, 7 * 40, 6
    M, _, _, _, _ = matrix_with_spectrum(rng, m, n, np.logspace(1, -1, k), mean=rng.uniform(0, 9, m))
    edges = np.linspace(0, n, n_blocks + 1).astype(int)
    spaces = [block_eigenspace(xp.asarray(M[:, a:b]), k, block_index=i, oversample=0)
              for i, (a, b) in enumerate(zip(edges[:-1], edges[1:]))]
    tree = tree_reduce(spaces, lambda g: merge_all(g, keep=2 * k))
    seq = merge_all(spaces, keep=2 * k)
    _, Uref, Sref, _ = dense_pca(M)
    bound = tol(np.float64, rounding_factor(m, n), Sref[0])
    for out in (tree, seq):
        np.testing.assert_allclose(to_numpy(out.S)[:k], Sref[:k], rtol=0, atol=bound)
        np.testing.assert_allclose(to_numpy(out.mean), M.mean(axis=1), rtol=tol(np.float64, 16))
    np.testing.assert_allclose(to_numpy(tree.S)[:k], to_numpy(seq.S)[:k], rtol=0, atol=bound)
    assert sine_angle(to_numpy(tree.U)[:, :k], to_numpy(seq.U)[:, :k]) <= bound / Sref[k - 1]


def test_merges_when_the_merged_space_spans_every_row(xp):
    # keep = 2k = m: after a few merges U_a is all of R^m, so nothing in H is new. Keeping a rounding
    # direction would make [U_a Q] m x (m + 1) and U lose orthonormality (found by hypothesis).
    from btfdist.linalg import block_pca

    rng = np.random.default_rng(0)
    spectrum = np.sort(rng.uniform(0.5, 3.0, 2))[::-1]
    M, *_ = matrix_with_spectrum(rng, 6, 88, spectrum, mean=rng.uniform(-2, 2, 6))
    result = block_pca(xp.asarray(M), 3, n_blocks=43)
    assert orthonormality_error(result.U) <= tol(np.float64, rounding_factor(6, 3))
