"""Make a Dask client: a LocalCluster of NumPy workers (default), a LocalCUDACluster with one worker per
GPU, or a connection to a running scheduler (by address or scheduler file)."""

from __future__ import annotations

import os
from pathlib import Path

from distributed import Client, LocalCluster


GPU_THREADS_PER_WORKER = 2


class ClusterError(ConnectionError):
    """No cluster could be made or reached (a ConnectionError, so callers treat it as bad input)."""


def make_client(*, workers: int | None = None, threads_per_worker: int | None = None,
                memory_limit="auto", scheduler: str | None = None, scheduler_file: str | None = None,
                gpu: bool = False, timeout: float = 10, dashboard: bool = True) -> Client:
    """Start or connect to a cluster and return a client.

    Parameters
    ----------
    workers, threads_per_worker, memory_limit
        Sizing of a LocalCluster (ignored when connecting). ``workers=None`` lets Dask size it to the machine.
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:8786``).
    scheduler_file : str, optional
        Scheduler file written by ``dask scheduler --scheduler-file``.
    gpu : bool
        Start a ``dask_cuda.LocalCUDACluster`` (one worker per visible GPU).
    timeout : float
        Seconds to wait for a scheduler: a dead address fails fast instead of hanging.
    dashboard : bool
        Serve the dashboard of a local cluster (on a free port).
    """
    if scheduler and scheduler_file:
        raise ValueError("give --scheduler or --scheduler-file, not both")
    if scheduler or scheduler_file:
        if scheduler_file:
            scheduler_file = str(Path(scheduler_file).expanduser())
        if scheduler_file and not Path(scheduler_file).is_file():
            raise ClusterError(f"scheduler file {scheduler_file} does not exist")
        target = scheduler or None
        try:
            return Client(target, scheduler_file=scheduler_file, timeout=f"{timeout}s")
        except (OSError, TimeoutError) as exc:
            where = scheduler or f"the address in {scheduler_file}"
            raise ClusterError(f"no Dask scheduler answered at {where} within {timeout:g} s ({type(exc).__name__})") from None
    address = ":0" if dashboard else None
    if gpu:
        try:
            from dask_cuda import LocalCUDACluster
        except ImportError:
            raise ClusterError("--gpu needs dask-cuda and CuPy: pip install 'btfdist[gpu]'") from None
        # Two threads per GPU worker: one block's chunks are read while another's products run (measured on
        # an H200, 28.4 GB store: 4.5 s against 5.4 s with one thread; benchmarks/results/gpu-e2e.md).
        cluster = LocalCUDACluster(memory_limit=memory_limit, dashboard_address=address,
                                   threads_per_worker=threads_per_worker or GPU_THREADS_PER_WORKER)
    else:
        kwargs = {}
        if workers is not None:
            kwargs["n_workers"] = workers
        if threads_per_worker is not None:
            kwargs["threads_per_worker"] = threads_per_worker
        elif workers is not None:
            kwargs["threads_per_worker"] = max(1, (os.cpu_count() or 1) // workers)
        cluster = LocalCluster(memory_limit=memory_limit, dashboard_address=address, processes=True, **kwargs)
    return Client(cluster)


def client_from_options(options: dict) -> Client:
    """:func:`make_client` from a resolved ``cluster`` config section (keys as in btfdist.yaml)."""
    return make_client(workers=options["workers"], threads_per_worker=options["threads-per-worker"],
                       memory_limit=options["memory-limit"], scheduler=options["scheduler"],
                       scheduler_file=options["scheduler-file"], gpu=options["gpu"], timeout=options["timeout"])


def worker_memory(client: Client) -> tuple[int | None, int | None]:
    """(smallest host memory limit of a worker, smallest total GPU memory of a worker or None) in bytes.

    GPU memory is asked of the workers themselves (CuPy on each), so it is None on NumPy-only workers.
    """
    info = client.scheduler_info(n_workers=-1)["workers"]
    if not info:
        raise ClusterError("the cluster has no workers")
    host = min((w.get("memory_limit") or 0) for w in info.values()) or None
    gpus = [g for g in client.run(_gpu_memory).values() if g]
    return host, (min(gpus) if gpus else None)


def _gpu_memory():
    """Total memory of this worker's GPU, or None if the worker has no CuPy or no GPU."""
    try:
        import cupy

        return int(cupy.cuda.runtime.memGetInfo()[1]) if cupy.cuda.runtime.getDeviceCount() else None
    except Exception:  # no cupy, no driver: a CPU worker
        return None


def worker_threads(client: Client) -> int:
    """Largest number of threads of a worker (tasks a worker runs at once)."""
    info = client.scheduler_info(n_workers=-1)["workers"]
    return max((w.get("nthreads") or 1) for w in info.values()) if info else 1


def dashboard_link(client: Client) -> str | None:
    """The dashboard URL, if the scheduler serves one."""
    try:
        return client.dashboard_link
    except Exception:  # no bokeh or no dashboard: not an error for the job
        return None
