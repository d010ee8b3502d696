"""BlockPCA against scikit-learn's own estimator checks and its exact PCA."""

import numpy as np
import pytest
from sklearn.decomposition import PCA
from sklearn.utils.estimator_checks import check_estimator

from _reference import matrix_with_spectrum, rounding_factor, tol
from btfdist.estimator import BlockPCA


def test_check_estimator_passes_in_full():
    # No expected failures: every check of scikit-learn's suite must pass.
    failures = [c for c in check_estimator(BlockPCA(), on_fail=None) if c["status"] == "failed"]
    assert not failures, "\n".join(f"{c['check_name']}: {c['exception']}" for c in failures)


@pytest.mark.parametrize("n_blocks", [1, 4])
def test_matches_exact_pca(rng, n_blocks):
    # Samples are columns of M, so X = M^T; exact rank 5 < n_components, so the block method is exact.
    M, *_ = matrix_with_spectrum(rng, 30, 400, np.logspace(1, 0, 5), mean=rng.uniform(0, 3, 30))
    X = M.T
    ours = BlockPCA(n_components=5, n_blocks=n_blocks, random_state=0).fit(X)
    ref = PCA(n_components=5, svd_solver="full").fit(X)
    atol = tol(np.float64, rounding_factor(400, 30), 10)
    signs = np.sign((ours.components_ * ref.components_).sum(axis=1))
    np.testing.assert_allclose(ours.components_ * signs[:, None], ref.components_, atol=atol / 1.0)
    np.testing.assert_allclose(ours.singular_values_, ref.singular_values_, rtol=0, atol=atol)
    np.testing.assert_allclose(ours.explained_variance_, ref.explained_variance_, rtol=atol)
    np.testing.assert_allclose(ours.explained_variance_ratio_, ref.explained_variance_ratio_, rtol=atol)
    np.testing.assert_allclose(ours.mean_, ref.mean_, rtol=atol)
    Z = ours.transform(X)
    np.testing.assert_allclose(Z * signs, ref.transform(X), atol=atol * 10)
    np.testing.assert_allclose(ours.inverse_transform(Z), X, atol=atol * 10)
    np.testing.assert_allclose(ours.fit_transform(X), Z, atol=atol * 10)
    assert ours.get_feature_names_out().tolist() == [f"blockpca{i}" for i in range(5)]


def test_float32_is_preserved(rng):
    X = rng.standard_normal((200, 12)).astype(np.float32)
    est = BlockPCA(n_components=3, random_state=1).fit(X)
    assert est.components_.dtype == np.float32 and est.transform(X).dtype == np.float32


def test_too_many_components_is_a_clear_error(rng):
    with pytest.raises(ValueError, match="n_components=9 must be between 1 and"):
        BlockPCA(n_components=9).fit(rng.standard_normal((20, 8)))
