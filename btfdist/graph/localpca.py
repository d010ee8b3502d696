"""Dask graphs of LocalPCA: clustering rounds over texel blocks of the coordinates, and the two passes over M
that fit each cluster's eigenspace and project its texels.

Only wiring lives here: every number is computed by :mod:`btfdist.linalg.localpca`.
"""

from __future__ import annotations

import itertools
from functools import partial, reduce
from operator import add, attrgetter

import dask
import dask.array as da
import numpy as np
from dask.base import tokenize

from ..io.chunks import ChunkStore
from ..linalg import error_terms, merge_all
from ..linalg._backend import namespace, to_numpy
from ..linalg.eigenspace import Eigenspace
from ..linalg.localpca import (LocalModel, StepResult, block_cluster_eigenspaces, cluster_step, merge_candidates,
                               merge_cluster_spaces, project_and_measure_clusters, reconstruct_clusters)
from ..linalg.merge import tree_reduce
from ..profiling import stage
from .blocks import Block, block_grid
from .compress import _block_data, _check_backend, _load, _shared, check_block_finite, limited
from ..linalg import defaults

__all__ = ["build_cluster_evaluate", "build_cluster_fit", "build_cluster_projection", "build_round"]


def _named_tree(items, func, prefix: str, split_every: int):
    """tree_reduce over delayed values with readable, unique task keys ``prefix-<j>``."""
    counter = itertools.count()

    def combine(group):
        return dask.delayed(func, pure=True)(list(group), dask_key_name=f"{prefix}-{next(counter)}")

    return tree_reduce(items, combine, split_every)


def _device(array, backend: str):
    if backend == "cupy":
        import cupy

        return cupy.asarray(array)
    return array


def _space_to_host(space):
    if space is None:
        return None
    return Eigenspace(space.n, to_numpy(space.mean), to_numpy(space.U), to_numpy(space.S),
                      float(to_numpy(space.energy)))


def _step_task(points, model: LocalModel, previous, backend: str) -> StepResult:
    x = _device(points, backend)
    model = LocalModel(_device(model.means, backend), _device(model.bases, backend))
    with stage("localpca-assign", device=backend == "cupy"):
        step = cluster_step(x.reshape(-1, x.shape[-1]), model, previous)
    return StepResult(labels=to_numpy(step.labels), changed=step.changed,
                      spaces=[_space_to_host(s) for s in step.spaces],
                      candidates=[(r, to_numpy(p)) for r, p in step.candidates])


def _sum(values):
    return sum(values)


def build_round(points, model: LocalModel, previous, *, split_every: int = defaults.SPLIT_EVERY,
                backend: str = "numpy", blas_threads: int | None = None):
    """One clustering round over texel blocks of the coordinates.

    Parameters
    ----------
    points : list
        Per block, the (s, k) coordinates ``V S`` of its texels (arrays or futures scattered to the workers).
    model : LocalModel
        The previous round's model (host arrays; delayed once into the graph).
    previous : list or None
        Per block, the previous round's labels (host arrays), or None in the first round.
    split_every : int
        Children per node of the reduction trees.
    backend : {"numpy", "cupy"}

    blas_threads : int, optional
        BLAS threads of every task (:func:`btfdist.graph.compress.build_fit`).

    Returns
    -------
    labels, changed, spaces, candidates : delayed
        Per-block labels (a list), the count of changed assignments, the merged per-cluster eigenspaces and
        the worst-reconstructed points (:func:`~btfdist.linalg.localpca.iterate` takes these four). Compute
        them together: each block's task runs once.
    """
    _check_backend(backend, False)
    n_clusters = model.n_clusters
    token = tokenize(points, model.means, model.bases, previous, backend)
    model_d = _shared(model, f"localpca-model-{token}")
    step = limited(_step_task, blas_threads)
    steps = [dask.delayed(step, pure=True)(p, model_d, None if previous is None else previous[i], backend,
                                                dask_key_name=f"localpca-assign-{token}-{i}")
             for i, p in enumerate(points)]
    labels = [dask.delayed(attrgetter("labels"))(s, dask_key_name=f"localpca-labels-{token}-{i}")
              for i, s in enumerate(steps)]
    changed = dask.delayed(_sum, pure=True)([dask.delayed(attrgetter("changed"))(s) for s in steps],
                                            dask_key_name=f"localpca-changed-{token}")
    spaces = _named_tree([dask.delayed(attrgetter("spaces"))(s) for s in steps], merge_cluster_spaces,
                         f"localpca-merge-{token}", split_every)
    cands = _named_tree([dask.delayed(attrgetter("candidates"))(s) for s in steps],
                        partial(merge_candidates, limit=n_clusters), f"localpca-candidates-{token}", split_every)
    return labels, changed, spaces, cands


def _cluster_fit_task(data, block: Block, labels, row_shape, n_clusters, keep, iters, seed, backend, dtype, solver):
    with stage("read block"):
        matrix, _ = _load(data, block, backend, dtype)
    with stage("localpca EM-PCA", device=backend == "cupy"):
        check_block_finite(matrix, block, row_shape)
        spaces = block_cluster_eigenspaces(matrix, _device(labels.reshape(-1), backend), n_clusters, keep,
                                           iters, seed, block.index, solver)
    return [_space_to_host(s) for s in spaces]


def _merge_clusters_task(groups, keep):
    out = list(groups[0])
    for spaces in groups[1:]:
        for j, space in enumerate(spaces):
            if space is not None:
                out[j] = space if out[j] is None else merge_all([out[j], space], keep)
    return out


def build_cluster_fit(cube, blocks: list[Block], labels, row_shape, *, n_clusters: int, keep: int,
                      iters: int = defaults.ITERS, split_every: int = defaults.SPLIT_EVERY,
                      seed: int = defaults.SEED, backend: str = "numpy",
                      dtype=np.float32, store: ChunkStore | None = None, blas_threads: int | None = None,
                      solver: str = defaults.SOLVER):
    """Pass 3: per block, an EM-PCA eigenspace of each cluster's columns (``localpca-block`` tasks); per
    cluster, a merge tree over blocks keeping ``keep`` components (``localpca-fit-merge``).

    Parameters
    ----------
    cube : dask.array.Array of shape (m, ny, nx)
        The raw BTF's matrix as a cube (gives the blocks' data, or only shapes with ``store``).
    blocks : list of Block
        The texel blocks.
    labels : numpy.ndarray of shape (ny, nx), int
        The cluster of every texel.
    row_shape : tuple of int
        ``(n_view, n_light, n_channel)``, for messages naming a non-finite value.
    n_clusters : int
        C.
    keep : int
        Components each block's per-cluster eigenspace has and each merge keeps.
    iters, split_every, seed : int
        Subspace iterations, children per merge node, seed (as in :func:`btfdist.graph.build_fit`).
    backend : {"numpy", "cupy"}
        Array library of the blocks.
    dtype : numpy dtype
        Of the large products.
    store : ChunkStore, optional
        The raw store's chunk files, read by the tasks themselves.

    blas_threads : int, optional
        BLAS threads of every task (:func:`btfdist.graph.compress.build_fit`).
    solver : {"em", "randomized", "exact"}
        Each cluster's solver (:func:`~btfdist.linalg.block_eigenspace`).

    Returns
    -------
    dask.delayed.Delayed
        A list of C host eigenspaces (None for a cluster without texels).
    """
    _check_backend(backend, False)
    token = tokenize(cube, store, [(b.y, b.x) for b in blocks], labels, n_clusters, keep, iters, seed, backend,
                     np.dtype(dtype).str, solver)
    cluster_fit = limited(_cluster_fit_task, blas_threads)
    spaces = [
        dask.delayed(cluster_fit, pure=True)(
            _block_data(cube, store, b), b, np.ascontiguousarray(labels[b.y, b.x]), tuple(row_shape), n_clusters,
            keep, iters, seed, backend, np.dtype(dtype), solver, dask_key_name=f"localpca-block-{token}-{b.index}")
        for b in blocks
    ]
    counter = itertools.count()

    def combine(group):
        merge_clusters = limited(_merge_clusters_task, blas_threads)
        return dask.delayed(merge_clusters, pure=True)(list(group), keep,
                                                       dask_key_name=f"localpca-fit-merge-{token}-{next(counter)}")

    return tree_reduce(spaces, combine, split_every)


def _cluster_project_task(data, block: Block, labels, means, bases, global_mean, backend, dtype):
    with stage("read block"):
        m, _ = _load(data, block, backend, dtype)
    xp = namespace(m)
    lab = _device(labels.reshape(-1), backend)
    with stage("localpca projection", device=backend == "cupy"):
        means_d, bases_d = xp.asarray(means), xp.asarray(bases)
        # The report describes what is stored: means, bases and weights rounded to the stored dtype, the
        # reconstruction in float64 (as evaluate forms it), a slab of columns at a time.
        W, terms = project_and_measure_clusters(m, lab, means_d, bases_d, xp.asarray(global_mean), dtype)
    shape = (block.y.stop - block.y.start, block.x.stop - block.x.start, W.shape[1])
    return to_numpy(W).reshape(shape), terms


def build_cluster_projection(cube, blocks: list[Block], labels, means, bases, global_mean, *,
                             backend: str = "numpy", dtype=np.float32, store: ChunkStore | None = None,
                             n_components: int | None = None, blas_threads: int | None = None):
    """Pass 4: per block (``localpca-project`` tasks), every texel's weights in its cluster's basis and the
    error terms of the reconstruction ``mu_l + B_l w`` against the data.

    Parameters
    ----------
    cube, blocks, labels : optional
        As in :func:`build_cluster_fit`.
    means : array of shape (C, m), or a future of one
        The cluster means.
    bases : array of shape (C, m, c), or a future of one
        The cluster bases.
    global_mean : array of shape (m,), or a future of one
        The mean the error report's captured energy is taken about.
    backend, dtype, store : optional
        As in :func:`build_cluster_fit`.
    n_components : int, optional
        c, needed when ``bases`` is a future.

    blas_threads : int, optional
        BLAS threads of every task (:func:`btfdist.graph.compress.build_fit`).

    Returns
    -------
    weights : dask.array.Array of shape (ny, nx, c)
        In ``dtype``.
    terms : dask.delayed.Delayed
        The summed :class:`~btfdist.linalg.ErrorTerms` of what is stored. Compute both together so each
        block is read once.
    """
    _check_backend(backend, False)
    c = int(bases.shape[2]) if hasattr(bases, "shape") else int(n_components)
    token = tokenize(cube, store, [(b.y, b.x) for b in blocks], labels, means, bases, global_mean, backend,
                     np.dtype(dtype).str)
    means_d = _shared(means, f"cluster-means-{token}")
    bases_d = _shared(bases, f"cluster-bases-{token}")
    gmean_d = _shared(global_mean, f"global-mean-{token}")
    cluster_project = limited(_cluster_project_task, blas_threads)
    outputs = {
        b.index: dask.delayed(cluster_project, pure=True, nout=2)(
            _block_data(cube, store, b), b, np.ascontiguousarray(labels[b.y, b.x]), means_d, bases_d, gmean_d,
            backend, np.dtype(dtype), dask_key_name=f"localpca-project-{token}-{b.index}")
        for b in blocks
    }
    tiles = [[[da.from_delayed(dask.delayed(lambda out: out[0])(outputs[b.index],
                                                               dask_key_name=f"localpca-w-{token}-{b.index}"),
                               shape=(b.y.stop - b.y.start, b.x.stop - b.x.start, c), dtype=np.dtype(dtype))]
              for b in row] for row in block_grid(blocks)]
    weights = da.block(tiles)
    terms = [dask.delayed(lambda out: out[1])(outputs[b.index], dask_key_name=f"localpca-terms-{token}-{b.index}")
             for b in blocks]
    total = dask.delayed(lambda ts: reduce(add, ts), pure=True)(terms, dask_key_name=f"localpca-error-{token}")
    return weights, total


def _cluster_evaluate_task(data, weights, labels, means, bases, global_mean, block, row_shape):
    m, _ = _load(data, block, "numpy", np.promote_types(data.dtype, np.float32))
    check_block_finite(m, block, row_shape)
    lab = np.asarray(labels).reshape(-1)
    approx = reconstruct_clusters(lab, means, bases, np.asarray(weights, dtype=np.float64).reshape(lab.size, -1))
    return error_terms(m, approx, global_mean)


def build_cluster_evaluate(cube, blocks: list[Block], means, bases, weights, labels, global_mean, *, row_shape,
                           store: ChunkStore | None = None, blas_threads: int | None = None):
    """The summed error terms of a LocalPCA model against the cube, one ``evaluate-block`` task per block.

    Parameters
    ----------
    cube, blocks : optional
        As in :func:`build_cluster_fit`.
    means : array of shape (C, m), float64, or a future of one
        The cluster means.
    bases : array of shape (C, m, c), float64, or a future of one
        The cluster bases.
    weights : dask.array.Array of shape (ny, nx, c)
        The texels' weights.
    labels : dask.array.Array of shape (ny, nx)
        The texels' clusters.
    global_mean : array of shape (m,), float64, or a future of one
        The mean the captured energy is taken about.
    row_shape : tuple of int
        ``(n_view, n_light, n_channel)``: a block holding NaN/Inf fails naming its first one.
    store : ChunkStore, optional
        As in :func:`build_cluster_fit`.
    blas_threads : int, optional
        BLAS threads of every task (:func:`btfdist.graph.compress.build_fit`).

    Returns
    -------
    dask.delayed.Delayed
        The summed :class:`~btfdist.linalg.ErrorTerms`.
    """
    token = tokenize(cube, store, [(b.y, b.x) for b in blocks], means, bases, global_mean)
    means_d = _shared(means, f"eval-cluster-means-{token}")
    bases_d = _shared(bases, f"eval-cluster-bases-{token}")
    gmean_d = _shared(global_mean, f"eval-mean-{token}")
    cluster_evaluate = limited(_cluster_evaluate_task, blas_threads)
    terms = [
        dask.delayed(cluster_evaluate, pure=True)(_block_data(cube, store, b), weights[b.y, b.x],
                                                  labels[b.y, b.x], means_d, bases_d, gmean_d, b, tuple(row_shape),
                                                  dask_key_name=f"evaluate-block-{token}-{b.index}")
        for b in blocks
    ]
    return dask.delayed(lambda ts: reduce(add, ts), pure=True)(terms, dask_key_name=f"evaluate-total-{token}")
