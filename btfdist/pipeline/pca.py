"""The block factorization every method builds on: :func:`run_pca`.

Planning (block size from the workers), the checkpoint, pass 1 (block eigenspaces and the merge tree), the
rank choice by target, then pass 2 (the projection on U, every prefix's exact error) or V in one pass. It
returns a :class:`Factorization`; writing it is the method's job.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import dask.array as da
import numpy as np

from ..graph import build_fit, build_projection, plan_blocks, rotate_store
from ..graph.blocks import HOST_COPIES, auto_block_columns
from ..linalg import finish_pca, leading_basis, products
from ..linalg.project import one_pass_projections, r_factor, rotate, stack_r
from ..runtime import progress as _progress
from ..runtime.checkpoint import DiscardOnBadInput, content_fingerprint
from ..runtime.resources import worker_resources
from . import targets

__all__ = ["Factorization", "run_pca"]



@dataclass
class Factorization:
    """``btf ~ mean + U diag(S) V^T`` as one run of the block method computed it.

    Parameters
    ----------
    U : numpy.ndarray of shape (m, k)
    S : numpy.ndarray of shape (k,)
    V : dask.array.Array or numpy.ndarray of shape (ny, nx, k)
        Lazy where pass 2 made it (from the projections, in memory or in the scratch store).
    mean : numpy.ndarray of shape (m,)
    dtype : numpy.dtype
        The compute dtype.
    backend : str
        "numpy" or "cupy".
    parameters : dict
        Every option the run used, the blocks and the iterations (attrs ``parameters``).
    timings : dict
        Seconds per pass (attrs ``timings_s``).
    passes : int
        Passes over the data.
    bytes_read : int
        Bytes of the chunk files (or of the data) read.
    report : dict
        The error report (attrs ``error_report``).
    rank_selection : dict or None
        The record of a rank chosen by target (attrs ``rank_selection``).
    blocks : list of btfdist.graph.blocks.Block
        The column blocks.
    checkpoint : btfdist.runtime.checkpoint.Checkpoint or None
        The checkpoint the run kept (to remove once the output is committed).
    started : float
        ``time.perf_counter()`` at the start of pass 1.
    """

    U: np.ndarray
    S: np.ndarray
    V: object
    mean: np.ndarray
    dtype: np.dtype
    backend: str
    parameters: dict
    timings: dict
    passes: int
    bytes_read: int
    report: dict
    rank_selection: dict | None = None
    blocks: list = field(default_factory=list)
    checkpoint: object = None
    started: float = 0.0


def run_pca(inputs, options, client, *, progress: bool = False, pause_timeout: float | None = None,
            scratch=None, guard=None) -> Factorization:
    """The block method on ``inputs`` with ``options`` on ``client``: passes 1 and 2 (or one pass).

    Parameters
    ----------
    inputs : btfdist.pipeline.inputs.Inputs
        The opened raw BTF (its ``out`` decides whether checkpoints are kept).
    options : btfdist.options.CompressOptions
        Resolved and checked against the matrix (:meth:`~btfdist.options.CompressOptions.for_matrix`).
    client : distributed.Client
        The cluster.
    progress : bool, default False
        Draw progress bars on stderr.
    pause_timeout : float, optional
        ``cluster.pause-timeout``: fail once every worker stayed paused on memory this long.
    scratch : btfdist.io.output.Scratch, optional
        Where pass 2's projections go (else into this process's memory).
    guard : btfdist.runtime.checkpoint.DiscardOnBadInput, optional
        The caller's guard around the whole run (and its write), told of the checkpoint; else one of its own.

    Returns
    -------
    Factorization

    Raises
    ------
    WorkerMemoryError
        A block does not fit a worker's memory limit, or the workers stayed paused.
    CheckpointError
        A resume whose checkpoint was made with other options or data.
    """
    if guard is None:   # a failure on the input takes back the checkpoint this run made
        with DiscardOnBadInput() as own:
            return run_pca(inputs, options, client, progress=progress, pause_timeout=pause_timeout,
                           scratch=scratch, guard=own)
    cube, store, ds, crop = inputs.cube, inputs.store, inputs.ds, inputs.crop
    m, ny, nx = cube.shape
    n = ny * nx
    k, keep = options.k, options.keep
    dtype = np.dtype(options.dtype)
    ckpt = inputs.checkpoint

    res = worker_resources(client)
    backend = options.backend or ("cupy" if res.gpu_memory else "numpy")
    block_cols = options.block_cols or auto_block_columns(
        m, k, dtype.itemsize, res.memory_limit, res.threads, res.gpu_memory, n_columns=n,
        total_threads=res.total_threads, host_available=res.available)
    resumed = ckpt is not None and ckpt.exists()
    if resumed:   # the blocks of the run it continues, whatever the workers would choose now
        block_cols = options.block_cols or ckpt.identity().get("block_cols", block_cols)
    blocks = plan_blocks(cube.chunks[1], cube.chunks[2], block_cols)
    largest = max(b.n_columns for b in blocks)
    res.check_fits(HOST_COPIES * m * largest * dtype.itemsize,
                   f"a block of {largest} texels x {m} rows ({dtype.name}, {HOST_COPIES} copies)")
    if ckpt is not None:   # only now, once nothing refuses the run: a refused run leaves no checkpoint
        identity = dict(source=inputs.source_name, data=content_fingerprint(inputs.source),
                        shape=list(ds["btf"].shape), crop=None if crop is None else crop.record(),  # exact record
                        k=k, iters=options.iters, keep=keep, split_every=options.split_every, seed=options.seed,
                        dtype=dtype.name, backend=backend, tf32=options.tf32, tol=options.tol,
                        oversample=options.oversample, solver=options.solver, block_cols=block_cols)
        ckpt.claim(inputs.out)
        guard.watch(ckpt, created=not resumed)
        if resumed:
            ckpt.check(identity)
        else:
            ckpt.start(identity)
    params = {**options.parameters(), "block_cols": block_cols, "n_blocks": len(blocks),
              "largest_block_cols": largest, "backend": backend,
              "reader": "chunks" if store is not None else "zarr"}
    one_pass = options.v == "one-pass"
    run = dict(n_blocks=len(blocks), block_bytes=n * m * cube.dtype.itemsize / len(blocks), show=progress,
               pause_timeout=pause_timeout)

    t0 = time.perf_counter()
    fit = build_fit(cube, blocks, inputs.row_shape, k=k, iters=options.iters, keep=keep,
                    split_every=options.split_every, seed=options.seed, backend=backend, dtype=dtype,
                    store=store, tf32=options.tf32, oversample=options.oversample, tol=options.tol,
                    solver=options.solver, merge=options.merge, coordinates=one_pass, checkpoint=ckpt)
    from dask.utils import key_split

    tasks = [key_split(key) for key in _progress.graph_of([fit])]
    params["checkpoint"] = {"resumed": resumed, "blocks_loaded": tasks.count("checkpoint-block"),
                            "merges_loaded": tasks.count("checkpoint-merge")} if ckpt is not None else None
    (root,), t_fit = _progress.compute(client, [fit], label="pass 1", prefix="empca-block",
                                       **{**run, "n_blocks": tasks.count("empca-block")})
    inputs.check_unchanged("after pass 1")
    if one_pass:
        root, kept = root
    params["block_iterations"] = [int(i) for i in root.iterations]
    # Block-sized products per block, averaged (as btfdist.linalg.PCAResult.products).
    params["products"] = (sum(products(i, options.solver) for i in root.iterations) / len(blocks)
                          + (not one_pass))
    common = dict(dtype=dtype, backend=backend, parameters=params, blocks=blocks, checkpoint=ckpt, started=t0)
    if one_pass:
        return _one_pass(inputs, blocks, kept, root, leading_basis(root, k, options.seed), t_fit, common)
    target = options.target
    k_project, k_estimate = (k, None) if target is None else targets.projection_rank(root, k, m, n, target)
    basis = leading_basis(root, k_project, options.seed)
    # U and the mean are one graph key each (not scattered data): a worker that dies holding the only copy
    # is then recomputed from the graph instead of failing the pass ("already forgotten").
    W, R, terms, resid = build_projection(cube, blocks, root.mean, basis, split_every=options.split_every,
                                          backend=backend, dtype=dtype, n_components=k_project, store=store,
                                          tf32=options.tf32, residuals=True)
    if scratch is None:
        # W comes to this process with R and the terms, from the same project tasks (one graph: a
        # persisted W could release the project results before a second compute asks for them).
        (W_val, R_val, terms_val, resid_val), t_proj = _progress.compute(
            client, [W, R, terms, resid], label="pass 2", prefix="project", **run)
        W = da.from_array(W_val, chunks=W.chunks)
    else:
        w_write = W.to_zarr(str(scratch.path), compute=False, zarr_format=3)
        (_, R_val, terms_val, resid_val), t_proj = _progress.compute(
            client, [w_write, R, terms, resid], label="pass 2", prefix="project", **run)
        W = da.from_zarr(str(scratch.path))
    final = finish_pca(root, basis, R_val, dtype, data_norm=math.sqrt(terms_val.data_sq))
    # Every prefix's error from W and each texel's residual (no data read), then the rank delivered.
    choice = targets.rank_from_pass2(client, W, resid_val, final, terms_val, target, k_estimate, k)
    final = targets.truncate(final, choice.k)
    report = choice.report
    report["computed_in"] = "pass 2 (residual of the projection on U, per block)"
    bytes_read = int(cube.nbytes) if crop is None else crop.bytes_read(store, blocks, ds)
    return Factorization(U=final.U, S=final.S, V=rotate_store(W, final.rotation), mean=root.mean,
                         timings={"pass1_fit": t_fit, "pass2_project": t_proj}, passes=2,
                         bytes_read=2 * bytes_read, report=report, rank_selection=choice.record, **common)


def _one_pass(inputs, blocks, kept, root, basis, t_fit, common) -> Factorization:
    """V in one pass: each block's W from the coordinates pass 1 kept (no second read), then S and V as after
    a projection; the error report is the estimate of :func:`btfdist.linalg.project.one_pass_terms`."""
    ny, nx = inputs.cube.shape[1:]
    t1 = time.perf_counter()
    projections, terms = one_pass_projections(kept, root.mean, basis)
    final = finish_pca(root, basis, stack_r([r_factor(w) for w in projections]), common["dtype"],
                       data_norm=math.sqrt(terms.data_sq))
    V = np.empty((ny, nx, basis.shape[1]), dtype=common["dtype"])
    for b, w in zip(blocks, projections):
        V[b.y, b.x] = rotate(w, final.rotation).reshape(b.y.stop - b.y.start, b.x.stop - b.x.start, -1)
    report = terms.report()
    report["computed_in"] = ("estimated in one pass (Pythagoras on the column norms pass 1 kept; "
                             "`btfdist evaluate` measures it)")
    crop = inputs.crop
    bytes_read = int(inputs.cube.nbytes) if crop is None else crop.bytes_read(inputs.store, blocks, inputs.ds)
    return Factorization(U=final.U, S=final.S, V=V, mean=root.mean, passes=1, bytes_read=bytes_read, report=report,
                         timings={"pass1_fit": t_fit, "one_pass_v": time.perf_counter() - t1}, **common)
