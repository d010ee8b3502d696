"""btfdist on a Dask cluster against Dask's and scikit-learn's out-of-core PCAs, on one Zarr store.

Every method reads the same raw store; errors are measured in memory against the same matrix (the store
is sized so that fits) together with the exact truncated SVD (eigendecomposition of the n x n Gram matrix
in float64).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass

import dask
import dask.array as da
import numpy as np

from btfdist.model.layout import as_matrix
from btfdist.io.stores import open_btf
from btfdist.linalg import abrdf_rmse_columns


@dataclass
class Row:
    method: str
    workers: str
    seconds: float
    passes: int
    gb_per_s: float
    abrdf_rmse: float
    excess_percent: float


def exact_truncated(M, k):
    mean = M.mean(axis=1, dtype=np.float64)
    A = M.astype(np.float64) - mean[:, None]
    w, Z = np.linalg.eigh(A.T @ A)
    Z = Z[:, ::-1][:, :k]
    return mean, A @ Z, Z  # reconstruction mean + (A Z) Z^T


def error(M, mean, U, S, V):
    approx = mean[:, None] + (np.asarray(U, np.float64) * np.asarray(S, np.float64)) @ np.asarray(V, np.float64).T
    return abrdf_rmse_columns(M, approx)


def run_btfdist(raw, out, k, workers, threads):
    from distributed import Client, LocalCluster

    from btfdist.api import compress

    with LocalCluster(n_workers=workers, threads_per_worker=threads, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        t = time.perf_counter()
        ds = compress(raw, out, k=k, client=client, overwrite=True)
        sec = time.perf_counter() - t
    m = int(np.prod(ds["U"].shape[:3]))
    return sec, (ds["mean"].values.reshape(m), ds["U"].values.reshape(m, k), ds["S"].values,
                 ds["V"].values.reshape(-1, k)), 2


def run_svd_compressed(raw, k, workers, threads):
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=threads, processes=True,
                      dashboard_address=None) as cluster, Client(cluster):
        t = time.perf_counter()
        M = as_matrix(open_btf(raw))
        mean = M.mean(axis=1, dtype=np.float64).astype(M.dtype).persist()
        u, s, vt = da.linalg.svd_compressed(M - mean[:, None], k, n_power_iter=2, iterator="QR", seed=0)
        mean, u, s, vt = dask.compute(mean, u, s, vt)
        sec = time.perf_counter() - t
    # one pass for the mean, then A Omega, 2 x (A^T Q, A Q), and Q^T A
    return sec, (mean, u, s, vt.T), 1 + 1 + 2 * 2 + 1


def run_incremental(raw, k, batch):
    from sklearn.decomposition import IncrementalPCA

    t = time.perf_counter()
    M = as_matrix(open_btf(raw))
    est = IncrementalPCA(n_components=k)
    n = M.shape[1]
    for a in range(0, n, batch):
        est.partial_fit(M[:, a:a + batch].compute().T)
    Z = np.concatenate([est.transform(M[:, a:a + batch].compute().T) for a in range(0, n, batch)])
    sec = time.perf_counter() - t
    S = np.linalg.norm(Z, axis=0)
    return sec, (est.mean_, est.components_.T, S, Z / S), 2


def write(rows, meta, stem):
    lines = [f"Store: {meta['store']} ({meta['m']} x {meta['n']} float32, {meta['gb']:.3f} GB), k = {meta['k']}; "
             f"machine: {meta['machine']}. Exact truncated-SVD ABRDF RMSE {meta['exact']:.6g}.", "",
             "| method | workers x threads | time (s) | passes over the data | GB/s (passes x size / time) | "
             "ABRDF RMSE | above exact (%) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.method} | {r.workers} | {r.seconds:.2f} | {r.passes} | {r.gb_per_s:.3f} | "
                     f"{r.abrdf_rmse:.6g} | {r.excess_percent:.3f} |")
    table = "\n".join(lines) + "\n"
    with open(stem + ".json", "w") as f:
        json.dump({"meta": meta, "rows": [asdict(r) for r in rows]}, f, indent=2)
    with open(stem + ".md", "w") as f:
        f.write(table)
    return table


def run(raw, workdir, k, batch=2048):
    M = as_matrix(open_btf(raw)).compute()
    m, n = M.shape
    gb = M.nbytes / 1e9
    mean, AZ, Z = exact_truncated(M, k)
    exact = abrdf_rmse_columns(M, mean[:, None] + AZ @ Z.T)
    rows = []

    def add(name, workers, result):
        sec, factors, passes = result
        e = error(M, *factors)
        rows.append(Row(name, workers, sec, passes, passes * gb / sec, e, 100 * (e / exact - 1)))

    cores = os.cpu_count() or 1
    add("btfdist compress", f"1 x {cores}", run_btfdist(raw, os.path.join(workdir, "c1.zarr"), k, 1, cores))
    add("btfdist compress", f"2 x {max(1, cores // 2)}",
        run_btfdist(raw, os.path.join(workdir, "c2.zarr"), k, 2, max(1, cores // 2)))
    add("dask svd_compressed (n_power_iter=2, QR)", f"2 x {max(1, cores // 2)}",
        run_svd_compressed(raw, k, 2, max(1, cores // 2)))
    add(f"sklearn IncrementalPCA (batch {batch})", "1 process", run_incremental(raw, k, batch))
    import platform

    meta = {"store": os.path.basename(str(raw)), "m": m, "n": n, "gb": gb, "k": k, "exact": exact,
            "machine": f"{platform.machine()}, {cores} cores, NumPy {np.__version__}, dask {dask.__version__}"}
    return rows, meta
