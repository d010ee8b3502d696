"""In-memory driver: the whole method on one NumPy or CuPy matrix, block by block."""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

from ._backend import namespace
from ._validation import check_iters, check_matrix, check_rank
from .eigenspace import Eigenspace
from .empca import block_eigenspace
from .merge import merge_all, tree_reduce
from .project import finish_pca, project, r_factor, rotate, stack_r

DEFAULT_BLOCK_COLS = 16384
MERGE_ORDERS = ("tree", "sequential")


@dataclass(frozen=True)
class PCAResult:
    """``M ~ mean + U diag(S) V^T``.

    Attributes
    ----------
    mean : (m,)    U : (m, k)    S : (k,)    V : (n, k)
        In the input's dtype and on its device. U and V have orthonormal columns (V's columns for S = 0 are
        zero), S is descending, signs are deterministic (each U column's largest entry is positive).
    energy : float
        ``||M - mean||_F^2``, so ``sum(S**2) / energy`` is the captured energy.
    """

    mean: Any
    U: Any
    S: Any
    V: Any
    energy: float


def column_blocks(n: int, n_blocks: int | None = None, block_cols: int | None = None) -> list[tuple[int, int]]:
    """Split ``range(n)`` into contiguous ``(start, stop)`` blocks, by count or by width.

    With ``n_blocks`` the widths differ by at most one; with ``block_cols`` all blocks but the last have that
    width. With neither, blocks are :data:`DEFAULT_BLOCK_COLS` wide.
    """
    if n_blocks is not None and block_cols is not None:
        raise ValueError("give n_blocks or block_cols, not both")
    if n_blocks is not None:
        if int(n_blocks) != n_blocks or not 1 <= n_blocks <= n:
            raise ValueError(f"n_blocks must be an integer in [1, n={n}], got {n_blocks!r}")
        edges = [round(i * n / n_blocks) for i in range(int(n_blocks) + 1)]
        return list(zip(edges[:-1], edges[1:]))
    width = DEFAULT_BLOCK_COLS if block_cols is None else block_cols
    if int(width) != width or width < 1:
        raise ValueError(f"block_cols must be a positive integer, got {block_cols!r}")
    width = int(width)
    return [(a, min(a + width, n)) for a in range(0, n, width)]


def reduce_eigenspaces(spaces, keep: int, merge: str = "tree", split_every: int = 2) -> Eigenspace:
    """Reduce block eigenspaces to one, by a ``split_every``-ary tree or sequentially (the seed's order)."""
    if merge not in MERGE_ORDERS:
        raise ValueError(f"merge must be one of {MERGE_ORDERS}, got {merge!r}")
    combine = partial(merge_all, keep=keep)
    if merge == "sequential":
        return combine(spaces)
    return tree_reduce(spaces, combine, split_every)


def leading_basis(space: Eigenspace, k: int, seed: int = 0):
    """The first ``k`` columns of a merged eigenspace's U, completed with orthonormal columns if it has
    fewer (possible only when the data has fewer than k independent directions).

    The completion comes from a Householder QR of ``[U, G]`` with ``G`` a seeded Gaussian draw: Q is
    orthogonal to rounding however ill-conditioned the draw is, and its first columns span U, so the new
    columns are orthogonal to U to rounding. (Projecting U out of ``G`` and then orthonormalizing it would
    multiply the remaining overlap by the condition number of the projected draw, which is unbounded in
    distribution when the completion is square, i.e. when ``k = m``.)
    """
    xp = namespace(space.U)
    u = space.U[:, :k]
    have = u.shape[1]
    missing = k - have
    if missing <= 0:
        return u
    rng = np.random.default_rng([int(seed), 2**31 - 1])
    extra = xp.asarray(rng.standard_normal((u.shape[0], missing)))
    q, _ = xp.linalg.qr(xp.concatenate([u, extra], axis=1))
    return xp.concatenate([u, q[:, have:k]], axis=1)


def block_pca(M, k: int, *, n_blocks: int | None = None, block_cols: int | None = None, iters: int = 15,
              keep: int | None = None, merge: str = "tree", split_every: int = 2, seed: int = 0) -> PCAResult:
    """Truncated PCA of the columns of ``M`` by the block method (EM-PCA per block, merge, project).

    Parameters
    ----------
    M : array of shape (m, n), float32 or float64, NumPy or CuPy
        Columns are samples (texels), rows are features (view, light, channel). Not modified.
    k : int
        Number of components, 1 <= k <= min(m, n).
    n_blocks, block_cols : int, optional
        Split the columns into this many blocks, or blocks this wide (default width
        :data:`DEFAULT_BLOCK_COLS`).
    iters : int, default 15
        EM-PCA iterations per block, at least 1 (0 would return the span of each block's random start).
    keep : int, optional
        Components kept by every merge (default 2k; at least k).
    merge : {"tree", "sequential"}
        Binary (``split_every``-ary) merge tree, or the seed's left-to-right order.
    split_every : int, default 2
        Children per node of the merge tree.
    seed : int, default 0
        Seeds each block's random start together with the block index.

    Returns
    -------
    PCAResult
    """
    check_matrix(M, "M")
    m, n = M.shape
    k = check_rank(k, m, n)
    iters = check_iters(iters)
    keep = 2 * k if keep is None else check_rank(keep, 10**18, 10**18, "keep")
    if keep < k:
        raise ValueError(f"keep={keep} must be at least k={k}")
    bounds = column_blocks(n, n_blocks, block_cols)

    spaces = [block_eigenspace(M[:, a:b], k, iters, seed, i, column_offset=a) for i, (a, b) in enumerate(bounds)]
    root = reduce_eigenspaces(spaces, keep, merge, split_every)
    u = leading_basis(root, k, seed)

    projections = [project(M[:, a:b], root.mean, u, block_index=i) for i, (a, b) in enumerate(bounds)]
    final = finish_pca(root, u, stack_r([r_factor(w) for w in projections]), M.dtype)
    xp = namespace(M)
    V = xp.concatenate([rotate(w, final.rotation) for w in projections], axis=0)
    return PCAResult(mean=root.mean.astype(M.dtype), U=final.U.astype(M.dtype), S=final.S.astype(M.dtype),
                     V=V, energy=float(root.energy))
