"""The GPU job as a user runs it (issue 22), every part in one call, results under OUT.json / OUT.md.

    python jobs/bench_gpu_command.py --out $OUT/gpu-command                 # the GPU machine (seed size)
    python jobs/bench_gpu_command.py --dry --out /tmp/dry/gpu-command       # this CPU machine: small, NumPy

Rows ``{method, seconds, abrdf_rmse, bytes, device}`` (plus what each part measures), every one from this
call and this device:

- ``command``: ``btfdist compress RAW OUT --gpu -k 120`` timed from start to exit in a new process: first with
  CuPy's kernel cache empty (a fresh machine), then again (warm cache); also with the GPU warm-up off
  (``BTFDIST_CLUSTER__GPU_WARMUP=0``), with ``--no-checkpoint`` and with ``--keep-blocks never``.
- ``compute``: ``btfdist.compress`` on a warm cluster in this process: one read (the default), two reads,
  no checkpoint, the stopping rule's cheaper check (tol 1e-3, 15 iterations), profiled stages; dask's
  ``svd_compressed`` (q = 2, CuPy chunks, 16 threads) on the same store in the same call.
- ``ooc``: the worker's GPU memory capped at a quarter of the data (``cluster.gpu-memory-limit``): the
  streaming path, with its peak device memory (CuPy's pool).
- ``disk``: the store's pages dropped from the page cache (``posix_fadvise``, checked with ``mincore``)
  before each run: the disk's sequential read rate, the compute from disk; ``layouts`` then writes float16
  and zstd stores of the same data (one at a time, the disk is small) and measures each from disk.
- ``shared``: a ``dask scheduler`` and 2 (and 4) ``dask cuda worker`` processes sharing GPU 0, with the same
  blocks as one worker: bit-identical or not, the transfer volume per merge level, TCP (and UCX when
  distributed-ucxx is installed).
- ``localpca``: ``--method localpca --clusters 32 --cluster-k 8`` against the plain factorization.
- ``model``: 2, 4 and 8 GPUs modelled from the measured stages (:mod:`bench_gpu_scaling`).

A ``--deadline`` (seconds from the start) makes each later part skip itself (a row says so) rather than
overrun the call.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_gpu_e2e import abrdf_rmse, compressed_factors, device_name, run_svd_compressed, settle, store_bytes  # noqa: E402
from bench_gpu_scaling import model_rows  # noqa: E402

from btfdist.io.pagecache import drop, files_of, residency  # noqa: E402
from btfdist.synth.lowrank import write_lowrank  # noqa: E402

GB = 1e9
START = time.perf_counter()
BIN = Path(sys.executable).with_name("btfdist")
DASK = Path(sys.executable).with_name("dask")


def elapsed() -> float:
    return time.perf_counter() - START


class Run:
    """The call's state: arguments, device, rows, and the save after every row."""

    def __init__(self, a):
        self.a = a
        self.gpu = not a.dry
        self.device = device_name() if self.gpu else f"CPU dry run ({os.cpu_count()} cores)"
        self.work = Path(a.workdir)
        self.work.mkdir(parents=True, exist_ok=True)
        self.result = {"device": self.device, "args": vars(a), "rows": [], "skipped": [], "notes": []}

    def left(self) -> float:
        return self.a.deadline - elapsed()

    def fits(self, part: str, need: float) -> bool:
        if self.left() >= need:
            return True
        self.result["skipped"].append(f"{part}: {self.left():.0f} s left of the deadline, about {need:.0f} s needed")
        print(f"skip {part}: out of time", flush=True)
        self.save()
        return False

    def add(self, row: dict) -> dict:
        row.setdefault("device", self.device)
        row.setdefault("bytes", self.result.get("store", {}).get("bytes"))
        row["at_s"] = round(elapsed(), 1)
        self.result["rows"].append(row)
        print(json.dumps({k: v for k, v in row.items() if k not in ("stages", "transfers")}, default=str), flush=True)
        self.save()
        return row

    def save(self) -> None:
        if "model" in self.a.parts.split(","):
            self.result["model"] = model_rows(self.result)
        Path(self.a.out + ".json").write_text(json.dumps(self.result, indent=2, default=str))
        Path(self.a.out + ".md").write_text(markdown(self.result))


# ---- the command as typed ---------------------------------------------------------------------------------


def command_row(run: Run, raw, label: str, *, cache: Path, args=(), env=None) -> dict:
    """``btfdist compress`` in a new process, timed from start to exit."""
    out = run.work / "cmd-out.zarr"
    cmd = [str(BIN), "compress", str(raw), str(out), "-k", str(run.a.k), "--overwrite", "--json", *args]
    if run.a.block_cols:
        cmd += ["--block-cols", str(run.a.block_cols)]
    if run.gpu:
        cmd.insert(4, "--gpu")
    else:
        cmd[4:4] = ["--workers", "1", "--threads-per-worker", str(run.a.cpu_threads)]
    environ = {**os.environ, "CUPY_CACHE_DIR": str(cache), **(env or {})}
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=environ,
                            start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=max(30, run.left()))
    except subprocess.TimeoutExpired:   # the whole process group: the command and its cluster's workers
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return run.add({"method": label, "part": "command", "seconds": time.perf_counter() - t,
                        "error": f"stopped at the call's deadline ({run.a.deadline:.0f} s)"})
    seconds = time.perf_counter() - t
    if proc.returncode != 0:
        return run.add({"method": label, "part": "command", "seconds": seconds, "error": stderr.strip()[-800:]})
    summary = json.loads(stdout)
    t_s, p = summary["timings_s"], summary["parameters"]
    inside = t_s.get("total") or 0.0
    return run.add({"method": label, "part": "command", "seconds": seconds,
                    "abrdf_rmse": summary["error_report"]["abrdf_rmse"], "bytes": summary["bytes_read"],
                    "inside_run_s": inside, "outside_run_s": seconds - inside, "pass1_s": t_s.get("pass1_fit"),
                    "pass2_s": t_s.get("pass2_project"), "finish_s": t_s.get("finish_write"),
                    "gpu_setup": p.get("gpu_setup"), "one_read": p.get("one_read", {}).get("reason"),
                    "n_blocks": p["n_blocks"], "command": " ".join(cmd[1:])})


def part_command(run: Run, raw) -> None:
    """First run with CuPy's kernel cache empty (a fresh machine), then the same command again."""
    fresh = run.work / "cupy-cache-fresh"
    shutil.rmtree(fresh, ignore_errors=True)
    # CuPy keeps each compiled kernel's source beside it: the names say which kernels the GPU path compiles.
    command_row(run, raw, "command, first run", cache=fresh, env={"CUPY_CACHE_SAVE_CUDA_SOURCE": "1"})
    run.result["kernels_compiled"] = kernel_names(fresh)
    command_row(run, raw, "command, warm", cache=fresh)
    run.result["kernel_cache_files"] = sum(1 for f in fresh.glob("*") if f.suffix != ".cu") if fresh.exists() else 0


def kernel_names(cache: Path) -> list[str]:
    """The kernels (``__global__`` functions) of every CUDA source CuPy saved in its cache folder."""
    import re

    names = set()
    for source in cache.glob("*.cu") if cache.exists() else []:
        names.update(re.findall(r"__global__\s+void\s+(\w+)", source.read_text(errors="replace")))
    return sorted(names)


def part_command_variants(run: Run, raw) -> None:
    fresh = run.work / "cupy-cache-fresh"
    if run.gpu and run.fits("command without warm-up", 60):
        cold = run.work / "cupy-cache-cold"
        shutil.rmtree(cold, ignore_errors=True)
        command_row(run, raw, "command, first run, GPU warm-up off", cache=cold,
                    env={"BTFDIST_CLUSTER__GPU_WARMUP": "0"})
        shutil.rmtree(cold, ignore_errors=True)
    if run.fits("command --no-checkpoint", 25):
        command_row(run, raw, "command, warm, --no-checkpoint", cache=fresh, args=["--no-checkpoint"])
    if run.fits("command --keep-blocks never", 25):
        command_row(run, raw, "command, warm, --keep-blocks never", cache=fresh, args=["--keep-blocks", "never"])


# ---- compute on a warm cluster -------------------------------------------------------------------------


def make_client(run: Run, workers: int = 1):
    from distributed import Client, LocalCluster

    t = time.perf_counter()
    if run.gpu:
        from dask_cuda import LocalCUDACluster

        cluster = LocalCUDACluster(dashboard_address=None, threads_per_worker=2)
    else:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=run.a.cpu_threads, dashboard_address=None)
    client = Client(cluster)
    client.wait_for_workers(workers)
    return client, time.perf_counter() - t


def compress_row(run: Run, client, raw, label: str, part: str, *, check=False, profile=False, **options) -> dict:
    from btfdist import profiling
    from btfdist.api import compress

    if profile:
        client.run(profiling.enable)
        client.run(profiling.snapshot, reset=True)
    out = run.work / "compute-out.zarr"
    if run.a.block_cols:
        options.setdefault("block_cols", run.a.block_cols)
    t = time.perf_counter()
    try:
        ds = compress(str(raw), str(out), k=run.a.k, client=client, overwrite=True, progress=False, **options)
    except Exception as exc:  # a failing setting is a row, not the end of the call
        return run.add({"method": label, "part": part, "seconds": time.perf_counter() - t,
                        "error": f"{type(exc).__name__}: {exc}"[:800]})
    seconds = time.perf_counter() - t
    stages = None
    if profile:
        stages = client.run(profiling.snapshot, reset=True)
        client.run(profiling.enable, False)
    a = ds.attrs
    row = {"method": label, "part": part, "seconds": seconds, "abrdf_rmse": a["error_report"]["abrdf_rmse"],
           "bytes": a["bytes_read"], "pass1_s": a["timings_s"]["pass1_fit"],
           "pass2_s": a["timings_s"].get("pass2_project"), "finish_s": a["timings_s"].get("finish_write"),
           "n_blocks": a["parameters"]["n_blocks"], "block_cols": a["parameters"]["block_cols"],
           "block_iterations": sorted(set(a["parameters"]["block_iterations"])),
           "one_read": a["parameters"]["one_read"], "gpu_setup": a["parameters"].get("gpu_setup"),
           "options": {k: v for k, v in options.items()}, "stages": stages}
    if check:
        mean, U, C = compressed_factors(out)
        row["abrdf_rmse_checked"] = abrdf_rmse(raw, mean, U, C, device=run.gpu)
    return run.add(row)


def part_compute(run: Run, client, raw) -> None:
    compress_row(run, client, raw, "compute, warm-up of a new cluster", "compute")
    compress_row(run, client, raw, "compute, one read", "compute", check=True)
    compress_row(run, client, raw, "compute, one read (again)", "compute")
    compress_row(run, client, raw, "compute, two reads (--keep-blocks never)", "compute", keep_blocks="never")
    compress_row(run, client, raw, "compute, one read, profiled (stages synchronized)", "compute", profile=True)
    one = next((r for r in run.result["rows"] if r["method"] == "compute, one read" and "error" not in r), None)
    if one:
        run.result["compute_block_cols"] = one["block_cols"]
        shutil.copytree(run.work / "compute-out.zarr", run.work / "reference.zarr", dirs_exist_ok=True)


def part_compute_extras(run: Run, client, raw) -> None:
    """The checkpoint's overhead, the stopping rule's cheaper check, TF32."""
    compress_row(run, client, raw, "compute, one read, --no-checkpoint", "compute", checkpoint=False)
    if run.fits("stopping rule", 20):
        compress_row(run, client, raw, "compute, tol 1e-3, iters <= 15 (c x c check)", "tol", tol=1e-3, iters=15)
        compress_row(run, client, raw, "compute, iters 15, no tol", "tol", iters=15)
    if run.gpu and run.fits("tf32", 10):
        compress_row(run, client, raw, "compute, one read, TF32", "compute", tf32=True)


def part_peers(run: Run, raw) -> None:
    try:
        row = run_svd_compressed(raw, run.a.k, run.a.threads, True, device=run.gpu)
        row["method"] = "svd_compressed: " + row["method"]
    except Exception as exc:  # a peer that does not fit is reported
        row = {"method": "svd_compressed", "error": f"{type(exc).__name__}: {exc}"[:800]}
    row["abrdf_rmse_checked"] = row.get("abrdf_rmse")
    run.add({**row, "part": "peers"})


def _pool_bytes(dask_worker=None):
    import cupy

    return int(cupy.get_default_memory_pool().total_bytes())


def _pool_reset(dask_worker=None):
    import cupy

    pool = cupy.get_default_memory_pool()
    pool.free_all_blocks()
    pool.set_limit(size=0)


def part_ooc(run: Run, client, raw) -> None:
    """The worker's GPU memory capped at a quarter of the data: blocks planned for it, read twice."""
    import dask

    if not run.gpu:
        run.result["skipped"].append("ooc: needs a GPU (the cap is CuPy's pool)")
        return
    limit = int(run.result["store"]["bytes"] / 4)
    client.run(_pool_reset)
    with dask.config.set({"btfdist.cluster.gpu-memory-limit": limit}):
        row = compress_row(run, client, raw, f"compute, GPU memory capped at a quarter of the data "
                                             f"({limit / GB:.1f} GB)", "ooc")
    row["peak_device_bytes"] = max(client.run(_pool_bytes).values())
    row["memory_limit"] = limit
    client.run(_pool_reset)
    run.save()


def part_pinned(run: Run) -> None:
    """What keeping the blocks in pinned host memory would cost instead of a second read: pinning (page-locked
    allocation) and the device-to-host copy, per GB."""
    import cupy
    import cupyx

    nbytes = 4 << 30
    t = time.perf_counter()
    host = cupyx.empty_pinned(nbytes, dtype=np.uint8)
    pin_s = time.perf_counter() - t
    run.add({"method": "pinned host allocation, 4 GiB (cudaHostAlloc)", "part": "pinned", "seconds": pin_s,
             "bytes": nbytes, "gb_s": nbytes / pin_s / GB})
    dev = cupy.ones(nbytes, dtype=np.uint8)
    cupy.cuda.Device().synchronize()
    t = time.perf_counter()
    dev.get(out=host)
    cupy.cuda.Device().synchronize()
    copy_s = time.perf_counter() - t
    run.add({"method": "device to pinned host copy, 4 GiB", "part": "pinned", "seconds": copy_s, "bytes": nbytes,
             "gb_s": nbytes / copy_s / GB})
    del host, dev
    cupy.get_default_memory_pool().free_all_blocks()
    cupy.get_default_pinned_memory_pool().free_all_blocks()


# ---- data on disk ------------------------------------------------------------------------------------------


def sequential_read(path, threads: int) -> tuple[float, int]:
    """Seconds to read every file under ``path`` once (``threads`` files at a time), and the bytes."""
    files = files_of(path)

    def read(f):
        n = 0
        with open(f, "rb", buffering=0) as fh:
            buf = bytearray(16 << 20)
            view = memoryview(buf)
            while True:
                got = fh.readinto(view)
                if not got:
                    return n
                n += got

    t = time.perf_counter()
    with ThreadPoolExecutor(threads) as pool:
        total = sum(pool.map(read, files))
    return time.perf_counter() - t, total


def dropped(path) -> float:
    """Drop the store's pages; the fraction still resident (checked with mincore)."""
    return drop(path).fraction


def disk_rows(run: Run, client, path, layout: str, *, compute: bool = True) -> None:
    for threads in (1, run.a.threads):
        still = dropped(path)
        seconds, nbytes = sequential_read(path, threads)
        run.add({"method": f"disk sequential read, {layout}, {threads} thread(s)", "part": "disk",
                 "seconds": seconds, "bytes": nbytes, "gb_s": nbytes / seconds / GB, "resident_before": still})
    if compute:
        still = dropped(path)
        row = compress_row(run, client, path, f"compute, from disk, {layout}", "disk")
        row["resident_before"] = still
        row["store_bytes"] = store_bytes(path)
        run.save()


def part_layouts(run: Run, client, raw) -> None:
    """float16 and zstd copies of the seed store's data (same generator and seed), one on disk at a time."""
    for dtype, compressor in (("float16", "none"), ("float32", "zstd")):
        need = run.result["store"]["bytes"] * (0.5 if dtype == "float16" else 1.0) * 1.1
        free = shutil.disk_usage(run.work).free
        if need > free:
            run.result["skipped"].append(f"layout {dtype} {compressor}: {need / GB:.0f} GB needed, "
                                         f"{free / GB:.0f} GB free")
            continue
        if not run.fits(f"layout {dtype} {compressor}", 60):
            return
        path = run.work / f"layout-{dtype}-{compressor}.zarr"
        t = time.perf_counter()
        write_lowrank(path, size=run.a.size, directions=run.a.directions, rank=200, noise=0.01, dtype=dtype,
                      compressor=compressor, overwrite=True, tile=run.a.tile)
        run.result.setdefault("layout_writes", {})[f"{dtype} {compressor}"] = time.perf_counter() - t
        settle()
        disk_rows(run, client, path, f"{dtype} {compressor}")
        shutil.rmtree(path)


# ---- several workers on one GPU ------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def shared_cluster(run: Run, workers: int, protocol: str, logs: Path):
    """A ``dask scheduler`` and ``workers`` worker processes that all use GPU 0 (or plain CPU workers)."""
    from distributed import Client

    port = _free_port()
    address = f"{protocol}://127.0.0.1:{port}"
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "0"}
    logs.mkdir(parents=True, exist_ok=True)
    procs = [subprocess.Popen([str(DASK), "scheduler", "--protocol", protocol, "--host", "127.0.0.1", "--port",
                               str(port), "--no-dashboard"], stdout=subprocess.DEVNULL,
                              stderr=open(logs / "scheduler.log", "w"), env=env, start_new_session=True)]
    kind = ["cuda", "worker"] if run.gpu else ["worker"]
    # One thread each: four workers of two threads would hold eight of the one-worker run's blocks at once
    # on one card (and those blocks are kept equal, so that the results can be compared bit for bit).
    threads = 1
    for i in range(workers):
        procs.append(subprocess.Popen([str(DASK), *kind, address, "--nthreads", str(threads), "--no-dashboard",
                                       "--memory-limit", run.a.worker_memory, "--name", f"shared-{i}"],
                                      stdout=subprocess.DEVNULL, stderr=open(logs / f"worker-{i}.log", "w"),
                                      env=env, start_new_session=True))
    client = Client(address, timeout="60s")
    client.wait_for_workers(workers, timeout=120)
    return client, procs


def stop(procs) -> None:
    for p in reversed(procs):
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)


def ucx_available(run: Run) -> bool:
    try:
        import distributed_ucxx  # noqa: F401  (installed: the ucx:// protocol is there)

        return True
    except ImportError:
        note = ("UCX: distributed-ucxx is not installed here (its CUDA 13 wheels, with libucx and rmm, are 53 MB: "
                "they do not fit the 64 MiB a call carries beside nvCOMP's); TCP only")
        if note not in run.result["notes"]:
            run.result["notes"].append(note)
        return False


def part_shared(run: Run, raw, reference, workers: int, protocol: str = "tcp") -> None:
    """``workers`` workers on GPU 0 with the one-worker run's blocks: equality, transfers per merge level."""
    import zarr

    from btfdist.runtime.transfers import clear_transfers, transfers_by_prefix

    if not reference.exists():
        run.result["skipped"].append(f"shared {workers} {protocol}: no one-worker reference")
        return
    ref = {name: zarr.open_group(str(reference), mode="r")[name][...] for name in ("U", "S", "V", "mean")}
    block_cols = run.result["compute_block_cols"]
    backend = {} if run.gpu else {"backend": "numpy"}
    logs = run.work / f"logs-{protocol}-{workers}"
    client, procs = shared_cluster(run, workers, protocol, logs)
    try:
        clear_transfers(client)
        row = compress_row(run, client, raw, f"compute, {workers} workers sharing GPU 0, {protocol}", "shared",
                           block_cols=block_cols, **backend)
        row["transfers"] = transfers_by_prefix(client, clear=True)
        out = zarr.open_group(str(run.work / "compute-out.zarr"), mode="r")
        row["bit_identical_to_one_worker"] = {name: bool(np.array_equal(out[name][...], ref[name])) for name in ref}
        row["max_abs_difference"] = {name: float(np.max(np.abs(out[name][...].astype(np.float64) - ref[name])))
                                     for name in ref}
        run.save()
        compress_row(run, client, raw, f"compute, {workers} workers sharing GPU 0, {protocol} (again)", "shared",
                     block_cols=block_cols, **backend)
    finally:
        client.close()
        stop(procs)
    tracebacks = [f.name for f in logs.glob("*.log") if "Traceback" in f.read_text(errors="replace")]
    if tracebacks:
        run.result["notes"].append(f"tracebacks in the logs of {workers} workers ({protocol}): {tracebacks}")


def part_localpca(run: Run, raw) -> None:
    if not run.fits("localpca", 90):
        return
    cache = run.work / "cupy-cache-fresh"
    command_row(run, raw, f"command, warm, LocalPCA C={run.a.clusters} c={run.a.cluster_k}", cache=cache,
                args=["--method", "localpca", "--clusters", str(run.a.clusters), "--cluster-k", str(run.a.cluster_k)])


# ---- tables ---------------------------------------------------------------------------------------------


def markdown(result) -> str:
    lines = [f"Device: {result['device']}.", ""]
    store = result.get("store")
    if store:
        lines += [f"Store {store['path']}: shape {store['shape']}, {store['bytes'] / GB:.2f} GB on disk "
                  f"(float32, uncompressed), written in {store['synth_s']:.1f} s.", ""]
    lines += ["| method | seconds | ABRDF RMSE | bytes | GB/s | device | notes |", "|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        if "error" in r:
            lines.append(f"| {r['method']} | failed | | | | {r['device']} | {r['error'][:200]} |")
            continue
        rmse = r.get("abrdf_rmse_checked", r.get("abrdf_rmse"))
        nbytes = r.get("bytes") or 0
        notes = []
        for key in ("pass1_s", "pass2_s", "finish_s", "outside_run_s"):
            if r.get(key) is not None:
                notes.append(f"{key.replace('_s', '')} {r[key]:.2f} s")
        if r.get("n_blocks"):
            notes.append(f"{r['n_blocks']} blocks")
        if isinstance(r.get("one_read"), dict):
            notes.append("one read" if r["one_read"]["kept"] else "two reads")
        if r.get("gpu_setup"):
            g = r["gpu_setup"]
            notes.append(f"warm-up {g.get('seconds', 0):.1f} s, {g.get('kernels_compiled')} kernels compiled")
        if r.get("peak_device_bytes"):
            notes.append(f"peak GPU pool {r['peak_device_bytes'] / GB:.1f} GB")
        if r.get("resident_before") is not None:
            notes.append(f"{r['resident_before']:.1%} cached before")
        if r.get("bit_identical_to_one_worker"):
            same = all(r["bit_identical_to_one_worker"].values())
            notes.append("bit-identical to one worker" if same else
                         "differs from one worker by " + ", ".join(f"{k} {v:.2g}" for k, v in
                                                                    r["max_abs_difference"].items()))
        gbs = nbytes / r["seconds"] / GB if nbytes and r.get("seconds") else float("nan")
        lines.append(f"| {r['method']} | {r['seconds']:.2f} | {'' if rmse is None else f'{rmse:.6g}'} | "
                     f"{nbytes / GB:.2f} GB | {gbs:.2f} | {r['device']} | {'; '.join(notes)} |")
    shared = [r for r in result["rows"] if r.get("transfers")]
    for r in shared:
        lines += ["", f"Transfers between workers in '{r['method']}' (by task prefix of the data moved):", "",
                  "| prefix | bytes | keys | seconds |", "|---|---|---|---|"]
        for prefix, t in r["transfers"].items():
            lines.append(f"| {prefix} | {t['bytes'] / 1e6:.1f} MB | {t['keys']} | {t['seconds']:.3f} |")
    profiled = [r for r in result["rows"] if r.get("stages")]
    for r in profiled:
        lines += ["", f"Stages of '{r['method']}' (seconds summed over the worker's task threads):", "",
                  "| stage | seconds | count |", "|---|---|---|"]
        for stages in r["stages"].values():
            for name, s in sorted(stages.items(), key=lambda kv: -kv[1]["seconds"]):
                lines.append(f"| {name} | {s['seconds']:.3f} | {s['count']} |")
    if result.get("model"):
        lines += ["", "Modelled from the stages measured above (jobs/bench_gpu_scaling.py; a model, not a run):", "",
                  "| GPUs | seconds | pass 1 | pass 2 | finish | read GB/s (all GPUs) | assumption |",
                  "|---|---|---|---|---|---|---|"]
        for m in result["model"]:
            lines.append(f"| {m['gpus']} | {m['seconds']:.2f} | {m['pass1_s']:.2f} | {m['pass2_s']:.2f} | "
                         f"{m['finish_s']:.2f} | {m['read_gb_s']:.1f} | {m['assumption']} |")
    if result.get("kernels_compiled"):
        names = result["kernels_compiled"]
        lines += ["", f"Kernels CuPy compiled in the first run ({len(names)}): " + ", ".join(f"`{n}`" for n in names)]
    for key in ("skipped", "notes"):
        if result.get(key):
            lines += ["", f"{key.capitalize()}:", ""] + [f"- {x}" for x in result[key]]
    return "\n".join(lines) + "\n"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--dry", action="store_true", help="CPU dry run: NumPy workers, small store")
    p.add_argument("--size", type=int, default=None, help="texels along y and x (default 512, dry 64)")
    p.add_argument("--directions", type=int, default=None, help="views = lights (default 95, dry 12)")
    p.add_argument("-k", type=int, default=None, help="components (default 120, dry 16)")
    p.add_argument("--threads", type=int, default=16, help="host threads of the peers and the disk reads")
    p.add_argument("--cpu-threads", type=int, default=1, help="dry run: threads per NumPy worker")
    p.add_argument("--block-cols", type=int, default=None,
                   help="texels per block for every run (default: planned from the workers; dry: 1024)")
    p.add_argument("--worker-memory", default="auto", help="memory limit of the shared-GPU workers")
    p.add_argument("--clusters", type=int, default=32)
    p.add_argument("--cluster-k", type=int, default=8)
    p.add_argument("--parts", default="command,compute,peers,ooc,pinned,disk,shared,localpca,layouts,model")
    p.add_argument("--deadline", type=float, default=480.0, help="seconds from the start for the whole call")
    p.add_argument("--workdir", default="/tmp/btfdist-gpu-command")
    a = p.parse_args()
    a.size = a.size or (64 if a.dry else 512)
    a.directions = a.directions or (12 if a.dry else 95)
    a.k = a.k or (16 if a.dry else 120)
    a.tile = None
    if a.dry and a.block_cols is None:
        # several blocks, so that the merges and the transfers between workers happen
        a.block_cols, a.tile = 1024, (16, a.size)
    parts = set(a.parts.split(","))
    run = Run(a)

    raw = run.work / f"lowrank-{a.size}-{a.directions}.zarr"
    t = time.perf_counter()
    write_lowrank(raw, size=a.size, directions=a.directions, rank=200, noise=0.01, overwrite=True, tile=a.tile)
    synth_s = time.perf_counter() - t
    settle()
    from btfdist.io.chunks import ChunkStore

    run.result["store"] = {"path": raw.name, "bytes": store_bytes(raw), "shape": list(ChunkStore.open(raw).shape),
                           "synth_s": synth_s, "resident": residency(raw).fraction}
    run.save()
    state = {"client": None}

    def client():
        if state["client"] is None:
            state["client"], start_s = make_client(run)
            run.result.setdefault("cluster_start_s", start_s)
        return state["client"]

    def close():
        if state["client"] is not None:
            state["client"].close()
            state["client"].cluster.close()
            state["client"] = None

    reference = run.work / "reference.zarr"
    # In priority order (the required rows first); each step runs while the deadline allows it.
    steps = [
        ("command", 60, lambda: part_command(run, raw)),
        ("compute", 60, lambda: part_compute(run, client(), raw)),
        ("peers", 30, lambda: part_peers(run, raw)),
        ("disk", 40, lambda: disk_rows(run, client(), raw, "float32 none")),
        ("ooc", 25, lambda: part_ooc(run, client(), raw)),
        ("pinned", 10, lambda: run.gpu and part_pinned(run)),
        ("command", 60, lambda: part_command_variants(run, raw)),
        ("compute", 30, lambda: part_compute_extras(run, client(), raw)),
        ("shared", 45, lambda: (close(), part_shared(run, raw, reference, 2))),
        ("shared", 45, lambda: part_shared(run, raw, reference, 4)),
        ("shared", 45, lambda: ucx_available(run) and part_shared(run, raw, reference, 2, "ucx")),
        ("localpca", 90, lambda: part_localpca(run, raw)),
        ("layouts", 90, lambda: (shutil.rmtree(reference, ignore_errors=True), part_layouts(run, client(), raw))),
    ]
    try:
        for part, need, step in steps:
            if part in parts and run.fits(part, need):
                try:
                    step()
                except Exception as exc:  # one part's failure is recorded; the others still run
                    import traceback

                    traceback.print_exc()
                    run.result["notes"].append(f"{part} failed: {type(exc).__name__}: {exc}"[:800])
                    run.save()
    finally:
        close()
    if "model" in parts:
        run.result["model"] = model_rows(run.result)
    run.save()
    print(markdown(run.result))


if __name__ == "__main__":
    main()
