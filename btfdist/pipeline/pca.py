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

from ..graph import build_fit, build_projection, build_reads, plan_blocks, rotate_store
from ..graph.blocks import (HOST_COPIES, KEEP_DEVICE_FRACTION, auto_block_columns, balanced_block_columns,
                            keep_block_columns, plan_keep)
from ..linalg import finish_pca, leading_basis, products
from ..linalg.project import one_pass_projections, r_factor, rotate, stack_r
from ..profiling import stage
from ..runtime import progress as _progress
from ..runtime.checkpoint import DiscardOnBadInput, content_fingerprint
from ..runtime.writes import stop_futures
from ..runtime.resources import keep_fraction, worker_resources
from . import targets

__all__ = ["W_IN_MEMORY_BYTES", "Factorization", "run_pca", "w_in_memory"]

#: Pass 2's projections W (texels x k) of at most this many bytes come to this process even when the run
#: writes an output; larger ones go to a scratch store beside it, written and read by the workers. On the
#: laptop benchmark's stores (2 worker processes, interleaved, medians) the scratch store cost 0.09 s of
#: 2.26 s on 0.3 GB (W 0.5 MiB, 8 rounds) and 0.23 s of 6.20 s on 1.3 GB (W 2 MiB, 4 rounds); the seed's GPU
#: job (262144 texels x 120, 126 MB) keeps its scratch store.
W_IN_MEMORY_BYTES = 64 * 2**20


def w_in_memory(n_texels: int, k: int, dtype) -> bool:
    """Whether pass 2's projections W (``n_texels`` x ``k`` of ``dtype``) stay in this process's memory.

    Parameters
    ----------
    n_texels : int
        Columns of the matrix (after any crop).
    k : int
        Components asked for (a rank target projects on at most this many).
    dtype : numpy dtype
        The compute dtype.

    Returns
    -------
    bool
        True where W takes at most :data:`W_IN_MEMORY_BYTES`.

    Examples
    --------
    >>> w_in_memory(4096, 32, "float32"), w_in_memory(262144, 120, "float32")
    (True, False)
    """
    return n_texels * k * np.dtype(dtype).itemsize <= W_IN_MEMORY_BYTES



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


def cluster_record(client, res) -> dict:
    """What ran the tasks, for attrs: the shape a local cluster was started with (and why,
    :mod:`btfdist.runtime.shape`) or "given client", with the workers and threads found.

    Parameters
    ----------
    client : distributed.Client
    res : btfdist.runtime.resources.WorkerResources

    Returns
    -------
    dict
    """
    record = dict(getattr(client, "btfdist_cluster", None)
                  or {"kind": "given client", "reason": "a client given, or the current one"})
    record.update(n_workers=res.workers, total_threads=res.total_threads, in_process=res.in_process)
    return record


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
        Where pass 2's projections go (else into this process's memory; :func:`w_in_memory` is the rule
        the "pca" method chooses by). Recorded as ``parameters.projections_in``.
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

    gpu_setup = _prepare_gpus(client, options)
    with stage("client: worker resources"):
        res = worker_resources(client)
    backend = options.backend or ("cupy" if res.gpu_memory else "numpy")
    block_cols = options.block_cols or auto_block_columns(
        m, k, dtype.itemsize, res.memory_limit, res.threads, res.gpu_memory, n_columns=n,
        total_threads=res.total_threads, host_available=res.available)
    resumed = ckpt is not None and ckpt.exists()
    if not resumed and not options.block_cols:
        narrowed = _one_read_columns(cube, m, n, k, dtype, res, backend, options, block_cols)
        # Wider blocks with fewer, more even ones, up to what the memory allows (or the one-read rule, where
        # it narrowed the blocks so that they stay in memory).
        ceiling = narrowed if narrowed < block_cols else auto_block_columns(
            m, k, dtype.itemsize, res.memory_limit, res.threads, res.gpu_memory, host_available=res.available)
        block_cols = _balanced_columns(cube, m, k, dtype, res, backend, options, narrowed, ceiling)
    if resumed:   # the blocks of the run it continues, whatever the workers would choose now
        block_cols = options.block_cols or ckpt.identity().get("block_cols", block_cols)
    blocks = plan_blocks(cube.chunks[1], cube.chunks[2], block_cols)
    keep_plan = _keep_plan(blocks, m, dtype, res, backend, options)
    blas_threads = res.blas_threads_for(len(blocks))   # fewer blocks than threads: each has more cores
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
              "reader": "chunks" if store is not None else "zarr", "one_read": keep_plan.record(),
              "gpu_setup": gpu_setup, "blas_threads": blas_threads, "cluster": cluster_record(client, res),
              "projections_in": "memory" if scratch is None else "scratch store"}
    run = dict(n_blocks=len(blocks), block_bytes=n * m * cube.dtype.itemsize / len(blocks), show=progress,
               pause_timeout=pause_timeout)

    t0 = time.perf_counter()
    held = {}
    try:
        return _passes(inputs, options, client, blocks, keep_plan, held, params, backend, dtype, ckpt, resumed, run, t0,
                       scratch)
    except BaseException:
        if held:   # reads still running are cancelled (and waited for) before the error goes up
            stop_futures(client, list(held.values()))
        raise
    finally:
        for future in held.values():   # the kept blocks: freed once pass 2 is done (or failed)
            future.release()


def _passes(inputs, options, client, blocks, keep_plan, held, params, backend, dtype, ckpt, resumed, run, t0,
            scratch):
    """Pass 1 and pass 2 (or V in one pass) of :func:`run_pca`; kept blocks are added to ``held``."""
    cube, store, ds, crop = inputs.cube, inputs.store, inputs.ds, inputs.crop
    m, ny, nx = cube.shape
    n = ny * nx
    k, keep = options.k, options.keep
    one_pass = options.v == "one-pass"
    blas_threads = params["blas_threads"]
    if keep_plan.keep:
        saved = set(ckpt.names()) if ckpt is not None else set()
        reads = build_reads(cube, [b for b in blocks if f"block-{b.index}" not in saved], backend=backend,
                            dtype=dtype, store=store)
        futures = client.compute(list(reads.values()), optimize_graph=False)
        held.update(zip(reads, futures))
    with stage("client: build graphs"):
        fit = build_fit(cube, blocks, inputs.row_shape, k=k, iters=options.iters, keep=keep,
                        split_every=options.split_every, seed=options.seed, backend=backend, dtype=dtype,
                        store=store, tf32=options.tf32, oversample=options.oversample, tol=options.tol,
                        solver=options.solver, merge=options.merge, coordinates=one_pass, checkpoint=ckpt,
                        kept=held, blas_threads=blas_threads)
    from dask.utils import key_split

    tasks = [key_split(key) for key in _progress.graph_of([fit])]
    params["checkpoint"] = {"resumed": resumed, "blocks_loaded": tasks.count("checkpoint-block"),
                            "merges_loaded": tasks.count("checkpoint-merge")} if ckpt is not None else None
    (root,), t_fit = _progress.compute(client, [fit], label="pass 1", prefix="empca-block",
                                       **{**run, "n_blocks": tasks.count("empca-block")})
    t_fit = time.perf_counter() - t0   # the reads of kept blocks were submitted before the pass's compute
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
                                          tf32=options.tf32, residuals=True, kept=held, blas_threads=blas_threads)
    if scratch is None:
        # W comes to this process with R and the terms, from the same project tasks (one graph: a
        # persisted W could release the project results before a second compute asks for them).
        (W_val, R_val, terms_val, resid_val), t_proj = _progress.compute(
            client, [W, R, terms, resid], label="pass 2", prefix="project", **run)
        W = da.from_array(W_val, chunks=_w_tile(cube, W_val.shape[2]))   # as the scratch store's, for V's write
    else:
        w_write = _scratch_writer(W, scratch.path, cube)
        (_, R_val, terms_val, resid_val), t_proj = _progress.compute(
            client, [w_write, R, terms, resid], label="pass 2", prefix="project", **run)
        W = da.from_zarr(str(scratch.path))
    with stage("client: finish (S, V rotation, every prefix's error)"):
        final = finish_pca(root, basis, R_val, dtype, data_norm=math.sqrt(terms_val.data_sq))
        # Every prefix's error from W and each texel's residual (no data read), then the rank delivered.
        choice = targets.rank_from_pass2(client, W, resid_val, final, terms_val, target, k_estimate, k,
                                         in_memory=scratch is None)
    final = targets.truncate(final, choice.k)
    report = choice.report
    report["computed_in"] = "pass 2 (residual of the projection on U, per block)"
    bytes_read = int(cube.nbytes) if crop is None else crop.bytes_read(store, blocks, ds)
    # A kept block was read once (by pass 1, or by pass 2 where a checkpoint gave its eigenspace).
    kept_share = sum(b.n_columns for b in blocks if b.index in held) / n
    return Factorization(U=final.U, S=final.S, V=rotate_store(W, final.rotation, blas_threads), mean=root.mean,
                         timings={"pass1_fit": t_fit, "pass2_project": t_proj}, passes=2,
                         bytes_read=int(round((2 - kept_share) * bytes_read)), report=report,
                         rank_selection=choice.record, **common)


def _keep_memory(res, backend):
    """The memory one worker's kept blocks live in: its share of its GPU, or its memory limit."""
    return res.gpu_memory if backend == "cupy" else res.memory_limit


def _one_read_columns(cube, m, n, k, dtype, res, backend, options, block_cols):
    """``block_cols``, or narrower blocks where the planned ones would be read twice but narrower ones
    would all stay in memory (the data itself must fit; never below a quarter of the planned width)."""
    if options.keep_blocks != "auto" or options.v != "projection":
        return block_cols
    if _keep_plan(plan_blocks(cube.chunks[1], cube.chunks[2], block_cols), m, dtype, res, backend, options).keep:
        return block_cols
    device = backend == "cupy"
    memory = _keep_memory(res, backend)
    if not memory:
        return block_cols
    narrower = keep_block_columns(n * m * dtype.itemsize, m * dtype.itemsize, workers=res.workers,
                                  threads=res.threads, memory=memory, device=device,
                                  fraction=KEEP_DEVICE_FRACTION if device else keep_fraction())
    if not max(2 * k, block_cols // 4) <= narrower < block_cols:
        return block_cols
    trial = plan_blocks(cube.chunks[1], cube.chunks[2], narrower)
    return narrower if _keep_plan(trial, m, dtype, res, backend, options).keep else block_cols


def _balanced_columns(cube, m, k, dtype, res, backend, options, block_cols, ceiling):
    """``block_cols`` widened, up to ``ceiling``, to the narrowest width with as few blocks as the cluster's
    threads (or the ceiling) need, where whole chunks do not divide the data evenly among the threads
    (:func:`~btfdist.graph.blocks.balanced_block_columns`); unchanged where that would make more blocks, or
    blocks that no longer stay in memory between the passes while the planned ones did."""
    y_chunks, x_chunks = cube.chunks[1], cube.chunks[2]
    planned = plan_blocks(y_chunks, x_chunks, block_cols)
    balanced = balanced_block_columns(y_chunks, x_chunks, max(ceiling, block_cols), res.total_threads,
                                      min_cols=2 * k)
    trial = plan_blocks(y_chunks, x_chunks, balanced)
    if len(trial) > len(planned):
        return block_cols
    if (_keep_plan(planned, m, dtype, res, backend, options).keep
            and not _keep_plan(trial, m, dtype, res, backend, options).keep):
        return block_cols
    return balanced


def _keep_plan(blocks, m, dtype, res, backend, options):
    """The one-read rule (:func:`btfdist.graph.blocks.plan_keep`) for this run's blocks and workers."""
    from ..graph.blocks import KeepPlan

    device = backend == "cupy"
    if options.v == "one-pass":
        return KeepPlan(False, "device" if device else "host", 0, 0, 0, options.keep_blocks,
                        "read once: V in one pass keeps what it needs of each block, not the block")
    return plan_keep([b.n_columns * m * dtype.itemsize for b in blocks], workers=res.workers, threads=res.threads,
                     memory=_keep_memory(res, backend), device=device,
                     fraction=KEEP_DEVICE_FRACTION if device else keep_fraction(), mode=options.keep_blocks)


def _prepare_gpus(client, options):
    """GPU workers capped and warmed up (:func:`btfdist.runtime.gpu.prepare_workers`); their reports, or None
    (no GPU worker, or NumPy blocks asked for)."""
    import dask

    if options.backend == "numpy":
        return None
    from ..runtime.gpu import prepare_workers

    t = time.perf_counter()
    found = prepare_workers(client, warmup=bool(dask.config.get("btfdist.cluster.gpu-warmup", True)),
                            memory_limit=dask.config.get("btfdist.cluster.gpu-memory-limit", None),
                            dtypes=(options.dtype,))
    found = {addr: r for addr, r in found.items() if r}
    if not found:
        return None
    warm = [r["warmup"] for r in found.values() if r.get("warmup")]
    return {"seconds": time.perf_counter() - t, "workers": len(found),
            "memory_limit": next(iter(found.values()))["memory_limit"],
            "kernels_compiled": max((w["kernels_compiled"] for w in warm), default=0),
            "warmed_before": all(w.get("warmed_before", False) for w in warm) if warm else None,
            "errors": sorted({e for w in warm for e in w.get("errors", {}).values()})}


def _w_tile(cube, k: int) -> tuple[int, int, int]:
    """W's chunks, in memory and in the scratch store: the store's tiles (V is written with them)."""
    return int(cube.chunks[1][0]), int(cube.chunks[2][0]), int(k)


def _scratch_writer(W, path, cube):
    """A delayed write of W into a scratch Zarr array chunked like the store's tiles.

    Blocks are unions of whole tiles, so each project task's rows of W fill whole chunks that no other task
    writes, whatever the blocks' sizes: no rechunk (``to_zarr`` would rechunk irregular blocks, with a
    warning, before writing), and no compression (the scratch is read once, from the page cache).
    """
    import zarr

    tile = _w_tile(cube, W.shape[2])
    target = zarr.create_array(str(path), shape=W.shape, chunks=tile, dtype=W.dtype, compressors=None,
                               zarr_format=3)
    return da.store(W, target, lock=False, compute=False)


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
