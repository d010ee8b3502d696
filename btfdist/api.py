"""The Python entry points: open, compress and evaluate BTFs on a Dask cluster.

Orchestration only: the data model lives in :mod:`btfdist.btf` (raw layout, readers, the compressed model
in :mod:`btfdist.btf.compressed`, outputs in :mod:`btfdist.btf.output`), block planning in
:mod:`btfdist.graph.blocks`, the graphs in :mod:`btfdist.graph` and the math in :mod:`btfdist.linalg`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import dask
import dask.array as da
import numpy as np
import xarray as xr

from . import __version__
from . import progress as _progress
from .btf.compressed import (KIND_PCA, WrittenDataError, build_compressed, check_written_v, kind_of,
                             open_compressed, validate_compressed, v_norm_tolerance, write_compressed)
from .btf.localpca import KIND_LOCALPCA
from .btf.layout import COLUMN_ORDER, ROW_ORDER, open_btf
from .btf.output import Scratch, check_output
from .btf.reader import absolute, as_cube, chunk_store_for, open_source
from .checkpoint import DiscardOnBadInput, check_before_start, source_fingerprint
from .config import resolve
from .graph import build_fit, build_projection, plan_blocks, rotate_store
from .graph.blocks import EVALUATE_BYTES_PER_VALUE, HOST_COPIES, auto_block_columns
from .graph.compress import build_evaluate
from .linalg import default_keep, finish_pca, leading_basis, products
from .linalg.project import one_pass_projections, r_factor, rotate, stack_r
from .linalg._validation import check_rank

__all__ = ["compress", "evaluate", "open_btf", "check_compress_inputs", "check_evaluate_inputs"]

# Kept importable from here for callers of earlier versions; their home is named beside each.
_MOVED = (auto_block_columns, check_written_v, v_norm_tolerance, WrittenDataError, write_compressed)  # noqa: F841


def _client_for(client, cluster_options: dict):
    """The given client, else the current one, else a new cluster from the resolved ``cluster`` options
    (closed on exit): :func:`btfdist.cluster.use_client`."""
    from .cluster import use_client

    return use_client(client, cluster_options)


def _versions(backend: str) -> dict:
    import dask as _dask
    import distributed
    import zarr

    v = {"btfdist": __version__, "dask": _dask.__version__, "distributed": distributed.__version__,
         "numpy": np.__version__, "xarray": xr.__version__, "zarr": zarr.__version__}
    if backend == "cupy":
        import cupy

        v["cupy"] = cupy.__version__
    return v


@dataclass(frozen=True)
class CompressInputs:
    """What :func:`check_compress_inputs` opened and checked.

    Attributes
    ----------
    ds : xarray.Dataset
        The raw BTF.
    source_name : str
        The absolute path of the raw store, or ``"<in-memory dataset>"``.
    cube : dask.array.Array of shape (m, ny, nx)
    row_shape : tuple of int
        ``(n_view, n_light, n_channel)``.
    store : btfdist.btf.chunks.ChunkStore or None
        The chunk files blocks read directly (reader "auto"), or None.
    options : dict
        The resolved ``compress`` options, with ``k`` and ``keep`` checked against the matrix.
    out : pathlib.Path or None
        The absolute output path, checked.
    crop : btfdist.btf.crop.Crop or None
        The texel crop and view / light subsets (``ds``, ``cube`` and ``store`` are restricted to it).
    """

    ds: xr.Dataset
    source_name: str
    cube: da.Array
    row_shape: tuple
    store: object
    options: dict
    out: Path | None
    crop: object = None


def check_compress_inputs(source, out=None, *, config_file=None, texels=None, views=None, lights=None,
                          **options) -> CompressInputs:
    """Open and check everything :func:`compress` reads and writes, before any cluster work.

    :func:`compress` starts with it; the CLI calls it before it starts a cluster, so a bad input is a
    one-line error without workers started.

    Parameters
    ----------
    source : path, xarray.Dataset or xarray.DataArray
        As in :func:`compress`.
    out : path, optional
        As in :func:`compress`.
    config_file : path, optional
        As in :func:`compress`.
    texels, views, lights : optional
        As in :func:`compress`: the crop is checked and applied.
    **options
        The ``compress`` options of :func:`compress` (``k``, ``keep``, ``overwrite``, ``reader``, ...);
        None takes the configured default.

    Returns
    -------
    CompressInputs

    Raises
    ------
    ConfigError
        An option outside its range (:data:`btfdist.config.OPTIONS`).
    ValueError
        ``k`` larger than the matrix allows, or ``keep < k``.
    FileNotFoundError, BTFFormatError
        A source that is missing or not a raw BTF.
    OutputError, FileExistsError
        As :func:`btfdist.btf.output.check_output`.
    """
    preset = options.pop("preset", None)
    if preset is not None:
        from .tradeoff import preset_options

        options = {**preset_options(preset), **{key: value for key, value in options.items() if value is not None}}
    opts = resolve("compress", options, config_file=config_file)
    opts["preset"] = preset
    ds, source_name = open_source(source)
    store = chunk_store_for(source, opts["reader"])
    from .btf.crop import Crop, apply_crop

    ds, store, crop = apply_crop(ds, store, Crop.from_options(ds["btf"].shape, texels, views, lights))
    cube, row_shape = as_cube(ds)
    m, ny, nx = cube.shape
    opts["k"] = k = check_rank(opts["k"], m, ny * nx)
    opts["keep"] = default_keep(k, opts["oversample"]) if opts["keep"] is None else opts["keep"]
    if opts["keep"] < k:
        raise ValueError(f"keep={opts['keep']} must be at least k={k}")
    if opts["v"] != "projection" or opts["merge"] != "tree":
        if opts["resume"]:
            raise ValueError("resume needs V by projection and the tree merge order (only they save checkpoints)")
        opts["checkpoint"] = False
    if opts["resume"] and (out is None or not opts["checkpoint"]):
        raise ValueError("resume needs an output and checkpoints on (it continues the checkpoint beside the output)")
    if out is not None:
        out = absolute(out)
        check_output(out, [source], overwrite=opts["overwrite"])
    check_before_start(out, checkpoint=opts["checkpoint"], resume=opts["resume"], overwrite=opts["overwrite"])
    return CompressInputs(ds, source_name, cube, row_shape, store, opts, out, crop)


def compress(source, out=None, *, k: int | None = None, iters: int | None = None, keep: int | None = None,
             split_every: int | None = None, seed: int | None = None, block_cols: int | None = None,
             dtype: str | None = None, overwrite: bool | None = None, backend: str | None = None,
             reader: str | None = None, tf32: bool | None = None, tol: float | None = None,
             oversample: int | None = None, solver: str | None = None, v: str | None = None,
             merge: str | None = None, preset: str | None = None, client=None, cluster: dict | None = None,
             progress: bool = False, config_file=None, target_rmse: float | None = None,
             energy: float | None = None, texels=None, views=None, lights=None, color: str | None = None,
             chroma_k: int | None = None, checkpoint: bool | None = None, resume: bool | None = None,
             method: str = "pca", clusters: int | None = None, cluster_k: int | None = None,
             cluster_iters: int | None = None) -> xr.Dataset:
    """Compress a raw BTF: ``btf ~ mean + U diag(S) V^T`` by the block method on a Dask cluster.

    Parameters
    ----------
    source : path, xarray.Dataset or xarray.DataArray
        The raw BTF (see :func:`btfdist.open_btf`). A path is made absolute first, so workers in another
        working directory read the same store.
    out : path, optional
        Zarr store to write the compressed BTF to (atomically: a temporary sibling renamed into place), made
        absolute like ``source``. Before the rename, V is read back in this process and checked against pass
        2 (:func:`check_written_v`). Without ``out`` the result is computed into memory.
    k, iters, keep, split_every, seed, block_cols : int, optional
        As in ``btfdist.yaml`` (section ``compress``): components (120), EM-PCA iterations per block (7),
        components each merge keeps (max(2k, k + oversample)), children per merge node (2), the seed (0) and texels per block
        (from the workers' memory). None takes the configured default. Checked against
        :data:`btfdist.config.OPTIONS` (e.g. ``iters >= 1``).
    dtype : {"float32", "float64"}, optional
        Dtype of the large products (configured default float32).
    overwrite : bool, optional
        Replace an existing ``out`` that btfdist wrote (configured default false).
    backend : {"numpy", "cupy"}, optional
        Array library of the workers' blocks (default: CuPy on a ``gpu`` cluster, else NumPy).
    reader : {"auto", "zarr"}, optional
        How blocks are read from a store: "auto" (default) reads the chunk files of the layouts btfdist
        writes itself, with many threads and, on GPU workers, through pinned memory with nvCOMP decoding
        (:mod:`btfdist.btf.chunks`); "zarr" always goes through zarr-python and dask.
    tf32 : bool, optional
        GPU only: float32 products on TF32 tensor cores (faster, inputs rounded to 10-bit mantissas; the error
        against float32 is in the README). Default from the config (false).
    tol : float, optional
        Stopping rule of each block (:func:`btfdist.linalg.block_eigenspace`): stop once its leading-k
        subspace moves by a principal angle of sine at most ``tol`` between iterations, ``iters`` the cap; 0
        runs every iteration (configured default: none, every iteration).
    oversample : int, optional
        Extra columns per block: blocks hand ``k + oversample`` components to the merges, the cut to k comes
        after the root (configured default 20).
    solver : {"em", "randomized", "exact"}, optional
        Per-block solver (configured default "em").
    v : {"projection", "one-pass"}, optional
        V by a second pass projecting the data on U (default), or in one pass from each block's coordinates
        kept from pass 1 (half the reads; its error report is then an estimate, flagged as such: measure it
        with :func:`evaluate`).
    merge : {"tree", "sequential"}, optional
        Merge order (configured default "tree").
    preset : {"fast", "balanced", "exact"}, optional
        Settings of the knobs from the trade-off sweep (:data:`btfdist.tradeoff.PRESETS`); an option given
        explicitly wins over its preset value, a preset over the config.
    client : distributed.Client, optional
        Cluster to run on; default the current client, else a new one from ``cluster`` options (section
        ``cluster`` of the config: workers, memory_limit, scheduler, gpu, ...).
    cluster : dict, optional
        Options of the ``cluster`` section for a new cluster (and ``pause-timeout`` for any).
    progress : bool, default False
        Draw progress bars on stderr.
    config_file : path, optional
        YAML file of options (sections ``compress`` and ``cluster``).
    target_rmse, energy : float, optional
        Deliver the smallest rank (at most ``k``) whose ABRDF RMSE is at most ``target_rmse``, or whose
        captured energy fraction is at least ``energy`` (one of them). Estimated from pass 1's spectrum,
        projected with a few components more and verified exactly in pass 2; attrs ``rank_selection``
        records the estimate, the rank delivered and whether the target was met, and a
        :class:`btfdist.scene.TargetWarning` says when it was not or when the estimate was too small.
    texels, views, lights : optional
        Compress only part of the BTF (:mod:`btfdist.btf.crop`): ``texels`` ``"Y0:Y1,X0:X1"`` or a pair of
        slices, ``views`` and ``lights`` ``"0:10,20"``, a slice or increasing indices. Only the chunks that
        overlap the crop are read (``bytes_read`` counts their files); a view or light subset reads whole
        chunks (they hold every direction) and keeps only its rows. attrs ``crop`` records the selection in
        the raw BTF's indices; :func:`evaluate` applies it to the raw BTF.
    color : {"ycocg", "ycbcr"}, optional
        Decorrelate the colour first and give each channel its own rank: ``k`` for luma, ``chroma_k``
        (default ``ceil(k / 4)``) for each chroma channel (:func:`btfdist.scene.compress_per_channel`;
        the output is the per-channel kind of :mod:`btfdist.btf.percolor`).
    chroma_k : int, optional
        Components per chroma channel (with ``color``).
    checkpoint : bool, optional
        Save each finished block eigenspace and merge node beside ``out`` (``.NAME.checkpoint/``, removed
        once ``out`` is committed; :mod:`btfdist.checkpoint`). Default from the config (true).
    resume : bool, optional
        Continue the run whose checkpoint is beside ``out``: saved blocks and nodes are loaded, not
        recomputed. Without it, a checkpoint found there stops the run (``overwrite`` discards it).
    method : {"pca", "localpca"}, default "pca"
        "localpca": clusters of texels with ``cluster_k`` components each, fitted after the full
        factorization (:func:`btfdist.localpca.compress_localpca`, which documents the Dataset it returns:
        the LocalPCA kind of :mod:`btfdist.btf.localpca`).
    clusters, cluster_k, cluster_iters : int, optional
        The LocalPCA options: clusters C, components per cluster c, cap on the clustering rounds.

    Returns
    -------
    xarray.Dataset
        ``U[view, light, channel, component]``, ``S[component]``, ``V[y, x, component]``,
        ``mean[view, light, channel]``, the raw coordinates and attrs with every parameter, the versions,
        timings per pass, bytes read and the error report, which holds the ABRDF RMSE, relative Frobenius
        error and captured energy of every prefix k' = 0..k (``abrdf_rmse_prefix``, ...). Lazily opened from
        ``out`` when given.

    Raises
    ------
    ConfigError
        An option outside its range (:data:`btfdist.config.OPTIONS`).
    WorkerMemoryError
        A block does not fit a worker's memory limit (checked before any task runs; the message names the
        limit needed), or every worker stayed paused on memory for ``cluster.pause-timeout`` seconds.
    WrittenDataError
        V read back from the output does not match pass 2 (the output is not committed).
    RuntimeError
        Called while a spawned worker process imports the main script (no ``if __name__ == "__main__":``
        guard around the call).

    Examples
    --------
    Dask starts worker processes that import the main script again, so a script guards the call:

    >>> if __name__ == "__main__":                                    # doctest: +SKIP
    ...     ds = btfdist.compress("raw.zarr", "out.zarr", k=120)
    """
    if method != KIND_PCA or clusters is not None or cluster_k is not None or cluster_iters is not None:
        from .localpca import compress_method

        return compress_method(method, source, out, clusters=clusters, cluster_k=cluster_k,
                               cluster_iters=cluster_iters, k=k, iters=iters, keep=keep, split_every=split_every,
                               seed=seed, block_cols=block_cols, dtype=dtype, overwrite=overwrite, backend=backend,
                               reader=reader, tf32=tf32, tol=tol, oversample=oversample, solver=solver, v=v,
                               merge=merge, preset=preset, client=client, cluster=cluster, progress=progress,
                               config_file=config_file, others=dict(target_rmse=target_rmse, energy=energy,
                                                                    texels=texels, views=views, lights=lights,
                                                                    color=color, chroma_k=chroma_k,
                                                                    resume=resume or None, checkpoint=checkpoint))
    if color is not None:
        from .scene import compress_per_channel

        if resume:
            raise ValueError("resume is not an option of a colour decorrelation (it keeps no checkpoints)")
        return compress_per_channel(
            source, out, color=color, k=k, chroma_k=chroma_k, overwrite=overwrite, texels=texels, views=views,
            lights=lights, client=client, cluster=cluster, progress=progress, config_file=config_file,
            iters=iters, keep=keep, split_every=split_every, seed=seed, block_cols=block_cols, dtype=dtype,
            backend=backend, reader=reader, tf32=tf32, target_rmse=target_rmse, energy=energy, tol=tol,
            oversample=oversample, solver=solver, v=v, merge=merge, preset=preset)
    if chroma_k is not None:
        raise ValueError("chroma_k needs a colour decorrelation (color='ycocg' or 'ycbcr'; CLI: --color)")
    from . import scene

    target = scene.check_target(target_rmse, energy)
    if target is not None and v == "one-pass":
        raise ValueError("a rank chosen by --target-rmse/--energy is verified in pass 2; V in one pass has none "
                         "(use v='projection')")
    given = dict(k=k, iters=iters, keep=keep, split_every=split_every, seed=seed, block_cols=block_cols,
                 dtype=dtype, overwrite=overwrite, reader=reader, tf32=tf32, tol=tol, oversample=oversample,
                 solver=solver, v=v, merge=merge, preset=preset, resume=resume, checkpoint=checkpoint)
    inputs = check_compress_inputs(source, out, config_file=config_file, texels=texels, views=views,
                                   lights=lights, **given)
    opts, cube, row_shape, store, ds, out = (inputs.options, inputs.cube, inputs.row_shape, inputs.store,
                                             inputs.ds, inputs.out)
    crop = inputs.crop
    if target is not None and opts["v"] == "one-pass":   # v from a config file or BTFDIST_COMPRESS__V
        raise ValueError("a rank chosen by --target-rmse/--energy is verified in pass 2; V in one pass has none "
                         "(v is 'one-pass' in the configuration; use v='projection')")
    cluster_opts = resolve("cluster", cluster, config_file=config_file)
    m, ny, nx = cube.shape
    n = ny * nx
    k, keep = opts["k"], opts["keep"]
    compute_dtype = np.dtype(opts["dtype"])

    guard = DiscardOnBadInput()   # a failure on the input takes back the checkpoint this run made
    with _client_for(client, cluster_opts) as cl, guard:
        from .cluster import worker_resources

        res = worker_resources(cl)
        if backend is None:
            backend = "cupy" if res.gpu_memory else "numpy"
        block_cols = opts["block-cols"] or auto_block_columns(
            m, k, compute_dtype.itemsize, res.memory_limit, res.threads, res.gpu_memory, n_columns=n,
            total_threads=res.total_threads, host_available=res.available)
        ckpt = check_before_start(out, checkpoint=opts["checkpoint"], resume=opts["resume"], overwrite=False)
        identity = dict(source=inputs.source_name, data=source_fingerprint(source) if ckpt is not None else None,
                        shape=list(ds["btf"].shape), crop=None if crop is None else crop.record(),  # exact, not a repr
                        k=k, iters=opts["iters"], keep=keep,
                        split_every=opts["split-every"], seed=opts["seed"], dtype=compute_dtype.name,
                        backend=backend, tf32=bool(opts["tf32"]), tol=opts["tol"], oversample=opts["oversample"],
                        solver=opts["solver"])
        resumed = ckpt is not None and ckpt.exists()
        if resumed:   # the blocks of the run it continues, whatever the workers would choose now
            block_cols = opts["block-cols"] or ckpt.identity().get("block_cols", block_cols)
            ckpt.check({**identity, "block_cols": block_cols})
        elif ckpt is not None:
            ckpt.start({**identity, "block_cols": block_cols})
        guard.watch(ckpt, created=not resumed)
        blocks = plan_blocks(cube.chunks[1], cube.chunks[2], block_cols)
        largest = max(b.n_columns for b in blocks)
        res.check_fits(HOST_COPIES * m * largest * compute_dtype.itemsize,
                       f"a block of {largest} texels x {m} rows ({compute_dtype.name}, {HOST_COPIES} copies)")
        block_bytes = n * m * cube.dtype.itemsize / len(blocks)
        params = dict(k=k, target_rmse=target_rmse, energy=energy, iters=opts["iters"], keep=keep,
                      split_every=opts["split-every"], seed=opts["seed"],
                      block_cols=block_cols, n_blocks=len(blocks), largest_block_cols=largest,
                      dtype=compute_dtype.name, backend=backend, reader="chunks" if store is not None else "zarr",
                      tf32=bool(opts["tf32"]), tol=opts["tol"], oversample=opts["oversample"],
                      solver=opts["solver"], v=opts["v"], merge=opts["merge"], preset=opts["preset"])
        one_pass = opts["v"] == "one-pass"
        run = dict(n_blocks=len(blocks), block_bytes=block_bytes, show=progress,
                   pause_timeout=cluster_opts["pause-timeout"])

        t0 = time.perf_counter()
        fit = build_fit(cube, blocks, row_shape, k=k, iters=opts["iters"], keep=keep,
                        split_every=opts["split-every"], seed=opts["seed"], backend=backend, dtype=compute_dtype,
                        store=store, tf32=bool(opts["tf32"]), oversample=opts["oversample"], tol=opts["tol"],
                        solver=opts["solver"], merge=opts["merge"], coordinates=one_pass, checkpoint=ckpt)
        from dask.utils import key_split

        tasks = [key_split(key) for key in _progress.graph_of([fit])]
        params["checkpoint"] = {"resumed": resumed, "blocks_loaded": tasks.count("checkpoint-block"),
                                "merges_loaded": tasks.count("checkpoint-merge")} if ckpt is not None else None
        (root,), t_fit = _progress.compute(cl, [fit], label="pass 1", prefix="empca-block",
                                           **{**run, "n_blocks": tasks.count("empca-block")})
        if one_pass:
            root, kept = root
        params["block_iterations"] = [int(i) for i in root.iterations]
        # Block-sized products per block, averaged (as btfdist.linalg.PCAResult.products).
        params["products"] = (sum(products(i, opts["solver"]) for i in root.iterations) / len(blocks)
                              + (not one_pass))
        if one_pass:
            basis = leading_basis(root, k, opts["seed"])
            return _finish_one_pass(inputs, blocks, kept, root, basis, compute_dtype, params,
                                    dict(t_fit=t_fit, t0=t0, backend=backend), source)
        k_project, k_estimate = (k, None) if target is None else scene.projection_rank(root, k, m, n, target)
        basis = leading_basis(root, k_project, opts["seed"])
        # U and the mean are one graph key each (not scattered data): a worker that dies holding the only copy
        # is then recomputed from the graph instead of failing the pass ("already forgotten").
        W, R, terms, resid = build_projection(cube, blocks, root.mean, basis, split_every=opts["split-every"],
                                              backend=backend, dtype=compute_dtype, n_components=k_project,
                                              store=store, tf32=bool(opts["tf32"]), residuals=True)
        scratch = None if out is None else Scratch(out, "W.zarr")  # marked: a killed run's is cleaned up later
        try:
            if scratch is None:
                # W comes to this process with R and the terms, from the same project tasks (one graph: a
                # persisted W could release the project results before a second compute asks for them).
                (W_val, R_val, terms_val, resid_val), t_proj = _progress.compute(
                    cl, [W, R, terms, resid], label="pass 2", prefix="project", **run)
                W = da.from_array(W_val, chunks=W.chunks)
            else:
                w_write = W.to_zarr(str(scratch.path), compute=False, zarr_format=3)
                (_, R_val, terms_val, resid_val), t_proj = _progress.compute(
                    cl, [w_write, R, terms, resid], label="pass 2", prefix="project", **run)
                W = da.from_zarr(str(scratch.path))
            final = finish_pca(root, basis, R_val, compute_dtype, data_norm=math.sqrt(terms_val.data_sq))
            # Every prefix's error from W and each texel's residual (no data read), then the rank delivered.
            choice = scene.rank_from_pass2(cl, W, resid_val, final, terms_val, target, k_estimate, k)
            final = scene.truncate(final, choice.k)
            V = rotate_store(W, final.rotation)
            report = choice.report
            report["computed_in"] = "pass 2 (residual of the projection on U, per block)"
            if out is not None:
                report["computed_in"] += "; V as written checked against it (column norms read back)"
            attrs = {
                "title": "btfdist compressed BTF",
                "btfdist_version": __version__,
                "parameters": params,
                "versions": _versions(backend),
                "timings_s": {"pass1_fit": t_fit, "pass2_project": t_proj},
                "passes_over_data": 2,
                "bytes_read": int(2 * cube.nbytes) if crop is None else 2 * crop.bytes_read(store, blocks, ds),
                **({} if crop is None else {"crop": crop.record()}),
                "source": inputs.source_name,
                "error_report": report,
                **({} if choice.record is None else {"rank_selection": choice.record}),
                "raw_attrs": {k_: v for k_, v in ds.attrs.items() if isinstance(v, (str, int, float, bool))},
                "row_order": ROW_ORDER, "column_order": COLUMN_ORDER,
                "model": "btf = mean + sum_c U[..., c] * S[c] * V[y, x, c]",
            }
            result = build_compressed(ds, final.U, final.S, V, root.mean, compute_dtype, attrs)
            t2 = time.perf_counter()
            if out is None:
                result = result.compute(scheduler=cl)   # this run's cluster, not the newest client
                result.attrs["timings_s"]["finish"] = time.perf_counter() - t2
                result.attrs["timings_s"]["total"] = time.perf_counter() - t0
                return result
            result.attrs["timings_s"]["total"] = None  # filled in once V is written, before the rename

            def before_commit(path):
                check_written_v(path, np.asarray(final.S), compute_dtype)
                _finish_attrs(path, t2, t0)

            # Unfused, V's tasks keep their rotate-v prefix on the dashboard (da.store fuses its sources).
            with dask.config.set({"optimization.fuse.active": False}):
                write_compressed(result, out, overwrite=opts["overwrite"], inputs=[source],
                                 before_commit=before_commit)
            if ckpt is not None:   # committed: nothing left to resume
                ckpt.remove()
        except OSError as exc:
            if exc.errno is None or exc.filename is not None:
                raise
            # A worker's write error (a full disk) names no file: say which output it was.
            raise OSError(exc.errno, f"{exc.strerror} (while writing {out})") from None
        finally:
            if scratch is not None:  # _progress.compute and write_compressed return once no task writes there
                scratch.remove()
    return xr.open_zarr(out, consolidated=False)


def _finish_one_pass(inputs, blocks, kept, root, basis, dtype, params, run, source):
    """V in one pass: each block's W from the coordinates pass 1 kept (no second read), then S and V as after
    a projection; the error report is the estimate of :func:`btfdist.linalg.project.one_pass_terms`."""
    ds, (_, ny, nx), out = inputs.ds, inputs.cube.shape, inputs.out
    t1 = time.perf_counter()
    projections, terms = one_pass_projections(kept, root.mean, basis)
    final = finish_pca(root, basis, stack_r([r_factor(w) for w in projections]), dtype,
                       data_norm=math.sqrt(terms.data_sq))
    V = np.empty((ny, nx, basis.shape[1]), dtype=dtype)
    for b, w in zip(blocks, projections):
        V[b.y, b.x] = rotate(w, final.rotation).reshape(b.y.stop - b.y.start, b.x.stop - b.x.start, -1)
    report = terms.report()
    report["computed_in"] = ("estimated in one pass (Pythagoras on the column norms pass 1 kept; "
                             "`btfdist evaluate` measures it)")
    attrs = {
        "title": "btfdist compressed BTF",
        "btfdist_version": __version__,
        "parameters": params,
        "versions": _versions(run["backend"]),
        "timings_s": {"pass1_fit": run["t_fit"], "one_pass_v": time.perf_counter() - t1},
        "passes_over_data": 1,
        "bytes_read": (int(inputs.cube.nbytes) if inputs.crop is None
                       else inputs.crop.bytes_read(inputs.store, blocks, ds)),
        **({} if inputs.crop is None else {"crop": inputs.crop.record()}),
        "source": inputs.source_name,
        "error_report": report,
        "raw_attrs": {k_: v_ for k_, v_ in ds.attrs.items() if isinstance(v_, (str, int, float, bool))},
        "row_order": ROW_ORDER, "column_order": COLUMN_ORDER,
        "model": "btf = mean + sum_c U[..., c] * S[c] * V[y, x, c]",
    }
    result = build_compressed(ds, final.U, final.S, V, root.mean, dtype, attrs)
    if out is None:
        result.attrs["timings_s"]["total"] = time.perf_counter() - run["t0"]
        return result
    t2 = time.perf_counter()
    result.attrs["timings_s"]["total"] = None

    def before_commit(path):
        check_written_v(path, np.asarray(final.S), dtype)
        _finish_attrs(path, t2, run["t0"])

    write_compressed(result, out, overwrite=inputs.options["overwrite"], inputs=[source], before_commit=before_commit)
    return xr.open_zarr(out, consolidated=False)


def evaluate(raw, compressed, *, client=None, cluster: dict | None = None, block_cols: int | None = None,
             reader: str | None = None, progress: bool = False, plots=None) -> dict:
    """Error report of a compressed BTF against its raw data, computed out-of-core block by block.

    Parameters
    ----------
    raw : path, xarray.Dataset or xarray.DataArray
        The raw BTF.
    compressed : path or xarray.Dataset
        A ``btfdist compress`` output.
    client : distributed.Client, optional
        As in :func:`compress`.
    cluster : dict, optional
        As in :func:`compress`.
    block_cols : int, optional
        Texels per block; default from the workers' memory (:data:`EVALUATE_BYTES_PER_VALUE` per value) and
        at least one block per worker thread where the chunks allow it.
    reader : {"auto", "zarr"}, optional
        As in :func:`compress`.
    progress : bool, default False
        Draw a progress bar on stderr.
    plots : path, optional
        A folder for the figures of :func:`btfdist.btf.plots.write_evaluation_plots` (spectrum, error against
        rank, per-texel and per-direction error). The blocks then also measure every prefix's error (one
        more m x k product each) and the report gains ``abrdf_rmse_prefix`` and ``plots``.

    Returns
    -------
    dict
        ``abrdf_rmse`` (the seed paper's eq. 7), ``relative_frobenius_error``, ``psnr_db`` (peak = max |raw|;
        None for an exact reconstruction, whose PSNR is infinite), ``captured_energy`` (1 - residual /
        centred energy), the sizes, ``n_blocks`` and ``seconds``. Every value is JSON (``allow_nan=False``).
    """
    ds, comp = check_evaluate_inputs(raw, compressed)
    store = chunk_store_for(raw, reader or resolve("compress")["reader"])
    if kind_of(comp) == KIND_LOCALPCA:
        from .localpca import evaluate_localpca

        if plots is not None:
            raise ValueError("evaluate --plots reads a full factorization's components; a LocalPCA store has none")
        cluster_opts = resolve("cluster", cluster)
        with _client_for(client, cluster_opts) as cl:
            return evaluate_localpca(ds, comp, store, cl, block_cols=block_cols, progress=progress,
                                     pause_timeout=cluster_opts["pause-timeout"])
    if "crop" in comp.attrs and store is not None:   # compressed from part of the raw BTF
        from .btf.crop import Crop, CroppedStore

        store = CroppedStore(store, Crop.from_attrs(comp.attrs["crop"], store.shape))
    if plots is not None:
        from .btf.plots import check_plot_dir

        plots = check_plot_dir(absolute(plots), [raw, compressed])
    cube, _ = as_cube(ds)
    m, ny, nx = cube.shape
    with _in_this_process():
        U = np.asarray(comp["U"].values, dtype=np.float64).reshape(m, -1)
        S = np.asarray(comp["S"].values, dtype=np.float64)
        mean = np.asarray(comp["mean"].values, dtype=np.float64).reshape(m)
    V = comp["V"].transpose("y", "x", "component").data
    V = V if isinstance(V, da.Array) else da.from_array(V)
    cluster_opts = resolve("cluster", cluster)
    with _client_for(client, cluster_opts) as cl:
        from .cluster import worker_resources

        res = worker_resources(cl)
        block_cols = block_cols or auto_block_columns(
            m, U.shape[1], 1, res.memory_limit, res.threads, n_columns=ny * nx, total_threads=res.total_threads,
            host_available=res.available, copies=EVALUATE_BYTES_PER_VALUE)
        blocks = plan_blocks(cube.chunks[1], cube.chunks[2], block_cols)
        largest = max(b.n_columns for b in blocks)
        res.check_fits(EVALUATE_BYTES_PER_VALUE * m * largest,
                       f"an evaluate block of {largest} texels x {m} rows ({EVALUATE_BYTES_PER_VALUE} bytes a value)")
        # graph keys, as in compress: recomputed if the workers holding them die
        if plots is None:
            terms, prefix = build_evaluate(cube, blocks, mean, U, S, V, store=store), "evaluate-block"
        else:
            from .graph.diagnostics import build_diagnostics

            terms, prefix = build_diagnostics(cube, blocks, mean, U, S, V, store=store), "diagnose-block"
        (total,), seconds = _progress.compute(cl, [terms], label="evaluate", prefix=prefix,
                                              n_blocks=len(blocks), block_bytes=cube.nbytes / len(blocks),
                                              show=progress, pause_timeout=cluster_opts["pause-timeout"])
    if plots is not None:
        from .scene import diagnostics_report

        return diagnostics_report(total, ds, comp, S, plots, seconds=seconds, n_blocks=len(blocks),
                                  inputs=[raw, compressed])
    report = total.report()
    report["seconds"] = seconds
    report["n_components"] = int(S.shape[0])
    report["n_blocks"] = len(blocks)
    return report


def check_evaluate_inputs(raw, compressed) -> tuple[xr.Dataset, xr.Dataset]:
    """Open and check a raw / compressed pair (shapes must agree) before any cluster work.

    Parameters
    ----------
    raw : path, xarray.Dataset or xarray.DataArray
        The raw BTF.
    compressed : path or xarray.Dataset
        A compressed BTF (:func:`btfdist.btf.compressed.open_compressed` opens a path).

    Returns
    -------
    raw : xarray.Dataset
    compressed : xarray.Dataset

    Raises
    ------
    FileNotFoundError, BTFFormatError
        A missing input, one that is not a raw or compressed BTF, or a pair whose shapes do not match.
    """
    ds, _ = open_source(raw)
    comp = compressed if isinstance(compressed, xr.Dataset) else open_compressed(compressed)
    from .btf.percolor import KIND_PER_CHANNEL, as_joint

    if validate_compressed(comp) == KIND_PER_CHANNEL:   # per-channel factors: their exactly equal joint form
        comp = as_joint(comp)
    if "crop" in comp.attrs:   # compressed from part of the raw BTF: compare that part
        from .btf.crop import Crop

        ds = Crop.from_attrs(comp.attrs["crop"], ds["btf"].shape).apply(ds)
    validate_compressed(comp, ds["btf"].shape, kinds=(KIND_PCA, KIND_LOCALPCA))
    return ds, comp


def _in_this_process():
    """Compute small things (coordinates, U, S, the mean) here with threads, not as tasks on the cluster a
    current client points to: no round trip, and nothing waits on workers before their memory is checked."""
    import dask

    return dask.config.set(scheduler="threads")


def _finish_attrs(path: Path, t_write_start: float, t0: float) -> None:
    import zarr

    group = zarr.open_group(str(path), mode="r+")
    timings = dict(group.attrs["timings_s"])
    timings["finish_write"] = time.perf_counter() - t_write_start
    timings["total"] = time.perf_counter() - t0
    group.attrs["timings_s"] = timings


# The private name the CLI used before btfdist.btf.compressed existed.
_open_compressed = open_compressed
