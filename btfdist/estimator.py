"""BlockPCA: the block method behind the scikit-learn transformer API."""

from __future__ import annotations

import numbers

import numpy as np
from sklearn.base import BaseEstimator, ClassNamePrefixFeaturesOutMixin, TransformerMixin
from sklearn.utils import check_random_state
from sklearn.utils._param_validation import Interval, StrOptions
from sklearn.utils.validation import check_array, check_is_fitted, validate_data

from .config import OPTIONS
from .linalg import block_pca, defaults


def _compress(name: str):
    return OPTIONS["compress"][name.replace("_", "-")]


def _constraints(name: str) -> list:
    """scikit-learn's parameter constraints for a key of the ``compress`` options (the one table)."""
    option = _compress(name)
    if option.choices:
        allowed = [StrOptions(set(option.choices))]
    else:
        ends = (not option.exclusive, option.maximum is not None and not option.maximum_exclusive)
        closed = {(True, True): "both", (True, False): "left", (False, True): "right", (False, False): "neither"}
        kind = numbers.Integral if option.kind is int else numbers.Real
        allowed = [Interval(kind, option.minimum, option.maximum, closed=closed[ends])]
    return allowed + ([None] if option.nullable else [])


class BlockPCA(ClassNamePrefixFeaturesOutMixin, TransformerMixin, BaseEstimator):
    """Truncated PCA by block EM-PCA and eigenspace merging (Ruiters, Rump, Klein 2009).

    The samples (rows of ``X``) are cut into blocks; each block's eigenspace is computed about its own mean by
    EM-PCA, the eigenspaces are merged by a tree, and a second pass projects the data on the result. ``X`` is
    the transpose of btfdist's BTF matrix M: rows are texels, columns are (view, light, channel).

    Parameters
    ----------
    n_components : int, default=None
        Number of components; None keeps ``min(n_samples, n_features)``.
    iters : int, default=3
        Most subspace iterations per block, at least 1 (0 would leave each block's random start as its basis).
    tol : float or None, default=None
        Stop a block's iterations once its leading subspace moves by less (sine of the largest principal angle
        between successive iterates); None or 0 runs every iteration.
    oversample : int, default=20
        Extra columns per block: blocks hand ``n_components + oversample`` components to the merges.
    solver : {"em", "randomized", "exact"}, default="randomized"
        Per-block solver (:func:`btfdist.linalg.block_eigenspace`).
    v : {"projection", "one-pass"}, default="projection"
        Scores for the fitted samples by a second pass, or in one pass from each block's kept coordinates
        (only ``fit_transform`` uses them; ``components_`` are the same either way).
    dtype : {None, "float32", "float64"}, default=None
        Compute dtype of the large products (None: that of ``X``).
    n_blocks : int, default=None
        Number of sample blocks (None: blocks of ``block_size`` samples).
    block_size : int, default=None
        Samples per block (None: btfdist's default width).
    keep : int, default=None
        Components kept by each merge (None: ``max(2 * n_components, n_components + oversample)``).
    merge : {"tree", "sequential"}, default="tree"
        Merge order.
    split_every : int, default=2
        Children per node of the merge tree.
    random_state : int, RandomState instance or None, default=None
        Seeds the EM-PCA starts (each block's start is drawn from this seed and the block index).

    Attributes
    ----------
    components_ : ndarray of shape (n_components, n_features)
        Principal axes (rows orthonormal), sorted by decreasing singular value.
    singular_values_ : ndarray of shape (n_components,)
    mean_ : ndarray of shape (n_features,)
    explained_variance_ : ndarray of shape (n_components,)
        ``singular_values_**2 / (n_samples - 1)``.
    explained_variance_ratio_ : ndarray of shape (n_components,)
        Share of the total variance, which the merges carry exactly (no extra pass).
    n_components_ : int
    n_iter_ : ndarray of shape (n_blocks,)
        Iterations each block ran (the stopping rule may end a block before ``iters``; 0 for an exact SVD).
    n_samples_ : int
    n_features_in_ : int
    feature_names_in_ : ndarray of shape (``n_features_in_``,)
        Only when ``X`` has string column names.
    """

    _parameter_constraints: dict = {
        "n_components": [Interval(numbers.Integral, 1, None, closed="left"), None],
        **{name: _constraints(name) for name in ("iters", "tol", "oversample", "solver", "v", "dtype", "keep",
                                                 "merge", "split_every")},
        "dtype": [StrOptions(set(_compress("dtype").choices)), None],   # None: the data's dtype
        "n_blocks": [Interval(numbers.Integral, 1, None, closed="left"), None],
        "block_size": [Interval(numbers.Integral, 1, None, closed="left"), None],
        "random_state": ["random_state"],
    }

    def __init__(self, n_components=None, *, iters=defaults.ITERS, tol=defaults.TOL, oversample=defaults.OVERSAMPLE,
                 solver=defaults.SOLVER, v=defaults.V, dtype=None, n_blocks=None, block_size=None, keep=None,
                 merge=defaults.MERGE, split_every=defaults.SPLIT_EVERY, random_state=None):
        self.n_components = n_components
        self.iters = iters
        self.tol = tol
        self.oversample = oversample
        self.solver = solver
        self.v = v
        self.dtype = dtype
        self.n_blocks = n_blocks
        self.block_size = block_size
        self.keep = keep
        self.merge = merge
        self.split_every = split_every
        self.random_state = random_state

    def fit(self, X, y=None):
        """Fit the model on ``X`` of shape (n_samples, n_features).

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Training data, float32 or float64 (other dtypes are converted to float64).
        y : None
            Ignored.

        Returns
        -------
        BlockPCA
            The fitted estimator.

        Raises
        ------
        ValueError
            If ``n_components`` exceeds ``min(n_samples, n_features)`` or a parameter is invalid.
        """
        self._fit(X)
        return self

    def fit_transform(self, X, y=None):
        """Fit on ``X`` and return its scores, ``V S`` of the block method (no second product with X).

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Training data.
        y : None
            Ignored.

        Returns
        -------
        ndarray of shape (n_samples, n_components)
            ``(X - mean_) @ components_.T`` as the fit computed it (from each block's kept coordinates with
            ``v="one-pass"``).
        """
        result = self._fit(X)
        return np.ascontiguousarray((result.V * result.S[None, :]).astype(self.components_.dtype))

    def _fit(self, X):
        self._validate_params()
        X = validate_data(self, X, dtype=[np.float64, np.float32], ensure_min_samples=1)
        n_samples, n_features = X.shape
        k = min(n_samples, n_features) if self.n_components is None else self.n_components
        if k > min(n_samples, n_features):
            raise ValueError(f"n_components={k} must be between 1 and min(n_samples, n_features)="
                             f"{min(n_samples, n_features)}")
        seed = int(check_random_state(self.random_state).randint(np.iinfo(np.int32).max))
        n_blocks = None if self.n_blocks is None else min(self.n_blocks, n_samples)
        result = block_pca(X.T, k, n_blocks=n_blocks, block_cols=self.block_size, iters=self.iters, tol=self.tol,
                           oversample=self.oversample, solver=self.solver, v=self.v, dtype=self.dtype,
                           keep=self.keep, merge=self.merge, split_every=self.split_every, seed=seed)
        self.components_ = np.ascontiguousarray(result.U.T)
        self.singular_values_ = result.S
        self.mean_ = result.mean
        ddof = max(n_samples - 1, 1)
        self.explained_variance_ = (result.S.astype(np.float64) ** 2 / ddof).astype(X.dtype)
        total = result.energy / ddof
        ratio = self.explained_variance_.astype(np.float64) / total if total > 0 else np.zeros(k)
        self.explained_variance_ratio_ = ratio.astype(X.dtype)
        self.n_components_ = k
        self.n_iter_ = np.asarray(result.iterations, dtype=np.int64)
        self.n_samples_ = n_samples
        return result

    def transform(self, X):
        """Project ``X`` on the components: ``(X - mean_) @ components_.T``.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Data with the features the model was fitted on.

        Returns
        -------
        numpy.ndarray of shape (n_samples, ``n_components_``)
            The component scores.
        """
        check_is_fitted(self)
        X = validate_data(self, X, dtype=[np.float64, np.float32], reset=False)
        return (X - self.mean_) @ self.components_.T

    def inverse_transform(self, X):
        """Map component scores back to feature space: ``X @ components_ + mean_``.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_components)
            Component scores, e.g. from :meth:`transform`.

        Returns
        -------
        numpy.ndarray of shape (n_samples, n_features)
            The reconstruction.

        Raises
        ------
        ValueError
            If ``X`` does not have ``n_components_`` columns.
        """
        check_is_fitted(self)
        X = check_array(X, dtype=[np.float64, np.float32])
        if X.shape[1] != self.n_components_:
            raise ValueError(f"X has {X.shape[1]} columns; this BlockPCA has {self.n_components_} components")
        return X @ self.components_ + self.mean_

    @property
    def _n_features_out(self):
        return self.components_.shape[0]

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.transformer_tags.preserves_dtype = ["float64", "float32"]
        return tags
