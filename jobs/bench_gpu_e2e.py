"""End to end on one GPU: `btfdist compress --gpu` of a page-cached store against dask's svd_compressed and
torch.pca_lowrank, all in one call, with the time split by stage; plus the on-disk layout table and the seed
paper's Figures 2 and 3 (runtime against m * n and against k).

    python jobs/bench_gpu_e2e.py --size 512 --directions 95 -k 120 --out $OUT/gpu-e2e
    python jobs/bench_gpu_e2e.py --parts layouts --layout-size 160 --out $OUT/layouts

Every row names the device. ABRDF RMSE (the seed's eq. 7) of every method is measured the same way, by one
more pass over the store on the GPU (``--no-check`` skips it). Parts (``--parts``, comma separated):
``layouts``, ``e2e``, ``peers``, ``tf32``, ``knobs`` (the seed's setting, the default, presets, TF32, one-pass V), ``sweep-n``,
``sweep-k``. Results: OUT.json and OUT.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np


from btfdist.io.chunks import ChunkStore
from btfdist.synth.lowrank import write_lowrank

GB = 1e9


def device_name() -> str:
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                             text=True, check=True).stdout.strip().splitlines()
        return out[0] if out else "unknown GPU"
    except (OSError, subprocess.CalledProcessError):
        return "no GPU"


def store_bytes(path) -> int:
    return sum(f.stat().st_size for f in Path(path, "btf", "c").rglob("*") if f.is_file())


def free_gpu():
    import cupy

    cupy.get_default_memory_pool().free_all_blocks()
    cupy.get_default_pinned_memory_pool().free_all_blocks()


def abrdf_rmse(raw, mean, basis, coeffs, block_cols: int = 32768, device: bool = True) -> float:
    """ABRDF RMSE of ``mean + basis @ coeffs`` (m, m x k, k x n; host arrays) against the store, on the GPU
    (NumPy on the host with ``device=False``: the CPU dry runs)."""
    if device:
        import cupy as xp
    else:
        xp = np
    store = ChunkStore.open(raw)
    ny, nx = store.shape[3:]
    ty = store.chunk_shape[3]
    rows = max(ty, (block_cols // nx) // ty * ty)
    m = store.n_rows
    mean_d = xp.asarray(np.asarray(mean, dtype=np.float32).reshape(m))
    basis_d = xp.asarray(np.asarray(basis, dtype=np.float32))
    total, n = 0.0, 0
    for y0 in range(0, ny, rows):
        ys = slice(y0, min(ny, y0 + rows))
        block = store.read_block(ys, slice(0, nx), device=device).astype(np.float32, copy=False)
        c = xp.asarray(np.ascontiguousarray(coeffs[:, y0 * nx: ys.stop * nx], dtype=np.float32))
        block -= mean_d[:, None]
        block -= basis_d @ c
        col = xp.sum(xp.square(block), axis=0, dtype=xp.float64)
        total += float(xp.sum(xp.sqrt(col / m)))
        n += block.shape[1]
        del block, c, col
    if device:
        free_gpu()
    return total / n


def compressed_factors(path):
    import zarr

    g = zarr.open_group(str(path), mode="r")
    U = g["U"][...].reshape(-1, g["S"].shape[0])
    S = g["S"][...]
    V = g["V"][...].reshape(-1, S.shape[0])
    return g["mean"][...].reshape(-1), U, (S[:, None] * V.T)


def run_btfdist(raw, out, k, iters, client, label, profile=False, check=True, tf32=False, **options):
    from btfdist import profiling
    from btfdist.api import compress

    if profile:
        client.run(profiling.enable)
        client.run(profiling.snapshot, reset=True)
    t = time.perf_counter()
    ds = compress(str(raw), str(out), k=k, iters=iters, client=client, overwrite=True, progress=False, tf32=tf32,
                  **options)
    seconds = time.perf_counter() - t
    stages = None
    if profile:
        stages = {w: s for w, s in client.run(profiling.snapshot, reset=True).items()}
        client.run(profiling.enable, False)
    a = ds.attrs
    row = {"method": label, "seconds": seconds, "pass1_s": a["timings_s"]["pass1_fit"],
           "pass2_s": a["timings_s"].get("pass2_project"), "finish_s": a["timings_s"].get("finish_write"),
           "options": {key: a["parameters"].get(key) for key in ("iters", "tol", "oversample", "keep", "solver", "v",
                                                                 "tf32")},
           "block_iterations": a["parameters"].get("block_iterations"),
           "products_per_block": a["parameters"].get("products"),
           "n_blocks": a["parameters"]["n_blocks"], "reader": a["parameters"]["reader"],
           "abrdf_rmse_pass2": a["error_report"]["abrdf_rmse"], "k": k, "iters": iters, "stages": stages}
    if check:
        mean, U, C = compressed_factors(out)
        row["abrdf_rmse"] = abrdf_rmse(raw, mean, U, C)
    else:
        row["abrdf_rmse"] = row["abrdf_rmse_pass2"]
    return row


def run_svd_compressed(raw, k, threads, check=True, device=True):
    """dask's svd_compressed (n_power_iter=2, QR) on the store with CuPy chunks (NumPy ones with
    ``device=False``), threads scheduler, in this process."""
    import dask
    import dask.array as da

    from btfdist.model.layout import as_matrix
    from btfdist.io.stores import open_btf

    M = as_matrix(open_btf(raw))
    if device:
        import cupy

        M = M.map_blocks(cupy.asarray, dtype=M.dtype, meta=cupy.empty((0, 0), dtype=M.dtype))
        seed = da.random.RandomState(RandomState=cupy.random.RandomState)
    else:
        M = M.astype(np.float32)
        seed = 0
    u, s, v = da.linalg.svd_compressed(M, k, n_power_iter=2, iterator="QR", seed=seed)
    t = time.perf_counter()
    with dask.config.set(scheduler="threads", num_workers=threads):
        u, s, v = dask.compute(u, s, v)
    if device:
        cupy.cuda.Device().synchronize()
        u, s, v = (cupy.asnumpy(x) for x in (u, s, v))
        free_gpu()
    seconds = time.perf_counter() - t
    chunks = "CuPy" if device else "NumPy"
    row = {"method": f"dask svd_compressed (n_power_iter=2, QR, {chunks} chunks, {threads} threads)",
           "seconds": seconds, "k": k}
    if check:
        row["abrdf_rmse"] = abrdf_rmse(raw, np.zeros(u.shape[0]), u, s[:, None] * v, device=device)
    return row


def run_torch_pca(raw, k, check=True):
    import cupy
    import torch

    store = ChunkStore.open(raw)
    ny, nx = store.shape[3:]
    t = time.perf_counter()
    M = store.read_block(slice(0, ny), slice(0, nx), device=True)
    cupy.cuda.Device().synchronize()
    load = time.perf_counter() - t
    A = torch.from_dlpack(M).T                       # texels are the samples
    torch.manual_seed(0)
    torch.cuda.synchronize()
    t = time.perf_counter()
    U, S, V = torch.pca_lowrank(A, q=k, center=True, niter=2)
    torch.cuda.synchronize()
    seconds = time.perf_counter() - t
    mean = A.mean(dim=0).cpu().numpy()
    U, S, V = U.cpu().numpy(), S.cpu().numpy(), V.cpu().numpy()
    del A, M
    torch.cuda.empty_cache()
    free_gpu()
    row = {"method": "torch.pca_lowrank (niter=2, in GPU memory; load excluded)", "seconds": seconds,
           "load_s": load, "k": k}
    if check:
        row["abrdf_rmse"] = abrdf_rmse(raw, mean, V, S[:, None] * U.T)
    return row


def gpu_cluster(threads=2):
    from dask_cuda import LocalCUDACluster
    from distributed import Client

    t = time.perf_counter()
    cluster = LocalCUDACluster(dashboard_address=None, threads_per_worker=threads)
    client = Client(cluster)
    client.wait_for_workers(1)
    return cluster, client, time.perf_counter() - t


def settle() -> float:
    """Write back dirty pages (a store just written is still being flushed to disk, which slows the reads of
    the runs that follow); the store stays in the page cache."""
    t = time.perf_counter()
    os.sync()
    return time.perf_counter() - t


def best_of(runs: int, fn):
    """The fastest of ``runs`` calls of ``fn`` (rows with 'seconds')."""
    return min((fn() for _ in range(runs)), key=lambda row: row["seconds"])


def layouts(workdir, size, directions, device, threads):
    """Read GB/s of the on-disk layouts (logical bytes of BTF per second), and their size on disk."""
    import cupy
    import zarr

    rows = []
    for dtype, compressor in (("float32", "none"), ("float32", "zstd"), ("float16", "none"), ("float16", "zstd")):
        path = Path(workdir) / f"layout-{dtype}-{compressor}.zarr"
        t = time.perf_counter()
        write_lowrank(path, size=size, directions=directions, rank=200, noise=0.01, dtype=dtype,
                      compressor=compressor, overwrite=True)
        t_write = time.perf_counter() - t
        store = ChunkStore.open(path)
        ny, nx = store.shape[3:]
        logical = store.n_rows * ny * nx * 4          # as float32, what the products see
        on_disk = store_bytes(path)
        whole = (slice(0, ny), slice(0, nx))
        times = {}
        store.read_block(*whole, device=True)          # warm: pinned buffers, nvCOMP, page cache
        for name, fn in {
            "gpu (pinned, nvCOMP)": lambda: store.read_block(*whole, device=True).astype(cupy.float32, copy=False),
            f"host, {threads} threads": lambda: store.read_block(*whole, threads=threads).astype(np.float32,
                                                                                                   copy=False),
            "host, 1 thread": lambda: store.read_block(*whole, threads=1).astype(np.float32, copy=False),
            "zarr-python, 1 thread": lambda: zarr.open_array(str(path / "btf"), mode="r")[...],
        }.items():
            best = float("inf")
            for _ in range(2):
                t = time.perf_counter()
                x = fn()
                if hasattr(x, "device"):
                    cupy.cuda.Device().synchronize()
                best = min(best, time.perf_counter() - t)
                del x
            free_gpu()
            times[name] = best
        rows.append({"dtype": dtype, "compressor": compressor, "logical_bytes": logical, "disk_bytes": on_disk,
                     "ratio": on_disk / (store.n_rows * ny * nx * np.dtype(dtype).itemsize),
                     "write_gb_s": logical / t_write / GB,
                     **{f"{k} GB/s": logical / v / GB for k, v in times.items()}, "device": device})
        print(rows[-1], flush=True)
        shutil.rmtree(path)
    return rows


def rewrite_markdown(json_path, md_path):
    """Regenerate a markdown table from a saved JSON result."""
    Path(md_path).write_text(markdown(json.loads(Path(json_path).read_text())))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--directions", type=int, default=95)
    p.add_argument("-k", type=int, default=120)
    p.add_argument("--iters", type=int, default=None, help="default: the compress default")
    p.add_argument("--workdir", default="/tmp/btfdist-gpu-e2e")
    p.add_argument("--parts", default="e2e,peers")
    p.add_argument("--layout-size", type=int, default=160)
    p.add_argument("--sweep-sizes", default="128,256,362")
    p.add_argument("--sweep-ks", default="8,16,32,64,120,180,240")
    p.add_argument("--threads", type=int, default=16)
    p.add_argument("--gpu-threads", default="2", help="threads per dask-cuda worker to try in the e2e part")
    p.add_argument("--knob-settings", default=None,
                   help='the knobs part\'s settings: a JSON file or text, [["label", {"oversample": 0}], ...]')
    p.add_argument("--no-check", dest="check", action="store_false")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    parts = set(a.parts.split(","))
    device = device_name()
    work = Path(a.workdir)
    work.mkdir(parents=True, exist_ok=True)
    result = {"device": device, "args": vars(a), "rows": [], "layouts": [], "sweep_n": [], "sweep_k": []}

    def save():
        Path(a.out + ".json").write_text(json.dumps(result, indent=2, default=str))
        Path(a.out + ".md").write_text(markdown(result))

    if "layouts" in parts:
        result["layouts"] = layouts(work, a.layout_size, a.directions, device, a.threads)
        save()
    raw = work / f"lowrank-{a.size}-{a.directions}.zarr"
    if parts & {"e2e", "peers", "tf32", "sweep-k", "knobs"}:
        t = time.perf_counter()
        write_lowrank(raw, size=a.size, directions=a.directions, rank=200, noise=0.01, overwrite=True)
        t_synth = time.perf_counter() - t
        settle()
        nbytes = store_bytes(raw)
        result["store"] = {"path": raw.name, "bytes": nbytes, "shape": list(ChunkStore.open(raw).shape),
                           "synth_s": t_synth, "synth_gb_s": nbytes / t_synth / GB}
        print(result["store"], flush=True)
        save()
    if "e2e" in parts:
        for gpu_threads in map(int, a.gpu_threads.split(",")):
            cluster, client, t_start = gpu_cluster(threads=gpu_threads)
            result.setdefault("cluster_start_s", t_start)
            tag = f"{gpu_threads} thread{'s' if gpu_threads > 1 else ''}/worker"
            try:
                for label, profile in ((f"btfdist compress --gpu, {tag} (cold)", False),
                                       (f"btfdist compress --gpu, {tag} (warm)", False),
                                       (f"btfdist compress --gpu, {tag} (warm, profiled: stages synchronized)", True)):
                    row = run_btfdist(raw, work / "out.zarr", a.k, a.iters, client, label, profile, a.check)
                    row.update(bytes=result["store"]["bytes"], device=device, cluster_start_s=t_start)
                    result["rows"].append(row)
                    print({k: v for k, v in row.items() if k != "stages"}, flush=True)
                    save()
            finally:
                client.close()
                cluster.close()
    if "tf32" in parts:
        cluster, client, _ = gpu_cluster()
        try:
            for label, tf32 in (("btfdist compress --gpu (warm-up of a new cluster)", False),
                                ("btfdist compress --gpu, FP32, same cluster", False),
                                ("btfdist compress --gpu --tf32, same cluster", True)):
                row = run_btfdist(raw, work / "out-tf32.zarr", a.k, a.iters, client, label, False, a.check, tf32)
                row.update(bytes=result["store"]["bytes"], device=device)
                result["rows"].append(row)
                print(row, flush=True)
                save()
        finally:
            client.close()
            cluster.close()
    if "knobs" in parts:
        # Issue 11's knobs end to end on one warm cluster: the seed's setting (k columns, every iteration)
        # against the oversampled default with its stopping rule, the presets, TF32 and V in one pass.
        settings = [
            ("warm-up (default)", dict()),
            ("seed's setting: iters 15, oversample 0, no stopping rule", dict(oversample=0, tol=0)),
            ("default: oversample 20, tol 1e-3, iters <= 15", dict()),
            ("default --tf32", dict(tf32=True)),
            ("--preset fast", dict(preset="fast")),
            ("default, V in one pass", dict(v="one-pass")),
            ("default (again)", dict()),
        ]
        if a.knob_settings:   # [[label, {option: value}], ...]
            given = Path(a.knob_settings)
            given = json.loads(given.read_text() if given.exists() else a.knob_settings)
            settings = [("warm-up (default)", dict())] + [tuple(x) for x in given]
        cluster, client, _ = gpu_cluster()
        try:
            for label, options in settings:
                iters = None if "preset" in options else options.pop("iters", a.iters)
                row = run_btfdist(raw, work / "out-knobs.zarr", a.k, iters, client, label, False, a.check, **options)
                row.update(bytes=result["store"]["bytes"], device=device, part="knobs")
                result["rows"].append(row)
                print({k: v for k, v in row.items() if k not in ("stages", "block_iterations")}, flush=True)
                save()
        finally:
            client.close()
            cluster.close()
    if "peers" in parts:
        for fn in (lambda: run_svd_compressed(raw, a.k, a.threads, a.check), lambda: run_torch_pca(raw, a.k, a.check)):
            try:
                row = fn()
            except Exception as exc:  # a peer that does not fit or fails is reported, not fatal
                row = {"method": getattr(fn, "__name__", "peer"), "error": f"{type(exc).__name__}: {exc}"}
            row.update(bytes=result["store"]["bytes"], device=device)
            result["rows"].append(row)
            print(row, flush=True)
            save()
    if parts & {"sweep-n", "sweep-k"}:
        cluster, client, _ = gpu_cluster()
        try:
            if "sweep-k" in parts:
                for k in map(int, a.sweep_ks.split(",")):
                    row = best_of(2, lambda: run_btfdist(raw, work / "out.zarr", k, a.iters, client, f"k={k}", False,
                                                         False))
                    row.update(bytes=result["store"]["bytes"], device=device)
                    result["sweep_k"].append(row)
                    print({x: row[x] for x in ("k", "seconds", "pass1_s", "pass2_s")}, flush=True)
                    save()
            if "sweep-n" in parts:
                for size in [*map(int, a.sweep_sizes.split(",")), a.size]:
                    path = raw if size == a.size else work / f"lowrank-{size}-{a.directions}.zarr"
                    if size != a.size:
                        write_lowrank(path, size=size, directions=a.directions, rank=200, noise=0.01,
                                      overwrite=True)
                        settle()
                    row = best_of(2, lambda: run_btfdist(path, work / "out.zarr", a.k, a.iters, client,
                                                         f"{size}^2 texels", False, False))
                    store = ChunkStore.open(path)
                    row.update(bytes=store_bytes(path), m=store.n_rows, n=size * size, device=device)
                    result["sweep_n"].append(row)
                    print({x: row[x] for x in ("m", "n", "seconds", "pass1_s", "pass2_s")}, flush=True)
                    save()
                    if path != raw:
                        shutil.rmtree(path)
        finally:
            client.close()
            cluster.close()
    save()
    print(markdown(result))


def markdown(result) -> str:
    dev = result["device"]
    lines = [f"Device: {dev}.", ""]
    store = result.get("store")
    if store:
        lines += [f"Store {store['path']}: shape {store['shape']}, {store['bytes'] / GB:.2f} GB float32 uncompressed, "
                  f"written in {store['synth_s']:.1f} s ({store['synth_gb_s']:.2f} GB/s, btfdist synth --lowrank). "
                  f"Cluster start (excluded below): {result.get('cluster_start_s', float('nan')):.1f} s.", ""]
    if result["rows"]:
        lines += ["| method | seconds | GB/s (store bytes / s) | pass 1 (s) | pass 2 (s) | rotate + write V (s) | "
                  "iterations per block | ABRDF RMSE |", "|---|---|---|---|---|---|---|---|"]
        for r in result["rows"]:
            if "error" in r:
                lines.append(f"| {r['method']} | failed: {r['error']} | | | | | | |")
                continue
            rmse = r.get("abrdf_rmse")
            its = r.get("block_iterations")
            its = "" if not its else (f"{min(its)}" if min(its) == max(its) else f"{min(its)}-{max(its)}")
            lines.append(f"| {r['method']} | {r['seconds']:.2f} | {r['bytes'] / r['seconds'] / GB:.2f} | "
                         f"{r.get('pass1_s') or float('nan'):.2f} | {r.get('pass2_s') or float('nan'):.2f} | "
                         f"{r.get('finish_s') or float('nan'):.2f} | {its} | {'' if rmse is None else f'{rmse:.6g}'} |")
        profiled = [r for r in result["rows"] if r.get("stages")]
        gpu_stages = ("host to device", "decode (nvCOMP)", "scatter into block (GPU)", "EM-PCA", "merge", "projection")
        for r in profiled:
            lines += ["", f"Stages of '{r['method']}' (seconds summed over the worker's tasks; 'read block' "
                      "contains the read, copy, decode and scatter rows):", ""]
            for worker, stages in r["stages"].items():
                lines += ["| stage | seconds | count |", "|---|---|---|"]
                for name, s in sorted(stages.items(), key=lambda kv: -kv[1]["seconds"]):
                    lines.append(f"| {name} | {s['seconds']:.3f} | {s['count']} |")
                busy = sum(stages[n]["seconds"] for n in gpu_stages if n in stages)
                wall = r["pass1_s"] + r["pass2_s"]
                lines += ["", f"GPU stages (synchronized; summed over the worker's task threads): {busy:.2f} s in "
                          f"{wall:.2f} s of the two passes, {busy / wall:.0%} (above 100 %: the GPU stages of two "
                          "task threads overlap, so the GPU is never idle)."]
    if result["layouts"]:
        keys = [k for k in result["layouts"][0] if k.endswith("GB/s")]
        lines += ["", "On-disk layouts (GB/s of float32 BTF delivered, best of 2, page-cached):", "",
                  "| dtype | compressor | size on disk / raw | write GB/s | " + " | ".join(keys) + " |",
                  "|---|---|---|---|" + "---|" * len(keys)]
        for r in result["layouts"]:
            lines.append(f"| {r['dtype']} | {r['compressor']} | {r['ratio']:.3f} | {r['write_gb_s']:.2f} | "
                         + " | ".join(f"{r[k]:.2f}" for k in keys) + " |")
    for name, key in (("Runtime against m n (k fixed)", "sweep_n"), ("Runtime against k", "sweep_k")):
        if result[key]:
            lines += ["", f"{name}:", "", "| m | n | k | seconds | pass 1 | pass 2 |", "|---|---|---|---|---|---|"]
            for r in result[key]:
                lines.append(f"| {r.get('m', '')} | {r.get('n', '')} | {r['k']} | {r['seconds']:.2f} | "
                             f"{r['pass1_s']:.2f} | {r['pass2_s']:.2f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
