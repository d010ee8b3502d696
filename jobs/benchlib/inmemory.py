"""In-memory block_pca against its peers on one matrix with a known exact truncation error.

The test matrix is M = mean 1^T + U0 diag(s) V0^T with orthonormal U0, centred orthonormal V0 and a slowly
decaying (BTF-like, power-law) spectrum s of rank r > k. Its exact rank-k truncated SVD is then known in
closed form, so every method's ABRDF RMSE is compared with the exact one without running a dense SVD at
full size: the residual of column j is sum_{i >= k} s_i^2 V0[j, i]^2.
"""

from __future__ import annotations

import json
import math
import platform
import time
from dataclasses import asdict, dataclass

import numpy as np

from btfdist.linalg import block_pca, column_blocks
from btfdist.linalg._backend import namespace


@dataclass
class Row:
    method: str
    device: str
    seconds: float
    gb_per_s: float
    abrdf_rmse: float
    excess_percent: float
    peer: str


def test_matrix(xp, m: int, n: int, rank: int, dtype, seed: int = 0, decay: float = 1.0):
    """(M, exact per-column squared residual norms at each k is computed by :func:`exact_abrdf_rmse`)."""
    rng = np.random.default_rng(seed)
    s = 100.0 * np.arange(1, rank + 1, dtype=np.float64) ** -decay
    u0, _ = xp.linalg.qr(xp.asarray(rng.standard_normal((m, rank)), dtype=xp.float32).astype(xp.float64))
    g = xp.asarray(rng.standard_normal((n, rank)), dtype=xp.float32).astype(xp.float64)
    g -= g.mean(axis=0)
    v0, _ = xp.linalg.qr(g)
    mean = xp.asarray(rng.uniform(0.5, 2.0, m))
    M = (mean[:, None] + (u0 * xp.asarray(s)) @ v0.T).astype(dtype)
    return M, s, v0


def exact_abrdf_rmse(s, v0, k: int, m: int) -> float:
    """ABRDF RMSE of the exact rank-k truncated SVD of the test matrix."""
    xp = namespace(v0)
    tail = xp.sum(xp.square(v0[:, k:]) * xp.asarray(s[k:] ** 2)[None, :], axis=1)
    return float(xp.mean(xp.sqrt(tail / m)))


def abrdf_rmse_blocked(M, mean, U, S, V, width: int = 8192) -> float:
    """ABRDF RMSE of a factorization, a column block at a time (no full-size temporary)."""
    xp = namespace(M)
    total = 0.0
    for a, b in column_blocks(M.shape[1], block_cols=width):
        approx = mean[:, None] + (U * S[None, :]) @ V[a:b].T
        resid = xp.sum(xp.square(M[:, a:b].astype(xp.float64) - approx.astype(xp.float64)), axis=0)
        total += float(xp.sum(xp.sqrt(resid / M.shape[0])))
    return total / M.shape[1]


def _sync(xp):
    if xp.__name__ == "cupy":
        xp.cuda.Device().synchronize()


def _timed(xp, fn, repeats: int):
    fn()  # warm-up: handles, plans, compilation
    times = []
    for _ in range(repeats):
        _sync(xp)
        t = time.perf_counter()
        out = fn()
        _sync(xp)
        times.append(time.perf_counter() - t)
    return float(np.median(times)), out


def device_name(xp) -> str:
    if xp.__name__ == "cupy":
        props = xp.cuda.runtime.getDeviceProperties(xp.cuda.Device().id)
        name = props["name"].decode() if isinstance(props["name"], bytes) else props["name"]
        return f"{name} (CuPy {xp.__version__})"
    import os

    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores (NumPy {np.__version__})"


def run(xp, m: int, n: int, k: int, rank: int, block_counts, peers, repeats: int = 3, seed: int = 0):
    """Run block_pca at several block counts and the named peers; return (rows, meta)."""
    M, s, v0 = test_matrix(xp, m, n, rank, np.float32, seed)
    exact = exact_abrdf_rmse(s, v0, k, m)
    gb = M.nbytes / 1e9
    device = device_name(xp)
    rows = []

    def add(method, seconds, mean, U, S, V, peer, passes):
        err = abrdf_rmse_blocked(M, mean, U, S, V)
        rows.append(Row(method, device, seconds, passes * gb / seconds, err, 100 * (err / exact - 1), peer))

    for nb in block_counts:
        width = math.ceil(n / nb)
        sec, r = _timed(xp, lambda: block_pca(M, k, block_cols=width), repeats)
        add(f"btfdist block_pca, {nb} block(s)", sec, r.mean, r.U, r.S, r.V, "exact truncated SVD", 2)
    for name in peers:
        sec, (mean, U, S, V) = _timed(xp, lambda: PEERS[name](M, k), 1 if name in SLOW else repeats)
        add(name, sec, mean, U, S, V, "exact truncated SVD", PASSES.get(name, 1))
    meta = {"m": m, "n": n, "k": k, "rank": rank, "dtype": "float32", "gb": gb, "exact_abrdf_rmse": exact,
            "device": device, "repeats": repeats, "spectrum": "100 * i**-1 (rank %d), no noise" % rank}
    return rows, meta


def _numpy_svd(M, k):
    mean = M.mean(axis=1, dtype=np.float64).astype(M.dtype)
    u, s, vt = np.linalg.svd(M - mean[:, None], full_matrices=False)
    return mean, u[:, :k], s[:k], vt[:k].T


def _sklearn(estimator):
    def fit(M, k):
        est = estimator(k)
        z = est.fit_transform(M.T)
        s = np.linalg.norm(z, axis=0)
        return est.mean_, est.components_.T, s, z / s
    return fit


def _sklearn_pca(k):
    from sklearn.decomposition import PCA

    return PCA(n_components=k, svd_solver="randomized", random_state=0)


def _sklearn_ipca(k):
    from sklearn.decomposition import IncrementalPCA

    return IncrementalPCA(n_components=k, batch_size=max(4 * k, 2048))


def _torch_lowrank(M, k):
    import cupy
    import torch

    t = torch.from_dlpack(M)
    mean = t.mean(dim=1, dtype=torch.float64).to(t.dtype)
    u, s, v = torch.svd_lowrank(t - mean[:, None], q=k + 10, niter=2)
    return (cupy.from_dlpack(mean), cupy.from_dlpack(u[:, :k].contiguous()),
            cupy.from_dlpack(s[:k].contiguous()), cupy.from_dlpack(v[:, :k].contiguous()))


PEERS = {
    "numpy.linalg.svd": _numpy_svd,
    "sklearn PCA(randomized)": _sklearn(_sklearn_pca),
    "sklearn IncrementalPCA": _sklearn(_sklearn_ipca),
    "torch.svd_lowrank(niter=2)": _torch_lowrank,
}
SLOW = {"numpy.linalg.svd", "sklearn IncrementalPCA"}
PASSES = {"sklearn PCA(randomized)": 7}   # randomized: 1 + 2 * n_iter(=auto: 4 for k < 0.1 min(m,n))... approx


def markdown(rows, meta) -> str:
    lines = [f"Matrix {meta['m']} x {meta['n']} float32 ({meta['gb']:.2f} GB), k = {meta['k']}, "
             f"{meta['spectrum']}; device: {meta['device']}; median of {meta['repeats']} runs after a warm-up.",
             f"Exact truncated-SVD ABRDF RMSE: {meta['exact_abrdf_rmse']:.6g}.", "",
             "| method | time (s) | GB/s (passes x size / time) | ABRDF RMSE | above exact (%) | compared with |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.method} | {r.seconds:.3f} | {r.gb_per_s:.2f} | {r.abrdf_rmse:.6g} | "
                     f"{r.excess_percent:.4f} | {r.peer} |")
    return "\n".join(lines) + "\n"


def write(rows, meta, stem: str) -> str:
    table = markdown(rows, meta)
    with open(stem + ".json", "w") as f:
        json.dump({"meta": meta, "rows": [asdict(r) for r in rows]}, f, indent=2)
    with open(stem + ".md", "w") as f:
        f.write(table)
    return table
