"""Errors of every prefix of a factorization, and the smallest rank that meets a target.

A compressed BTF ``mean + U diag(S) V^T`` with k components can be cut to any prefix k' <= k (a renderer may
load only the first k' components). These functions give the error of every prefix exactly, block by block
(arrays in, arrays out: NumPy or CuPy), and choose a rank from a spectrum.
"""

from __future__ import annotations

import math

import numpy as np

from ._backend import namespace

__all__ = ["prefix_column_residuals", "prefix_column_residuals_projected", "prefix_sum_rmse",
           "estimate_rank", "pick_rank", "frobenius_prefix"]


def prefix_column_residuals(residual, U, W):
    """Squared residual of every column for every prefix k' = 0..k of ``U W`` (exact, any U).

    Parameters
    ----------
    residual : array of shape (m, s)
        ``block - mean - U W``: the residual of the full k-component reconstruction.
    U : array of shape (m, k)
        Left factor (orthonormal for a btfdist output; not assumed).
    W : array of shape (k, s)
        ``diag(S) V^T`` for the block's columns.

    Returns
    -------
    array of shape (k + 1, s), float64
        Row k' holds ``||block_j - mean - U[:, :k'] W[:k', j]||^2``; row k is the column norms of ``residual``.

    Notes
    -----
    Dropping components i > k' adds ``U_t W_t`` (t: the tail) to the residual r, so
    ``||r'||^2 = ||r||^2 + 2 (U_t^T r) . W_t + W_t^T (U_t^T U_t) W_t``. With ``G = U^T r`` and ``C = U^T U``
    both tail sums are accumulated from the last component down: removing component i adds
    ``2 G_i W_i + C_ii W_i^2 + 2 W_i sum_{l > i} C_il W_l``. Costs one m x k x s product (G) and one
    k x k x s product, against the m x k x s product of the reconstruction itself.
    """
    xp = namespace(residual, U, W)
    r = residual.astype(xp.float64)
    u = U.astype(xp.float64)
    w = W.astype(xp.float64)
    k = u.shape[1]
    G = u.T @ r                                    # (k, s)
    C = u.T @ u                                    # (k, k)
    upper = xp.triu(C, 1) @ w                      # (k, s): sum_{l > i} C_il W_l
    added = 2.0 * G * w + xp.diag(C)[:, None] * w * w + 2.0 * w * upper   # (k, s), component i's term
    base = xp.sum(r * r, axis=0)                   # (s,)
    # Row k' = base + sum_{i >= k'} added_i: a reversed cumulative sum, with row k = base.
    tail = xp.cumsum(added[::-1], axis=0)[::-1]    # tail[i] = sum_{l >= i} added_l
    out = xp.empty((k + 1, r.shape[1]), dtype=xp.float64)
    out[:k] = base[None, :] + tail
    out[k] = base
    return xp.maximum(out, 0.0)                    # rounding may dip a zero residual below 0


def prefix_column_residuals_projected(residual_sq, W):
    """:func:`prefix_column_residuals` when the residual is orthogonal to an orthonormal U (V by projection).

    Parameters
    ----------
    residual_sq : array of shape (s,)
        Squared residual of each column at k components.
    W : array of shape (k, s)
        ``diag(S) V^T`` of the block's columns in the final basis.

    Returns
    -------
    array of shape (k + 1, s), float64
        ``residual_sq + sum_{i >= k'} W_i^2`` (Pythagoras: U orthonormal and the residual orthogonal to it).
    """
    xp = namespace(residual_sq, W)
    w2 = xp.square(W.astype(xp.float64))
    k = w2.shape[0]
    base = residual_sq.astype(xp.float64)
    out = xp.empty((k + 1, base.shape[0]), dtype=xp.float64)
    out[:k] = base[None, :] + xp.cumsum(w2[::-1], axis=0)[::-1]
    out[k] = base
    return out


def prefix_sum_rmse(prefix_sq, n_rows: int) -> np.ndarray:
    """Per prefix, ``sum_j sqrt(prefix_sq[k', j] / m)``: the block's share of the ABRDF RMSE times n.

    Parameters
    ----------
    prefix_sq : array of shape (k + 1, s)
        Squared residuals per prefix and column (NumPy or CuPy).
    n_rows : int
        m.

    Returns
    -------
    numpy.ndarray of shape (k + 1,), float64
        Summed on the array's device, returned on the host (small).
    """
    xp = namespace(prefix_sq)
    total = xp.sum(xp.sqrt(prefix_sq / float(n_rows)), axis=1)
    return np.asarray(total.get() if hasattr(total, "get") else total, dtype=np.float64)


def frobenius_prefix(residual_sq: float, S) -> np.ndarray:
    """``||M - M_k'||_F^2`` for k' = 0..k: the residual at k plus the trailing ``S_j^2`` (exact when U is
    orthonormal and V comes from the projection).

    Parameters
    ----------
    residual_sq : float
        ``||M - M_k||_F^2``.
    S : array of shape (k,)
        The singular values.

    Returns
    -------
    numpy.ndarray of shape (k + 1,)

    Examples
    --------
    >>> frobenius_prefix(1.0, [2.0, 1.0]).tolist()
    [6.0, 2.0, 1.0]
    """
    s2 = np.square(np.asarray(S, dtype=np.float64))
    tail = np.concatenate([np.cumsum(s2[::-1])[::-1], [0.0]])
    return float(residual_sq) + tail


def estimate_rank(S, energy: float, n_rows: int, n_columns: int, *, target_rmse: float | None = None,
                  energy_fraction: float | None = None) -> int | None:
    """The smallest rank whose error, estimated from a spectrum, meets a target; None if none of ``S`` does.

    Parameters
    ----------
    S : array of shape (c,)
        Leading singular values of the centred data (e.g. pass 1's merged eigenspace), descending.
    energy : float
        ``||M - mean||_F^2``, the centred data's total energy (pass 1 tracks it exactly).
    n_rows, n_columns : int
        m and n.
    target_rmse : float, optional
        ABRDF RMSE to reach. The estimate uses the root mean square ``sqrt(residual / (m n))``, which by
        Jensen's inequality is at least the ABRDF RMSE (the mean of per-column root mean squares): the
        estimate errs towards a larger rank, and pass 2 measures the exact value of every prefix.
    energy_fraction : float, optional
        Fraction of the centred energy to capture (e.g. 0.999).

    Returns
    -------
    int or None
        The estimated rank (0 if the mean alone meets the target).

    Examples
    --------
    Spectrum 4, 2, 1 of a centred matrix with energy 21 (nothing else), 3 rows x 7 columns:

    >>> estimate_rank([4.0, 2.0, 1.0], 21.0, 3, 7, energy_fraction=0.95)
    2
    >>> estimate_rank([4.0, 2.0, 1.0], 21.0, 3, 7, target_rmse=math.sqrt(1.0 / 21))
    2
    """
    if (target_rmse is None) == (energy_fraction is None):
        raise ValueError("give exactly one of target_rmse and energy_fraction")
    s2 = np.square(np.asarray(S, dtype=np.float64))
    captured = np.concatenate([[0.0], np.cumsum(s2)])          # captured[k'] for k' = 0..c
    residual = np.maximum(float(energy) - captured, 0.0)
    if energy_fraction is not None:
        ok = captured >= energy_fraction * float(energy) * (1 - 1e-12) if energy > 0 else np.ones_like(captured, bool)
    else:
        ok = np.sqrt(residual / (n_rows * n_columns)) <= target_rmse
    hits = np.flatnonzero(ok)
    return int(hits[0]) if hits.size else None


def pick_rank(values, target: float, *, at_least: bool = False) -> int | None:
    """Smallest index k' with ``values[k'] <= target`` (or ``>=`` with ``at_least``); None if there is none.

    Parameters
    ----------
    values : array-like
        Per rank k', the error (or the captured energy with ``at_least``).
    target : float
        What to reach.
    at_least : bool
        Look for ``values >= target`` instead.

    Returns
    -------
    int or None

    Examples
    --------

    >>> pick_rank([0.5, 0.2, 0.1, 0.05], 0.1)
    2
    >>> pick_rank([0.0, 0.9, 0.99], 0.999, at_least=True) is None
    True
    """
    values = np.asarray(values, dtype=np.float64)
    hits = np.flatnonzero(values >= target if at_least else values <= target)
    return int(hits[0]) if hits.size else None


def rms_from_sq(residual_sq, n_rows: int, n_columns: int) -> float:
    """Root mean square of a residual with squared Frobenius norm ``residual_sq``.

    Parameters
    ----------
    residual_sq : float
        ``||M - M~||_F^2``.
    n_rows, n_columns : int
        m and n.

    Returns
    -------
    float
    """
    return math.sqrt(max(float(residual_sq), 0.0) / (n_rows * n_columns))
