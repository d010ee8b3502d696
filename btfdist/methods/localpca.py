"""The "localpca" method: LocalPCA compression on a Dask cluster, as the seed paper accelerates it (its Table 1,
lower part).

1. The full block factorization (k components) by :func:`btfdist.pipeline.pca.run_pca`: passes 1 and 2.
2. Clustering of the texels' coordinates ``V S`` (n x k, held on the workers block by block): k-means++
   seeding, k-means, then Mueller's iteration (:mod:`btfdist.linalg.localpca`), each round one task per
   texel block and a reduction tree of per-cluster eigenspaces (:mod:`btfdist.graph.localpca`). These rounds
   read the coordinates, not the data.
3. Per cluster, an EM-PCA eigenspace of its texels in every block and a merge tree over blocks (pass 3),
   then every texel's weights in its cluster's c-component basis and the error report (pass 4).
"""

from __future__ import annotations

import json
import time

import numpy as np
import xarray as xr

from ..graph.localpca import build_cluster_fit, build_cluster_projection, build_round
from ..io.compressed import write_compressed
from ..linalg.localpca import (check_cluster_sizes, cluster_bases, equal_storage_rank, iterate, kmeans_model,
                               kmeans_plus_plus, seed_sample, stored_floats)
from ..model.localpca import KIND_LOCALPCA, localpca_dataset
from ..options import LocalPCAOptions
from ..pipeline.evaluate import evaluate_localpca
from ..pipeline.pca import run_pca
from ..pipeline.record import output_attrs
from ..runtime import progress as _progress
from ..runtime.writes import on_client
from .registry import Method, register_method

__all__ = ["LOCALPCA", "run", "summary"]


def run(inputs, options, client, *, progress: bool = False, pause_timeout=None) -> xr.Dataset:
    """LocalPCA compression of ``inputs``: C clusters of texels, c components each.

    Parameters
    ----------
    inputs : btfdist.pipeline.inputs.Inputs
        The raw BTF; ``inputs.out`` is written when set.
    options : btfdist.options.CompressOptions
        The full factorization's options; ``options.method_options`` is the
        :class:`~btfdist.options.LocalPCAOptions` (C, c, the cap on the rounds, the components kept).
    client : distributed.Client
    progress : bool, default False
    pause_timeout : float, optional

    Returns
    -------
    xarray.Dataset
        The LocalPCA variant (:mod:`btfdist.model.localpca`): ``cluster_mean``, ``cluster_U``, ``weights``,
        ``cluster[y, x]`` and attrs with ``method = "localpca"``, every parameter, timings per stage, the
        passes over the data (4) and over the coordinates, and the error report. Lazily opened from
        ``inputs.out`` when given.

    Raises
    ------
    ValueError
        A cluster with fewer than c + 1 texels after clustering, before anything is written.
    """
    lp = options.method_options
    cube, store, row_shape = inputs.cube, inputs.store, inputs.row_shape
    m, ny, nx = cube.shape
    n = ny * nx
    k = options.k
    C, c = lp.clusters, lp.cluster_k
    dtype = np.dtype(options.dtype)
    seed, split = options.seed, options.split_every

    t0 = time.perf_counter()
    full = run_pca(inputs, options, client, progress=progress, pause_timeout=pause_timeout)
    V = full.V.compute(scheduler=client) if hasattr(full.V, "compute") else full.V
    t_full = time.perf_counter() - t0
    p, backend = full.parameters, full.backend
    blas = p.get("blas_threads")   # each task's share of the cores, as the factorization's
    blocks = full.blocks
    coords = (np.asarray(V, dtype=np.float32) * np.asarray(full.S, dtype=np.float32)).reshape(ny, nx, k)
    global_mean = np.asarray(full.mean, dtype=np.float64).reshape(m)

    # Clustering: the coordinates stay on the workers, one piece per texel block.
    t1 = time.perf_counter()
    points = client.scatter([np.ascontiguousarray(coords[b.y, b.x]) for b in blocks])
    flat = coords.reshape(n, k)
    model = kmeans_model(kmeans_plus_plus(flat[seed_sample(n, seed)], C, seed))
    run_ = dict(n_blocks=len(blocks), block_bytes=flat.nbytes / len(blocks), show=False, pause_timeout=pause_timeout)

    def round_(model, labels):
        graph = build_round(points, model, labels, split_every=split, backend=backend, blas_threads=blas)
        (labels_, changed, spaces, cands), _ = _progress.compute(client, list(graph), label="clustering",
                                                                 prefix="localpca-assign", **run_)
        return labels_, changed, spaces, cands

    block_labels, _, counts, rounds, converged = iterate(round_, model, c, lp.cluster_iters)
    t_cluster = time.perf_counter() - t1
    check_cluster_sizes(counts, c)
    labels = np.empty((ny, nx), dtype=np.int32)
    for b, lab in zip(blocks, block_labels):
        labels[b.y, b.x] = np.asarray(lab).reshape(b.y.stop - b.y.start, b.x.stop - b.x.start)

    run_ = dict(n_blocks=len(blocks), block_bytes=n * m * cube.dtype.itemsize / len(blocks), show=progress,
                pause_timeout=pause_timeout)
    fit = build_cluster_fit(cube, blocks, labels, row_shape, n_clusters=C, keep=lp.cluster_keep, iters=p["iters"],
                            split_every=split, seed=seed, backend=backend, dtype=dtype, store=store, blas_threads=blas,
                            solver=p["solver"])
    (spaces,), t_fit = _progress.compute(client, [fit], label="pass 3 (clusters)", prefix="localpca-block", **run_)
    means, bases, S = cluster_bases(spaces, c, seed)
    means_f, bases_f, gmean_f = client.scatter([means, bases, global_mean], broadcast=True)
    weights, terms = build_cluster_projection(cube, blocks, labels, means_f, bases_f, gmean_f, backend=backend,
                                              dtype=dtype, store=store, n_components=c, blas_threads=blas)
    (weights_val, terms_val), t_proj = _progress.compute(client, [weights, terms], label="pass 4 (clusters)",
                                                         prefix="localpca-project", **run_)

    report = terms_val.report()
    report["computed_in"] = "pass 4 (residual of each texel's cluster reconstruction, per block)"
    params = {**p, "method": KIND_LOCALPCA, "clusters": C, "cluster_k": c, "cluster_iters": lp.cluster_iters,
              "cluster_keep": lp.cluster_keep,
              "seeding": f"k-means++ on {min(n, len(seed_sample(n, seed)))} texels sampled with seed {seed}"}
    full_timings = {**full.timings, "total": t_full}
    attrs = output_attrs(
        inputs, title="btfdist compressed BTF (LocalPCA)", parameters=params, backend=backend,
        timings={"full_factorization": t_full, "clustering": t_cluster, "pass3_cluster_fit": t_fit,
                 "pass4_cluster_project": t_proj, "total": time.perf_counter() - t0},
        passes=full.passes + 2,   # the full factorization's, then passes 3, 4
        bytes_read=full.bytes_read + int(2 * cube.nbytes), error_report=report, model=None,
        passes_over_coordinates=int(sum(rounds)),
        clustering_rounds={"kmeans": int(rounds[0]), "local_pca": int(rounds[1]), "converged": bool(converged)},
        stored_floats=int(stored_floats(m, n, C, c)), equal_storage_k=int(equal_storage_rank(m, n, C, c)),
        full_factorization={"k": k, "error_report": full.report, "timings_s": full_timings})
    result = localpca_dataset(inputs.ds, means, bases, S, counts, weights_val, labels, global_mean, row_shape, dtype,
                              attrs)
    if inputs.out is None:
        inputs.check_unchanged("at the end of the run")
        return result
    write_compressed(result, inputs.out, overwrite=options.overwrite, inputs=[inputs.source],
                     before_commit=lambda _: inputs.check_unchanged("before the output was committed"),
                     compute_with=on_client(client))
    return xr.open_zarr(inputs.out, consolidated=False)


def summary(ds: xr.Dataset, out, as_json: bool = False) -> str:
    """What ``btfdist compress --method localpca`` prints: one line, or the JSON summary.

    Parameters
    ----------
    ds : xarray.Dataset
        The LocalPCA compressed BTF written to ``out``.
    out : path
        Where it was written.
    as_json : bool, default False

    Returns
    -------
    str
    """
    if as_json:
        return json.dumps(dict(out=str(out), **{key: ds.attrs[key] for key in (
            "parameters", "timings_s", "bytes_read", "error_report", "clustering_rounds")}), indent=2,
            allow_nan=False)
    p, e, t = ds.attrs["parameters"], ds.attrs["error_report"], ds.attrs["timings_s"]
    return (f"wrote {out}: LocalPCA, {p['clusters']} clusters x {p['cluster_k']} components after k={p['k']}, "
            f"{p['backend']}; {ds.attrs['passes_over_data']} passes over the data and "
            f"{ds.attrs['passes_over_coordinates']} over the coordinates; total {t['total']:.1f} s; "
            f"ABRDF RMSE {e['abrdf_rmse']:.4g}, relative Frobenius error {e['relative_frobenius_error']:.4g}")


LOCALPCA = register_method(Method(
    KIND_LOCALPCA, run=run, summary=summary, evaluate=evaluate_localpca, options=LocalPCAOptions,
    refuses={key: "" for key in ("target-rmse", "energy", "texels", "views", "lights")},
    needs="method='localpca' (CLI: --method localpca)", description="LocalPCA", evaluate_plots=False,
))
