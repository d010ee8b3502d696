"""Per-block eigenspace by EM-PCA (Roweis 1998), the seed paper's BlockSVD about the block's own mean."""

from __future__ import annotations

import numpy as np

from ._backend import namespace
from ._validation import check_finite as _check_finite
from ._validation import check_matrix
from .eigenspace import Eigenspace


def random_start(m: int, k: int, seed: int, block_index: int, xp=np):
    """The seeded random m x k start of EM-PCA for one block, float64, on the namespace's device.

    Seeded from ``SeedSequence([seed, block_index])``, so a rerun, a retry or another worker of the same
    backend starts from the same matrix. CuPy draws on the device (a host draw of m x k normals costs more
    than an EM iteration there), so NumPy and CuPy starts differ; both converge to the same subspace.
    """
    sequence = np.random.SeedSequence([int(seed), int(block_index)])
    if xp is np:
        return np.random.default_rng(sequence).standard_normal((m, k))
    state = int(sequence.generate_state(1, np.uint32)[0])
    return xp.random.RandomState(state).standard_normal((m, k), dtype=xp.float64)


def sum_of_squares(a, width: int = 4096):
    """||a||_F^2 in float64, a slab of columns at a time so the temporary stays small."""
    xp = namespace(a)
    return sum(xp.sum(xp.square(a[:, j:j + width]), dtype=xp.float64) for j in range(0, a.shape[1], width))


def orthonormal_basis(a):
    """Orthonormal basis (Householder QR, float64) of the columns of a tall ``a``; never NaN, even for a
    rank-deficient or zero ``a`` (the extra columns are then arbitrary but orthonormal)."""
    xp = namespace(a)
    q, _ = xp.linalg.qr(a.astype(xp.float64, copy=False))
    return q


def left_singular(p):
    """Left singular vectors and values of a wide ``p`` (c x s, c <= s), float64.

    Through the R factor of ``p.T`` so the SVD is of a small c x c matrix and small singular values keep their
    relative accuracy (a Gram matrix p p^T would square the condition number).
    """
    xp = namespace(p)
    r = xp.linalg.qr(p.T.astype(xp.float64), mode="r")
    u, s, _ = xp.linalg.svd(r.T, full_matrices=False)
    return u, s


def block_eigenspace(block, k: int, iters: int = 15, seed: int = 0, block_index: int = 0,
                     *, column_offset: int = 0, check_finite: bool = True,
                     overwrite_block: bool = False) -> Eigenspace:
    """Leading eigenspace of one column block, about the block's own mean.

    Parameters
    ----------
    block : array of shape (m, s), float32 or float64, NumPy or CuPy
        Whole columns of M. Not modified unless ``overwrite_block``.
    k : int
        Number of components to compute (fewer are returned when ``min(m, s) < k``).
    iters : int, default 15
        EM-PCA iterations (each one E step and one M step).
    seed, block_index : int
        Together they seed the random start (:func:`random_start`).
    column_offset : int
        Column of M where the block starts; used only in error messages.
    check_finite : bool, default True
        Raise ``ValueError`` naming the first NaN or Inf. A caller that has already checked (with a message
        in its own terms) may pass False to save a pass over the block.
    overwrite_block : bool, default False
        Centre ``block`` in place instead of in a copy (saves a block of memory and a pass; the caller must
        own the buffer: it holds the centred block afterwards).

    Returns
    -------
    Eigenspace
        ``(n=s, mean, U, S, energy)`` with ``U`` of shape (m, min(k, m, s)), all float64 on the block's device.

    Notes
    -----
    EM-PCA alternates X = (C^T C)^-1 C^T A and C = A X^T (X X^T)^-1. Both steps are equivariant under
    C -> C G and X -> G' X for invertible k x k G, G': the subspaces they produce depend only on the spans of
    C and of the rows of X. We therefore keep C and the rows of X orthonormal (QR in float64 after each step),
    which makes the k x k solves identities and leaves the sequence of subspaces exactly that of EM-PCA, while
    multiplying by A only once between orthonormalizations, so directions down to eps * sigma_1 survive (a
    solve with X X^T would square the condition number). The last basis Q is then rotated by the SVD of the
    projection P = Q^T A (Rayleigh-Ritz), as in the seed paper. Large products run in the block's dtype;
    everything of size k x k, k x s or m x k in float64.
    """
    check_matrix(block, "block")
    if check_finite:
        _check_finite(block, f"block {block_index}", column_offset=column_offset)
    if isinstance(iters, bool) or int(iters) != iters or iters < 0:
        raise ValueError(f"iters must be a non-negative integer, got {iters!r}")
    xp = namespace(block)
    dtype = block.dtype
    m, s = block.shape

    mean = xp.mean(block, axis=1, dtype=xp.float64)
    if overwrite_block:
        block -= mean.astype(dtype)[:, None]
        a = block
    else:
        a = block - mean.astype(dtype)[:, None]
    energy = sum_of_squares(a)

    if min(m, s) <= k:
        # The block's whole column space fits in k components: take it exactly.
        u, sv, _ = xp.linalg.svd(a.astype(xp.float64), full_matrices=False)
        return Eigenspace(n=s, mean=mean, U=u, S=sv, energy=energy)

    q = orthonormal_basis(random_start(m, k, seed, block_index, xp))
    for _ in range(int(iters)):
        x = q.astype(dtype).T @ a                      # E step, C^T C = I:    k x s
        qx = orthonormal_basis(x.T)                    # rows of X orthonormal: s x k
        q = orthonormal_basis(a @ qx.astype(dtype))    # M step, X X^T = I:    m x k
    p = q.astype(dtype).T @ a                          # projection, k x s
    up, sp = left_singular(p)
    return Eigenspace(n=s, mean=mean, U=q @ up, S=sp, energy=energy)
