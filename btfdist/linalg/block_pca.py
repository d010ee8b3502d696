"""In-memory driver: the whole method on one NumPy or CuPy matrix, block by block."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np

from . import defaults
from ._backend import is_cupy, namespace, set_tf32
from ._validation import check_iters, check_matrix, check_oversample, check_rank, check_solver, check_tol
from .eigenspace import Eigenspace
from .empca import block_eigenspace, products
from .merge import merge_all, tree_reduce
from .threads import default_share, limit_blas
from .project import coordinates_in, finish_pca, project, r_factor, rotate, stack_r

# The defaults and choices of every knob live in btfdist.linalg.defaults.
DEFAULT_BLOCK_COLS = defaults.BLOCK_COLS
MERGE_ORDERS, V_MODES, COMPUTE_DTYPES = defaults.MERGE_ORDERS, defaults.V_MODES, defaults.COMPUTE_DTYPES
DEFAULT_ITERS, DEFAULT_TOL, DEFAULT_OVERSAMPLE = defaults.ITERS, defaults.TOL, defaults.OVERSAMPLE


def default_keep(k: int, oversample: int) -> int:
    """Components each merge keeps when ``keep`` is not given.

    Parameters
    ----------
    k : int
        Components wanted.
    oversample : int
        Extra columns per block.

    Returns
    -------
    int
        ``max(2k, k + oversample)``: every component a block hands up survives the first merge.

    Examples
    --------
    >>> default_keep(24, 20), default_keep(8, 20)
    (48, 28)
    """
    return max(2 * int(k), int(k) + int(oversample))


def check_options(k: int, m: int, n: int, *, iters=DEFAULT_ITERS, tol=DEFAULT_TOL, oversample=DEFAULT_OVERSAMPLE,
                  keep=None, merge: str = defaults.MERGE, split_every=defaults.SPLIT_EVERY, solver: str = defaults.SOLVER,
                  v: str = defaults.V, dtype=None) -> dict:
    """Every numerical option of the block method checked and normalized (defaults filled in).

    Parameters
    ----------
    k : int
        Components wanted.
    m, n : int
        Rows and columns of the matrix.
    iters, tol, oversample, keep, merge, split_every, solver, v, dtype : optional
        As in :func:`block_pca`.

    Returns
    -------
    dict
        The options by name (``split_every``, ``keep`` filled in; ``dtype`` None for the data's).

    Raises
    ------
    ValueError, TypeError
        A one-line message naming the option and what it accepts.

    Examples
    --------
    >>> check_options(8, 100, 1000, oversample=10)["keep"]
    18
    >>> check_options(8, 100, 1000, solver="svd")
    Traceback (most recent call last):
    ...
    ValueError: solver must be one of em, randomized, exact, got 'svd'
    """
    k = check_rank(k, m, n)
    oversample = check_oversample(oversample)
    keep = default_keep(k, oversample) if keep is None else check_rank(keep, 10**18, 10**18, "keep")
    if keep < k:
        raise ValueError(f"keep={keep} must be at least k={k}")
    if merge not in MERGE_ORDERS:
        raise ValueError(f"merge must be one of {MERGE_ORDERS}, got {merge!r}")
    if isinstance(split_every, bool) or int(split_every) != split_every or split_every < 2:
        raise ValueError(f"split_every must be an integer >= 2, got {split_every!r}")
    if v not in V_MODES:
        raise ValueError(f"v must be one of {', '.join(V_MODES)}, got {v!r}")
    if dtype is not None and str(np.dtype(dtype)) not in COMPUTE_DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(COMPUTE_DTYPES)}, got {dtype!r}")
    return dict(k=k, iters=check_iters(iters), tol=check_tol(tol), oversample=oversample, keep=keep, merge=merge,
                split_every=int(split_every), solver=check_solver(solver), v=v,
                dtype=None if dtype is None else str(np.dtype(dtype)))


@dataclass(frozen=True)
class PCAResult:
    """``M ~ mean + U diag(S) V^T``.

    All four arrays are in the compute dtype and on the input's device.

    Parameters
    ----------
    mean : array of shape (m,)
        Mean of the columns of M.
    U : array of shape (m, k)
        Orthonormal columns; signs are deterministic (each column's largest entry is positive).
    S : array of shape (k,)
        Singular values, descending.
    V : array of shape (n, k)
        Orthonormal columns (those for S = 0 are zero).
    energy : float
        ``||M - mean||_F^2``, so ``sum(S**2) / energy`` is the captured energy.
    iterations : tuple of int
        Iterations each block ran (block order; 0 for an exact SVD).
    products : float
        Block-sized products per block, averaged over the blocks (each one sweep over a block in memory),
        both passes: ``2 iterations + 1`` for EM-PCA, one more for the projection.
    passes : int
        Passes over the data: 2 with V by projection, 1 in one pass.
    options : dict
        Every option the run used, after defaults (what a store's attrs record).
    """

    mean: Any
    U: Any
    S: Any
    V: Any
    energy: float
    iterations: tuple = ()
    products: float = 0.0
    passes: int = 2
    options: dict = field(default_factory=dict)


def column_blocks(n: int, n_blocks: int | None = None, block_cols: int | None = None) -> list[tuple[int, int]]:
    """Split ``range(n)`` into contiguous ``(start, stop)`` blocks, by count or by width.

    With ``n_blocks`` the widths differ by at most one; with ``block_cols`` all blocks but the last have that
    width. With neither, blocks are :data:`DEFAULT_BLOCK_COLS` wide.

    Parameters
    ----------
    n : int
        Number of columns.
    n_blocks : int, optional
        Number of blocks, in [1, n].
    block_cols : int, optional
        Width of each block (positive).

    Returns
    -------
    list of (int, int)
        ``(start, stop)`` pairs covering ``range(n)`` in order.

    Raises
    ------
    ValueError
        If both are given, or either is out of range.

    Examples
    --------
    >>> column_blocks(10, n_blocks=3)
    [(0, 3), (3, 7), (7, 10)]
    >>> column_blocks(10, block_cols=4)
    [(0, 4), (4, 8), (8, 10)]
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


def reduce_eigenspaces(spaces, keep: int, merge: str = defaults.MERGE,
                       split_every: int = defaults.SPLIT_EVERY) -> Eigenspace:
    """Reduce block eigenspaces to one, by a ``split_every``-ary tree or sequentially (the seed's order).

    Parameters
    ----------
    spaces : sequence of Eigenspace
        The block eigenspaces, in block order.
    keep : int
        Components each merge keeps.
    merge : {"tree", "sequential"}
        The reduction order.
    split_every : int
        Children per tree node.

    Returns
    -------
    Eigenspace
        Of all the blocks' columns.

    Raises
    ------
    ValueError
        For an unknown ``merge``.
    """
    if merge not in MERGE_ORDERS:
        raise ValueError(f"merge must be one of {MERGE_ORDERS}, got {merge!r}")
    combine = partial(merge_all, keep=keep)
    if merge == "sequential":
        return combine(spaces)
    return tree_reduce(spaces, combine, split_every)


def leading_basis(space: Eigenspace, k: int, seed: int = defaults.SEED):
    """The first ``k`` columns of a merged eigenspace's U, completed with orthonormal columns if it has fewer.

    Fewer is possible only when the data has fewer than k independent directions.

    The completion comes from a Householder QR of ``[U, G]`` with ``G`` a seeded Gaussian draw: Q is
    orthogonal to rounding however ill-conditioned the draw is, and its first columns span U, so the new
    columns are orthogonal to U to rounding. (Projecting U out of ``G`` and then orthonormalizing it would
    multiply the remaining overlap by the condition number of the projected draw, which is unbounded in
    distribution when the completion is square, i.e. when ``k = m``.)

    Parameters
    ----------
    space : Eigenspace
        The merged eigenspace.
    k : int
        Columns wanted (at most m).
    seed : int
        Seeds the Gaussian draw of the completion.

    Returns
    -------
    array of shape (m, k)
        Orthonormal columns, on ``space.U``'s device; ``space.U[:, :k]`` itself when it has k columns.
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


def block_pca(M, k: int, *, n_blocks: int | None = None, block_cols: int | None = None,
              iters: int = DEFAULT_ITERS, tol: float | None = DEFAULT_TOL, oversample: int = DEFAULT_OVERSAMPLE,
              keep: int | None = None, merge: str = defaults.MERGE, split_every: int = defaults.SPLIT_EVERY,
              solver: str = defaults.SOLVER, v: str = defaults.V, dtype=None, tf32: bool = False,
              seed: int = defaults.SEED, blas_threads: int | None = None) -> PCAResult:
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
    iters : int, default :data:`DEFAULT_ITERS`
        Most iterations per block, at least 1 (0 would return the span of each block's random start).
    tol : float or None, default :data:`DEFAULT_TOL`
        Stop a block's iterations once its leading-k subspace moves by a principal angle of sine at most
        ``tol`` between two iterations; None runs all ``iters``.
    oversample : int, default :data:`DEFAULT_OVERSAMPLE`
        Extra columns p per block: blocks compute and hand ``k + p`` components to the merges, the cut to k
        happens once, after the merge root.
    keep : int, optional
        Components kept by every merge (default :func:`default_keep`; at least k).
    merge : {"tree", "sequential"}
        Binary (``split_every``-ary) merge tree, or the seed's left-to-right order.
    split_every : int, default 2
        Children per node of the merge tree.
    solver : {"em", "randomized", "exact"}
        Per-block solver (:func:`~btfdist.linalg.block_eigenspace`).
    v : {"projection", "one-pass"}
        V by projecting the data on the final U (a second pass, exact within span(U)), or from each block's
        coordinates in its own ``k + p`` subspace, kept from pass 1 and rotated into the final U (one pass;
        loses each block's tail beyond its ``k + p`` components).
    dtype : {None, "float32", "float64"}
        Compute dtype of the large products (None: M's dtype). Small factors are float64 throughout.
    tf32 : bool, default False
        CuPy float32 only: the products on TF32 tensor cores.
    seed : int, default 0
        Seeds each block's random start together with the block index.
    blas_threads : int, optional
        BLAS threads of the computation (:func:`btfdist.linalg.threads.limit_blas`); default its share
        (:func:`btfdist.linalg.threads.default_share`): the cores, or inside a task of threads that run at
        once, the cores over those threads.

    Returns
    -------
    PCAResult
        With the iterations each block ran, the products and passes it took, and the options used.
    """
    check_matrix(M, "M")
    m, n = M.shape
    opts = check_options(k, m, n, iters=iters, tol=tol, oversample=oversample, keep=keep, merge=merge,
                         split_every=split_every, solver=solver, v=v, dtype=dtype)
    k = opts["k"]
    if tf32 and not (is_cupy(M) and np.dtype(opts["dtype"] or M.dtype) == np.float32):
        raise ValueError("tf32 needs a CuPy float32 computation: NumPy has no TF32 mode")
    compute = np.dtype(opts["dtype"] or M.dtype)
    bounds = column_blocks(n, n_blocks, block_cols)
    xp = namespace(M)
    if is_cupy(M):
        set_tf32(bool(tf32))
    threads = default_share() if blas_threads is None else int(blas_threads)
    with limit_blas(threads):
        try:
            def block(a, b):
                return M[:, a:b].astype(compute, copy=False)

            fits = [block_eigenspace(block(a, b), k, opts["iters"], seed, i, oversample=opts["oversample"],
                                     tol=opts["tol"], solver=opts["solver"], coordinates=opts["v"] == "one-pass",
                                     column_offset=a)
                    for i, (a, b) in enumerate(bounds)]
            spaces = [f[0] for f in fits] if opts["v"] == "one-pass" else fits
            root = reduce_eigenspaces(spaces, opts["keep"], opts["merge"], opts["split_every"])
            u = leading_basis(root, k, seed)
            if opts["v"] == "one-pass":
                projections = [coordinates_in(sp.U, co, sp.mean, root.mean, u) for sp, co in fits]
            else:
                projections = [project(block(a, b), root.mean, u, block_index=i) for i, (a, b) in enumerate(bounds)]
            final = finish_pca(root, u, stack_r([r_factor(w) for w in projections]), compute)
            V = xp.concatenate([rotate(w, final.rotation) for w in projections], axis=0)
        finally:
            if is_cupy(M) and tf32:
                set_tf32(False)
    passes = 1 if opts["v"] == "one-pass" else 2
    n_products = sum(products(i, opts["solver"]) for i in root.iterations) / len(bounds) + (passes == 2)
    opts.update(dtype=compute.name, tf32=bool(tf32), seed=int(seed), n_blocks=len(bounds), blas_threads=threads)
    return PCAResult(mean=root.mean.astype(compute), U=final.U.astype(compute), S=final.S.astype(compute),
                     V=V, energy=float(root.energy), iterations=tuple(root.iterations),
                     products=n_products, passes=passes, options=opts)
