"""Merging two eigenspaces: Brand's SVD update generalized to two SVDs, with exact mean bookkeeping."""

from __future__ import annotations

import math

import numpy as np

from ._backend import eps, namespace
from .eigenspace import Eigenspace
from . import defaults


def merge(a: Eigenspace, b: Eigenspace, keep: int | None = None) -> Eigenspace:
    """Eigenspace of the union of the columns behind ``a`` and ``b``, about the union's mean.

    Parameters
    ----------
    a, b : Eigenspace
        Eigenspaces of two disjoint sets of columns, each about its own mean.
    keep : int, optional
        Number of leading components to keep (all of them when None).

    Returns
    -------
    Eigenspace
        ``n = n_a + n_b``, ``mean = (n_a mean_a + n_b mean_b) / n``, and the leading ``keep`` components of
        the scatter of the union, which is the two scatters plus the rank-one term
        ``(n_a n_b / n) d d^T`` with ``d = mean_b - mean_a`` (as in incremental PCA). ``energy`` is exact.

    Notes
    -----
    With B = [U_b S_b, sqrt(n_a n_b / n) d], the union's centred factor is [U_a S_a, B]. Write
    B = U_a L + H with H orthogonal to U_a, H = Q R, and take the SVD
    of the small K = [[S_a, L], [0, R]]: U = [U_a Q] U_K. H is small wherever U_b already lies in span(U_a):
    its directions at rounding level (relative to the larger of the two spectra) are dropped, and the kept
    Q is projected off U_a a second time after normalizing ("twice is enough"), since normalizing a small H
    magnifies what is left of its overlap with U_a. That remainder is moved into L, so B = U_a L + Q R holds
    to rounding; directions that do not survive the second projection (noise inside span(U_a)) are dropped,
    so [U_a Q] stays orthonormal even when U_a already spans every row.
    """
    xp = namespace(a.U, b.U)
    if a.U.shape[0] != b.U.shape[0]:
        raise ValueError(f"cannot merge eigenspaces of {a.U.shape[0]} and {b.U.shape[0]} rows")
    n = a.n + b.n
    m = a.U.shape[0]
    weight = a.n * b.n / n
    delta = b.mean - a.mean
    delta_sq = float(xp.sum(xp.square(delta)))
    mean = a.mean + (b.n / n) * delta
    energy = a.energy + b.energy + weight * delta_sq

    u1, s1 = a.U, a.S
    c1 = s1.shape[0]
    factor = xp.concatenate([b.U * b.S[None, :], math.sqrt(weight) * delta[:, None]], axis=1)
    c2 = factor.shape[1]

    coef = u1.T @ factor
    h = factor - u1 @ coef

    if xp is np:
        # The SVD of H itself: the same factors as QR then the SVD of R, in less time on the host (LAPACK's
        # tall SVD, 48 ms for 19683 x 53, against 70 ms for Householder QR with its Q formed).
        qh, (ur, sh, vht) = None, xp.linalg.svd(h, full_matrices=False)
    else:   # cuSOLVER's QR is the fast one on a GPU
        qh, rh = xp.linalg.qr(h)
        ur, sh, vht = xp.linalg.svd(rh, full_matrices=False)
    # ||[U_a S_a, B]||_2 is at least the larger of S_a[0] and a bound on ||B||_2; no m-sized SVD needed.
    b_top = float(b.S[0]) if b.S.shape[0] else 0.0
    scale = max(float(s1[0]) if c1 else 0.0, math.sqrt(b_top**2 + weight * delta_sq))
    tol = eps(xp.float64) * max(m, c1 + c2) * scale
    kept = int(xp.count_nonzero(sh > tol))
    q = ur[:, :kept] if qh is None else qh @ ur[:, :kept]
    rfac = sh[:kept, None] * vht[:kept]
    overlap = u1.T @ q
    uq, sq, vqt = xp.linalg.svd(q - u1 @ overlap, full_matrices=False)
    # A direction that was genuinely new keeps norm ~1 after the second projection; one that shrinks was
    # rounding noise in span(U_a) (always so when U_a already spans all m rows) and is dropped with its
    # part of R, which is at the rank tolerance.
    new = sq > 0.5
    q = uq[:, new]
    coef += overlap @ rfac
    rfac = (sq[new, None] * vqt[new]) @ rfac
    r = int(q.shape[1])

    k_mat = xp.zeros((c1 + r, c1 + c2), dtype=xp.float64)
    k_mat[:c1, :c1] = xp.diag(s1)
    k_mat[:c1, c1:] = coef
    k_mat[c1:, c1:] = rfac
    uk, sk, _ = xp.linalg.svd(k_mat, full_matrices=False)
    c = sk.shape[0] if keep is None else min(int(keep), sk.shape[0])
    u = xp.concatenate([u1, q], axis=1) @ uk[:, :c]
    return Eigenspace(n=n, mean=mean, U=u, S=sk[:c], energy=energy,
                      iterations=tuple(a.iterations) + tuple(b.iterations))


def merge_all(spaces, keep: int | None = None) -> Eigenspace:
    """Merge a sequence of eigenspaces left to right (one node of the merge tree, or the seed's sequential
    order).

    Parameters
    ----------
    spaces : iterable of Eigenspace
        At least one.
    keep : int, optional
        Components each merge keeps (default: all, as :func:`merge`).

    Returns
    -------
    Eigenspace
    """
    spaces = list(spaces)
    if not spaces:
        raise ValueError("nothing to merge")
    out = spaces[0]
    for other in spaces[1:]:
        out = merge(out, other, keep)
    return out


def tree_reduce(items, combine, split_every: int = defaults.SPLIT_EVERY):
    """Reduce ``items`` with a tree of ``combine`` calls, ``split_every`` children per node.

    ``combine`` takes a list of items; a group of one passes up unchanged. Works on plain values and on
    ``dask.delayed`` values alike (this module imports no dask).

    Parameters
    ----------
    items : iterable
        At least one.
    combine : callable
        ``combine(list_of_items) -> item``.
    split_every : int, default 2
        Children per node, at least 2.

    Returns
    -------
    object
        The root: what the last ``combine`` returned (the item itself when there is one).

    Examples
    --------
    >>> tree_reduce(range(7), sum, 2)
    21
    """
    if isinstance(split_every, bool) or int(split_every) != split_every or split_every < 2:
        raise ValueError(f"split_every must be an integer >= 2, got {split_every!r}")
    level = list(items)
    if not level:
        raise ValueError("nothing to reduce")
    while len(level) > 1:
        level = [
            level[i] if i + 1 == min(i + split_every, len(level)) else combine(level[i:i + split_every])
            for i in range(0, len(level), int(split_every))
        ]
    return level[0]
