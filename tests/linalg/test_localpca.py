"""LocalPCA math against an exact reference: Mueller's iteration written out with float64 dense SVDs."""

import math

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from _reference import rounding_factor, sine_angle, tol
from btfdist.linalg import block_pca
from btfdist.linalg._backend import to_numpy
from btfdist.linalg.localpca import (block_cluster_eigenspaces, check_cluster_sizes, check_options, cluster_bases,
                                     cluster_step, iterate, kmeans_model,
                                     equal_storage_rank, kmeans_plus_plus, local_pca, merge_cluster_spaces,
                                     project_clusters, reconstruct_clusters, seed_sample, stored_floats)
from btfdist.linalg.merge import tree_reduce

SIZES = (60, 80, 100)        # texels per cluster
SPREAD = (5.0, 2.0)          # singular values per texel of each cluster's own directions
NOISE = 0.01


def clustered(rng, m=40, sizes=SIZES, spread=SPREAD, noise=NOISE, separation=3.0):
    """Columns of M from len(sizes) affine subspaces (own mean and rank len(spread)) plus isotropic noise,
    shuffled; returns (M (m x n) float64, the true labels)."""
    columns, labels = [], []
    for j, s in enumerate(sizes):
        mean = separation * rng.standard_normal(m)
        basis, _ = np.linalg.qr(rng.standard_normal((m, len(spread))))
        coeff = rng.standard_normal((len(spread), s)) * np.asarray(spread)[:, None]
        columns.append(mean[:, None] + basis @ coeff + noise * rng.standard_normal((m, s)))
        labels += [j] * s
    order = rng.permutation(sum(sizes))
    return np.concatenate(columns, axis=1)[:, order], np.asarray(labels)[order]


def reference_local_pca(P, centres, c, iters=20):
    """Mueller et al.'s iteration on the rows of P, written independently: float64 dense SVD of each cluster's
    centred members, k-means (no components) first. Returns labels, per-cluster means, bases, spectra."""
    P = np.asarray(P, dtype=np.float64)
    C = centres.shape[0]
    means = np.asarray(centres, dtype=np.float64)
    bases = [np.zeros((P.shape[1], 0))] * C

    def assign():
        r = np.empty((P.shape[0], C))
        for j in range(C):
            d = P - means[j]
            d = d - (d @ bases[j]) @ bases[j].T
            r[:, j] = np.einsum("ij,ij->i", d, d)
        return np.argmin(r, axis=1)

    def refit(labels, width):
        out_means, out_bases, spectra = [], [], []
        for j in range(C):
            mine = P[labels == j]
            mu = mine.mean(axis=0)
            _, s, vt = np.linalg.svd(mine - mu, full_matrices=False)
            out_means.append(mu)
            out_bases.append(vt[:width].T * (s[:width] > 0))
            spectra.append(s)
        return np.array(out_means), out_bases, spectra

    labels = None
    for width in (0, c):
        for _ in range(iters):
            new = assign()
            changed = labels is None or bool((new != labels).any())
            labels = new
            means, bases, _ = refit(labels, width)
            if not changed:
                break
        if width == 0:
            means, bases, _ = refit(labels, c)
    means, bases, spectra = refit(labels, c)
    return labels, means, bases, spectra


def _basis_tolerance(spectrum, c, n):
    # Wedin: the computed c-dimensional subspace moves by (rounding) / gap; the rounding of an SVD of an
    # n-row matrix is eps * sqrt(n) * s_1.
    return tol(np.float64, rounding_factor(n, spectrum.size), spectrum[0] / (spectrum[c - 1] - spectrum[c]))


@pytest.mark.parametrize("n_blocks", [1, 2, 3, 7])
def test_direct_local_pca_matches_the_dense_reference(xp, rng, n_blocks):
    M, truth = clustered(rng)
    C, c = len(SIZES), len(SPREAD)
    P = xp.asarray(M.T)
    fit = local_pca(P, C, c, n_blocks=n_blocks, seed=3)
    centres = to_numpy(kmeans_plus_plus(P[xp.asarray(seed_sample(P.shape[0], 3))], C, 3))
    labels, means, bases, spectra = reference_local_pca(M.T, centres, c)
    np.testing.assert_array_equal(to_numpy(fit.labels), labels)
    assert adjusted_rand_score(truth, labels) == 1.0
    assert fit.converged
    np.testing.assert_array_equal(fit.counts, np.bincount(labels))
    for j in range(C):
        n_j = int((labels == j).sum())
        np.testing.assert_allclose(to_numpy(fit.model.means[j]), means[j],
                                   atol=tol(np.float64, rounding_factor(n_j, M.shape[0]), np.abs(M).max()))
        assert sine_angle(bases[j], to_numpy(fit.model.bases[j])) <= _basis_tolerance(spectra[j], c, n_j)


def test_clustering_the_coordinates_equals_clustering_the_data(xp, rng):
    # With U spanning the centred data, the coordinates w = U^T (M - mean) are an isometric image of the
    # columns: the same k-means++ draws, the same assignments, the same local subspaces (mapped by U).
    M, truth = clustered(rng)
    C, c = len(SIZES), len(SPREAD)
    k = C * (len(SPREAD) + 1)            # rank of the centred data without noise is at most C (rank + 1)
    res = block_pca(xp.asarray(M), M.shape[0], n_blocks=1)     # every direction: an exact isometry
    X = res.V * res.S
    fit = local_pca(X, C, c, seed=5)
    centres = to_numpy(kmeans_plus_plus(xp.asarray(M.T)[xp.asarray(seed_sample(M.shape[1], 5))], C, 5))
    labels, _, bases, spectra = reference_local_pca(M.T, centres, c)
    np.testing.assert_array_equal(to_numpy(fit.labels), labels)
    U = to_numpy(res.U).astype(np.float64)
    for j in range(C):
        n_j = int((labels == j).sum())
        assert sine_angle(bases[j], U @ to_numpy(fit.model.bases[j])) <= 10 * _basis_tolerance(spectra[j], c, n_j)
    # Truncated to the k leading components (all the structure, not the noise) the clusters stay the masks.
    res_k = block_pca(xp.asarray(M), k, n_blocks=3)
    fit_k = local_pca(res_k.V * res_k.S, C, c, seed=5)
    assert adjusted_rand_score(truth, to_numpy(fit_k.labels)) == 1.0


def test_local_pca_is_deterministic_for_a_seed(xp, rng):
    M, _ = clustered(rng, sizes=(40, 50, 30, 60), separation=1.0)
    P = xp.asarray(M.T)
    a = local_pca(P, 6, 1, seed=11, n_blocks=3)
    b = local_pca(P, 6, 1, seed=11, n_blocks=3)
    np.testing.assert_array_equal(to_numpy(a.labels), to_numpy(b.labels))
    np.testing.assert_array_equal(to_numpy(a.model.bases), to_numpy(b.model.bases))


def test_kmeans_plus_plus_draws_distinct_points_reproducibly(rng):
    X = rng.standard_normal((500, 4))
    centres = kmeans_plus_plus(X, 8, seed=2)
    rows = [int(np.flatnonzero((X == c_).all(axis=1))[0]) for c_ in centres]
    assert len(set(rows)) == 8                                   # data points, all different
    np.testing.assert_array_equal(centres, kmeans_plus_plus(X, 8, seed=2))
    # Points that coincide: once every point is a centre, the draws repeat the last one.
    same = np.repeat(X[:2], 5, axis=0)
    assert len({tuple(c_) for c_ in kmeans_plus_plus(same, 4, seed=0)}) == 2


def test_an_empty_cluster_is_moved_to_the_worst_reconstructed_point(rng):
    # Two centres on one spot: ties go to the lower index, so cluster 1 starts empty. It must be moved to the
    # point worst reconstructed (one of the far group's), and the rounds then split that group.
    X = np.concatenate([rng.normal(0, 0.01, (50, 3)), rng.normal(5, 0.3, (60, 3))])
    model = kmeans_model(np.array([[0.0, 0, 0], [0.0, 0, 0], [5.0, 5, 5]]))

    def round_(model, labels):
        step = cluster_step(X, model, labels)
        return step.labels, step.changed, step.spaces, step.candidates

    labels, final, counts, rounds, _ = iterate(round_, model, 1, 20)
    assert counts.min() > 0 and counts[0] == 50 and counts.sum() == 110
    assert set(labels[50:].tolist()) == {1, 2}
    # An outlier ends as a cluster of its own, which cannot hold one component about its mean.
    Y = np.concatenate([X, [[40.0, 40.0, 40.0]]])
    fit = local_pca(Y, 3, 1, seed=0)
    assert sorted(fit.counts.tolist())[0] == 1
    with pytest.raises(ValueError, match=r"cluster_k=1 is larger than cluster \d can hold: it has 1 texel"):
        check_cluster_sizes(fit.counts, 1)


@pytest.mark.parametrize("args, message", [
    ((0, 2, 100, 10), "clusters must be at least 1, got 0"),
    ((3, 0, 100, 10), "cluster_k must be at least 1, got 0"),
    ((101, 1, 100, 10), "clusters=101 is more than the 100 texels"),
    ((3, 11, 100, 10), "cluster_k=11 is larger than the 10 rows"),
    ((30, 4, 100, 10), "cluster_k=4 is larger than a cluster can hold"),
    ((2.5, 1, 100, 10), "clusters must be an integer"),
])
def test_bad_options_are_one_line_errors(args, message):
    with pytest.raises((ValueError, TypeError), match=message) as err:
        check_options(*args)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="cluster_k=8 must be less than k=8"):
        check_options(2, 8, 100, 50, coordinates=8)


@pytest.mark.parametrize("n_blocks", [1, 3])
def test_per_cluster_factors_match_dense_svd(xp, rng, n_blocks):
    # The final stage on M: EM-PCA per cluster and block, merged over blocks, against the cluster's dense SVD.
    M, labels = clustered(rng)
    C, c = len(SIZES), len(SPREAD)
    Md, lab = xp.asarray(M), xp.asarray(labels)
    edges = [round(i * M.shape[1] / n_blocks) for i in range(n_blocks + 1)]
    per_block = [block_cluster_eigenspaces(Md[:, a:b], lab[a:b], C, 2 * c, iters=15, block_index=i)
                 for i, (a, b) in enumerate(zip(edges[:-1], edges[1:]))]
    means, bases, S = cluster_bases(tree_reduce(per_block, merge_cluster_spaces), c)
    for j in range(C):
        mine = M[:, labels == j]
        mu = mine.mean(axis=1)
        u, s, _ = np.linalg.svd(mine - mu[:, None], full_matrices=False)
        # Each block hands 2c components to the merges: dropping block i's tail perturbs the union's scatter
        # by at most t_i^2 (its first dropped singular value, squared), so by Davis-Kahan the subspace moves
        # by at most sum_i t_i^2 / (s_c^2 - s_(c+1)^2); the EM-PCA error, (s_(2c+1)/s_c)^(2 iters), and
        # rounding come on top.
        tails = []
        for a, b in zip(edges[:-1], edges[1:]):
            part = M[:, a:b][:, labels[a:b] == j]
            sv = np.linalg.svd(part - part.mean(axis=1, keepdims=True), compute_uv=False)
            tails.append(sv[2 * c] if sv.size > 2 * c else 0.0)
        bound = sum(t**2 for t in tails) / (s[c - 1] ** 2 - s[c] ** 2) + _basis_tolerance(s, c, mine.shape[1])
        assert sine_angle(u[:, :c], to_numpy(bases[j])) <= bound
        # Singular values: the dropped tails move them by at most sum_i t_i^2 / s (Weyl on the scatter).
        np.testing.assert_allclose(to_numpy(S[j]), s[:c], rtol=tol(np.float64, rounding_factor(*mine.shape), 10)
                                   + sum(t**2 for t in tails) / s[c - 1] ** 2)
        np.testing.assert_allclose(to_numpy(means[j]), mu, atol=tol(np.float64, rounding_factor(*mine.shape),
                                                                    np.abs(M).max()))
    W = project_clusters(Md, lab, means, bases)
    approx = to_numpy(reconstruct_clusters(lab, means, bases, W))
    B, mu = to_numpy(bases), to_numpy(means)
    expected = np.empty_like(M)
    for j in range(C):
        sel = labels == j
        expected[:, sel] = mu[j][:, None] + B[j] @ (B[j].T @ (M[:, sel] - mu[j][:, None]))
    np.testing.assert_allclose(approx, expected, atol=tol(np.float64, rounding_factor(*M.shape), np.abs(M).max()))
    # What is left is the noise only: per column, about NOISE * sqrt(m - c).
    rmse = np.sqrt(((approx - M) ** 2).mean(axis=0)).mean()
    assert rmse <= 1.2 * NOISE * math.sqrt((M.shape[0] - c) / M.shape[0])


def test_stored_floats_and_equal_storage_rank():
    m, n, C, c = 363, 256, 3, 2
    floats = stored_floats(m, n, C, c)
    assert floats == C * m * (c + 1) + n * (c + 1)
    k = equal_storage_rank(m, n, C, c)
    assert m + k * (m + n + 1) <= floats < m + (k + 1) * (m + n + 1)


def test_examples_in_the_docstrings_hold():
    import doctest

    import btfdist.linalg.localpca

    result = doctest.testmod(btfdist.linalg.localpca)
    assert result.attempted >= 4 and result.failed == 0


@pytest.mark.parametrize("stored", [None, np.float32])
def test_project_and_measure_in_slabs_matches_the_whole_block(xp, rng, monkeypatch, stored):
    # Pass 4 measures a slab of columns at a time; with slabs of 7 columns (many per cluster) it must give the
    # weights and the error terms of the whole-block formulas, for the factors rounded to the stored dtype.
    import btfdist.linalg.localpca as lp
    from btfdist.linalg import error_terms

    monkeypatch.setattr(lp, "SLAB", 7)
    M, labels = clustered(rng)
    C, c = len(SIZES), len(SPREAD)
    Md, lab = xp.asarray(M), xp.asarray(labels)
    spaces = block_cluster_eigenspaces(Md, lab, C, 2 * c, iters=15)
    means, bases, _ = cluster_bases(spaces, c)
    W, terms = lp.project_and_measure_clusters(Md, lab, means, bases, xp.asarray(M.mean(axis=1)), stored)
    # The same products on fewer columns: equal to rounding (BLAS may block them differently).
    np.testing.assert_allclose(to_numpy(W), to_numpy(project_clusters(Md, lab, means, bases)), rtol=0,
                               atol=tol(np.float64, rounding_factor(*M.shape), np.abs(M).max()))
    rounded = [a if stored is None else a.astype(stored).astype(np.float64) for a in (means, bases, W)]
    expected = error_terms(Md, reconstruct_clusters(lab, *rounded), xp.asarray(M.mean(axis=1)))
    scale = tol(np.float64, rounding_factor(*M.shape))
    for field in ("sum_column_rmse", "residual_sq", "data_sq", "centred_sq"):
        assert getattr(terms, field) == pytest.approx(getattr(expected, field), rel=scale), field
    assert (terms.n_columns, terms.n_rows, terms.peak) == (expected.n_columns, expected.n_rows, expected.peak)
