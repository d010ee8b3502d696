"""BLAS threads: every task runs with its share of the cores, asked of threadpoolctl from inside the task.

The limit is process-wide (OpenBLAS keeps one pool per process), so concurrent callers are counted: the
tests start real threads, a real in-process client and real worker processes.
"""

from __future__ import annotations

import importlib
import threading

import numpy as np
import pytest
from distributed import Client, LocalCluster

import btfdist
from btfdist import profiling
from btfdist.linalg import threads as blas
from btfdist.runtime.resources import blas_share

CORES = blas.available_cores()


def test_limit_is_in_force_for_concurrent_callers_and_restored_after_the_last():
    before = blas.blas_threads()
    inside, release = [], threading.Event()
    started = threading.Barrier(3)

    def task():
        with blas.limit_blas(1):
            started.wait(timeout=30)
            release.wait(timeout=30)       # both are inside at once
            inside.append(blas.blas_threads())

    workers = [threading.Thread(target=task) for _ in range(2)]
    for w in workers:
        w.start()
    started.wait(timeout=30)
    assert blas.blas_threads() == 1         # the main thread sees the process-wide pool limited too
    release.set()
    for w in workers:
        w.join(timeout=30)
    assert inside == [1, 1]
    assert blas.blas_threads() == before    # the last one out restored it


def test_nested_and_smaller_requests_keep_the_smallest_until_it_leaves():
    before = blas.blas_threads()
    with blas.limit_blas(2):
        assert blas.blas_threads() == 2
        with blas.limit_blas(1):
            assert blas.blas_threads() == 1
        assert blas.blas_threads() == 2
    assert blas.blas_threads() == before
    with blas.limit_blas(None):
        assert blas.blas_threads() == before


def test_share_of_each_host():
    laptop = {"tcp://h:1": {"nthreads": 1}, "tcp://h:2": {"nthreads": 1}}
    assert blas_share(laptop, {a: (None, 2, "h", i) for i, a in enumerate(laptop)}) == 1
    one = {"tcp://h:1": {"nthreads": 3}}
    assert blas_share(one, {"tcp://h:1": (None, 16, "h", 1)}) == 5
    # two hosts: the busier one decides
    two = {"tcp://a:1": {"nthreads": 2}, "tcp://b:1": {"nthreads": 8}}
    assert blas_share(two, {"tcp://a:1": (None, 8, "a", 1), "tcp://b:1": (None, 8, "b", 1)}) == 1


def test_block_pca_limits_its_blas_inside_and_records_it(monkeypatch):
    module = importlib.import_module("btfdist.linalg.block_pca")   # the package re-exports the function

    seen = []
    original = module.block_eigenspace

    def probe(*args, **kwargs):
        seen.append(blas.blas_threads())
        return original(*args, **kwargs)

    monkeypatch.setattr(module, "block_eigenspace", probe)
    M = np.random.default_rng(0).standard_normal((60, 200))
    before = blas.blas_threads()
    result = btfdist.block_pca(M, 4, n_blocks=2, blas_threads=1)
    assert seen == [1, 1] and result.options["blas_threads"] == 1
    assert blas.blas_threads() == before
    seen.clear()
    result = btfdist.block_pca(M, 4, n_blocks=2)   # default: its share, the cores from the main thread
    assert seen == [min(before, CORES)] * 2 and result.options["blas_threads"] == min(before, CORES)


def test_block_pca_in_threads_of_a_worker_takes_the_cores_over_the_threads():
    """block_pca called from the tasks of an in-process worker with 2 threads (a user's own map over
    blocks): each call's share is cores // 2, and the BLAS pool inside is that."""
    def fit(seed):
        import btfdist as b
        from btfdist.linalg.threads import blas_threads

        M = np.random.default_rng(seed).standard_normal((50, 120))
        r = b.block_pca(M, 3, n_blocks=2)
        return r.options["blas_threads"], blas_threads()

    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        shares = client.gather(client.map(fit, range(4)))
    assert {s for s, _ in shares} == {blas.share(CORES, 2)}
    assert blas.blas_threads() == min(blas.blas_threads(), CORES)


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    from btfdist.synth.materials import write_synthetic

    path = tmp_path_factory.mktemp("blas") / "raw.zarr"
    write_synthetic(str(path), "brick", 16, "ubo2003", 0, noise=0.01, tile=(8, 8))   # 4 chunks: blocks, merges
    return str(path)


def _compress_on(client, raw):
    client.run(profiling.enable)
    client.run(profiling.snapshot, True)
    try:
        ds = btfdist.compress(raw, k=6, block_cols=64, client=client)
        snaps = client.run(profiling.snapshot, True)
    finally:
        client.run(profiling.enable, False)
    seen = {name: stats["blas_threads"] for snap in snaps.values() for name, stats in snap.items()
            if "blas_threads" in stats}
    return ds, seen


def test_in_process_client_tasks_run_one_blas_thread_each(raw, monkeypatch):
    """The notebook case: Client(processes=False) runs 2 tasks at once in this process; each task's BLAS
    is its share (cores // 2), seen from inside the block tasks, merges and projections."""
    import btfdist.graph.compress as graph

    inside = []
    original = graph.block_eigenspace

    def probe(*args, **kwargs):   # the workers are threads of this process: the patch reaches the task
        inside.append(blas.blas_threads())
        return original(*args, **kwargs)

    monkeypatch.setattr(graph, "block_eigenspace", probe)
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        ds, seen = _compress_on(client, raw)
    want = blas.share(CORES, 2)
    assert ds.attrs["parameters"]["blas_threads"] == want
    assert inside and set(inside) == {want}
    assert seen["task"] == want and seen["merge"] == want


def test_worker_processes_get_their_host_share(raw):
    """Two single-thread worker processes share the cores; one alone gets them all (the nanny starts workers
    with OPENBLAS_NUM_THREADS=1: the share is set inside the task, up or down)."""
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        ds, seen = _compress_on(client, raw)
    assert ds.attrs["parameters"]["blas_threads"] == blas.share(CORES, 2) == seen["task"]
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        ds, seen = _compress_on(client, raw)
    assert ds.attrs["parameters"]["blas_threads"] == CORES == seen["task"]
