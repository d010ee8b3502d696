"""Error reports of compressed BTFs against their raw data, block by block on a cluster: the inputs opened
and checked (:func:`prepare_evaluate`), the "pca" kind's report and figures (:func:`evaluate_pca`) and the
LocalPCA kind's (:func:`evaluate_localpca`). Each method names its evaluator (:mod:`btfdist.methods`).
"""

from __future__ import annotations

from dataclasses import dataclass

import dask
import dask.array as da
import numpy as np
import xarray as xr

from ..graph.compress import build_evaluate
from ..graph.diagnostics import build_diagnostics
from ..io.compressed import open_compressed
from ..io.crop import CroppedStore
from ..io.reader import chunk_store_for, open_source
from ..io.stores import absolute
from ..model.compressed import kind_of, validate_compressed
from ..model.crop import Crop
from ..runtime import progress as _progress
from ..runtime.resources import worker_resources
from ..viz.plots import check_plot_dir
from ..graph.blocks import EVALUATE_BYTES_PER_VALUE, auto_block_columns, plan_blocks
from ..model.localpca import VARIABLES, check_localpca
from ..io.reader import as_cube
from ..graph.localpca import build_cluster_evaluate
from ..viz.plots import write_evaluation_plots


def diagnostics_report(total, ds, comp, S, plots, *, seconds: float, n_blocks: int, inputs=()) -> dict:
    """The evaluate report from summed :class:`~btfdist.graph.diagnostics.Diagnostics`, and its figures.

    Parameters
    ----------
    total : btfdist.graph.diagnostics.Diagnostics
        The summed measures of every block.
    ds : xarray.Dataset
        The raw BTF (cropped as the compressed one).
    comp : xarray.Dataset
        The compressed BTF (joint form).
    S : numpy.ndarray of shape (k,)
        Its singular values.
    plots : pathlib.Path
        The folder for the figures.
    seconds : float
        The evaluate pass's time.
    n_blocks : int
        Blocks of that pass.
    inputs : iterable
        Paths the figures may not overlap.

    Returns
    -------
    dict
        The usual report plus ``abrdf_rmse_prefix`` (k + 1 values, k' = 0..k) and ``plots`` (the files).
    """
    report = total.terms.report()
    report["seconds"] = seconds
    report["n_components"] = int(S.shape[0])
    report["n_blocks"] = n_blocks
    prefix = total.prefix_abrdf_rmse()
    report["abrdf_rmse_prefix"] = [float(v) for v in prefix]
    n_view, n_light, n_channel, ny, nx = ds["btf"].shape
    m = n_view * n_light * n_channel
    texel_rmse = np.sqrt(total.texel_sq(ny, nx) / m)
    direction_rmse = np.sqrt(total.row_sq.reshape(n_view, n_light, n_channel).sum(axis=2) / (n_channel * ny * nx))
    name = getattr(comp, "encoding", {}).get("source") or ""
    title = f"{name}  k = {S.shape[0]}, ABRDF RMSE {report['abrdf_rmse']:.4g}".strip()
    files = write_evaluation_plots(
        plots, S=S, prefix_rmse=prefix, texel_rmse=texel_rmse, direction_rmse=direction_rmse,
        view_theta=ds["view_theta"].values if "view_theta" in ds.coords else None,
        light_theta=ds["light_theta"].values if "light_theta" in ds.coords else None,
        energy=total.terms.centred_sq or None, title=title, inputs=inputs, texel_origin=_origin(ds))
    report["plots"] = [str(p) for p in files]
    return report


def _origin(ds) -> tuple[int, int]:
    """Raw (y, x) of the first texel: the y and x coordinates where they are integer positions, else 0."""
    out = []
    for dim in ("y", "x"):
        values = ds[dim].values if dim in ds.coords else None
        out.append(int(values[0]) if values is not None and values.dtype.kind in "iu" else 0)
    return tuple(out)


def evaluate_localpca(ds: xr.Dataset, comp: xr.Dataset, client, *, store=None, block_cols=None,
                      progress: bool = False, pause_timeout=None, plots=None, inputs=()) -> dict:
    """Error report of a LocalPCA store against its raw data, block by block (the part of
    :func:`btfdist.evaluate` for this kind).

    Parameters
    ----------
    ds : xarray.Dataset
        The raw BTF.
    comp : xarray.Dataset
        The LocalPCA compressed BTF.
    client : distributed.Client
        The cluster to run on.
    store : ChunkStore, optional
        The raw store's chunk files, or None (read through dask).
    block_cols : int, optional
        Texels per block (default from the workers' memory).
    progress : bool, default False
        Draw a progress bar.
    pause_timeout : float, optional
        As ``cluster.pause-timeout``.
    plots : path, optional
        Not taken: a LocalPCA store has no full factorization's components to plot.
    inputs : iterable
        Unused (as :func:`evaluate_pca`).

    Returns
    -------
    dict
        As :func:`btfdist.evaluate`, with ``method``, ``n_clusters`` and ``n_components``.
    """
    if plots is not None:
        raise ValueError("evaluate --plots reads a full factorization's components; a LocalPCA store has none")
    check_localpca(comp, ds["btf"].shape)
    cube, row_shape = as_cube(ds)
    m, ny, nx = cube.shape
    C = comp.sizes["cluster_id"]
    c = comp.sizes["component"]
    comp = comp.assign({name: comp[name].transpose(*dims) for name, dims in VARIABLES.items()})  # the kind's order
    means = np.asarray(comp["cluster_mean"].values, dtype=np.float64).reshape(C, m)
    bases = np.asarray(comp["cluster_U"].values, dtype=np.float64).reshape(C, m, c)
    gmean = (np.asarray(comp["mean"].values, dtype=np.float64).reshape(m) if "mean" in comp
             else means.mean(axis=0))
    weights = comp["weights"].data if isinstance(comp["weights"].data, da.Array) else da.from_array(comp["weights"].values)
    labels = comp["cluster"].data if isinstance(comp["cluster"].data, da.Array) else da.from_array(comp["cluster"].values)
    res = worker_resources(client)
    max_cols = block_cols or auto_block_columns(
        m, c, 1, res.memory_limit, res.threads, n_columns=ny * nx, total_threads=res.total_threads,
        host_available=res.available, copies=EVALUATE_BYTES_PER_VALUE)
    blocks = plan_blocks(cube.chunks[1], cube.chunks[2], max_cols)
    means_f, bases_f, gmean_f = client.scatter([means, bases, gmean], broadcast=True)
    terms = build_cluster_evaluate(cube, blocks, means_f, bases_f, weights, labels, gmean_f, row_shape=row_shape,
                                   store=store, blas_threads=res.blas_threads_for(len(blocks)))
    (total,), seconds = _progress.compute(client, [terms], label="evaluate", prefix="evaluate-block",
                                          n_blocks=len(blocks), block_bytes=cube.nbytes / len(blocks),
                                          show=progress, pause_timeout=pause_timeout)
    report = total.report()
    report["seconds"] = seconds
    report["method"] = "localpca"
    report["n_clusters"] = int(C)
    report["n_components"] = int(c)
    report["n_blocks"] = len(blocks)
    return report


def evaluate_pca(ds: xr.Dataset, comp: xr.Dataset, client, *, store=None, block_cols=None, progress: bool = False,
                 pause_timeout=None, plots=None, inputs=()) -> dict:
    """Error report of a compressed BTF of the "pca" kind against its raw data, block by block.

    Parameters
    ----------
    ds : xarray.Dataset
        The raw BTF (cropped as the compressed one).
    comp : xarray.Dataset
        The compressed BTF.
    client : distributed.Client
        The cluster to run on.
    store : ChunkStore or CroppedStore, optional
        The raw store's chunk files, or None (read through dask).
    block_cols : int, optional
        Texels per block; default from the workers' memory (:data:`EVALUATE_BYTES_PER_VALUE` per value) and
        at least one block per worker thread where the chunks allow it.
    progress : bool, default False
        Draw a progress bar.
    pause_timeout : float, optional
        As ``cluster.pause-timeout``.
    plots : pathlib.Path, optional
        A checked folder for the figures (:func:`diagnostics_report`); the blocks then also measure every
        prefix's error.
    inputs : iterable
        Paths the figures may not overlap.

    Returns
    -------
    dict
        As :func:`btfdist.evaluate`.
    """
    cube, row_shape = as_cube(ds)
    m, ny, nx = cube.shape
    with dask.config.set(scheduler="threads"):   # small things here, not as tasks on the cluster
        U = np.asarray(comp["U"].values, dtype=np.float64).reshape(m, -1)
        S = np.asarray(comp["S"].values, dtype=np.float64)
        mean = np.asarray(comp["mean"].values, dtype=np.float64).reshape(m)
    V = comp["V"].transpose("y", "x", "component").data
    V = V if isinstance(V, da.Array) else da.from_array(V)
    res = worker_resources(client)
    block_cols = block_cols or auto_block_columns(
        m, U.shape[1], 1, res.memory_limit, res.threads, n_columns=ny * nx, total_threads=res.total_threads,
        host_available=res.available, copies=EVALUATE_BYTES_PER_VALUE)
    blocks = plan_blocks(cube.chunks[1], cube.chunks[2], block_cols)
    largest = max(b.n_columns for b in blocks)
    res.check_fits(EVALUATE_BYTES_PER_VALUE * m * largest,
                   f"an evaluate block of {largest} texels x {m} rows ({EVALUATE_BYTES_PER_VALUE} bytes a value)")
    # graph keys, as in compress: recomputed if the workers holding them die
    if plots is None:
        terms, prefix = build_evaluate(cube, blocks, mean, U, S, V, row_shape=row_shape, store=store,
                                       blas_threads=res.blas_threads_for(len(blocks))), "evaluate-block"
    else:
        terms, prefix = build_diagnostics(cube, blocks, mean, U, S, V, row_shape=row_shape, store=store,
                                          blas_threads=res.blas_threads_for(len(blocks))), "diagnose-block"
    (total,), seconds = _progress.compute(client, [terms], label="evaluate", prefix=prefix, n_blocks=len(blocks),
                                          block_bytes=cube.nbytes / len(blocks), show=progress,
                                          pause_timeout=pause_timeout)
    if plots is not None:
        return diagnostics_report(total, ds, comp, S, plots, seconds=seconds, n_blocks=len(blocks), inputs=inputs)
    report = total.report()
    report["seconds"] = seconds
    report["n_components"] = int(S.shape[0])
    report["n_blocks"] = len(blocks)
    return report


def open_evaluate_inputs(raw, compressed) -> tuple[xr.Dataset, xr.Dataset]:
    """Open and check a raw / compressed pair (shapes must agree) before any cluster work.

    Parameters
    ----------
    raw : path, xarray.Dataset or xarray.DataArray
        The raw BTF.
    compressed : path or xarray.Dataset
        A compressed BTF of any registered kind (:func:`btfdist.io.compressed.open_compressed` opens a path).

    Returns
    -------
    raw : xarray.Dataset
        Cropped as the compressed BTF was made (its attrs ``crop``).
    compressed : xarray.Dataset

    Raises
    ------
    FileNotFoundError, BTFFormatError
        A missing input, one that is not a raw or compressed BTF, or a pair whose shapes do not match.
    """
    ds, _ = open_source(raw)
    comp = compressed if isinstance(compressed, xr.Dataset) else open_compressed(compressed)
    if "crop" in comp.attrs:   # compressed from part of the raw BTF: compare that part
        ds = Crop.from_attrs(comp.attrs["crop"], ds["btf"].shape).apply(ds)
    validate_compressed(comp, ds["btf"].shape)
    return ds, comp


@dataclass(frozen=True)
class EvaluateJob:
    """An evaluate run opened and checked (:func:`prepare_evaluate`), ready to run.

    Parameters
    ----------
    ds : xarray.Dataset
        The raw BTF, cropped as the compressed one.
    comp : xarray.Dataset
        The compressed BTF.
    store : ChunkStore, CroppedStore or None
        The raw store's chunk files.
    plots : pathlib.Path or None
        The checked folder for figures.
    paths : tuple
        The inputs, which figures may not overlap.
    evaluator : callable
        The kind's evaluator (:func:`evaluate_pca`, :func:`evaluate_localpca`, ...).
    """

    ds: xr.Dataset
    comp: xr.Dataset
    store: object
    plots: object
    paths: tuple
    evaluator: object

    def run(self, client, *, block_cols=None, progress: bool = False, pause_timeout=None) -> dict:
        """Compute the report on ``client``.

        Parameters
        ----------
        client : distributed.Client
        block_cols : int, optional
        progress : bool, default False
        pause_timeout : float, optional

        Returns
        -------
        dict
        """
        return self.evaluator(self.ds, self.comp, client, store=self.store, block_cols=block_cols, progress=progress,
                              pause_timeout=pause_timeout, plots=self.plots, inputs=self.paths)


def prepare_evaluate(raw, compressed, *, reader=None, plots=None, methods) -> EvaluateJob:
    """Open and check what :func:`btfdist.evaluate` reads and writes, and pick the kind's evaluator.

    Parameters
    ----------
    raw : path, xarray.Dataset or xarray.DataArray
        The raw BTF.
    compressed : path or xarray.Dataset
        A compressed BTF of any registered kind.
    reader : {"auto", "zarr"}, optional
        How blocks read the raw store (default the configured ``compress.reader``).
    plots : path, optional
        A folder for figures (checked here, written by the evaluator).
    methods : mapping of str to Method
        The registered methods (:func:`btfdist.methods.registered`); the compressed kind names one.

    Returns
    -------
    EvaluateJob

    Raises
    ------
    FileNotFoundError, BTFFormatError, OutputError, NotADirectoryError, ValueError
        Bad inputs, a plot folder that overlaps them, figures of a kind that has none.
    """
    from ..config import resolve

    ds, comp = open_evaluate_inputs(raw, compressed)
    method = methods[kind_of(comp)]
    if plots is not None and not method.evaluate_plots:
        raise ValueError(f"evaluate --plots reads a full factorization's components; a {method.description} "
                         "store has none")
    store = chunk_store_for(raw, reader or resolve("compress")["reader"])
    if "crop" in comp.attrs and store is not None:   # compressed from part of the raw BTF
        store = CroppedStore(store, Crop.from_attrs(comp.attrs["crop"], store.shape))
    if plots is not None:
        plots = check_plot_dir(absolute(plots), [raw, compressed])
    return EvaluateJob(ds, comp, store, plots, (raw, compressed), method.evaluate or evaluate_pca)
