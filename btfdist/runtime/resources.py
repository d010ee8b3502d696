"""What a run needs to know of the workers: memory limits, threads, GPU memory, and whether a block fits
(:func:`worker_resources`, :class:`WorkerResources`)."""

from __future__ import annotations
import math
import os
import socket
import time
from dataclasses import dataclass, field
from distributed import Client
from ..errors import ClusterError, WorkerMemoryError


def _gpu_memory():
    """``(bytes, device id)`` of this worker's GPU, or None if the worker has no CuPy or no GPU.

    The bytes are the device's total memory, or the limit set on CuPy's default memory pool when that is
    smaller (``cluster.gpu-memory-limit``, :class:`btfdist.runtime.gpu.GPUWorkerSetup`); the id is the
    device's PCI bus id, so that workers sharing one card are found and share its memory.
    """
    try:
        import cupy

        if not cupy.cuda.runtime.getDeviceCount():
            return None
        total = int(cupy.cuda.runtime.memGetInfo()[1])
        limit = int(cupy.get_default_memory_pool().get_limit())
        device = cupy.cuda.Device()
        try:
            ident = str(device.pci_bus_id)
        except Exception:  # an old driver without the attribute: the ordinal is the best we have
            ident = f"device {device.id}"
        return (min(total, limit) if limit else total), ident
    except Exception:  # no cupy, no driver: a CPU worker
        return None


def gpu_shares(found: dict) -> dict:
    """Each worker's share of its GPU's memory: workers that report the same device split it evenly.

    Parameters
    ----------
    found : dict
        Worker address to ``(bytes, device id)`` or None, as :func:`_gpu_memory` answers ``client.run``.

    Returns
    -------
    dict
        Worker address to bytes (workers without a GPU left out).

    Examples
    --------
    Two workers on one 80 GB card and one on another:

    >>> gpu_shares({"a": (80e9, "0000:01"), "b": (80e9, "0000:01"), "c": (80e9, "0000:02"), "d": None})
    {'a': 40000000000.0, 'b': 40000000000.0, 'c': 80000000000.0}
    """
    counts: dict = {}
    for value in found.values():
        if value:
            counts[value[1]] = counts.get(value[1], 0) + 1
    return {addr: value[0] / counts[value[1]] for addr, value in found.items() if value}
def _worker_facts():
    """(GPU memory or None, cores this worker process may use, host name, process id): what a run asks of
    each worker."""
    from ..linalg.threads import available_cores

    return _gpu_memory(), available_cores(), socket.gethostname(), os.getpid()


def blas_share(info: dict, facts: dict, tasks: int | None = None) -> int:
    """BLAS threads per task: the smallest, over hosts, of the host's cores over the tasks it runs at once
    (its worker threads, or ``tasks`` where a pass has fewer).

    Parameters
    ----------
    info : dict
        The scheduler's worker info (``client.scheduler_info()["workers"]``), by address.
    facts : dict
        ``(gpu_memory, cores, host, pid)`` of each worker, by address (workers missing here count as on a
        host of their own with one core per thread).
    tasks : int, optional
        Tasks of the pass (its blocks): a host never runs more at once.

    Returns
    -------
    int
        At least 1.

    Examples
    --------
    Two single-threaded workers of a 2-core laptop, and one worker of 2 threads:

    >>> two = {"tcp://a:1": {"nthreads": 1}, "tcp://a:2": {"nthreads": 1}}
    >>> blas_share(two, {"tcp://a:1": (None, 2, "a", 7), "tcp://a:2": (None, 2, "a", 7)})
    1
    >>> blas_share({"tcp://a:1": {"nthreads": 1}}, {"tcp://a:1": (None, 2, "a", 7)})
    2

    One block on the first: it has both cores.

    >>> blas_share(two, {"tcp://a:1": (None, 2, "a", 7), "tcp://a:2": (None, 2, "a", 8)}, tasks=1)
    2
    """
    from ..linalg.threads import share

    hosts: dict[str, list] = {}
    for addr, w in info.items():
        fact = facts.get(addr)
        host = fact[2] if fact else addr
        cores = fact[1] if fact else (w.get("nthreads") or 1)
        entry = hosts.setdefault(host, [0, 0])
        entry[0] += w.get("nthreads") or 1
        entry[1] = max(entry[1], cores)
    limit = tasks if tasks else None
    return min(share(cores, min(threads, limit or threads)) for threads, cores in hosts.values()) if hosts else 1


def pause_fraction() -> float:
    """Share of its memory limit at which distributed stops a worker from running tasks.

    The ``pause`` threshold, else the nanny's ``terminate`` threshold, else the whole limit (this process's
    Dask config; a LocalCluster's workers share it).

    Returns
    -------
    float
        A fraction in (0, 1], e.g. 0.8 with distributed's defaults.
    """
    import dask

    for key in ("distributed.worker.memory.pause", "distributed.worker.memory.terminate"):
        value = dask.config.get(key, False)
        if value:
            return float(value)
    return 1.0


def keep_fraction() -> float:
    """Share of a host worker's memory limit that kept blocks and working copies may fill (one read).

    distributed's ``target`` threshold, where a worker starts moving its data to disk, else ``spill``, else
    :func:`pause_fraction`: kept blocks below it stay in memory.

    Returns
    -------
    float
        A fraction in (0, 1], e.g. 0.6 with distributed's defaults.
    """
    import dask

    for key in ("distributed.worker.memory.target", "distributed.worker.memory.spill"):
        value = dask.config.get(key, False)
        if value:
            return float(value)
    return pause_fraction()


@dataclass(frozen=True)
class WorkerResources:
    """What the workers can give a run, as sizing and the memory check need it.

    Parameters
    ----------
    memory_limit : int or None
        Smallest memory limit of a worker, bytes (None: no limit).
    available : float or None
        Smallest, over workers, of ``pause_fraction * limit - process memory in use``: the bytes a worker's
        running tasks may add before distributed pauses it (None: no limit).
    in_use : int
        Process memory of the worker that has least available, bytes.
    threads : int
        Largest number of threads of a worker (its tasks at once).
    total_threads : int
        Threads of all workers.
    gpu_memory : int or None
        Smallest GPU memory of a worker: its card's memory (or the pool limit set on it) over the workers that
        share the card (None: NumPy workers).
    fraction : float
        :func:`pause_fraction`.
    tightest : str
        Address of the worker with least available memory.
    workers : int, default 1
        Number of workers.
    gpus : int, default 0
        Distinct GPUs the workers use.
    blas_threads : int
        BLAS threads per task (:func:`blas_share`) when every worker thread runs one.
    in_process : bool
        Whether the workers run in this process (an in-process cluster: threads, no worker processes).
    info, facts : dict
        The scheduler's worker info and what each worker said of itself (:func:`blas_share`).
    """

    memory_limit: int | None
    available: float | None
    in_use: int
    threads: int
    total_threads: int
    gpu_memory: int | None
    fraction: float
    tightest: str
    workers: int = 1
    gpus: int = 0
    blas_threads: int = 1
    in_process: bool = False
    info: dict = field(default_factory=dict, repr=False)
    facts: dict = field(default_factory=dict, repr=False)

    def blas_threads_for(self, tasks: int) -> int:
        """BLAS threads per task of a pass of ``tasks`` tasks (more than :attr:`blas_threads` where the pass
        has fewer tasks than the cluster has threads).

        Parameters
        ----------
        tasks : int
            Tasks of the pass.

        Returns
        -------
        int
        """
        return blas_share(self.info, self.facts, tasks) if self.info else self.blas_threads

    def check_fits(self, task_bytes: float, what: str) -> None:
        """Raise unless ``threads`` tasks of ``task_bytes`` each fit in :attr:`available`.

        Passes when :attr:`available` is None (no memory limit).

        Parameters
        ----------
        task_bytes : float
            Worker memory one task needs, bytes.
        what : str
            Describes one task's block for the message (its texels and rows).

        Raises
        ------
        WorkerMemoryError
            If they do not fit; the message names the memory limit that would be needed.
        """
        from dask.utils import format_bytes

        if self.available is None or self.threads * task_bytes <= self.available:
            return
        need = math.ceil((self.in_use + self.threads * task_bytes) / self.fraction / 2**20) * 2**20
        raise WorkerMemoryError(
            f"{what} needs about {format_bytes(task_bytes)} of worker memory per task; worker {self.tightest} runs "
            f"{self.threads} task(s) at once and its process already uses {format_bytes(self.in_use)}, so it needs a "
            f"memory limit of at least {format_bytes(need)} (distributed pauses a worker at "
            f"{self.fraction:.0%} of its limit) but has {format_bytes(self.memory_limit)}: raise --memory-limit "
            f"(cluster.memory-limit), use fewer threads per worker or smaller blocks (--block-cols)"
        )


def worker_resources(client: Client, wait: float = 5.0) -> WorkerResources:
    """:class:`WorkerResources` of the client's cluster now.

    Parameters
    ----------
    client : distributed.Client
        A connected client.
    wait : float
        Seconds to wait for a first worker (a LocalCluster's worker may be restarting).

    Returns
    -------
    WorkerResources
        From the scheduler's worker info; GPU memory asked of the workers unless the tightest one is past its
        pause threshold.

    Raises
    ------
    ClusterError
        The cluster has no workers.
    """
    deadline = time.monotonic() + wait
    info = client.scheduler_info(n_workers=-1)["workers"]
    while not info and time.monotonic() < deadline:
        time.sleep(0.1)
        info = client.scheduler_info(n_workers=-1)["workers"]
    if not info:
        raise ClusterError("the cluster has no workers")
    fraction = pause_fraction()
    limits = [w.get("memory_limit") or 0 for w in info.values()]
    room = {addr: (fraction * w["memory_limit"] - (w.get("metrics") or {}).get("memory", 0))
            for addr, w in info.items() if w.get("memory_limit")}
    limited = bool(room) and all(limits)
    tightest = min(room, key=room.get) if limited else next(iter(info))
    in_use = int((info[tightest].get("metrics") or {}).get("memory", 0))
    # A worker already past its pause threshold runs nothing, client.run included: the caller's
    # check_fits fails on it, so do not ask it for its GPU.
    starved = limited and room[tightest] <= 0
    facts = {} if starved else client.run(_worker_facts)
    found = {addr: fact[0] for addr, fact in facts.items()}
    shares = gpu_shares(found)
    return WorkerResources(
        memory_limit=min(limits) if all(limits) else None,
        available=room[tightest] if limited else None,
        in_use=in_use,
        threads=max((w.get("nthreads") or 1) for w in info.values()),
        total_threads=sum((w.get("nthreads") or 1) for w in info.values()),
        gpu_memory=int(min(shares.values())) if shares else None,
        fraction=fraction,
        tightest=tightest,
        workers=len(info),
        gpus=len({value[1] for value in found.values() if value}),
        blas_threads=blas_share(info, facts),
        in_process=bool(facts) and all(fact[2:] == (socket.gethostname(), os.getpid()) for fact in facts.values()),
        info=info,
        facts=facts,
    )


GPU_THREADS_PER_WORKER = 2
