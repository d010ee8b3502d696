"""The two passes as Dask graphs over a (m, ny, nx) cube of whole-direction chunks."""

from __future__ import annotations

import contextlib
import itertools
import math
from functools import partial, reduce
from operator import add, itemgetter

import dask
import dask.array as da
import numpy as np
from dask.base import tokenize
from dask.sizeof import sizeof

from ..linalg import (block_eigenspace, error_terms, merge_all, project_and_measure, r_factor, reconstruct, rotate,
                      stack_r, tree_reduce)
from ..io.chunks import ChunkStore
from ..linalg._backend import is_cupy, namespace, set_tf32, to_numpy
from ..linalg._validation import first_non_finite
from ..linalg.threads import limit_blas
from ..profiling import stage
from ..linalg.eigenspace import Eigenspace
from ..linalg.empca import (centre_rows, column_sums_of_squares, peak_magnitude, sum_of_squares,
                            takes_row_sweeps)
from .blocks import Block, block_grid
from ..linalg import defaults

BACKENDS = ("numpy", "cupy")


@sizeof.register(Eigenspace)
def _sizeof_eigenspace(space) -> int:
    """Bytes of an eigenspace's arrays (NumPy or CuPy): what the scheduler and the transfer logs count, not
    the 56 bytes of the dataclass object."""
    return int(sum(getattr(a, "nbytes", 8) for a in (space.mean, space.U, space.S, space.energy))) + 64


def _check_backend(backend: str, tf32: bool) -> None:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if tf32 and backend != "cupy":
        raise ValueError("tf32 needs GPU workers (backend 'cupy'): NumPy has no TF32 mode")


def _block_data(cube, store, block: Block, kept=None):
    """What a block task receives: the block kept in worker memory (a future of a ``read-block`` task), the
    :class:`~btfdist.io.chunks.ChunkStore` (the task reads its own chunks, many at once, straight to its
    device) or, without one, dask's slice of the cube."""
    if kept and block.index in kept:
        return kept[block.index]
    return store if store is not None else cube[:, block.y, block.x]


def _load(data, block: Block, backend: str, dtype):
    """A block as an (m, s) matrix of ``dtype`` on the backend's device, and whether the task owns it (a
    fresh buffer it may overwrite, not a view of the caller's array).

    ``data`` is a :class:`~btfdist.io.chunks.ChunkStore` (read here), dask's (m, by, bx) slice of the cube,
    or a block kept in the worker's memory by a ``read-block`` task (:func:`build_reads`): an (m, s) matrix
    already in ``dtype`` on the device, or for a float32 host block a :class:`KeptBlock` holding one; other
    tasks read it too, so it is never owned (pass 1 centres a KeptBlock in place, :func:`_eigenspace`).
    """
    if hasattr(data, "read_block"):   # a ChunkStore, or a CroppedStore over one
        matrix = data.read_block(block.y, block.x, device=backend == "cupy")
        return matrix.astype(dtype, copy=False), True
    if isinstance(data, KeptBlock) or getattr(data, "ndim", None) == 2:   # kept by read-block
        matrix = data.matrix if isinstance(data, KeptBlock) else data
        if (backend == "cupy") != is_cupy(matrix) or matrix.dtype != dtype:
            raise TypeError(f"{block.label()}: a kept block of {type(matrix).__module__} {matrix.dtype}, expected "
                            f"{backend} {np.dtype(dtype)}")
        return matrix, False
    source = data.reshape(data.shape[0], -1)
    block_matrix = np.ascontiguousarray(source, dtype=dtype)
    if backend == "cupy":
        import cupy

        return cupy.asarray(block_matrix), True
    return block_matrix, not np.may_share_memory(block_matrix, source)


def _reading(data):
    """The "read block" stage, except for a block kept in memory (nothing is read)."""
    kept = isinstance(data, KeptBlock) or getattr(data, "ndim", None) == 2
    return contextlib.nullcontext() if kept else stage("read block")


def _read_task(data, block, backend, dtype):
    with stage("read block", device=backend == "cupy"):
        matrix, owned = _load(data, block, backend, dtype)
        if not takes_row_sweeps(matrix):   # CuPy and float64 blocks are kept as they are (and never changed)
            return matrix
        # Pass 1 centres a kept float32 host block in place: never a view of an array dask holds for others.
        return KeptBlock(matrix if owned else matrix.copy())


def build_reads(cube, blocks: list[Block], *, backend: str = "numpy", dtype=np.float32,
                store: ChunkStore | None = None) -> dict:
    """One ``read-block`` task per block whose result, the block as an (m, s) matrix of ``dtype`` on the
    backend's device (a C-ordered float32 host block in a :class:`KeptBlock`, which pass 1 centres in place),
    stays in its worker's memory: pass 1 and pass 2 both use it (one read of the store).

    Parameters
    ----------
    cube : dask.array.Array of shape (m, ny, nx)
        As in :func:`build_fit`.
    blocks : list of Block
        The blocks to read.
    backend : {"numpy", "cupy"}, default "numpy"
        As in :func:`build_fit`.
    dtype : numpy dtype, default float32
        As in :func:`build_fit`.
    store : ChunkStore, optional
        As in :func:`build_fit`.

    Returns
    -------
    dict of int to dask.delayed.Delayed
        By block index. Compute them to futures (``client.compute``) and hand those to :func:`build_fit`
        and :func:`build_projection` as ``kept``; releasing the futures frees the blocks.
    """
    _check_backend(backend, False)
    token = tokenize(cube, store, [(b.y, b.x) for b in blocks], backend, np.dtype(dtype).str)
    return {b.index: dask.delayed(_read_task, pure=True)(_block_data(cube, store, b), b, backend, np.dtype(dtype),
                                                        dask_key_name=f"read-block-{token}-{b.index}")
            for b in blocks}


def check_block_finite(data, block: Block, row_shape) -> None:
    """Raise ValueError naming the first NaN/Inf of a block by view, light, channel and texel.

    Parameters
    ----------
    data : array of shape (m, by, bx) or (m, by * bx), NumPy or CuPy
        The block as read (scanned on its device, :func:`btfdist.linalg._validation.first_non_finite`).
    block : Block
        Where it lies.
    row_shape : tuple of int
        ``(n_view, n_light, n_channel)``.

    Raises
    ------
    ValueError
        With the count of non-finite values and the first one's place.
    """
    found = first_non_finite(data.reshape(data.shape[0], -1))
    if found is None:
        return
    count, row, col, kind = found
    yy, xx = divmod(col, block.x.stop - block.x.start)
    view, light, channel = np.unravel_index(row, row_shape)
    raise ValueError(
        f"{block.label()} contains {count} non-finite value(s); the first is {kind} at view {view}, "
        f"light {light}, channel {channel}, texel y={block.y.start + yy}, x={block.x.start + xx}"
    )


def magnitude_limit(dtype, m: int) -> float:
    """The largest magnitude a block of ``m`` rows may hold for products in ``dtype``
    (:func:`check_block_magnitude`).

    Parameters
    ----------
    dtype : numpy dtype
    m : int

    Returns
    -------
    float
    """
    return float(np.finfo(np.dtype(dtype)).max) / (2 * math.sqrt(max(m, 1)))


def check_block_magnitude(peak: float, dtype, m: int, block: Block) -> None:
    """Raise ValueError when a block's values are too large for products in ``dtype``.

    A column of m rows centred about its mean is at most ``2 sqrt(m) peak`` in norm, and every large product
    of the method (``Q^T A``, ``A^T U`` with orthonormal Q and U) is bounded by such norms: below
    ``finfo(dtype).max / (2 sqrt(m))`` none overflows. (Sums of squares are scaled and never overflow.)

    Parameters
    ----------
    peak : float
        ``max |block|``.
    dtype : numpy dtype
        The dtype of the products.
    m : int
        Rows of the block.
    block : Block
        Where it lies (for the message).

    Raises
    ------
    ValueError
        Naming the block, its largest value, the bound and what to do.

    Examples
    --------
    >>> from btfdist.graph.blocks import Block
    >>> check_block_magnitude(3e38, np.float32, 100, Block(0, slice(0, 1), slice(0, 8)))
    Traceback (most recent call last):
    ...
    ValueError: block 0 (y 0:1, x 0:8) holds values up to 3e+38: too large for float32 products (a centred column of 100 rows overflows them above 1.7e+37); scale the data down, or compress with --dtype float64
    """
    limit = magnitude_limit(dtype, m)
    if peak > limit:
        raise ValueError(f"{block.label()} holds values up to {peak:.3g}: too large for {np.dtype(dtype).name} products "
                         f"(a centred column of {m} rows overflows them above {limit:.2g}); scale the data down, or "
                         "compress with --dtype float64")


def _eigenspace_task(data, block, row_shape, k, iters, seed, backend, dtype, tf32, oversample, tol, solver,
                     coordinates, blas_threads=None):
    with limit_blas(blas_threads), stage("task", blas=True):
        return _eigenspace(data, block, row_shape, k, iters, seed, backend, dtype, tf32, oversample, tol, solver,
                           coordinates)


def _eigenspace(data, block, row_shape, k, iters, seed, backend, dtype, tf32, oversample, tol, solver, coordinates):
    if backend == "cupy":
        set_tf32(tf32)
    with _reading(data):
        matrix, owned = _load(data, block, backend, dtype)
    device = backend == "cupy"
    timer = partial(stage, device=device)
    if not coordinates and takes_row_sweeps(matrix):
        # Checks, mean and energy in the centring's one sweep (linalg.empca.centre_rows); a kept block is
        # centred in place, once, and pass 2 measures it so (KeptBlock).
        with stage("centre"):
            kept = isinstance(data, KeptBlock)
            if kept and data.moments is not None:
                centred, moments = matrix, data.moments
            else:
                centred = matrix if owned or kept else np.empty_like(matrix)
                moments = centre_rows(matrix, out=centred, limit=magnitude_limit(matrix.dtype, matrix.shape[0]))
                if kept:
                    data.moments = moments   # also when it stopped: pass 2 refuses a half-centred block
            if moments.stopped == "non-finite":   # the slabs before the first bad one are finite, centred or not
                check_block_finite(matrix, block, row_shape)
            check_block_magnitude(moments.peak, matrix.dtype, matrix.shape[0], block)
        with stage("EM-PCA"):
            return block_eigenspace(centred, k, iters, seed, block.index, oversample=oversample, tol=tol,
                                    solver=solver, centred=moments, timer=timer)
    with stage("finite check", device=device):
        check_block_finite(matrix, block, row_shape)   # on the device: a host pass would cost more than EM-PCA
        peak = peak_magnitude(matrix)
        check_block_magnitude(peak, matrix.dtype, matrix.shape[0], block)
    with stage("EM-PCA", device=device):
        if not coordinates:
            return block_eigenspace(matrix, k, iters, seed, block.index, oversample=oversample, tol=tol,
                                    solver=solver, check_finite=False, overwrite_block=owned, timer=timer)
        # V in one pass: what the end needs of this block, taken while it is in memory (before centring).
        data_sq = float(sum_of_squares(matrix, peak=peak))
        space, coords = block_eigenspace(matrix, k, iters, seed, block.index, oversample=oversample, tol=tol,
                                         solver=solver, coordinates=True, check_finite=False, overwrite_block=owned,
                                         timer=timer)
        centred = matrix if owned else matrix - space.mean.astype(matrix.dtype)[:, None]
        column_sq = column_sums_of_squares(centred, 2 * peak)   # centred values: at most twice the peak
        return space, (_to_host(space), to_numpy(coords), to_numpy(column_sq), data_sq, peak)


class KeptBlock:
    """A block a ``read-block`` task keeps in its worker's memory for both passes (one read), and what pass 1
    made of it.

    A C-ordered float32 host block is centred in place by its pass-1 task (a centred copy is a fresh
    block-sized allocation, whose first-touch page faults cost more than the centring itself); ``moments``
    then says so, and pass 2 measures the centred values (:func:`btfdist.linalg.project_and_measure`'s
    ``centred``), which is what it makes of a block read again. Other blocks (CuPy, float64) are kept as
    plain arrays, as read: a GPU worker's spilling and memory accounting see the CuPy array itself. A task
    that finds ``moments`` set never centres again, so a task run twice cannot centre twice.

    Parameters
    ----------
    matrix : array of shape (m, s)
        The block in the compute dtype on the backend's device.
    """

    __slots__ = ("matrix", "moments")

    def __init__(self, matrix):
        self.matrix = matrix
        self.moments = None

    def __reduce__(self):   # sent to another worker: the matrix and what pass 1 made of it
        return _rebuild_kept, (self.matrix, self.moments)


def _rebuild_kept(matrix, moments):
    block = KeptBlock(matrix)
    block.moments = moments
    return block


@sizeof.register(KeptBlock)
def _sizeof_kept(block) -> int:
    """Bytes of the matrix and, once pass 1 centred it, its row means: what the worker's memory accounting
    and the transfer logs must see of a kept block."""
    means = block.moments.mean.nbytes if block.moments is not None else 0
    return int(getattr(block.matrix, "nbytes", 0)) + int(means)


def _space_of(output):
    return output[0]


def _kept_of(output):
    return output[1]


def _merge_task(group, keep, blas_threads=None):
    with limit_blas(blas_threads), stage("merge", device=any(is_cupy(space.U) for space in group), blas=True):
        return merge_all(group, keep)


def _to_host(space: Eigenspace) -> Eigenspace:
    return Eigenspace(space.n, to_numpy(space.mean), to_numpy(space.U), to_numpy(space.S),
                      float(to_numpy(space.energy)), tuple(space.iterations))


_NUMBER_WORDS = ("zero one two three four five six seven eight nine ten eleven twelve thirteen fourteen fifteen "
                 "sixteen seventeen eighteen nineteen").split()
_TENS_WORDS = "twenty thirty forty fifty sixty seventy eighty ninety".split()


def level_word(level: int) -> str:
    """A tree level spelled in words, so that it survives in a task's prefix.

    dask's ``key_split`` drops a key's words from the first one with a digit: ``merge-2-...`` would show as
    ``merge``.

    Parameters
    ----------
    level : int
        The level, 0 to 99.

    Returns
    -------
    str
        Lower-case English words, hyphenated above twenty.

    Raises
    ------
    ValueError
        For a level of 100 or more.

    Examples
    --------
    >>> level_word(1), level_word(21)
    ('one', 'twenty-one')
    """
    if level < 20:
        return _NUMBER_WORDS[level]
    tens, units = divmod(level, 10)
    if level >= 100:
        raise ValueError(f"a merge tree of {level} levels: split-every or the blocks are wrong")
    return _TENS_WORDS[tens - 2] + (f"-{_NUMBER_WORDS[units]}" if units else "")


def _named_tree(items, func, prefix: str, token: str, split_every: int, *args, checkpoint=None, ranges=None,
                backend: str = "numpy"):
    """tree_reduce over delayed values with readable, unique task keys ``<prefix>-<level>-<token>-<j>``: the
    level (in words, 1 above the leaves) is part of the prefix the dashboard shows (``merge-two``).

    With a :class:`~btfdist.runtime.checkpoint.Checkpoint` (and ``ranges``: the first and last block of each item, by
    key), every node saves its result as ``node-<first>-<last>``, and a node saved by an earlier run is
    loaded instead (``checkpoint-merge`` task): its whole subtree is then out of the graph.
    """
    counter = itertools.count()
    levels = {}
    ranges = dict(ranges or {})
    saved = set(checkpoint.names()) if checkpoint is not None else set()

    def combine(group):
        level = 1 + max(levels.get(getattr(item, "key", None), 0) for item in group)
        j = next(counter)
        key = f"{prefix}-{level_word(level)}-{token}-{j}"
        if checkpoint is None:
            node = dask.delayed(func, pure=True)(list(group), *args, dask_key_name=key)
        else:
            covered = [ranges[item.key] for item in group]
            span = (min(lo for lo, _ in covered), max(hi for _, hi in covered))
            name = f"node-{span[0]}-{span[1]}"
            if name in saved:
                node = dask.delayed(checkpoint.load_on, pure=True)(name, backend,
                                                          dask_key_name=f"checkpoint-merge-{token}-{j}")
            else:
                node = dask.delayed(checkpoint.saving(func, name), pure=True)(list(group), *args,
                                                                               dask_key_name=key)
            ranges[node.key] = span
        levels[node.key] = level
        return node

    return tree_reduce(items, combine, split_every)


def build_fit(cube, blocks: list[Block], row_shape, *, k: int, iters: int = defaults.ITERS, keep: int | None = None,
              split_every: int = defaults.SPLIT_EVERY, seed: int = defaults.SEED, backend: str = "numpy",
              dtype=np.float32, store: ChunkStore | None = None, tf32: bool = False,
              oversample: int = defaults.OVERSAMPLE, tol: float | None = defaults.TOL, solver: str = defaults.SOLVER,
              merge: str = defaults.MERGE, coordinates: bool = False, checkpoint=None, kept: dict | None = None,
              blas_threads: int | None = None):
    """Pass 1: one ``empca-block`` task per block and a tree of merges over them (task prefixes
    ``merge-one``, ``merge-two``, ... by level; ``merge-chain`` in the sequential order).

    With ``checkpoint`` (a :class:`~btfdist.runtime.checkpoint.Checkpoint`), every block eigenspace and tree node is
    saved by its task, and those an earlier run saved are loaded instead of computed. Building it computes
    nothing.

    Parameters
    ----------
    cube : dask.array.Array of shape (m, ny, nx)
        The raw BTF (:func:`btfdist.io.reader.as_cube`).
    blocks : list of Block
        The plan (:func:`~btfdist.graph.blocks.plan_blocks`).
    row_shape : tuple of int
        ``(n_view, n_light, n_channel)``, for error messages.
    k : int
        Wanted components per block (each computes ``k + oversample``).
    iters : int, default :data:`btfdist.linalg.defaults.ITERS`
        Most EM-PCA iterations per block (the stopping rule's cap).
    keep : int, optional
        Components each merge keeps (default 2k).
    split_every : int, default 2
        Children per merge node.
    seed : int, default 0
        Seeds every block's start together with its index.
    backend : {"numpy", "cupy"}, default "numpy"
        Array library of the block tasks.
    dtype : numpy dtype, default float32
        Dtype of the big products.
    store : ChunkStore, optional
        The cube's own chunk files: each block task reads its chunks itself instead of receiving them
        through dask (``cube`` then only gives shapes).
    tf32 : bool, default False
        Let the float32 products of CuPy blocks use TF32 tensor cores.
    oversample : int, default :data:`btfdist.linalg.defaults.OVERSAMPLE`
        Extra columns per block; blocks hand ``k + oversample`` components to the merges.
    tol : float, optional
        The stopping rule of :func:`~btfdist.linalg.block_eigenspace` (None or 0: every iteration).
    solver : {"em", "randomized", "exact"}, default "em"
        Per-block solver.
    merge : {"tree", "sequential"}, default "tree"
        A ``split_every``-ary tree, or the seed's left-to-right chain.
    coordinates : bool, default False
        V in one pass: also keep what the end needs of every block (see Returns).
    checkpoint : btfdist.runtime.checkpoint.Checkpoint, optional
        Where block eigenspaces and tree nodes are saved, and loaded from when an earlier run saved them
        (the tree merge order and V by projection only: a one-pass run keeps block coordinates in memory).
    kept : dict of int to distributed.Future, optional
        Blocks already read into the workers' memory (:func:`build_reads`), by block index: their tasks
        take the kept matrix instead of reading the store (a float32 host block is centred in place, once:
        :class:`KeptBlock`).
    blas_threads : int, optional
        BLAS threads of every task (:func:`btfdist.linalg.threads.limit_blas`): its share of its host's cores.
        None leaves the workers' setting as it is.

    Returns
    -------
    dask.delayed.Delayed or (Delayed, Delayed)
        Of the host :class:`~btfdist.linalg.Eigenspace` of all columns about their mean (its ``iterations``
        are each block's, in block order). With ``coordinates``, also a delayed list with, per block, its own
        host eigenspace, its coordinates in it (c x s), its centred columns' squared norms, ``||M_i||_F^2`` and
        ``max |M_i|``: all that :func:`~btfdist.linalg.project.one_pass_projections` needs, without a
        second read.
    """
    _check_backend(backend, tf32)
    keep = 2 * k if keep is None else keep
    kept = dict(kept or {})
    token = tokenize(cube, store, [(b.y, b.x) for b in blocks], k, iters, keep, split_every, seed, backend,
                     np.dtype(dtype).str, tf32, oversample, tol, solver, merge,
                     sorted((i, getattr(f, "key", f)) for i, f in kept.items()))
    if kept and coordinates:
        raise ValueError("V in one pass reads the data once already: it keeps no blocks")
    if checkpoint is not None and (coordinates or merge != "tree"):
        raise ValueError("checkpoints (--resume) need V by projection and the tree merge order")
    saved = set(checkpoint.names()) if checkpoint is not None else set()
    spaces = []
    for b in blocks:
        name = f"block-{b.index}"
        if name in saved:   # finished by an earlier run: read back, not recomputed
            spaces.append(dask.delayed(checkpoint.load_on, pure=True)(name, backend,
                                                             dask_key_name=f"checkpoint-block-{token}-{b.index}"))
            continue
        task = _eigenspace_task if checkpoint is None else checkpoint.saving(_eigenspace_task, name)
        spaces.append(dask.delayed(task, pure=True)(
            _block_data(cube, store, b, kept), b, tuple(row_shape), k, iters, seed, backend, np.dtype(dtype), tf32,
            oversample, tol, solver, coordinates, blas_threads, dask_key_name=f"empca-block-{token}-{b.index}"))
    kept = None
    if coordinates:
        outputs = spaces
        spaces = [dask.delayed(_space_of, pure=True)(o, dask_key_name=f"space-{token}-{j}")
                  for j, o in enumerate(outputs)]
        kept = dask.delayed(list, pure=True)([dask.delayed(_kept_of, pure=True)(o, dask_key_name=f"kept-{token}-{j}")
                                              for j, o in enumerate(outputs)], dask_key_name=f"kept-{token}")
    if merge == "sequential":
        root = spaces[0]
        for j, other in enumerate(spaces[1:]):
            root = dask.delayed(_merge_task, pure=True)([root, other], keep, blas_threads,
                                                        dask_key_name=f"merge-chain-{token}-{j}")
    else:
        ranges = {space.key: (b.index, b.index) for space, b in zip(spaces, blocks)}
        root = _named_tree(spaces, _merge_task, "merge", token, split_every, keep, blas_threads, checkpoint=checkpoint,
                           ranges=ranges, backend=backend)
    root = dask.delayed(_to_host, pure=True)(root, dask_key_name=f"eigenspace-{token}")
    return root if kept is None else (root, kept)


def _project_task(data, block, mean, U, backend, dtype, tf32=False, residuals=False, blas_threads=None):
    with limit_blas(blas_threads), stage("task", blas=True):
        return _project(data, block, mean, U, backend, dtype, tf32, residuals)


def _project(data, block, mean, U, backend, dtype, tf32, residuals):
    if backend == "cupy":
        set_tf32(tf32)
    with _reading(data):
        m, owned = _load(data, block, backend, dtype)
    xp = namespace(m)
    centred = data.moments if isinstance(data, KeptBlock) else None   # centred in place by pass 1
    with stage("projection", device=backend == "cupy"):
        W, terms, resid = project_and_measure(m, xp.asarray(mean), xp.asarray(U), block_index=block.index,
                                              return_residuals=True, centred=centred, overwrite_block=owned)
        R = r_factor(W)
    shape = (block.y.stop - block.y.start, block.x.stop - block.x.start, W.shape[1])
    with stage("W to host"):
        out = to_numpy(W).reshape(shape), to_numpy(R), terms
        return (*out, to_numpy(resid).reshape(shape[:2])) if residuals else out


def _shared(value, name):
    """One graph key for a value every task reads: arrays are delayed once; futures (already scattered to
    the workers, which keeps a large U out of the graph itself) are used as they are."""
    if hasattr(value, "key") or dask.is_dask_collection(value):
        return value
    return dask.delayed(value, name=name)


def build_projection(cube, blocks: list[Block], mean, U, *, split_every: int = defaults.SPLIT_EVERY,
                     backend: str = "numpy",
                     dtype=np.float32, n_components: int | None = None, store: ChunkStore | None = None,
                     tf32: bool = False, residuals: bool = False, kept: dict | None = None,
                     blas_threads: int | None = None):
    """Pass 2: one ``project`` task per block against the shared ``mean`` and ``U``.

    Compute the three results together so each block is read once.

    Parameters
    ----------
    cube : dask.array.Array of shape (m, ny, nx)
        As in :func:`build_fit`.
    blocks : list of Block
        As in :func:`build_fit`.
    mean : array of shape (m,) or a future of one
        The global mean (an array is delayed once into the graph; a future, already scattered to the
        workers, keeps it out of the graph).
    U : array of shape (m, k) or a future of one
        The basis to project on.
    split_every : int, default 2
        Children per node of the R-factor tree.
    backend : {"numpy", "cupy"}, default "numpy"
        As in :func:`build_fit`.
    dtype : numpy dtype, default float32
        As in :func:`build_fit`.
    n_components : int, optional
        k, needed when ``U`` is a future.
    store : ChunkStore, optional
        As in :func:`build_fit`.
    tf32 : bool, default False
        As in :func:`build_fit`.
    residuals : bool, default False
        Also return each texel's squared residual (a fourth value).
    kept : dict of int to distributed.Future, optional
        Blocks pass 1 kept in the workers' memory (:func:`build_reads`), by block index: projected where
        they are, without reading the store again (the others are read).
    blas_threads : int, optional
        As in :func:`build_fit`.

    Returns
    -------
    W : dask.array.Array of shape (ny, nx, k)
        The projections (V S before the final rotation).
    R : dask.delayed.Delayed
        The R factor of all of W (a tree of small QRs).
    terms : dask.delayed.Delayed
        The summed :class:`~btfdist.linalg.ErrorTerms`.
    residual_map : dask.delayed.Delayed
        Only with ``residuals``: a float64 NumPy array (ny, nx) of each texel's squared residual, from which
        the error of every prefix of the final factors is exact
        (:func:`btfdist.graph.diagnostics.build_prefix_rmse`).
    """
    k = int(U.shape[1]) if hasattr(U, "shape") else int(n_components)
    _check_backend(backend, tf32)
    kept = dict(kept or {})
    token = tokenize(cube, store, [(b.y, b.x) for b in blocks], mean, U, backend, np.dtype(dtype).str, tf32,
                     residuals, sorted((i, getattr(f, "key", f)) for i, f in kept.items()))
    mean_d = _shared(mean, f"global-mean-{token}")
    u_d = _shared(U, f"merged-basis-{token}")
    outputs = {
        b.index: dask.delayed(_project_task, pure=True, nout=4 if residuals else 3)(
            _block_data(cube, store, b, kept), b, mean_d, u_d, backend, np.dtype(dtype), tf32, residuals, blas_threads,
            dask_key_name=f"project-{token}-{b.index}")
        for b in blocks
    }
    # da.block nests lists per axis (y, x, component): the innermost list holds the one component chunk.
    tiles = [[[da.from_delayed(dask.delayed(itemgetter(0))(outputs[b.index], dask_key_name=f"w-{token}-{b.index}"),
                               shape=(b.y.stop - b.y.start, b.x.stop - b.x.start, k), dtype=np.dtype(dtype))]
              for b in row] for row in block_grid(blocks)]
    W = da.block(tiles)
    rs = [dask.delayed(itemgetter(1))(outputs[b.index], dask_key_name=f"r-{token}-{b.index}") for b in blocks]
    R = _named_tree(rs, partial(_limited, stack_r, blas_threads), "r-merge", token, split_every)
    terms = [dask.delayed(itemgetter(2))(outputs[b.index], dask_key_name=f"terms-{token}-{b.index}") for b in blocks]
    total = dask.delayed(lambda ts: reduce(add, ts), pure=True)(terms, dask_key_name=f"error-terms-{token}")
    if not residuals:
        return W, R, total
    # Delayed, not a dask array: array graph optimization would fuse copies of the project tasks into it.
    res = [dask.delayed(itemgetter(3))(outputs[b.index], dask_key_name=f"res-{token}-{b.index}") for b in blocks]
    shape = (int(cube.shape[1]), int(cube.shape[2]))
    residual_map = dask.delayed(_residual_map, pure=True)(res, [(b.y, b.x) for b in blocks], shape,
                                                          dask_key_name=f"residual-map-{token}")
    return W, R, total, residual_map


def _residual_map(tiles, places, shape):
    out = np.empty(shape, dtype=np.float64)
    for tile, (ys, xs) in zip(tiles, places):
        out[ys, xs] = tile
    return out


def _limited(func, blas_threads, *args):
    """``func(*args)`` with at most ``blas_threads`` BLAS threads (a small task's body)."""
    with limit_blas(blas_threads):
        return func(*args)


def limited(func, blas_threads: int | None):
    """A task function: ``func`` with at most ``blas_threads`` BLAS threads (``func`` itself for None).

    Parameters
    ----------
    func : callable
        The task's function (positional arguments only).
    blas_threads : int or None
        As in :func:`build_fit`.

    Returns
    -------
    callable
    """
    return func if blas_threads is None else partial(_limited, func, blas_threads)


def rotate_store(W, rotation, blas_threads: int | None = None):
    """V from the stored projections: ``W @ rotation`` block by block (reads W, never the data), one
    ``rotate-v`` task per block of W.

    The layer is a plain (materialized) one, not a blockwise ``map_blocks``: dask fuses blockwise layers into
    the writer's tasks (and ``da.store`` optimizes its sources itself), which would rename them, so the
    dashboard would never show V being made.

    Parameters
    ----------
    W : dask.array.Array of shape (ny, nx, k)
        The projections of pass 2.
    rotation : array of shape (k, k)
        :attr:`btfdist.linalg.Projection.rotation`.
    blas_threads : int, optional
        As in :func:`build_fit`.

    Returns
    -------
    dask.array.Array of shape (ny, nx, k)
    """
    from dask.highlevelgraph import HighLevelGraph

    rotation = np.asarray(rotation)
    if W.numblocks[-1] != 1:
        W = W.rechunk({W.ndim - 1: -1})
    # The rotation may keep fewer columns than W has (a rank chosen by target keeps a prefix).
    # A name of its own per W and rotation: two runs on one client must not share keys.
    name = f"rotate-v-{tokenize(W, rotation)}"
    layer = {(name, *index): (_limited, rotate, blas_threads, (W.name, *index), rotation)
             for index in np.ndindex(*W.numblocks)}
    graph = HighLevelGraph.from_collections(name, layer, dependencies=[W])
    chunks = (*W.chunks[:-1], (rotation.shape[1],))
    return da.Array(graph, name, chunks, meta=W._meta)


def _evaluate_task(data, V, mean, U, S, block, row_shape, blas_threads=None):
    with limit_blas(blas_threads):
        return _evaluate(data, V, mean, U, S, block, row_shape)


def _evaluate(data, V, mean, U, S, block, row_shape):
    m, _ = _load(data, block, "numpy", np.promote_types(data.dtype, np.float32))
    check_block_finite(m, block, row_shape)   # a NaN would otherwise come out as a NaN error, not a message
    approx = reconstruct(mean, U, S, V.reshape(-1, V.shape[-1]))
    return error_terms(m, approx, mean)


def build_evaluate(cube, blocks: list[Block], mean, U, S, V, *, row_shape, store: ChunkStore | None = None,
                   blas_threads: int | None = None):
    """The error of ``mean + U diag(S) V^T`` (:func:`btfdist.linalg.reconstruct`) against the cube, one
    ``evaluate-block`` task per block.

    Parameters
    ----------
    cube : dask.array.Array of shape (m, ny, nx)
        As in :func:`build_fit`.
    blocks : list of Block
        As in :func:`build_fit`.
    mean : array of shape (m,) or a future of one
        float64.
    U : array of shape (m, k) or a future of one
        float64.
    S : array of shape (k,) or a future of one
        float64.
    V : dask.array.Array of shape (ny, nx, k)
        The compressed BTF's V.
    row_shape : tuple of int
        ``(n_view, n_light, n_channel)``: a block holding NaN/Inf fails naming its first one
        (:func:`check_block_finite`).
    store : ChunkStore, optional
        As in :func:`build_fit`.
    blas_threads : int, optional
        As in :func:`build_fit`.

    Returns
    -------
    dask.delayed.Delayed
        Of the summed :class:`~btfdist.linalg.ErrorTerms`.
    """
    token = tokenize(cube, store, [(b.y, b.x) for b in blocks], mean, U, S)
    mean_d = _shared(mean, f"eval-mean-{token}")
    u_d = _shared(U, f"eval-u-{token}")
    s_d = _shared(S, f"eval-s-{token}")
    terms = [
        dask.delayed(_evaluate_task, pure=True)(_block_data(cube, store, b), V[b.y, b.x], mean_d, u_d, s_d, b,
                                                tuple(row_shape), blas_threads,
                                                dask_key_name=f"evaluate-block-{token}-{b.index}")
        for b in blocks
    ]
    return dask.delayed(lambda ts: reduce(add, ts), pure=True)(terms, dask_key_name=f"evaluate-total-{token}")
