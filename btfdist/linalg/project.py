"""Pass 2: project every block on the merged U, then turn the projections into S and V."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._backend import eps, namespace, svd_flip
from ._validation import check_matrix
from .empca import (RowMoments, _squares, centre_slab, column_sums_of_squares, peak_magnitude, slab_rows, slab_sums,
                    sum_of_squares, takes_row_sweeps)
from .metrics import ErrorTerms


def project(block, mean, U, *, block_index: int = 0):
    """Coordinates of a block's centred columns in the basis ``U``.

    Parameters
    ----------
    block : array of shape (m, s)
        Whole columns of M (not modified).
    mean : array of shape (m,)
        The global mean.
    U : array of shape (m, k)
        Orthonormal basis.
    block_index : int, default 0
        Names the block in error messages.

    Returns
    -------
    array of shape (s, k), in the block's dtype
        ``W = (block - mean)^T U``: the block's rows of V S before the final rotation.
    """
    # Finiteness was checked when pass 1 read the same block; only the shape and dtype are checked here.
    check_matrix(block, f"block {block_index}")
    return _centred(block, mean).T @ U.astype(block.dtype)


def coordinates_in(block_U, coords, block_mean, mean, U):
    """A block's projection W on the final basis ``U`` from what pass 1 kept of it (V in one pass).

    Pass 1 keeps the block's coordinates ``C = U_i^T (M_i - mu_i)`` in its own basis ``U_i`` (c x s, from
    :func:`~btfdist.linalg.block_eigenspace` with ``coordinates=True``). With ``M_i - mean ~ U_i C +
    (mu_i - mean) 1^T``, ``W = (M_i - mean)^T U ~ C^T (U_i^T U) + 1 ((mu_i - mean)^T U)``: no pass over the
    data. It is exact for the part of the block inside span(U_i); the part outside (the block's own tail
    beyond its c components) is what the second pass would have added back.

    Parameters
    ----------
    block_U : array (m, c), float64
        The block's basis ``U_i`` (its eigenspace before any merge).
    coords : array (c, s)
        ``U_i^T (M_i - mu_i)``, in the block's dtype.
    block_mean, mean : arrays (m,)
        The block's mean ``mu_i`` and the global mean.
    U : array (m, k)
        The final (merged) orthonormal basis.

    Returns
    -------
    W : array (s, k), in the dtype of ``coords``
    """
    rotation = (block_U.T @ U).astype(coords.dtype)          # c x k, small
    offset = ((block_mean - mean) @ U).astype(coords.dtype)  # k
    return coords.T @ rotation + offset[None, :]


def _centred(block, mean):
    return block - mean.astype(block.dtype)[:, None]


def project_and_measure(block, mean, U, *, block_index: int = 0, return_residuals: bool = False,
                        centred: RowMoments | None = None, overwrite_block: bool = False):
    """:func:`project`, plus the block's :class:`~btfdist.linalg.metrics.ErrorTerms` for the approximation
    ``mean + U U^T (block - mean)``, which is what the final factors reconstruct.

    With ``return_residuals`` a third value is returned: each column's squared residual (s,), float64, from
    which the error of every prefix of the final factors follows (:mod:`btfdist.linalg.rank`).

    The residual ``a - U W^T`` costs one more m x s x k product, a few percent of pass 1's work, and no
    extra pass over the data; its column norms are summed in float64. (Pythagoras,
    ``||a||^2 - ||W||^2``, would save the product but loses everything below ``eps * ||a||^2``.)

    Parameters
    ----------
    block : array of shape (m, s)
        As in :func:`project`.
    mean : array of shape (m,)
        As in :func:`project`.
    U : array of shape (m, k)
        As in :func:`project`.
    block_index : int, default 0
        As in :func:`project`.
    return_residuals : bool, default False
        Also return each column's squared residual.
    centred : RowMoments, optional
        ``block`` holds the block's columns centred about their own means ``centred.mean``, as pass 1's
        :func:`~btfdist.linalg.empca.centre_rows` left them (a C-ordered float32 host block only): they are
        measured against ``mean`` without the raw block. A raw float32 host block is centred the same way,
        slab by slab, before it is measured, so both give the same bits.
    overwrite_block : bool, default False
        A raw C-ordered float32 host block may be left holding its centred values (the caller owns it):
        the second sweep then reads them instead of centring each slab again.

    Returns
    -------
    W : array of shape (s, k)
        As :func:`project` returns it.
    terms : ErrorTerms
        Of the block against ``mean + U W^T``.
    residuals : array of shape (s,), float64
        Only with ``return_residuals``: ``||block_j - mean - U W_j||^2`` per column.
    """
    check_matrix(block, f"block {block_index}")
    xp = namespace(block, U)
    u = U.astype(block.dtype)
    if centred is not None and (not takes_row_sweeps(block) or centred.stopped is not None
                                or centred.mean.shape != (block.shape[0],)):
        raise ValueError(f"block {block_index}: centred moments are for a whole, centred C-ordered float32 host "
                         "block")
    if takes_row_sweeps(block):
        W, col_sq, data_sq, resid, peak = _measure_float32_by_rows(block, np.asarray(mean, np.float64), u, centred,
                                                                   overwrite_block)
    elif xp is np and block.flags.c_contiguous:
        peak = peak_magnitude(block)
        W, col_sq, data_sq, resid = _measure_by_rows(block, mean.astype(block.dtype), u, peak)
    else:
        peak = peak_magnitude(block)
        a = _centred(block, mean)
        W = a.T @ u
        # Slabs of columns keep the temporary residual small (the block itself dominates a worker's memory).
        # The centred columns and residuals are at most about twice the block's peak: squared after the
        # power-of-two scaling that keeps float32 squares of data near 1e-30 or 1e30 from underflowing or
        # overflowing.
        col_sq = column_sums_of_squares(a, 2 * peak)
        slab = SLAB if xp is not np else RESIDUAL_SLAB
        resid = xp.empty(block.shape[1], dtype=xp.float64)
        for j in range(0, block.shape[1], slab):
            resid[j:j + slab] = column_sums_of_squares(a[:, j:j + slab] - u @ W[j:j + slab].T, 2 * peak)
        data_sq = sum_of_squares(block, peak=peak)
    terms = ErrorTerms(
        n_columns=int(block.shape[1]), n_rows=int(block.shape[0]),
        sum_column_rmse=float(xp.sum(xp.sqrt(resid / block.shape[0]))),
        residual_sq=float(xp.sum(resid)),
        data_sq=float(data_sq),
        centred_sq=float(xp.sum(col_sq)),
        peak=peak,
    )
    if return_residuals:
        return W, terms, resid
    return W, terms


def _measure_by_rows(block, mean, u, peak):
    """W, the centred columns' and the residuals' squared norms and the data's, for a C-ordered host block,
    in two sweeps of slabs of rows (:func:`~btfdist.linalg.empca.slab_rows`; float64 blocks; float32 ones:
    :func:`_measure_float32_by_rows`).

    On the host the column-slab path streamed the block through memory six times (peak aside: the centred
    copy, W, its column norms, the residual's product, its norms, the data's norm); here each slab of rows
    (a few MB: it stays in the caches) is centred, squared and multiplied while it is there, and no centred
    copy of the block is made. The slabs' temporaries are allocated once: distributed's workers run with
    ``MALLOC_TRIM_THRESHOLD_`` set, which pins glibc's mmap threshold at 128 KiB, so a fresh slab-sized
    temporary per step would be a fresh mapping and its page faults (measured: pass 2 half again slower in
    worker processes than in one). W sums the slabs' float32 products in float64 (no less accurate than one
    float32 product over all m rows). The squares are those of :func:`column_sums_of_squares` (float64
    sums, scaled where float32 squares would underflow or overflow).
    """
    m, s = block.shape
    k = u.shape[1]
    step = slab_rows(s)
    W = np.zeros((s, k))
    col_sq = np.zeros(s)
    resid = np.zeros(s)
    data_sq = 0.0
    centred = np.empty((min(step, m), s), block.dtype)
    product = np.empty_like(centred)
    partial = np.empty((s, k), block.dtype)
    for i in range(0, m, step):
        rows = block[i:i + step]
        c = centred[:rows.shape[0]]
        data_sq += float(_squares(rows, np, peak, axis=None))
        np.subtract(rows, mean[i:i + step, None], out=c)
        col_sq += _squares(c, np, 2 * peak, axis=0)
        np.matmul(c.T, u[i:i + step], out=partial)
        W += partial
    W = W.astype(block.dtype)
    for i in range(0, m, step):
        rows = block[i:i + step]
        c, p = centred[:rows.shape[0]], product[:rows.shape[0]]
        np.subtract(rows, mean[i:i + step, None], out=c)
        np.matmul(u[i:i + step], W.T, out=p)
        c -= p
        resid += _squares(c, np, 2 * peak, axis=0)
    return W, col_sq, data_sq, resid


def _measure_float32_by_rows(block, mean, u, centred: RowMoments | None = None, overwrite: bool = False):
    """:func:`_measure_by_rows` for a C-ordered float32 host block, each slab squared in float64 once.

    Pass 2 measures the block as pass 1 centred it: each slab of rows is the block's own centred values
    ``c = fl32(a - mu_b)`` about its row means ``mu_b`` (:func:`~btfdist.linalg.empca.centre_rows`'s
    arithmetic: given in ``block`` with ``centred``, else made from the raw slab while it is in cache), then
    shifted to the global mean in float64, ``w = c - (mu - mu_b)``. So a block kept in memory, which pass 1
    centred in place (no centred copy, whose fresh pages cost more than the centring), and the same block
    read again from the store give the same bits (with ``overwrite`` a raw block keeps its centred slabs
    for the second sweep). ``w`` is within one float32 rounding of the centred columns ``a - mu``, below
    the products' own. The centred columns' squares and the slab's row sums come from ``w`` while it is in
    cache (the peak from the raw slab, or pass 1's), and the float32 slab the product needs is ``w`` rounded
    once. The data's own squared norm follows without a third squaring: row by row,
    ``sum a^2 = sum w^2 + 2 mu . (w 1) + s mu . mu`` (float64 sums; float32 squares lie far inside float64's
    range, so no scaling is needed for data near 1e-30 or 1e30). The residual is formed in float32, as the
    product's inputs are, and squared in float64 the same way. Slabs are sized by
    :func:`~btfdist.linalg.empca.slab_rows` (measured: 8960 columns in 128-row slabs took 1.559 s, in these
    0.974 s).

    Returns
    -------
    W, col_sq, data_sq, resid, peak
    """
    m, s = block.shape
    k = u.shape[1]
    step = slab_rows(s)
    rows_per = min(step, m)
    W = np.zeros((s, k))
    col_sq = np.zeros(s)
    resid = np.zeros(s)
    cross = 0.0
    wide = np.empty((rows_per, s))
    narrow = np.empty((rows_per, s), np.float32)
    product = np.empty_like(narrow)
    partial = np.empty((s, k), np.float32)
    if centred is None:
        own = None if overwrite else np.empty_like(narrow)
        block_mean = np.empty(m)
        peak = 0.0
    else:
        block_mean, peak = centred.mean, centred.peak

    def centred_rows(i, given):
        """The slab's centred values (float32) and their means: from the block where it holds them
        (``given``), else made as pass 1 made them (into the block itself with ``overwrite``)."""
        rows = block[i:i + step]
        mu_b = block_mean[i:i + step]
        if given:
            return rows, mu_b
        w = wide[:rows.shape[0]]
        c_b = rows if overwrite else own[:rows.shape[0]]
        centre_slab(w, slab_sums(rows, w), mu_b)
        np.copyto(c_b, w, casting="same_kind")
        return c_b, mu_b

    for i in range(0, m, step):
        rows = block[i:i + step]
        if centred is None and rows.size:   # the raw values' peak (pass 1's is given with its centred block)
            peak = max(peak, abs(float(rows.max())), abs(float(rows.min())))
        c_b, mu_b = centred_rows(i, centred is not None)
        n_rows = c_b.shape[0]
        w, c, mu = wide[:n_rows], narrow[:n_rows], mean[i:i + step]
        np.copyto(w, c_b)
        w -= (mu - mu_b)[:, None]
        col_sq += np.einsum("ij,ij->j", w, w)
        cross += float(mu @ w.sum(axis=1))
        np.copyto(c, w, casting="same_kind")
        np.matmul(c.T, u[i:i + step], out=partial)
        W += partial
    data_sq = float(col_sq.sum()) + 2 * cross + s * float(mean @ mean)
    W = W.astype(np.float32)
    shift = (mean - block_mean).astype(np.float32)
    for i in range(0, m, step):
        c_b, _ = centred_rows(i, centred is not None or overwrite)
        n_rows = c_b.shape[0]
        w, c, p = wide[:n_rows], narrow[:n_rows], product[:n_rows]
        np.subtract(c_b, shift[i:i + step, None], out=c)
        np.matmul(u[i:i + step], W.T, out=p)
        c -= p
        np.copyto(w, c)
        resid += np.einsum("ij,ij->j", w, w)
    return W, col_sq, data_sq, resid, peak


def r_factor(W):
    """R factor (float64) of a block's projection W, so that stacked blocks combine as one tall QR (TSQR).

    Parameters
    ----------
    W : array of shape (s, k)

    Returns
    -------
    array of shape (min(s, k), k), float64
    """
    xp = namespace(W)
    return xp.linalg.qr(W.astype(xp.float64), mode="r")


def stack_r(factors):
    """Combine R factors of row blocks into the R factor of their stack.

    Parameters
    ----------
    factors : iterable of arrays of shape (r_i, k)
        R factors of row blocks (:func:`r_factor`), one namespace.

    Returns
    -------
    array of shape (min(sum r_i, k), k)
        ``R`` with ``R^T R = sum_i R_i^T R_i``.
    """
    factors = list(factors)
    xp = namespace(*factors)
    if len(factors) == 1:
        return factors[0]
    return xp.linalg.qr(xp.concatenate(factors, axis=0), mode="r")


RANK_TOL = 8.0
SLAB = 4096  # columns per slab when temporaries would otherwise be the size of a block
RESIDUAL_SLAB = 512  # columns per slab of the residual of an F-ordered host block (its temporary stays small)


@dataclass(frozen=True)
class Projection:
    """The finishing step of pass 2.

    Parameters
    ----------
    U : array (m, k), float64
        Final left singular vectors, ``U_merged @ Z`` with deterministic signs.
    S : array (k,), float64
        Singular values of the projected data, descending; those at rounding level are exactly 0.
    rotation : array (k, k), float64
        Maps a block's ``W`` to its rows of V: ``V_block = W @ rotation`` (columns for S = 0 are zero).
    """

    U: Any
    S: Any
    rotation: Any


def finish_projection(R, U, data_norm: float, dtype) -> Projection:
    """Exact SVD of the projected data ``W = A^T U`` from its R factor.

    The seed paper takes S as the column norms of W and V = W / S, which is exact only if U were the exact
    singular basis. Here W = Q_W R and R = U_R S V_R^T give A^T U = (Q_W U_R) S V_R^T, so with Z = V_R the
    final U is ``U Z``, V is ``W Z / S`` (orthonormal) and ``U S V^T = U U^T A`` exactly: the best
    approximation of the data within span(U).

    Singular values at or below ``RANK_TOL * eps(dtype) * data_norm`` are set to 0 and their V columns to
    zero, so rank-deficient data gives zeros, never NaN. ``data_norm`` is ``||M||_F`` (uncentred): storing M
    in ``dtype`` perturbs it by up to ``eps / 2 * ||M||_F`` in norm, so by Weyl's theorem smaller singular
    values are not determined by the stored data at all; the factor covers centring and product rounding.

    Parameters
    ----------
    R : array of shape (r, k), float64
        R factor of all the projections W stacked.
    U : array of shape (m, k)
        The basis the data was projected on.
    data_norm : float
        ``||M||_F`` (uncentred), for the rank tolerance.
    dtype : numpy dtype
        Dtype of the data's products.

    Returns
    -------
    Projection
    """
    xp = namespace(R, U)
    m, k = U.shape
    _, s, vt = xp.linalg.svd(R, full_matrices=False)
    z = vt.T
    if s.shape[0] < k:  # fewer rows than components: complete with zero singular values
        z = _complete(z, k)
        s = xp.concatenate([s, xp.zeros(k - s.shape[0], dtype=s.dtype)])
    tol = RANK_TOL * eps(dtype) * float(data_norm)
    s = xp.where(s > tol, s, 0.0)
    u, zt = svd_flip(U @ z, z.T)
    inv = xp.where(s > 0, 1.0 / xp.where(s > 0, s, 1.0), 0.0)
    return Projection(U=u, S=s, rotation=zt.T * inv[None, :])


def finish_pca(space, basis, R, dtype, *, data_norm: float | None = None) -> Projection:
    """The method's last step, shared by :func:`~btfdist.linalg.block_pca` and the graph path: the final
    ``U``, ``S`` and the rotation that turns every block's projection into its rows of ``V``.

    Pass 1 gives the merged eigenspace ``space`` (its mean and ``basis``, the first k columns of its U, see
    :func:`~btfdist.linalg.leading_basis`); pass 2 projects every block on ``basis`` about ``space.mean``
    and combines the R factors of the projections (:func:`r_factor`, :func:`stack_r`) into ``R``. This
    takes the exact SVD of the projected data from ``R`` (:func:`finish_projection`).

    Parameters
    ----------
    space : Eigenspace
        The root of the merge tree (all columns, about their mean).
    basis : array of shape (m, k)
        The orthonormal basis pass 2 projected on.
    R : array of shape (r, k), r <= k
        R factor of all the projections stacked, float64.
    dtype : numpy dtype
        Dtype of the data's products (sets the rank tolerance).
    data_norm : float, optional
        ``||M||_F`` (uncentred). Default: from ``space``, ``sqrt(energy + n ||mean||^2)``; pass 2's summed
        ``data_sq`` gives the same to rounding.

    Returns
    -------
    Projection
        ``U`` (m x k, deterministic signs), ``S`` (k,), ``rotation`` (k x k), all float64; V of a block is
        ``rotate(W_block, rotation)``.

    References
    ----------
    .. [1] A. R. Benson, D. F. Gleich and J. Demmel, "Direct QR factorizations for tall-and-skinny matrices
       in MapReduce architectures", IEEE BigData 2013: the SVD of a tall matrix from its (TSQR) R factor.

    Examples
    --------
    >>> import numpy as np
    >>> from btfdist.linalg import block_eigenspace, leading_basis
    >>> M = np.random.default_rng(0).standard_normal((6, 40))
    >>> space = block_eigenspace(M, 2, 15, 0, 0)
    >>> basis = leading_basis(space, 2)
    >>> W = project(M, space.mean, basis)
    >>> final = finish_pca(space, basis, r_factor(W), M.dtype)
    >>> V = rotate(W, final.rotation)
    >>> bool(np.allclose(V.T @ V, np.eye(2)))
    True
    """
    if data_norm is None:
        xp = namespace(space.mean)
        data_norm = math.sqrt(float(space.energy) + space.n * float(xp.sum(xp.square(space.mean))))
    return finish_projection(R, basis, data_norm, dtype)


def rotate(W, rotation):
    """A block's rows of V from its projection ``W`` (in W's dtype).

    Parameters
    ----------
    W : array of shape (s, k)
        The block's projection (:func:`project`).
    rotation : array of shape (k, k)
        :attr:`Projection.rotation`.

    Returns
    -------
    array of shape (s, k)
    """
    return W @ rotation.astype(W.dtype)


def _complete(z, k):
    """Extend the orthonormal columns of ``z`` (k x c) to an orthonormal k x k matrix."""
    xp = namespace(z)
    q, _ = xp.linalg.qr(xp.concatenate([z, xp.eye(k, dtype=z.dtype)], axis=1))
    # QR of [z, I] spans R^k; its first c columns equal z up to sign, the rest complete it.
    q = q[:, :k]
    q[:, : z.shape[1]] = z
    return q


def one_pass_terms(column_sq, block_U, coords, block_mean, mean, U, W, *, data_sq: float, peak: float) -> ErrorTerms:
    """A block's :class:`~btfdist.linalg.metrics.ErrorTerms` for V in one pass, estimated without the data.

    The one-pass model reconstructs ``mean + U W^T``. For column j with ``a_j = M_j - mu_i`` and
    ``d = mu_i - mean``, Pythagoras in span(U) gives ``||M_j - mean - U w_j||^2 = ||a_j + d||^2 - ||w_j||^2``
    when ``w_j = U^T (a_j + d)``. Pass 1 kept ``||a_j||^2`` (``column_sq``) and ``c_j = U_i^T a_j``, so
    ``||a_j + d||^2 ~ ||a_j||^2 + 2 (U_i^T d) . c_j + ||d||^2`` (exact when d lies in span(U_i)). The estimate
    is clipped at 0 and loses what lies below ``eps * ||a_j||^2`` (a second pass measures it exactly).
    ``centred_sq`` is exact: the ``a_j`` of a block sum to zero, so the cross terms cancel in the sum.

    Parameters
    ----------
    column_sq : array of shape (s,), float64
        ``||a_j||^2`` of the block's columns about the block's mean.
    block_U : array of shape (m, c), float64
        The block's own basis.
    coords : array of shape (c, s)
        The block's coordinates in it.
    block_mean, mean : arrays of shape (m,)
        The block's mean and the global mean.
    U : array of shape (m, k)
        The final basis.
    W : array of shape (s, k)
        The block's projection (:func:`coordinates_in`).
    data_sq : float
        ``||M_i||_F^2`` (uncentred), kept from pass 1.
    peak : float
        ``max |M_i|``, kept from pass 1.

    Returns
    -------
    ErrorTerms
        The block's terms; ``sum_column_rmse`` and ``residual_sq`` estimated as above.
    """
    xp = namespace(coords, U)
    d = block_mean - mean
    d_sq = float(xp.sum(xp.square(d)))
    cross = 2.0 * ((block_U.T @ d) @ coords.astype(xp.float64))
    resid = column_sq + cross + d_sq - xp.sum(xp.square(W.astype(xp.float64)), axis=1)
    resid = xp.maximum(resid, 0.0)
    return ErrorTerms(
        n_columns=int(coords.shape[1]), n_rows=int(U.shape[0]),
        sum_column_rmse=float(xp.sum(xp.sqrt(resid / U.shape[0]))),
        residual_sq=float(xp.sum(resid)),
        data_sq=float(data_sq),
        centred_sq=float(xp.sum(column_sq)) + coords.shape[1] * d_sq,
        peak=float(peak),
    )


def one_pass_projections(kept, mean, U):
    """Every block's W on the final basis from what pass 1 kept, and their summed estimated error terms.

    Parameters
    ----------
    kept : sequence of (Eigenspace, coords, column_sq, data_sq, peak)
        Per block, as :func:`btfdist.graph.build_fit` returns them with ``coordinates=True``.
    mean, U : arrays
        The global mean (m,) and the final basis (m, k), float64.

    Returns
    -------
    (list of W arrays (s_i, k), ErrorTerms)
    """
    projections, total = [], None
    for space, coords, column_sq, data_sq, peak in kept:
        W = coordinates_in(space.U, coords, space.mean, mean, U)
        terms = one_pass_terms(column_sq, space.U, coords, space.mean, mean, U, W, data_sq=data_sq, peak=peak)
        projections.append(W)
        total = terms if total is None else total + terms
    return projections, total
