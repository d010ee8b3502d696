"""LocalPCA compression on a Dask cluster, as the seed paper accelerates it (its Table 1, lower part).

1. The full block factorization (k components) by :func:`btfdist.compress`: passes 1 and 2 over the data.
2. Clustering of the texels' coordinates ``V S`` (n x k, held on the workers block by block): k-means++
   seeding, k-means, then Mueller's iteration (:mod:`btfdist.linalg.localpca`), each round one task per
   texel block and a reduction tree of per-cluster eigenspaces (:mod:`btfdist.graph.localpca`). These rounds
   read the coordinates, not the data.
3. Per cluster, an EM-PCA eigenspace of its texels in every block and a merge tree over blocks (pass 3),
   then every texel's weights in its cluster's c-component basis and the error report (pass 4).
"""

from __future__ import annotations

import time

import numpy as np
import xarray as xr

from . import __version__
from . import progress as _progress
from .btf.compressed import write_compressed
from .btf.localpca import KIND_LOCALPCA, VARIABLES, check_localpca, is_localpca, localpca_dataset
from .btf.output import check_output
from .btf.reader import absolute, as_cube, chunk_store_for, open_source
from .config import resolve
from .graph import plan_blocks
from .graph.blocks import EVALUATE_BYTES_PER_VALUE, auto_block_columns
from .graph.localpca import build_cluster_evaluate, build_cluster_fit, build_cluster_projection, build_round
from .linalg._validation import check_iters, check_rank
from .linalg.localpca import (DEFAULT_ITERS, check_cluster_sizes, check_options, cluster_bases, equal_storage_rank,
                              iterate, kmeans_model, kmeans_plus_plus, seed_sample, stored_floats)

__all__ = ["compress_localpca", "evaluate_localpca", "check_localpca_options", "compress_method", "is_localpca"]

METHODS = ("pca", KIND_LOCALPCA)


def compress_method(method, source, out=None, *, clusters=None, cluster_k=None, cluster_iters=None, others=None,
                    **options):
    """:func:`btfdist.compress` for a ``method`` other than "pca" (or LocalPCA options given).

    Parameters
    ----------
    method : {"pca", "localpca"}
    source : path, xarray.Dataset or xarray.DataArray
        As :func:`btfdist.compress`.
    out : path, optional
        As :func:`btfdist.compress`.
    clusters, cluster_k, cluster_iters : int, optional
        The LocalPCA options; "localpca" needs ``clusters`` and ``cluster_k``, "pca" takes none of them.
    others : dict, optional
        Options of :func:`btfdist.compress` that LocalPCA does not combine with (target_rmse, energy, crops,
        colour); any that is set is an error.
    **options
        The rest, passed to :func:`compress_localpca`.

    Returns
    -------
    xarray.Dataset

    Raises
    ------
    ValueError
        An unknown method, LocalPCA options without method "localpca" or with an option it does not take.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "pca":
        raise ValueError("clusters, cluster_k and cluster_iters need method='localpca' (CLI: --method localpca)")
    if clusters is None or cluster_k is None:
        raise ValueError("method 'localpca' needs clusters and cluster_k (CLI: --clusters C --cluster-k c)")
    given = sorted(name for name, value in (others or {}).items() if value is not None)
    if given:
        raise ValueError(f"method 'localpca' does not take {', '.join(given)}")
    return compress_localpca(source, out, clusters=clusters, cluster_k=cluster_k, cluster_iters=cluster_iters,
                             **options)


def check_method_options(method, clusters, cluster_k, cluster_iters, inputs, *, others=None) -> dict:
    """The CLI's check of the method options before a cluster starts; returns the keyword arguments that
    :func:`btfdist.compress` takes for them (none for method "pca").

    Parameters
    ----------
    method : {"pca", "localpca"}
    clusters, cluster_k, cluster_iters : int or None
    inputs : btfdist.api.CompressInputs
        What :func:`btfdist.api.check_compress_inputs` checked (the matrix's shape and k).
    others : dict, optional
        Options LocalPCA does not combine with (any that is set is an error).

    Returns
    -------
    dict

    Raises
    ------
    ValueError
        One line: the option that is missing, out of range or not combinable.
    """
    if method == "pca" and clusters is None and cluster_k is None and cluster_iters is None:
        return {}
    if method != KIND_LOCALPCA:
        raise ValueError("--clusters, --cluster-k and --cluster-iters need --method localpca")
    if clusters is None or cluster_k is None:
        raise ValueError("--method localpca needs --clusters and --cluster-k")
    given = sorted(name for name, value in (others or {}).items() if value is not None)
    if given:
        raise ValueError(f"--method localpca does not take {', '.join('--' + g.replace('_', '-') for g in given)}")
    m, ny, nx = inputs.cube.shape
    check_localpca_options(clusters, cluster_k, cluster_iters, None, m, ny * nx, inputs.options["k"])
    return dict(method=method, clusters=clusters, cluster_k=cluster_k, cluster_iters=cluster_iters)


def summary_line(out, ds) -> str:
    """The one line ``btfdist compress --method localpca`` prints.

    Parameters
    ----------
    out : path
        Where it was written.
    ds : xarray.Dataset
        The LocalPCA compressed BTF written there.

    Returns
    -------
    str
    """
    p, e, t = ds.attrs["parameters"], ds.attrs["error_report"], ds.attrs["timings_s"]
    return (f"wrote {out}: LocalPCA, {p['clusters']} clusters x {p['cluster_k']} components after k={p['k']}, "
            f"{p['backend']}; {ds.attrs['passes_over_data']} passes over the data and "
            f"{ds.attrs['passes_over_coordinates']} over the coordinates; total {t['total']:.1f} s; "
            f"ABRDF RMSE {e['abrdf_rmse']:.4g}, relative Frobenius error {e['relative_frobenius_error']:.4g}")


def check_localpca_options(clusters, cluster_k, cluster_iters, cluster_keep, m: int, n: int, k: int):
    """Check the LocalPCA options against the matrix and the full factorization's k.

    Parameters
    ----------
    clusters, cluster_k : int
        C and c (see :func:`btfdist.linalg.localpca.check_options`).
    cluster_iters, cluster_keep : int or None
        Cap on the rounds (default 20) and components per block's cluster eigenspace (default 2c).
    m, n : int
        Rows and texels of the matrix.
    k : int
        Components of the full factorization.

    Returns
    -------
    C, c, iters, keep : int

    Raises
    ------
    TypeError, ValueError
        One line naming the option.
    """
    C, c = check_options(clusters, cluster_k, n, m, coordinates=k)
    iters = DEFAULT_ITERS if cluster_iters is None else check_iters(cluster_iters)
    keep = 2 * c if cluster_keep is None else check_rank(cluster_keep, 10**18, 10**18, "cluster_keep")
    if keep < c:
        raise ValueError(f"cluster_keep={keep} must be at least cluster_k={c}")
    return C, c, iters, keep


def compress_localpca(source, out=None, *, clusters: int, cluster_k: int, cluster_iters: int | None = None,
                      cluster_keep: int | None = None, k: int | None = None, iters: int | None = None,
                      keep: int | None = None, split_every: int | None = None, seed: int | None = None,
                      block_cols: int | None = None, dtype: str | None = None, overwrite: bool | None = None,
                      backend: str | None = None, reader: str | None = None, tf32: bool | None = None,
                      tol: float | None = None, oversample: int | None = None, solver: str | None = None,
                      v: str | None = None, merge: str | None = None, preset: str | None = None,
                      client=None, cluster: dict | None = None, progress: bool = False,
                      config_file=None) -> xr.Dataset:
    """LocalPCA compression of a raw BTF: C clusters of texels, c components each.

    Parameters
    ----------
    source : path, xarray.Dataset or xarray.DataArray
        As :func:`btfdist.compress`.
    out : path, optional
        As :func:`btfdist.compress`.
    clusters : int
        Clusters C, ``1 <= C <= n`` (texels).
    cluster_k : int
        Components c per cluster: ``1 <= c < k``, and ``C (c + 1) <= n``; after clustering every cluster must
        have at least ``c + 1`` texels.
    cluster_iters : int, optional
        Cap on the rounds of k-means and of Mueller's iteration (each stops earlier once no assignment
        changes); default 20.
    cluster_keep : int, optional
        Components each block's per-cluster eigenspace hands to the merges (default 2c).
    k, iters, keep, split_every, seed, block_cols : int, optional
        As :func:`btfdist.compress`; ``k`` is the full factorization's, whose coordinates are clustered.
    dtype, overwrite, backend, reader, tf32 : optional
        As :func:`btfdist.compress`.
    tol, oversample, solver, v, merge, preset : optional
        The full factorization's knobs, as :func:`btfdist.compress` takes them.
    client, cluster, progress, config_file : optional
        As :func:`btfdist.compress`.

    Returns
    -------
    xarray.Dataset
        The LocalPCA variant (:mod:`btfdist.btf.localpca`): ``cluster_mean``, ``cluster_U``, ``weights``,
        ``cluster[y, x]`` and attrs with ``method = "localpca"``, every parameter, timings per stage, the
        passes over the data (4) and over the coordinates, and the error report. Lazily opened from ``out``
        when given.

    Raises
    ------
    TypeError, ValueError
        A bad option (C or c below 1, more clusters than texels, c larger than a cluster can hold, c >= k),
        before any work; a cluster with fewer than c + 1 texels after clustering, before anything is written.

    Examples
    --------
    >>> if __name__ == "__main__":                                    # doctest: +SKIP
    ...     ds = btfdist.compress("raw.zarr", "lpca.zarr", k=32, method="localpca", clusters=8, cluster_k=4)
    """
    from . import api

    opts = resolve("compress", dict(k=k, seed=seed, dtype=dtype, overwrite=overwrite, split_every=split_every,
                                    iters=iters), config_file=config_file)
    cluster_opts = resolve("cluster", cluster, config_file=config_file)
    ds, source_name = open_source(source)
    cube, row_shape = as_cube(ds)
    m, ny, nx = cube.shape
    n = ny * nx
    k = check_rank(opts["k"], m, n)
    C, c, cluster_iters, cluster_keep = check_localpca_options(clusters, cluster_k, cluster_iters, cluster_keep,
                                                               m, n, k)
    out = None if out is None else absolute(out)
    if out is not None:
        check_output(out, [source], overwrite=opts["overwrite"])
    compute_dtype = np.dtype(opts["dtype"])
    seed_value = opts["seed"]
    split = opts["split-every"]

    with api._client_for(client, cluster_opts) as cl:
        t0 = time.perf_counter()
        full = api.compress(source, None, k=k, iters=iters, keep=keep, split_every=split_every, seed=seed,
                            block_cols=block_cols, dtype=dtype, backend=backend, reader=reader, tf32=tf32,
                            tol=tol, oversample=oversample, solver=solver, v=v, merge=merge, preset=preset,
                            client=cl, cluster=cluster, progress=progress, config_file=config_file)
        t_full = time.perf_counter() - t0
        p = full.attrs["parameters"]
        backend = p["backend"]
        store = chunk_store_for(source, "zarr" if p["reader"] == "zarr" else "auto")
        blocks = plan_blocks(cube.chunks[1], cube.chunks[2], p["block_cols"])
        coords = (full["V"].values.astype(np.float32) * full["S"].values.astype(np.float32)).reshape(ny, nx, k)
        global_mean = np.asarray(full["mean"].values, dtype=np.float64).reshape(m)

        # Clustering: the coordinates stay on the workers, one piece per texel block.
        t1 = time.perf_counter()
        points = cl.scatter([np.ascontiguousarray(coords[b.y, b.x]) for b in blocks])
        flat = coords.reshape(n, k)
        model = kmeans_model(kmeans_plus_plus(flat[seed_sample(n, seed_value)], C, seed_value))
        run = dict(n_blocks=len(blocks), block_bytes=flat.nbytes / len(blocks), show=False,
                   pause_timeout=cluster_opts["pause-timeout"])

        def round_(model, labels):
            graph = build_round(points, model, labels, split_every=split, backend=backend)
            (labels_, changed, spaces, cands), _ = _progress.compute(cl, list(graph), label="clustering",
                                                                     prefix="localpca-assign", **run)
            return labels_, changed, spaces, cands

        block_labels, _, counts, rounds, converged = iterate(round_, model, c, cluster_iters)
        t_cluster = time.perf_counter() - t1
        check_cluster_sizes(counts, c)
        labels = np.empty((ny, nx), dtype=np.int32)
        for b, lab in zip(blocks, block_labels):
            labels[b.y, b.x] = np.asarray(lab).reshape(b.y.stop - b.y.start, b.x.stop - b.x.start)

        run = dict(n_blocks=len(blocks), block_bytes=n * m * cube.dtype.itemsize / len(blocks), show=progress,
                   pause_timeout=cluster_opts["pause-timeout"])
        fit = build_cluster_fit(cube, blocks, labels, row_shape, n_clusters=C, keep=cluster_keep, iters=p["iters"],
                                split_every=split, seed=seed_value, backend=backend, dtype=compute_dtype,
                                store=store)
        (spaces,), t_fit = _progress.compute(cl, [fit], label="pass 3 (clusters)", prefix="localpca-block", **run)
        means, bases, S = cluster_bases(spaces, c, seed_value)
        means_f, bases_f, gmean_f = cl.scatter([means, bases, global_mean], broadcast=True)
        weights, terms = build_cluster_projection(cube, blocks, labels, means_f, bases_f, gmean_f, backend=backend,
                                                  dtype=compute_dtype, store=store, n_components=c)
        (weights_val, terms_val), t_proj = _progress.compute(cl, [weights, terms], label="pass 4 (clusters)",
                                                             prefix="localpca-project", **run)

    report = terms_val.report()
    report["computed_in"] = "pass 4 (residual of each texel's cluster reconstruction, per block)"
    floats = stored_floats(m, n, C, c)
    params = {**p, "method": "localpca", "clusters": C, "cluster_k": c, "cluster_iters": cluster_iters,
              "cluster_keep": cluster_keep, "seeding": f"k-means++ on {min(n, len(seed_sample(n, seed_value)))} "
                                                     f"texels sampled with seed {seed_value}"}
    attrs = {
        "title": "btfdist compressed BTF (LocalPCA)",
        "btfdist_version": __version__,
        "parameters": params,
        "versions": full.attrs["versions"],
        "timings_s": {"full_factorization": t_full, "clustering": t_cluster, "pass3_cluster_fit": t_fit,
                      "pass4_cluster_project": t_proj, "total": time.perf_counter() - t0},
        "passes_over_data": int(full.attrs["passes_over_data"]) + 2,   # the full factorization's, then passes 3, 4
        "passes_over_coordinates": int(sum(rounds)),
        "clustering_rounds": {"kmeans": int(rounds[0]), "local_pca": int(rounds[1]), "converged": bool(converged)},
        "bytes_read": int(full.attrs["bytes_read"]) + int(2 * cube.nbytes),
        "stored_floats": int(floats),
        "equal_storage_k": int(equal_storage_rank(m, n, C, c)),
        "full_factorization": {"k": k, "error_report": full.attrs["error_report"],
                               "timings_s": full.attrs["timings_s"]},
        "source": source_name,
        "error_report": report,
        "raw_attrs": {k_: v for k_, v in ds.attrs.items() if isinstance(v, (str, int, float, bool))},
        "row_order": "view,light,channel", "column_order": "y,x",
    }
    result = localpca_dataset(ds, means, bases, S, counts, weights_val, labels, global_mean, row_shape,
                              compute_dtype, attrs)
    if out is None:
        return result
    write_compressed(result, out, overwrite=opts["overwrite"], inputs=[source])
    return xr.open_zarr(out, consolidated=False)


def evaluate_localpca(ds: xr.Dataset, comp: xr.Dataset, store, cl, *, block_cols=None, progress: bool = False,
                      pause_timeout=None) -> dict:
    """Error report of a LocalPCA store against its raw data, block by block (the part of
    :func:`btfdist.evaluate` for this kind).

    Parameters
    ----------
    ds : xarray.Dataset
        The raw BTF.
    comp : xarray.Dataset
        The LocalPCA compressed BTF.
    store : ChunkStore or None
        The raw store's chunk files, or None (read through dask).
    cl : distributed.Client
        The cluster to run on.
    block_cols : int, optional
        Texels per block (default from the workers' memory).
    progress : bool, default False
        Draw a progress bar.
    pause_timeout : float, optional
        As ``cluster.pause-timeout``.

    Returns
    -------
    dict
        As :func:`btfdist.evaluate`, with ``method``, ``n_clusters`` and ``n_components``.
    """
    import dask.array as da


    check_localpca(comp, ds["btf"].shape)
    cube, _ = as_cube(ds)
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
    from .cluster import worker_resources

    res = worker_resources(cl)
    max_cols = block_cols or auto_block_columns(
        m, c, 1, res.memory_limit, res.threads, n_columns=ny * nx, total_threads=res.total_threads,
        host_available=res.available, copies=EVALUATE_BYTES_PER_VALUE)
    blocks = plan_blocks(cube.chunks[1], cube.chunks[2], max_cols)
    means_f, bases_f, gmean_f = cl.scatter([means, bases, gmean], broadcast=True)
    terms = build_cluster_evaluate(cube, blocks, means_f, bases_f, weights, labels, gmean_f, store=store)
    (total,), seconds = _progress.compute(cl, [terms], label="evaluate", prefix="evaluate-block",
                                          n_blocks=len(blocks), block_bytes=cube.nbytes / len(blocks),
                                          show=progress, pause_timeout=pause_timeout)
    report = total.report()
    report["seconds"] = seconds
    report["method"] = "localpca"
    report["n_clusters"] = int(C)
    report["n_components"] = int(c)
    report["n_blocks"] = len(blocks)
    return report

