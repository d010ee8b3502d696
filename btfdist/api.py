"""The Python entry points: open, compress and evaluate BTFs on a Dask cluster."""

from __future__ import annotations

import contextlib
import math
import os
import time
from pathlib import Path

import dask.array as da
import numpy as np
import xarray as xr

from . import __version__
from . import progress as _progress
from .btf.localpca import check_localpca, is_localpca
from .btf.layout import BTFFormatError, ROW_DIMS, is_zarr_store, open_btf, validate_dataset
from .btf.output import AtomicOutput, Scratch, check_output, compute_writes, mark
from .btf.reader import checked_variable
from .config import resolve
from .graph import build_fit, build_projection, plan_blocks, rotate_store
from .graph.compress import build_evaluate
from .linalg import finish_projection, leading_basis
from .linalg._validation import check_rank

__all__ = ["compress", "evaluate", "open_btf", "auto_block_columns", "check_written_v", "WrittenDataError"]

# Per-task working set, in copies of the block: the chunks dask holds, their concatenation and the
# centred block, plus a copy's worth of slack for float16 stores and small temporaries (host); on a GPU the
# block, the centred block and a slack copy.
HOST_COPIES = 4
GPU_COPIES = 3
MEMORY_FRACTION = 0.5
# evaluate's task holds the float32 block, its float64 copy, the float64 reconstruction, their difference and
# its square (4 + 4 * 8 bytes per value), plus slack: 40 bytes per value of the block.
EVALUATE_BYTES_PER_VALUE = 40


def auto_block_columns(m: int, k: int, itemsize: int, host_memory: float | None, threads: int = 1,
                       gpu_memory: float | None = None, *, n_columns: int | None = None,
                       total_threads: int | None = None, host_available: float | None = None,
                       copies: float = HOST_COPIES) -> int:
    """Texel columns per block so that ``threads`` concurrent blocks fit a worker's memory and, where the
    data allows it, every thread of the cluster gets a block.

    Parameters
    ----------
    m : int
        Rows of the matrix (view x light x channel).
    k : int
        Components; never fewer than 2k columns, where EM-PCA's costs would be dominated by overheads.
    itemsize : int
        Bytes per value of the block as the tasks hold it.
    host_memory : float or None
        A worker's memory limit in bytes; half of it goes to blocks (the rest is Dask's headroom, the merges'
        m x 2k factors and the network buffers). None: no limit.
    threads : int
        Tasks a worker runs at once (they share its memory).
    gpu_memory : float, optional
        A worker's GPU memory in bytes (GPU blocks hold :data:`GPU_COPIES` copies).
    n_columns, total_threads : int, optional
        Columns of the whole matrix and threads of the whole cluster: blocks are at most
        ``n_columns // total_threads`` wide, so there are at least as many blocks as threads.
    host_available : float, optional
        Bytes a worker's tasks may add before distributed pauses it (its pause threshold less what its
        process holds already); the budget never exceeds it.
    copies : float
        Copies of the block one task holds (:data:`HOST_COPIES` for compress).

    Examples
    --------
    A 1.1 GB float32 store (m = 19683 rows, n = 118 x 118 = 13924 texels) on a 2-core laptop's default
    LocalCluster (2 workers x 1 thread, 16 GiB each): memory alone allows one block of every texel, no
    parallelism; with the cluster's threads counted there are two blocks.

    >>> auto_block_columns(19683, 32, 4, 16 * 2**30)
    27275
    >>> auto_block_columns(19683, 32, 4, 16 * 2**30, n_columns=13924, total_threads=2)
    6962

    With 600 MiB workers, memory is the bound; one that already uses 200 MiB of it before the 80 % pause
    threshold leaves 280 MiB for its tasks:

    >>> auto_block_columns(19683, 32, 4, 600 * 2**20, n_columns=13924, total_threads=2)
    998
    >>> auto_block_columns(19683, 32, 4, 600 * 2**20, n_columns=13924, total_threads=2,
    ...                    host_available=0.8 * 600 * 2**20 - 200 * 2**20)
    932
    """
    budgets = []
    if host_memory:
        per_worker = MEMORY_FRACTION * host_memory
        if host_available is not None:
            per_worker = min(per_worker, host_available)
        budgets.append(per_worker / max(threads, 1) / (copies * m * itemsize))
    if gpu_memory:   # the worker's threads share its one GPU
        budgets.append(MEMORY_FRACTION * gpu_memory / max(threads, 1) / (GPU_COPIES * m * itemsize))
    cols = int(min(budgets)) if budgets else 65536
    if n_columns and total_threads and total_threads > 1:
        cols = min(cols, max(n_columns // total_threads, 1))
    return max(cols, 2 * k)


def _in_this_process():
    """Compute small things (coordinates, U, S, the mean) here with threads, not as tasks on the cluster a
    current client points to: no round trip, and nothing waits on workers before their memory is checked."""
    import dask

    return dask.config.set(scheduler="threads")


def _absolute(path) -> Path:
    """``path`` as an absolute, normalized path (symlinks kept): workers in another working directory must
    read and write the same files as this process."""
    return Path(os.path.abspath(Path(path).expanduser()))


def _as_btf(source) -> tuple[xr.Dataset, str]:
    if isinstance(source, (str, os.PathLike)):
        source = _absolute(source)
        with _in_this_process():
            ds = open_btf(source)
        # Read through the checked reader, so a damaged chunk is a one-line StoreReadError, not a codec's.
        ds["btf"] = (ds["btf"].dims, checked_variable(source, "btf"), ds["btf"].attrs)
        return ds, str(source)
    if isinstance(source, xr.DataArray):
        source = source.to_dataset(name="btf")
    if not isinstance(source, xr.Dataset):
        raise TypeError(f"source must be a path, an xarray Dataset or DataArray; got {type(source).__name__}")
    validate_dataset(source)
    return source, "<in-memory dataset>"


def _chunk_store(source, reader: str):
    """The raw store's chunk files when ``source`` is a store whose layout :mod:`btfdist.btf.chunks` reads
    itself (and ``reader`` is "auto"), else None: dask then reads through zarr-python."""
    if reader not in ("auto", "zarr"):
        raise ValueError(f"reader must be 'auto' or 'zarr', got {reader!r}")
    if reader == "zarr" or not isinstance(source, (str, os.PathLike)):
        return None
    from .btf.chunks import ChunkStore

    return ChunkStore.open(_absolute(source), "btf")


def _cube(ds: xr.Dataset):
    data = ds["btf"].data
    if not isinstance(data, da.Array):
        from .btf.layout import as_matrix

        data = as_matrix(ds).reshape(-1, ds.sizes["y"], ds.sizes["x"])
    if data.dtype == np.float16:
        data = data.astype(np.float32)
    n_view, n_light, n_channel, ny, nx = ds["btf"].shape
    return data.reshape(n_view * n_light * n_channel, ny, nx), (n_view, n_light, n_channel)


@contextlib.contextmanager
def _client_for(client, cluster_options: dict):
    """The given client, else the current one, else a new cluster from the resolved ``cluster`` options
    (closed on exit)."""
    if client is not None:
        yield client
        return
    from distributed import get_client

    with contextlib.suppress(ValueError):
        yield get_client()
        return
    from .cluster import client_from_options

    made = client_from_options(cluster_options)
    try:
        yield made
    finally:
        cluster = made.cluster
        made.close()
        if cluster is not None:
            cluster.close()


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


def compress(source, out=None, *, k: int | None = None, iters: int | None = None, keep: int | None = None,
             split_every: int | None = None, seed: int | None = None, block_cols: int | None = None,
             dtype: str | None = None, overwrite: bool | None = None, backend: str | None = None,
             reader: str | None = None, tf32: bool | None = None, client=None, cluster: dict | None = None,
             progress: bool = False, config_file=None, method: str = "pca", clusters: int | None = None,
             cluster_k: int | None = None, cluster_iters: int | None = None) -> xr.Dataset:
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
    k, iters, keep, split_every, seed, block_cols, dtype, overwrite
        As in ``btfdist.yaml`` (section ``compress``); None takes the configured default. Checked against
        :data:`btfdist.config.OPTIONS` (e.g. ``iters >= 1``).
    reader : {"auto", "zarr"}, optional
        How blocks are read from a store: "auto" (default) reads the chunk files of the layouts btfdist
        writes itself, with many threads and, on GPU workers, through pinned memory with nvCOMP decoding
        (:mod:`btfdist.btf.chunks`); "zarr" always goes through zarr-python and dask.
    tf32 : bool, optional
        GPU only: float32 products on TF32 tensor cores (faster, inputs rounded to 10-bit mantissas; the error
        against float32 is in the README). Default from the config (false).
    backend : {"numpy", "cupy"}, optional
        Array library of the workers' blocks (default: CuPy on a ``gpu`` cluster, else NumPy).
    client : distributed.Client, optional
        Cluster to run on; default the current client, else a new one from ``cluster`` options (section
        ``cluster`` of the config: workers, memory_limit, scheduler, gpu, ...).
    cluster : dict, optional
        Options of the ``cluster`` section for a new cluster (and ``pause-timeout`` for any).
    progress : bool
        Draw progress bars on stderr.
    config_file : path, optional
        YAML file of options (sections ``compress`` and ``cluster``).
    method : {"pca", "localpca"}
        "localpca": clusters of texels with ``cluster_k`` components each, after the full factorization
        (:func:`btfdist.localpca.compress_localpca`, which documents ``clusters``, ``cluster_k`` and
        ``cluster_iters`` and the Dataset it returns).

    Returns
    -------
    xarray.Dataset
        ``U[view, light, channel, component]``, ``S[component]``, ``V[y, x, component]``,
        ``mean[view, light, channel]``, the raw coordinates and attrs with every parameter, the versions,
        timings per pass, bytes read and the error report. Lazily opened from ``out`` when given.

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
    if method != "pca" or clusters is not None or cluster_k is not None or cluster_iters is not None:
        return _compress_method(method, source, out, clusters=clusters, cluster_k=cluster_k,
                                cluster_iters=cluster_iters, k=k, iters=iters, keep=keep, split_every=split_every,
                                seed=seed, block_cols=block_cols, dtype=dtype, overwrite=overwrite, backend=backend,
                                reader=reader, tf32=tf32, client=client, cluster=cluster, progress=progress,
                                config_file=config_file)
    opts = resolve("compress", dict(k=k, iters=iters, keep=keep, split_every=split_every, seed=seed,
                                    block_cols=block_cols, dtype=dtype, overwrite=overwrite, reader=reader,
                                    tf32=tf32),
                   config_file=config_file)
    cluster_opts = resolve("cluster", cluster, config_file=config_file)
    ds, source_name = _as_btf(source)
    store = _chunk_store(source, opts["reader"])
    cube, row_shape = _cube(ds)
    m, ny, nx = cube.shape
    n = ny * nx
    k = check_rank(opts["k"], m, n)
    keep = 2 * k if opts["keep"] is None else opts["keep"]
    if keep < k:
        raise ValueError(f"keep={keep} must be at least k={k}")
    compute_dtype = np.dtype(opts["dtype"])
    out = None if out is None else _absolute(out)
    if out is not None:
        check_output(out, [source], overwrite=opts["overwrite"])

    with _client_for(client, cluster_opts) as cl:
        from .cluster import worker_resources

        res = worker_resources(cl)
        if backend is None:
            backend = "cupy" if res.gpu_memory else "numpy"
        max_cols = opts["block-cols"] or auto_block_columns(
            m, k, compute_dtype.itemsize, res.memory_limit, res.threads, res.gpu_memory, n_columns=n,
            total_threads=res.total_threads, host_available=res.available)
        blocks = plan_blocks(cube.chunks[1], cube.chunks[2], max_cols)
        largest = max(b.n_columns for b in blocks)
        res.check_fits(HOST_COPIES * m * largest * compute_dtype.itemsize,
                       f"a block of {largest} texels x {m} rows ({compute_dtype.name}, {HOST_COPIES} copies)")
        block_bytes = n * m * cube.dtype.itemsize / len(blocks)
        params = dict(k=k, iters=opts["iters"], keep=keep, split_every=opts["split-every"], seed=opts["seed"],
                      block_cols=max_cols, n_blocks=len(blocks), largest_block_cols=largest,
                      dtype=compute_dtype.name, backend=backend, reader="chunks" if store is not None else "zarr",
                      tf32=bool(opts["tf32"]))
        run = dict(n_blocks=len(blocks), block_bytes=block_bytes, show=progress,
                   pause_timeout=cluster_opts["pause-timeout"])

        t0 = time.perf_counter()
        fit = build_fit(cube, blocks, row_shape, k=k, iters=opts["iters"], keep=keep,
                        split_every=opts["split-every"], seed=opts["seed"], backend=backend, dtype=compute_dtype,
                        store=store, tf32=bool(opts["tf32"]))
        (root,), t_fit = _progress.compute(cl, [fit], label="pass 1", prefix="empca-block", **run)
        u = leading_basis(root, k, opts["seed"])
        # U and the mean go to every worker once, instead of riding inside the graph.
        mean_f, u_f = cl.scatter([root.mean, u], broadcast=True)
        W, R, terms = build_projection(cube, blocks, mean_f, u_f, split_every=opts["split-every"],
                                       backend=backend, dtype=compute_dtype, n_components=k, store=store,
                                       tf32=bool(opts["tf32"]))
        scratch = None if out is None else Scratch(out, "W.zarr")  # marked: a killed run's is cleaned up later
        try:
            if scratch is None:
                W = cl.persist(W, optimize_graph=False)   # keeps the project keys R and terms share
                (R_val, terms_val), t_proj = _progress.compute(cl, [R, terms], label="pass 2", prefix="project",
                                                               **run)
            else:
                w_write = W.to_zarr(str(scratch.path), compute=False, zarr_format=3)
                (_, R_val, terms_val), t_proj = _progress.compute(
                    cl, [w_write, R, terms], label="pass 2", prefix="project", **run)
                W = da.from_zarr(str(scratch.path))
            data_norm = math.sqrt(terms_val.data_sq)
            final = finish_projection(R_val, u, data_norm, compute_dtype)
            V = rotate_store(W, final.rotation)
            report = terms_val.report()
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
                "bytes_read": int(2 * cube.nbytes),
                "source": source_name,
                "error_report": report,
                "raw_attrs": {k_: v for k_, v in ds.attrs.items() if isinstance(v, (str, int, float, bool))},
                "row_order": "view,light,channel", "column_order": "y,x",
                "model": "btf = mean + sum_c U[..., c] * S[c] * V[y, x, c]",
            }
            result = _compressed_dataset(ds, final, root.mean, V, row_shape, compute_dtype, attrs)
            t2 = time.perf_counter()
            if out is None:
                result = result.compute()
                result.attrs["timings_s"]["finish"] = time.perf_counter() - t2
                result.attrs["timings_s"]["total"] = time.perf_counter() - t0
                return result
            result.attrs["timings_s"]["total"] = None  # filled in once V is written, before the rename

            def before_commit(path):
                check_written_v(path, np.asarray(final.S), compute_dtype)
                _finish_attrs(path, t2, t0)

            write_compressed(result, out, overwrite=opts["overwrite"], inputs=[source], before_commit=before_commit)
        except OSError as exc:
            if exc.errno is None or exc.filename is not None:
                raise
            # A worker's write error (a full disk) names no file: say which output it was.
            raise OSError(exc.errno, f"{exc.strerror} (while writing {out})") from None
        finally:
            if scratch is not None:  # _progress.compute and write_compressed return once no task writes there
                scratch.remove()
    return xr.open_zarr(out, consolidated=False)


METHODS = ("pca", "localpca")


def _compress_method(method, source, out, *, clusters, cluster_k, cluster_iters, **options):
    """Dispatch to the compression variant ``method`` (the LocalPCA options need method "localpca")."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "pca":
        raise ValueError("clusters, cluster_k and cluster_iters need method='localpca'")
    if clusters is None or cluster_k is None:
        raise ValueError("method 'localpca' needs clusters and cluster_k (--clusters C --cluster-k c)")
    from .localpca import compress_localpca

    return compress_localpca(source, out, clusters=clusters, cluster_k=cluster_k, cluster_iters=cluster_iters,
                             **options)


class WrittenDataError(OSError):
    """What a store holds after writing is not what the run computed (typically: the workers wrote to a
    file system this process does not see)."""


def v_norm_tolerance(S, dtype) -> np.ndarray:
    """Per component, how far the squared column norm of a written V may be from 1 (S > 0) by rounding.

    V's column j is ``W z_j / s_j`` computed in ``dtype`` from the stored projections W (k columns). Rounding
    ``z_j / s_j`` to ``dtype`` and the k-term products err by at most ``(k + 1) u ||W||_F / s_j`` in norm
    (u = eps / 2; ``||W||_F^2 = sum(S**2)`` up to the zeroed rank-level values), so the squared norm by
    ``(k + 1) eps ||W||_F / s_j``; the bound is twice that, which covers the second-order terms and the
    float64 errors of the small SVD (about eps64 ||W|| / s_j). Components near the rank tolerance get a
    bound above 1: their V column is not determined by the data.

    Parameters
    ----------
    S : array of shape (k,)
        The singular values pass 2 computed (0 where at rank level).
    dtype : numpy dtype
        The compute dtype of the products that made V.

    Returns
    -------
    numpy.ndarray of shape (k,)
        The bound per component (0 where S = 0: that column must be exactly zero).
    """
    S = np.asarray(S, dtype=np.float64)
    k = S.shape[0]
    eps = float(np.finfo(np.dtype(dtype)).eps)
    w_norm = math.sqrt(float(np.sum(S**2)))
    with np.errstate(divide="ignore"):
        return np.where(S > 0, 2 * (k + 1) * eps * w_norm / np.where(S > 0, S, 1.0), 0.0)


def check_written_v(path, S, dtype) -> None:
    """Read V back from the store at ``path`` (in this process) and check it is what pass 2 computed.

    Pass 2 measured the error report from the projections W; V is ``W Z / S`` written by the workers. A V
    written where this process cannot read it (a worker-local directory, a relative path resolved in a
    worker's working directory) reads back as fill values, so: every column with S > 0 must have unit norm
    to rounding (:func:`v_norm_tolerance`), every column with S = 0 must be zero, so ``||V||_F^2`` is the
    count of S > 0.

    Raises
    ------
    WrittenDataError
        Naming the first component whose norm does not match, and ``||V||_F^2`` read and expected.
    """
    path = Path(path)
    V = da.from_zarr(str(path / "V"))
    sq = np.asarray((V.astype(np.float64) ** 2).sum(axis=(0, 1)).compute(scheduler="threads"))
    S = np.asarray(S, dtype=np.float64)
    expected = (S > 0).astype(np.float64)
    bound = v_norm_tolerance(S, dtype)
    ok = np.abs(sq - expected) <= bound   # NaN (fill values) is never ok
    if ok.all():
        return
    j = int(np.argmin(ok))
    raise WrittenDataError(
        f"V as read back from {path} does not match pass 2: component {j} has squared norm {sq[j]:.6g}, expected "
        f"{expected[j]:g} (to {bound[j]:.1g}); ||V||_F^2 = {np.nansum(sq):.6g}, expected {expected.sum():g}. The "
        f"workers may not write where this process reads: write the output to a file system that every worker "
        f"and this process share (with an absolute path); nothing was committed"
    )


def _compressed_dataset(ds, final, mean, V, row_shape, dtype, attrs) -> xr.Dataset:
    k = final.S.shape[0]
    comp = np.arange(k)
    coords = {name: ds[name] for name in ("view_theta", "view_phi", "light_theta", "light_phi", "channel", "y", "x")
              if name in ds.coords}
    U = np.asarray(final.U, dtype=dtype).reshape(*row_shape, k)
    return xr.Dataset(
        {
            "U": (ROW_DIMS + ("component",), U),
            "S": (("component",), np.asarray(final.S, dtype=dtype)),
            "V": (("y", "x", "component"), V.astype(dtype)),
            "mean": (ROW_DIMS, np.asarray(mean, dtype=dtype).reshape(row_shape)),
        },
        coords={**coords, "component": comp},
        attrs=attrs,
    )


def _finish_attrs(path: Path, t_write_start: float, t0: float) -> None:
    import zarr

    group = zarr.open_group(str(path), mode="r+")
    timings = dict(group.attrs["timings_s"])
    timings["finish_write"] = time.perf_counter() - t_write_start
    timings["total"] = time.perf_counter() - t0
    group.attrs["timings_s"] = timings


def write_compressed(ds: xr.Dataset, out, *, overwrite: bool = False, before_commit=None, inputs=()) -> Path:
    """Write a compressed BTF Dataset to a Zarr store, atomically (see :mod:`btfdist.btf.output`).

    Parameters
    ----------
    ds : xarray.Dataset
        The compressed BTF; the store or file it was read from (``ds.encoding["source"]``) counts as an input.
    out : str or path-like
        The store to write; its root attributes get ``btfdist_written``.
    overwrite : bool
        Replace an existing store that btfdist wrote (and nothing else).
    before_commit : callable, optional
        Called with the temporary store's path once it is written, before it is renamed onto ``out``.
    inputs : iterable, optional
        Further inputs that ``out`` may not be, contain or lie inside.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    OutputError, FileExistsError, NotADirectoryError
        As :func:`btfdist.btf.output.check_output`.
    """
    with AtomicOutput(out, [ds, *inputs], overwrite=overwrite) as partial:
        compute_writes(ds.assign_attrs(mark(ds.attrs)).to_zarr(str(partial), mode="w-", zarr_format=3,
                                                              consolidated=False, compute=False))
        if before_commit is not None:
            before_commit(partial)
    return Path(out)


def evaluate(raw, compressed, *, client=None, cluster: dict | None = None, block_cols: int | None = None,
             reader: str | None = None, progress: bool = False) -> dict:
    """Error report of a compressed BTF against its raw data, computed out-of-core block by block.

    Parameters
    ----------
    raw : path, xarray.Dataset or xarray.DataArray
        The raw BTF.
    compressed : path or xarray.Dataset
        A ``btfdist compress`` output.
    client, cluster
        As in :func:`compress`.
    block_cols : int, optional
        Texels per block; default from the workers' memory (:data:`EVALUATE_BYTES_PER_VALUE` per value) and
        at least one block per worker thread where the chunks allow it.
    reader : {"auto", "zarr"}, optional
        As in :func:`compress`.
    progress : bool
        Draw a progress bar on stderr.

    Returns
    -------
    dict
        ``abrdf_rmse`` (the seed paper's eq. 7), ``relative_frobenius_error``, ``psnr_db`` (peak = max |raw|;
        None for an exact reconstruction, whose PSNR is infinite), ``captured_energy`` (1 - residual /
        centred energy), the sizes, ``n_blocks`` and ``seconds``. Every value is JSON (``allow_nan=False``).
    """
    ds, comp = check_evaluate_inputs(raw, compressed)
    store = _chunk_store(raw, reader or resolve("compress")["reader"])
    if is_localpca(comp):
        from .localpca import evaluate_localpca

        cluster_opts = resolve("cluster", cluster)
        with _client_for(client, cluster_opts) as cl:
            return evaluate_localpca(ds, comp, store, cl, block_cols=block_cols, progress=progress,
                                     pause_timeout=cluster_opts["pause-timeout"])
    cube, row_shape = _cube(ds)
    m, ny, nx = cube.shape
    with _in_this_process():
        U = np.asarray(comp["U"].values, dtype=np.float64).reshape(m, -1)
        S = np.asarray(comp["S"].values, dtype=np.float64)
        mean = np.asarray(comp["mean"].values, dtype=np.float64).reshape(m)
    V = comp["V"].data if isinstance(comp["V"].data, da.Array) else da.from_array(comp["V"].values)
    cluster_opts = resolve("cluster", cluster)
    with _client_for(client, cluster_opts) as cl:
        from .cluster import worker_resources

        res = worker_resources(cl)
        max_cols = block_cols or auto_block_columns(
            m, U.shape[1], 1, res.memory_limit, res.threads, n_columns=ny * nx, total_threads=res.total_threads,
            host_available=res.available, copies=EVALUATE_BYTES_PER_VALUE)
        blocks = plan_blocks(cube.chunks[1], cube.chunks[2], max_cols)
        largest = max(b.n_columns for b in blocks)
        res.check_fits(EVALUATE_BYTES_PER_VALUE * m * largest,
                       f"an evaluate block of {largest} texels x {m} rows ({EVALUATE_BYTES_PER_VALUE} bytes a value)")
        mean_f, us_f = cl.scatter([mean, U * S], broadcast=True)
        terms = build_evaluate(cube, blocks, mean_f, us_f, V, store=store)
        (total,), seconds = _progress.compute(cl, [terms], label="evaluate", prefix="evaluate-block",
                                              n_blocks=len(blocks), block_bytes=cube.nbytes / len(blocks),
                                              show=progress, pause_timeout=cluster_opts["pause-timeout"])
    report = total.report()
    report["seconds"] = seconds
    report["n_components"] = int(S.shape[0])
    report["n_blocks"] = len(blocks)
    return report


def check_evaluate_inputs(raw, compressed) -> tuple[xr.Dataset, xr.Dataset]:
    """Open and check a raw / compressed pair (shapes must agree) before any cluster work."""
    ds, _ = _as_btf(raw)
    comp = compressed if isinstance(compressed, xr.Dataset) else _open_compressed(compressed)
    if is_localpca(comp):
        check_localpca(comp, ds["btf"].shape)
        return ds, comp
    row_shape = tuple(ds["btf"].shape[:3])
    ny, nx = ds["btf"].shape[3:]
    for name, shape in {"U": (*row_shape, None), "V": (ny, nx, None), "mean": row_shape}.items():
        if name not in comp:
            raise BTFFormatError(f"compressed BTF has no {name}; is it a `btfdist compress` output?")
        got = comp[name].shape
        if tuple(s for s, e in zip(got, shape) if e is not None) != tuple(e for e in shape if e is not None):
            raise BTFFormatError(f"compressed {name} has shape {got}, which does not match the raw BTF {ds['btf'].shape}")
    return ds, comp


def _open_compressed(path) -> xr.Dataset:
    path = _absolute(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    if not is_zarr_store(path):
        raise BTFFormatError(f"{path} is not a Zarr store; expected a `btfdist compress` output")
    return xr.open_zarr(path, consolidated=False)
