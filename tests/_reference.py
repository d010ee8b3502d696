"""Exact references and tolerances for the numerical tests.

Every tolerance is ``eps(dtype) * factor * condition``: the factor covers the dimension-dependent growth of
rounding errors (sqrt of the summation length for products), the condition number the amplification the
math allows (e.g. sigma_1 / gap for singular vectors, by Wedin's theorem).
"""

from __future__ import annotations

import math

import numpy as np
from sklearn.utils.extmath import svd_flip

from btfdist.linalg._backend import to_numpy


def tol(dtype, factor: float = 1.0, condition: float = 1.0) -> float:
    """The one tolerance helper: ``eps(dtype) * factor * condition``."""
    return float(np.finfo(np.dtype(dtype)).eps) * factor * condition


def rounding_factor(m: int, n: int) -> float:
    """Growth of rounding errors in products of an m x n matrix: a constant times sqrt(max(m, n))."""
    return 8.0 * math.sqrt(max(m, n))


def random_orthonormal(rng, rows: int, cols: int, *, centred: bool = False) -> np.ndarray:
    """Haar-like random orthonormal columns; with ``centred`` each column also sums to zero."""
    g = rng.standard_normal((rows, cols))
    if centred:
        g -= g.mean(axis=0)
    q, r = np.linalg.qr(g)
    return q * np.sign(np.diag(r))


def matrix_with_spectrum(rng, m: int, n: int, spectrum, *, mean=None, dtype=np.float64):
    """M = mean 1^T + U diag(spectrum) V^T with V orthogonal to the ones vector.

    Then the column mean of M is exactly ``mean`` and the centred matrix has exactly the singular values
    ``spectrum`` (before rounding M to ``dtype``). Returns (M, mean, U, spectrum, V), factors in float64.
    """
    spectrum = np.asarray(spectrum, dtype=np.float64)
    r = spectrum.size
    u = random_orthonormal(rng, m, r)
    v = random_orthonormal(rng, n, r, centred=True)
    mu = np.zeros(m) if mean is None else np.asarray(mean, dtype=np.float64)
    M = mu[:, None] + (u * spectrum) @ v.T
    return M.astype(dtype), mu, u, spectrum, v


def dense_pca(M):
    """Float64 dense SVD of the centred matrix: (mean, U, S, V) with deterministic signs."""
    M = to_numpy(M).astype(np.float64)
    mean = M.mean(axis=1)
    u, s, vt = np.linalg.svd(M - mean[:, None], full_matrices=False)
    u, vt = svd_flip(u, vt)  # scikit-learn's rule itself, independent of btfdist's call path
    return mean, u, s, vt.T


def sine_angle(U1, U2) -> float:
    """sin of the largest principal angle between span(U2) and span(U1) (U1 at least as wide), in float64."""
    q1, _ = np.linalg.qr(to_numpy(U1).astype(np.float64))
    q2, _ = np.linalg.qr(to_numpy(U2).astype(np.float64))
    return float(np.linalg.norm(q2 - q1 @ (q1.T @ q2), 2))


def orthonormality_error(A) -> float:
    """max |A^T A - I| in float64."""
    A = to_numpy(A).astype(np.float64)
    return float(np.abs(A.T @ A - np.eye(A.shape[1])).max())


def seed_block_pca(M, k: int, n_blocks: int, iters: int = 15, seed: int = 0):
    """The seed paper's variant, as a reference: a global mean pass first, each block's offset from it
    appended as an extra column, plain (mean-free) merges, then the projection.

    Written independently of btfdist's merge bookkeeping (numpy only, float64) so that our mean-carrying
    merge can be compared with it.
    """
    M = np.asarray(M, dtype=np.float64)
    m, n = M.shape
    mean = M.mean(axis=1)
    edges = [round(i * n / n_blocks) for i in range(n_blocks + 1)]
    spaces = []
    for i in range(n_blocks):
        block = M[:, edges[i]:edges[i + 1]]
        mu = block.mean(axis=1)
        a = block - mu[:, None]
        rng = np.random.default_rng([seed, i])
        c = rng.standard_normal((m, k))
        for _ in range(iters):  # EM-PCA as written by Roweis, with the k x k solves
            x = np.linalg.solve(c.T @ c, c.T @ a)
            c = np.linalg.solve(x @ x.T, x @ a.T).T
        d = mu - mean
        q, _ = np.linalg.qr(np.column_stack([c, d]))
        p = q.T @ (a + d[:, None])
        up, sp, _ = np.linalg.svd(p, full_matrices=False)
        spaces.append((q @ up, sp))
    u1, s1 = spaces[0]
    for u2, s2 in spaces[1:]:
        l = u1.T @ u2
        h = u2 - u1 @ l
        q, r = np.linalg.qr(h)
        kk = np.block([[np.diag(s1), l * s2], [np.zeros((q.shape[1], s1.size)), r * s2]])
        uk, sk, _ = np.linalg.svd(kk)
        u1 = (np.hstack([u1, q]) @ uk)[:, : 2 * k]
        s1 = sk[: 2 * k]
    u = u1[:, :k]
    w = (M - mean[:, None]).T @ u
    s = np.linalg.norm(w, axis=0)
    return mean, u, s, w / s


def model_matrices(ds, m):
    """mean, U, S, V of a compressed BTF as float64 matrices (m rows)."""
    U = ds.U.values.reshape(m, -1).astype(np.float64)
    S = ds.S.values.astype(np.float64)
    V = ds.V.values.reshape(-1, S.size).astype(np.float64)
    mean = ds["mean"].values.reshape(m).astype(np.float64)
    return mean, U, S, V


def direct_prefix_rmse(M, mean, U, S, V):
    """ABRDF RMSE of every prefix, reconstructing each prefix in float64."""
    out = []
    for p in range(S.size + 1):
        approx = mean[:, None] + (U[:, :p] * S[:p]) @ V[:, :p].T
        out.append(np.mean(np.sqrt(np.sum(np.square(M - approx), axis=0) / M.shape[0])))
    return np.array(out)


def exact_rank_errors(M):
    """ABRDF RMSE and captured energy of the exact truncated SVD, for every rank 0..min(m, n)."""
    mean, U, S, V = dense_pca(M.astype(np.float64))
    return direct_prefix_rmse(M.astype(np.float64), mean, U, S, V), np.concatenate([[0], np.cumsum(S**2)]) / np.sum(S**2)
