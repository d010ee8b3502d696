"""GPU workers made ready before the first block: CuPy's kernels compiled, the CUDA context and library
handles created, the memory pool capped (:func:`prepare_workers`).

On a fresh machine CuPy compiles every elementwise and reduction kernel at its first use (NVRTC, a few tenths
of a second each; the compiled kernels go into CuPy's kernel cache, ``~/.cupy/kernel_cache`` or
``$CUPY_CACHE_DIR``, where every later process finds them), and a worker's first CUDA call creates its
context and the cuBLAS, cuSOLVER and cuRAND handles. A first ``btfdist compress --gpu`` spent most of its pass
1 there (35.6 s against 6.5 s warm on an H200). The block tasks' own kernels are few and fixed: the products
and factorizations are cuBLAS/cuSOLVER calls (precompiled), the rest (centring, dtype casts, column norms,
the finiteness scan, the reader's scatter) are CuPy's built-in elementwise and reduction kernels. So
:func:`warm_up` runs each GPU function of the block tasks once on tiny arrays of the run's dtype, several at
a time in threads (NVRTC compiles without holding the GIL), which fills CuPy's cache with exactly the kernels
the tasks will ask for; a task then loads them (milliseconds) instead of compiling them one after another.

Once per machine at install, ``python -m btfdist.runtime.gpu`` does the same in the current process and
prints what it compiled; every later run finds the kernels in the cache. Each run also does it on every GPU
worker before pass 1 (``cluster.gpu-warmup``, on by default), which on a warm cache takes milliseconds.
"""

from __future__ import annotations

import asyncio
import functools
import os
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..linalg import block_eigenspace, merge_all, project_and_measure, r_factor, stack_r
from ..linalg._validation import first_non_finite
from ..linalg.empca import column_sums_of_squares, peak_magnitude, sum_of_squares
from ..linalg.project import one_pass_projections

__all__ = ["cache_dir", "prepare_here", "prepare_workers", "warm_up", "warm_up_pieces"]

#: Threads that compile at once (NVRTC is CPU-bound; more than the pieces gain nothing).
WARMUP_THREADS = 8

_LOCK = threading.Lock()
_DONE: dict = {}


def cache_dir() -> Path:
    """CuPy's kernel cache folder (``$CUPY_CACHE_DIR``, default ``~/.cupy/kernel_cache``).

    Returns
    -------
    pathlib.Path
    """
    return Path(os.environ.get("CUPY_CACHE_DIR") or Path("~/.cupy/kernel_cache").expanduser())


def _cached_kernels() -> int:
    folder = cache_dir()
    try:
        return sum(1 for f in folder.iterdir() if f.suffix != ".cu")
    except OSError:
        return 0


def _tiny_store(folder: Path, dtype: str, compressor: str, tag: str = ""):
    """A (2, 3, 2, 8, 8) raw store of whole-direction 4 x 4 chunks, as btfdist writes them."""
    import zarr

    path = folder / f"tiny-{dtype}-{compressor}{tag}.zarr"
    compressors = None if compressor == "none" else [zarr.codecs.ZstdCodec(level=1)]
    array = zarr.create_array(str(path), name="btf", shape=(2, 3, 2, 8, 8), chunks=(2, 3, 2, 4, 4), dtype=dtype,
                              compressors=compressors, zarr_format=3)
    array[...] = np.random.default_rng(0).uniform(0.5, 1.5, array.shape).astype(dtype)
    return path


def warm_up_pieces(xp, dtype="float32", folder: Path | None = None) -> dict:
    """The GPU functions of the block tasks, each a callable running it once on tiny arrays of ``dtype``.

    One per thing a task does on its device: pass 1's block eigenspace (EM-PCA; with the stopping rule; the
    randomized and exact solvers; V in one pass and its column norms), the finiteness scan (clean and with a
    NaN, whose report uses other kernels), pass 2's projection with its error terms and R factors, the
    merges, and the chunk reader (float32 and float16 chunks, uncompressed and zstd; ``folder`` holds the
    tiny stores, None leaves the reader out).

    Parameters
    ----------
    xp : module
        ``cupy`` (or ``numpy``, to run the same code on the host).
    dtype : str, default "float32"
        The run's compute dtype.
    folder : pathlib.Path, optional
        A scratch folder for the reader's tiny stores.

    Returns
    -------
    dict of str to callable
    """
    dtype = np.dtype(dtype)
    m, s, k, p = 24, 64, 3, 2
    rng = np.random.default_rng(0)
    host = (rng.standard_normal((m, s)) + 2.0).astype(dtype)

    def block():
        return xp.asarray(host.copy())

    def em(**kw):
        return lambda: block_eigenspace(block(), k, 3, 0, 0, oversample=p, check_finite=False, overwrite_block=True,
                                        **kw)

    def one_pass():
        matrix = block()
        data_sq, peak = float(sum_of_squares(matrix)), float(xp.max(xp.abs(matrix)))
        space, coords = block_eigenspace(matrix, k, 3, 0, 0, oversample=p, coordinates=True, check_finite=False)
        column_sq = column_sums_of_squares(matrix - space.mean.astype(dtype)[:, None])
        one_pass_projections([(space, coords, column_sq, data_sq, peak)], space.mean, space.U[:, :k])

    def finite():   # the block task's checks before EM-PCA: the scan and the peak (its max and min kernels)
        first_non_finite(block())
        peak_magnitude(block())
        bad = block()
        bad[1, 2] = float("nan")
        first_non_finite(bad)

    def projection():
        space = block_eigenspace(block(), k, 3, 0, 0, oversample=p, check_finite=False)
        W, _, _ = project_and_measure(block(), space.mean, space.U[:, :k], return_residuals=True)
        stack_r([r_factor(W), r_factor(W)])

    def merges():
        a = block_eigenspace(block(), k, 3, 0, 0, oversample=p, check_finite=False)
        b = block_eigenspace(block()[:, ::-1].copy(), k, 3, 0, 1, oversample=p, check_finite=False)
        merge_all([a, b], 2 * k)

    pieces = {
        "EM-PCA": em(),
        "EM-PCA, stopping rule": em(tol=1e-3),
        "randomized": em(solver="randomized"),
        "exact, wide": em(solver="exact"),
        # fewer columns than k + p: the block's whole column space, by an SVD of the tall block
        "exact, tall": lambda: block_eigenspace(block()[:, :4].copy(), k, 3, 0, 0, oversample=p, check_finite=False),
        "V in one pass": one_pass,
        "finiteness scan": finite,
        "projection": projection,
        "merge": merges,
    }
    if folder is not None:
        from ..io.chunks import ChunkStore

        def reader(on_disk, compressor):
            def read():
                store = ChunkStore.open(_tiny_store(folder, on_disk, compressor, f"-for-{dtype.name}"))
                matrix = store.read_block(slice(0, 8), slice(0, 4), device=xp is not np)
                return matrix.astype(dtype, copy=False)
            return read

        for on_disk in ("float32", "float16"):
            for compressor in ("none", "zstd"):
                pieces[f"reader, {on_disk} {compressor}"] = reader(on_disk, compressor)
    return pieces


def warm_up(xp=None, dtypes=("float32",), threads: int = WARMUP_THREADS) -> dict:
    """Run :func:`warm_up_pieces` for every dtype, ``threads`` at a time; what was compiled and how long it took.

    Parameters
    ----------
    xp : module, optional
        Default ``cupy``.
    dtypes : sequence of str, default ("float32",)
        Compute dtypes to compile for.
    threads : int, default :data:`WARMUP_THREADS`
        Pieces run at once.

    Returns
    -------
    dict
        ``seconds`` (wall), ``kernels_compiled`` (files CuPy's cache gained), ``cache_dir``, ``pieces``
        (seconds each) and ``errors`` (a piece that failed, by name: a warm-up never fails the run; the task
        meets the same error and reports it properly).
    """
    if xp is None:
        import cupy as xp
    before = _cached_kernels()
    start = time.perf_counter()
    times, errors = {}, {}
    with tempfile.TemporaryDirectory(prefix="btfdist-warmup-") as tmp:
        pieces = {}
        for dtype in dtypes:
            pieces.update({f"{name} ({dtype})": fn for name, fn in warm_up_pieces(xp, dtype, Path(tmp)).items()})

        def timed(item):
            name, fn = item
            t = time.perf_counter()
            try:
                fn()
                if xp is not np:
                    xp.cuda.get_current_stream().synchronize()
            except Exception as exc:  # reported, not raised: see Returns
                errors[name] = f"{type(exc).__name__}: {exc}"
            times[name] = time.perf_counter() - t

        with ThreadPoolExecutor(max(1, int(threads)), thread_name_prefix="btfdist-warmup") as pool:
            list(pool.map(timed, pieces.items()))
    return {"seconds": time.perf_counter() - start, "kernels_compiled": _cached_kernels() - before,
            "cache_dir": str(cache_dir()), "pieces": times, "errors": errors}


def prepare_here(warmup: bool = True, memory_limit=None, dtypes=("float32",)) -> dict | None:
    """Make this process's GPU ready: cap CuPy's pool at ``memory_limit``, warm up once (:func:`warm_up`).

    Parameters
    ----------
    warmup : bool, default True
        Compile the kernels and create the handles (once per process; later calls return the first report).
    memory_limit : str or int, optional
        A size (``"8GiB"``, bytes): CuPy's default pool allocates nothing past it, and block planning sees it
        as the GPU's memory.
    dtypes : sequence of str, default ("float32",)
        Compute dtypes to warm up for.

    Returns
    -------
    dict or None
        None where there is no CuPy or no GPU; else ``memory_limit`` (bytes or None) and, with ``warmup``, the
        warm-up's report (``warmed_before: True`` when an earlier call did it).
    """
    try:
        import cupy

        if not cupy.cuda.runtime.getDeviceCount():
            return None
    except Exception:  # no cupy, no driver, no device: nothing to prepare
        return None
    from dask.utils import parse_bytes

    with _LOCK:
        limit = None
        if memory_limit not in (None, "auto"):
            limit = int(parse_bytes(memory_limit))
            pool = cupy.get_default_memory_pool()
            if pool.get_limit() != limit:
                pool.free_all_blocks()   # cached buffers beyond the new cap would count against it
                pool.set_limit(size=limit)
        out = {"memory_limit": limit}
        if warmup:
            todo = tuple(d for d in dtypes if d not in _DONE)
            if todo:
                report = warm_up(cupy, todo)
                _DONE.update({d: report for d in todo})
                out["warmup"] = report
            else:
                out["warmup"] = {**_DONE[dtypes[0]], "warmed_before": True}
        return out


async def _prepare_worker(warmup, memory_limit, dtypes, dask_worker=None):
    """``client.run`` target: :func:`prepare_here` in a thread, so the worker's event loop keeps answering."""
    loop = asyncio.get_running_loop()
    return await loop.run_in_executor(None, functools.partial(prepare_here, warmup, memory_limit, dtypes))


def prepare_workers(client, *, warmup: bool = True, memory_limit=None, dtypes=("float32",)) -> dict:
    """:func:`prepare_here` on every worker of ``client`` at once; returns each worker's answer.

    Parameters
    ----------
    client : distributed.Client
    warmup : bool, default True
        As in :func:`prepare_here`.
    memory_limit : str or int, optional
        As in :func:`prepare_here`.
    dtypes : sequence of str, default ("float32",)
        As in :func:`prepare_here`.

    Returns
    -------
    dict
        Worker address to its answer (None for a worker without a GPU). A worker paused on memory runs
        nothing, ``client.run`` included: it is not asked (the run's memory check reports it).
    """
    info = client.scheduler_info(n_workers=-1)["workers"]
    ready = [addr for addr, w in info.items() if w.get("status", "running") == "running"]
    if not ready:
        return {}
    return client.run(_prepare_worker, warmup, memory_limit, tuple(dtypes), workers=ready)


def _main() -> None:   # python -m btfdist.runtime.gpu: compile once, at install
    import json

    report = prepare_here(True)
    if report is None:
        raise SystemExit("error: no CuPy or no CUDA GPU in this process: nothing to compile")
    print(json.dumps(report["warmup"], indent=2))


if __name__ == "__main__":
    _main()
