"""The laptop path: btfdist on a NumPy LocalCluster against dask ``svd_compressed`` and scikit-learn, on Zarr
stores of 0.3 GB, 1.3 GB and one four times the workers' memory (issue 20).

Every store's exact rank-k fit comes from the float64 Gram matrix of its centred columns on the smaller side
(eigh), accumulated a column block at a time and cached beside the store; every method's error is the ABRDF
RMSE of its factors against the same data, a column block at a time, in float64. Each row records the load
average (``os.getloadavg``) before and after it: the machine is named and its load is part of the result.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field

import numpy as np

K = 32
WORKERS, THREADS = 2, 1


@dataclass
class Store:
    name: str
    path: str
    m: int
    n: int
    nbytes: int
    worker_memory: str | None = None   # a memory limit per worker (the out-of-core store)


@dataclass
class Row:
    store: str
    method: str
    where: str
    repeat: int
    seconds: float
    passes: int
    gb_per_s: float
    abrdf_rmse: float
    excess_percent: float
    load_before: float
    load_after: float
    cpu_seconds: float = 0.0   # CPU time of this process, its workers and its children: less load-sensitive
    note: str = ""
    extra: dict = field(default_factory=dict)


def machine() -> str:
    import dask
    import sklearn

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import psutil

    return (f"{cpu}, {cores} cores, {psutil.virtual_memory().total / 2**30:.0f} GiB; Python {platform.python_version()}, "
            f"NumPy {np.__version__}, dask {dask.__version__}, scikit-learn {sklearn.__version__}")


def load() -> float:
    return round(os.getloadavg()[0], 2)


def _process_cpu() -> tuple[int, float]:
    import psutil

    t = psutil.Process().cpu_times()
    return os.getpid(), t.user + t.system


def cpu_now(client=None) -> float:
    """CPU seconds so far of this process, the waited-for children (a command and its workers) and the
    worker processes of ``client`` (not counted twice when they run in this process)."""
    import resource

    own = _process_cpu()[1]
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    total = own + children.ru_utime + children.ru_stime
    if client is not None:
        total += sum(cpu for pid, cpu in client.run(_process_cpu).values() if pid != os.getpid())
    return total


# ---- stores ---------------------------------------------------------------------------------------------

def make_stores(workdir: str, which) -> list[Store]:
    """The benchmark stores in ``workdir`` (made once; reused while they exist)."""
    from btfdist.io.chunks import stored_nbytes
    from btfdist.synth.lowrank import write_lowrank
    from btfdist.synth.materials import write_synthetic

    os.makedirs(workdir, exist_ok=True)
    specs = {
        # the store: a 64 x 64 brick, 81 x 81 directions, 19683 x 4096 float32
        "tiny": dict(kind="synth", size=16),   # a smoke test of this script (seconds)
        "0.3GB": dict(kind="synth", size=64),
        "1.3GB": dict(kind="synth", size=128),
        # 3072 x 193600 float32 (2.38 GB), low rank plus noise with a flat spectrum, in 12.6 MB chunks, for
        # 2 workers of 300 MiB: four times their memory
        "2.4GB-out-of-core": dict(kind="lowrank", size=440, directions=32, memory="300MiB"),
    }
    stores = []
    for name in which:
        spec = specs[name]
        path = os.path.join(workdir, f"{name}.zarr")
        done = path + ".complete"   # beside the store: zarr warns of files it does not know inside one
        if stored_nbytes(path) is None or not os.path.exists(done):
            t = time.perf_counter()
            if spec["kind"] == "synth":
                write_synthetic(path, "brick", spec["size"], "ubo2003", 0, noise=0.01, overwrite=True)
            else:
                write_lowrank(path, size=spec["size"], directions=spec["directions"], rank=200, decay=0.5,
                              noise=0.01, seed=0, tile=(32, 32), backend="numpy", overwrite=True)
            open(done, "w").close()
            print(f"made {path} in {time.perf_counter() - t:.1f} s", flush=True)
        import btfdist

        shape = btfdist.open_btf(path)["btf"].shape
        m, n = int(np.prod(shape[:3])), int(shape[3] * shape[4])
        stores.append(Store(name, path, m, n, int(stored_nbytes(path)), spec.get("memory")))
    return stores


def matrix_blocks(path, width: int = 4096):
    """(start, stop, block as float64 (m, s)) over the store's columns, read by the direct chunk reader."""
    from btfdist.io.chunks import ChunkStore
    from btfdist.graph.blocks import plan_blocks
    import btfdist

    ds = btfdist.open_btf(path)
    store = ChunkStore.open(path)
    y_chunks, x_chunks = ds["btf"].data.chunks[3], ds["btf"].data.chunks[4]
    for b in plan_blocks(y_chunks, x_chunks, width):
        block = store.read_block(b.y, b.x).reshape(store.n_rows, b.y.stop - b.y.start, b.x.stop - b.x.start)
        yield b, block


def exact_reference(store: Store, k: int = K) -> dict:
    """The exact rank-k fit's ABRDF RMSE (and the mean), cached beside the store."""
    cache = store.path + f".exact-k{k}.npz"
    if os.path.exists(cache):
        with np.load(cache) as f:
            return {"mean": f["mean"], "abrdf_rmse": float(f["abrdf_rmse"]), "seconds": float(f["seconds"]),
                    "how": str(f["how"])}
    t = time.perf_counter()
    m, n = store.m, store.n
    total = np.zeros(m)
    for _, block in matrix_blocks(store.path):
        total += block.reshape(m, -1).sum(axis=1, dtype=np.float64)
    mean = total / n
    if m <= n:   # Gram of the rows: U directly
        gram = np.zeros((m, m))
        for _, block in matrix_blocks(store.path):
            a = block.reshape(m, -1).astype(np.float64) - mean[:, None]
            gram += a @ a.T
        w, vecs = np.linalg.eigh(gram)
        U = vecs[:, ::-1][:, :k]
        how = "eigh of the float64 Gram matrix"
        resid = []
        for _, block in matrix_blocks(store.path):
            a = block.reshape(m, -1).astype(np.float64) - mean[:, None]
            resid.append(np.maximum(np.einsum("ij,ij->j", a, a) - np.einsum("ij,ij->j", U.T @ a, U.T @ a), 0))
        resid = np.concatenate(resid)
    else:        # the columns in memory, in (y, x) order
        A = np.concatenate([b.reshape(m, -1) for _, b in matrix_blocks(store.path)], axis=1)[:, _column_order(store)]
        A64 = A.astype(np.float64) - mean[:, None]
        del A
        if n <= GRAM_LIMIT:   # Gram of the columns (n x n): exact
            w, Z = np.linalg.eigh(A64.T @ A64)
            Z = Z[:, ::-1][:, :k]
            resid = np.sum(np.square(A64 - (A64 @ Z) @ Z.T), axis=0)
            how = "eigh of the float64 Gram matrix"
        else:
            resid, how = _converged_residual(A64, k)
    rmse = float(np.mean(np.sqrt(resid / m)))
    seconds = time.perf_counter() - t
    np.savez(cache, mean=mean, abrdf_rmse=rmse, seconds=seconds, how=how)
    return {"mean": mean, "abrdf_rmse": rmse, "seconds": seconds, "how": how}


GRAM_LIMIT = 8192


def _converged_residual(A64, k, extra=64, most=40, rtol=1e-9):
    """Per-column residual of the rank-k fit by float64 subspace iteration with k + ``extra`` columns, run
    until the fit's total residual changes by less than ``rtol`` (relative) between iterations: the rate is
    (s_(k+extra+1) / s_k)^2 per iteration, so this is the exact fit to far below the differences measured."""
    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(A64 @ rng.standard_normal((A64.shape[1], k + extra)))
    previous = None
    for it in range(most):
        Z, _ = np.linalg.qr(A64.T @ Q)
        Q, _ = np.linalg.qr(A64 @ Z)
        u, _, _ = np.linalg.svd(Q.T @ A64, full_matrices=False)
        U = Q @ u[:, :k]
        P = U.T @ A64
        resid = np.maximum(np.einsum("ij,ij->j", A64, A64) - np.einsum("ij,ij->j", P, P), 0)
        total = float(resid.sum())
        if previous is not None and abs(previous - total) <= rtol * total:
            return resid, f"float64 subspace iteration, {k + extra} columns, converged in {it + 1} iterations"
        previous = total
    return resid, f"float64 subspace iteration, {k + extra} columns, {most} iterations (not converged to {rtol:g})"


def _column_order(store: Store):
    """Positions, in (y, x) C order, of the columns as :func:`matrix_blocks` yields them."""
    import btfdist

    ds = btfdist.open_btf(store.path)
    nx = ds.sizes["x"]
    idx = []
    for b, _ in matrix_blocks(store.path):
        yy, xx = np.meshgrid(np.arange(b.y.start, b.y.stop), np.arange(b.x.start, b.x.stop), indexing="ij")
        idx.append((yy * nx + xx).ravel())
    return np.argsort(np.concatenate(idx))


def factor_error(store: Store, mean, U, S, V) -> float:
    """ABRDF RMSE of ``mean + U diag(S) V^T`` (V of shape (ny, nx, k) or (n, k) in (y, x) C order)."""
    import btfdist

    ds = btfdist.open_btf(store.path)
    ny, nx = ds.sizes["y"], ds.sizes["x"]
    m = store.m
    mean = np.asarray(mean, np.float64).reshape(m)
    US = np.asarray(U, np.float64).reshape(m, -1) * np.asarray(S, np.float64)[None, :]
    V = np.asarray(V, np.float64).reshape(ny, nx, -1)
    total = 0.0
    for b, block in matrix_blocks(store.path):
        v = V[b.y, b.x].reshape(-1, V.shape[-1])
        d = block.reshape(m, -1).astype(np.float64) - mean[:, None] - US @ v.T
        total += float(np.sum(np.sqrt(np.einsum("ij,ij->j", d, d) / m)))
    return total / (ny * nx)


# ---- methods --------------------------------------------------------------------------------------------

#: The rows of btfdist's runs that write no output store, as the peer's rows write none.
IN_MEMORY_RESULT = {"btfdist default": "btfdist default, result in memory",
                    "btfdist --preset fast": "btfdist --preset fast, result in memory"}


def btfdist_api(store, client, out, **options):
    """btfdist's API on the store: written to ``out``, or returned in memory where ``out`` is None."""
    from btfdist.api import compress

    t = time.perf_counter()
    ds = compress(store.path, out, k=K, client=client, overwrite=out is not None, **options)
    sec = time.perf_counter() - t
    k = ds.sizes["component"]
    factors = (ds["mean"].values, ds["U"].values.reshape(store.m, k), ds["S"].values, ds["V"].values)
    p = ds.attrs["parameters"]
    extra = {"n_blocks": p["n_blocks"], "blas_threads": p.get("blas_threads"), "cluster": p.get("cluster", {}).get("kind"),
             "timings_s": ds.attrs["timings_s"]}
    return sec, factors, ds.attrs["passes_over_data"], extra


def btfdist_cli(store, out, memory=None, **flags):
    cmd = [sys.executable, "-m", "btfdist", "compress", store.path, out, "-k", str(K), "--overwrite", "--json"]
    if memory:
        cmd += ["--memory-limit", memory, "--workers", str(WORKERS), "--threads-per-worker", str(THREADS)]
    for key, value in flags.items():
        cmd += [f"--{key.replace('_', '-')}", str(value)]
    env = dict(os.environ, BTFDIST_CLUSTER__PROGRESS="false")
    t = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    sec = time.perf_counter() - t
    if done.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed: {done.stderr.strip()[-2000:]}")
    summary = json.loads(done.stdout)
    import xarray as xr

    ds = xr.open_zarr(out, consolidated=False)
    k = ds.sizes["component"]
    factors = (ds["mean"].values, ds["U"].values.reshape(store.m, k), ds["S"].values, ds["V"].values)
    p = summary["parameters"]
    extra = {"n_blocks": p["n_blocks"], "blas_threads": p.get("blas_threads"),
             "cluster": p.get("cluster", {}).get("kind"), "api_total_s": summary["timings_s"].get("total")}
    return sec, factors, 2, extra


def svd_compressed(store, client, q):
    import dask
    import dask.array as da

    import btfdist
    from btfdist.model.layout import as_matrix

    t = time.perf_counter()
    M = as_matrix(btfdist.open_btf(store.path))
    mean = M.mean(axis=1, dtype=np.float64).astype(M.dtype).persist()
    u, s, vt = da.linalg.svd_compressed(M - mean[:, None], K, n_power_iter=q, iterator="QR", seed=0)
    mean, u, s, vt = dask.compute(mean, u, s, vt)
    sec = time.perf_counter() - t
    # the mean's pass, A Omega, q x (A^T Q, A Q) and Q^T A
    return sec, (mean, u, s, vt.T), 1 + 1 + 2 * q + 1, {"oversample": 10}


def load_matrix(store):
    import btfdist
    from btfdist.model.layout import as_matrix

    import dask

    with dask.config.set(scheduler="threads"):
        return np.ascontiguousarray(as_matrix(btfdist.open_btf(store.path)).compute())


def sk_randomized(M, n_iter):
    from sklearn.utils.extmath import randomized_svd

    t = time.perf_counter()
    mean = M.mean(axis=1, dtype=np.float64)
    u, s, vt = randomized_svd(M - mean.astype(M.dtype)[:, None], K, n_iter=n_iter, random_state=0)
    sec = time.perf_counter() - t
    return sec, (mean, u, s, vt.T), 1 + 2 * n_iter + 2, {"n_oversamples": 10, "load": "excluded"}


def sk_incremental(store, batch=2048):
    from sklearn.decomposition import IncrementalPCA

    import btfdist
    from btfdist.model.layout import as_matrix

    import dask

    t = time.perf_counter()
    with dask.config.set(scheduler="threads"):
        M = as_matrix(btfdist.open_btf(store.path))
        est = IncrementalPCA(n_components=K)
        n = M.shape[1]
        for a in range(0, n, batch):
            est.partial_fit(np.asarray(M[:, a:a + batch].compute()).T)
        Z = np.concatenate([est.transform(np.asarray(M[:, a:a + batch].compute()).T) for a in range(0, n, batch)])
    sec = time.perf_counter() - t
    S = np.linalg.norm(Z, axis=0)
    return sec, (est.mean_, est.components_.T, S, Z / S), 2, {"batch": batch}


def block_pca_memory(M, **options):
    from btfdist.linalg import block_pca

    t = time.perf_counter()
    r = block_pca(M, K, **options)
    sec = time.perf_counter() - t
    return sec, (r.mean, r.U, r.S, r.V), r.passes, {"n_blocks": r.options["n_blocks"],
                                                     "blas_threads": r.options["blas_threads"]}


# ---- the run ----------------------------------------------------------------------------------------------

def run(stores, workdir, repeats, log=print, skip=()):
    from distributed import Client, LocalCluster

    rows: list[Row] = []
    exact = {}
    for store in stores:
        ref = exact_reference(store)
        exact[store.name] = {"abrdf_rmse": ref["abrdf_rmse"], "seconds": ref["seconds"], "how": ref["how"],
                             "m": store.m, "n": store.n, "gb": store.nbytes / 1e9,
                             "worker_memory": store.worker_memory}
        log(f"{store.name}: {store.m} x {store.n}, {store.nbytes / 1e9:.2f} GB, exact rank-{K} ABRDF RMSE "
            f"{ref['abrdf_rmse']:.6g} ({ref['seconds']:.0f} s to compute, cached)")
        gb = store.nbytes / 1e9

        def add(method, where, rep, call, client=None, note=""):
            if method in skip:
                return
            before, cpu0 = load(), cpu_now(client)
            try:
                sec, factors, passes, extra = call()
            except Exception as exc:   # a peer that cannot run here is a result too: kept as a failed row
                reason = " ".join(f"{type(exc).__name__}: {exc}".split())[:160]
                rows.append(Row(store.name, method, where, rep, float("nan"), 0, float("nan"), float("nan"),
                                float("nan"), before, load(), round(cpu_now(client) - cpu0, 2),
                                f"failed: {reason}", {}))
                log(f"  {method:<42} {where:<28} rep {rep}: FAILED ({reason})")
                return
            cpu = cpu_now(client) - cpu0
            err = factor_error(store, *factors)
            row = Row(store.name, method, where, rep, round(sec, 3), passes, round(passes * gb / sec, 3), err,
                      round(100 * (err / ref["abrdf_rmse"] - 1), 4), before, load(), round(cpu, 2), note, extra)
            rows.append(row)
            log(f"  {method:<42} {where:<28} rep {rep}: {sec:8.2f} s ({cpu:6.1f} CPU s)  excess "
                f"{row.excess_percent:+.3f} %  load {before:.1f}->{row.load_after:.1f}")


        out = os.path.join(workdir, "out.zarr")
        memory = store.worker_memory or "auto"
        cluster_where = f"{WORKERS} x {THREADS} processes" + (f", {memory} each" if store.worker_memory else "")
        # btfdist and svd_compressed on two clusters of the same shape, each warmed up first (the workers import
        # btfdist and dask's array code on their first tasks; not timed): a peer whose workers die out of core
        # (svd_compressed's rechunk in 300 MiB workers) must not leave restarted workers to the other's rows.
        # Both clusters are up together and each repeat runs btfdist's rows and then the peer's, so the
        # machine's drift (20 % within an hour here) falls on both sides of each ratio alike.
        with LocalCluster(n_workers=WORKERS, threads_per_worker=THREADS, processes=True, memory_limit=memory,
                          dashboard_address=None) as cluster, Client(cluster) as client, \
                LocalCluster(n_workers=WORKERS, threads_per_worker=THREADS, processes=True, memory_limit=memory,
                             dashboard_address=None) as peer_cluster, Client(peer_cluster) as peer:
            btfdist_api(store, client, out)
            try:
                svd_compressed(store, peer, 1)
            except Exception:   # the timed rows record the failure
                pass
            for rep in range(repeats):
                for name, options in (("btfdist default", {}), ("btfdist --preset fast", {"preset": "fast"}),
                                      ("btfdist --preset exact", {"preset": "exact"})):
                    add(name, cluster_where, rep, lambda: btfdist_api(store, client, out, **options), client,
                        "API, warm cluster")
                # The peer's factors end in this process's memory; so do these (no output store written).
                for name, options in ((IN_MEMORY_RESULT["btfdist default"], {}),
                                      (IN_MEMORY_RESULT["btfdist --preset fast"], {"preset": "fast"})):
                    add(name, cluster_where, rep, lambda: btfdist_api(store, client, None, **options), client,
                        "API, warm cluster, out=None")
                for q in (1, 2, 4):
                    add(f"dask svd_compressed q={q}", cluster_where, rep, lambda: svd_compressed(store, peer, q),
                        peer)
        if not store.worker_memory:   # an in-process client shares the client's memory: not the out-of-core case
            with LocalCluster(n_workers=1, threads_per_worker=WORKERS * THREADS, processes=False,
                              dashboard_address=None) as cluster, Client(cluster) as client:
                btfdist_api(store, client, out)   # warm
                for rep in range(repeats):
                    add("btfdist default", f"in-process client, 1 x {WORKERS * THREADS} threads", rep,
                        lambda: btfdist_api(store, client, out), client, "API, Client(processes=False)")
        for rep in range(repeats):
            add("btfdist compress (CLI, whole process)", "its own cluster (auto shape)" if not store.worker_memory
                else cluster_where, rep, lambda: btfdist_cli(store, out, store.worker_memory))
        M = load_matrix(store)
        for rep in range(repeats):
            for n_iter in (2, 4):
                add(f"sklearn randomized_svd n_iter={n_iter}", "in memory, this process", rep,
                    lambda: sk_randomized(M, n_iter), note="load excluded")
            from btfdist.options import PRESETS

            for name, options in (("block_pca default", {}), ("block_pca fast", PRESETS["fast"]),
                                  ("block_pca exact", PRESETS["exact"])):
                add(name, "in memory, this process", rep, lambda: block_pca_memory(M, **options),
                    note="load excluded")
        M = None   # free it before the streamed peer
        add("sklearn IncrementalPCA", "this process, streamed", 0, lambda: sk_incremental(store))
    return rows, exact


def profile(store, workdir, log=print) -> list[dict]:
    """Stage seconds of one btfdist default run (summed over the workers' tasks, and the client's own), on a
    process cluster and on in-process threads, each after a warm-up run."""
    from distributed import Client, LocalCluster

    from btfdist import profiling
    from btfdist.api import compress

    tables = []
    for processes, nw, nt in ((True, WORKERS, THREADS), (False, 1, WORKERS * THREADS)):
        with LocalCluster(n_workers=nw, threads_per_worker=nt, processes=processes, dashboard_address=None) as cl, \
                Client(cl) as client:
            out = os.path.join(workdir, "profile.zarr")
            compress(store.path, out, k=K, client=client, overwrite=True)   # warm-up
            client.run(profiling.enable)
            client.run(profiling.snapshot, True)
            profiling.enable()
            profiling.snapshot(True)
            before = load()
            t = time.perf_counter()
            ds = compress(store.path, out, k=K, client=client, overwrite=True)
            wall = time.perf_counter() - t
            snaps = client.run(profiling.snapshot, True)
            mine = profiling.snapshot(True)
            client.run(profiling.enable, False)
            profiling.enable(False)
        stages: dict[str, dict] = {}
        for snap in list(snaps.values()) + ([mine] if processes else []):
            for name, s in snap.items():
                entry = stages.setdefault(name, {"seconds": 0.0, "count": 0})
                entry["seconds"] += s["seconds"]
                entry["count"] += s["count"]
                if "blas_threads" in s:
                    entry["blas_threads"] = max(entry.get("blas_threads", 0), s["blas_threads"])
        table = {"store": store.name, "cluster": f"{nw} x {nt} {'processes' if processes else 'in-process threads'}",
                 "wall_s": round(wall, 3), "timings_s": ds.attrs["timings_s"], "load_before": before,
                 "load_after": load(), "stages": stages}
        tables.append(table)
        log(f"profile {table['cluster']}: {wall:.2f} s; " +
            ", ".join(f"{k} {v['seconds']:.2f}" for k, v in sorted(stages.items(), key=lambda kv: -kv[1]["seconds"])))
    return tables
