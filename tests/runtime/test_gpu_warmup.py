"""The GPU warm-up (issue 22): every GPU function of the block tasks is run once on tiny arrays before pass
1, several at a time, so CuPy compiles each kernel once, in parallel, into its cache. On this machine the
same pieces run with NumPy: they must cover every function of btfdist.linalg (and the chunk reader) that the
block tasks call, or a kernel would still be compiled inside a task."""

import sys
import threading

import dask
import numpy as np
import pytest

from btfdist.graph import build_fit, build_projection, build_reads, plan_blocks
from btfdist.io.chunks import ChunkStore
from btfdist.io.reader import as_cube
from btfdist.io.stores import open_btf, write_btf
from btfdist.linalg import leading_basis
from btfdist.runtime.gpu import prepare_here, prepare_workers, warm_up, warm_up_pieces
from _helpers import low_rank_btf

ROOT = "btfdist/"
WATCHED = ("btfdist/linalg/", "btfdist/io/chunks.py")


class _Calls:
    """The btfdist.linalg and chunk-reader functions called, in every thread, while active."""

    def __init__(self):
        self.seen = set()

    def __call__(self, frame, event, arg):
        if event == "call":
            code = frame.f_code
            if any(w in code.co_filename for w in WATCHED):
                self.seen.add((code.co_filename.split(ROOT, 1)[-1], code.co_name))

    def __enter__(self):
        threading.setprofile(self)
        sys.setprofile(self)
        return self

    def __exit__(self, *exc):
        sys.setprofile(None)
        threading.setprofile(None)


#: Host-side helpers the block tasks call on plain numbers, not arrays (no kernel): the sum of error terms and
#: the BLAS thread limit of a task (threadpoolctl on the host's libraries).
HOST_ONLY = {("linalg/metrics.py", "__add__"), ("linalg/threads.py", "limit_blas")}


def _task_calls(tmp_path, **fit_options):
    """What pass 1 and pass 2's block tasks call, run by dask's synchronous scheduler on a small store (the
    graphs are built outside the trace: only the tasks' calls count)."""
    _, ds = low_rank_btf(np.random.default_rng(3))
    path = write_btf(ds, tmp_path / "raw.zarr", tile=(4, 20))
    store = ChunkStore.open(path)
    cube, _ = as_cube(open_btf(path))
    blocks = plan_blocks(cube.chunks[1], cube.chunks[2], 160)
    with dask.config.set(scheduler="sync"):
        reads = build_reads(cube, blocks, store=store)
        fit = build_fit(cube, blocks, (4, 5, 3), k=4, store=store, **fit_options)
        with _Calls() as calls:
            kept = {i: d.compute() for i, d in reads.items()}
            root = dask.compute(fit)[0]
        root = root[0] if isinstance(root, tuple) else root
        basis = leading_basis(root, 4)
        twice = build_projection(cube, blocks, root.mean, basis, store=store, residuals=True)
        once = build_projection(cube, blocks, root.mean, basis, store=store, kept=kept)
        with _Calls() as more:
            dask.compute(*twice)
            dask.compute(*once)
    return (calls.seen | more.seen) - HOST_ONLY


@pytest.mark.parametrize("fit_options", [
    dict(),                                   # the defaults: EM-PCA, every iteration
    dict(tol=1e-3, iters=15),                 # the stopping rule
    dict(solver="randomized"),
    dict(coordinates=True),                   # V in one pass
], ids=["default", "stopping-rule", "randomized", "one-pass"])
def test_warm_up_calls_every_function_the_block_tasks_call(tmp_path, fit_options, monkeypatch):
    import btfdist.io.chunks

    tasks = _task_calls(tmp_path, **fit_options)
    monkeypatch.setattr(btfdist.io.chunks, "_POOLS", {})   # reader threads started under the trace
    with _Calls() as calls:
        report = warm_up(np, ("float32",), threads=4)
    assert report["errors"] == {}
    missing = sorted(tasks - calls.seen)
    assert not missing, f"the block tasks call functions the warm-up never runs: {missing}"


def test_warm_up_report(tmp_path):
    report = warm_up(np, ("float32", "float64"), threads=3)
    pieces = warm_up_pieces(np, "float32", tmp_path)
    assert set(report["pieces"]) == {f"{name} ({d})" for name in pieces for d in ("float32", "float64")}
    assert report["errors"] == {} and report["seconds"] > 0
    assert report["kernels_compiled"] == 0        # NumPy compiles nothing (no CuPy cache is written)


def test_a_failing_piece_is_reported_not_raised(monkeypatch):
    import btfdist.runtime.gpu as gpu

    def broken(xp, dtype="float32", folder=None):
        return {"fails": lambda: 1 / 0, "works": lambda: None}

    monkeypatch.setattr(gpu, "warm_up_pieces", broken)
    report = warm_up(np, ("float32",))
    assert report["errors"] == {"fails (float32)": "ZeroDivisionError: division by zero"}
    assert set(report["pieces"]) == {"fails (float32)", "works (float32)"}


def test_workers_without_a_gpu_answer_none():
    from distributed import Client, LocalCluster

    assert prepare_here() is None or prepare_here()["memory_limit"] is None
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        answers = prepare_workers(client, memory_limit="1GiB")
    assert len(answers) == 1
    if not _has_gpu():
        assert list(answers.values()) == [None]


def _has_gpu() -> bool:
    try:
        import cupy

        return cupy.cuda.runtime.getDeviceCount() > 0
    except Exception:
        return False


@pytest.mark.gpu
def test_gpu_warm_up_fills_the_kernel_cache(tmp_path, monkeypatch):
    """In a fresh process with an empty cache folder: the warm-up compiles kernels, and a second warm-up in
    another fresh process finds them all (compiles nothing)."""
    import json
    import subprocess

    env = {**__import__("os").environ, "CUPY_CACHE_DIR": str(tmp_path / "cache")}
    code = ("import json; from btfdist.runtime.gpu import warm_up; r = warm_up(); "
            "print(json.dumps({k: r[k] for k in ('kernels_compiled', 'errors', 'seconds')}))")
    first = json.loads(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                                      check=True).stdout.splitlines()[-1])
    second = json.loads(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                                       check=True).stdout.splitlines()[-1])
    assert first["errors"] == {} and first["kernels_compiled"] > 0
    assert second["kernels_compiled"] == 0 and second["errors"] == {}
