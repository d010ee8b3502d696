"""The shape of a local cluster: in-process threads or worker processes, and how many (:func:`local_shape`).

The rule (``cluster.local-workers: auto``): a run starts **one in-process worker with a thread per core**
when its data is small for the machine, and **worker processes** otherwise:

- threads when the raw data is at most :data:`THREAD_BYTES_PER_CORE` per core (1 GiB; 2 GiB on a 2-core
  laptop) and at most :data:`THREAD_MEMORY_FRACTION` of the memory the run may use (the memory limit given,
  else the machine's available memory), and no number of workers above 1 is asked for;
- processes otherwise, and whenever the data size is not known.

Why: NumPy's products, the chunk reads and the copies release the GIL, so threads of one process compute a
block as fast as worker processes do, and start in a fraction of a second, where a worker process costs
one to a few seconds to start and import NumPy, Dask and btfdist (measured in
``benchmarks/results/laptop-cpu.md``); on a small input that start is a large part of the run. Worker
processes pay off where the run is long enough to hide their start, and where a worker's memory limit must
hold apart from the client's (a store larger than the workers' memory: distributed pauses, and its nanny
restarts, a process worker; an in-process worker shares the client's memory). Every task's BLAS pool is its
share of the cores either way (:mod:`btfdist.linalg.threads`).

``threads`` or ``processes`` forces the choice. The choice and its reason are recorded in the output's
attrs (``parameters.cluster``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

__all__ = ["LOCAL_WORKERS", "ClusterShape", "THREAD_BYTES_PER_CORE", "THREAD_MEMORY_FRACTION", "local_shape",
           "small_for_threads"]

#: Raw data per core up to which a local cluster is one in-process worker of threads.
THREAD_BYTES_PER_CORE = 1 << 30
#: Largest share of the memory the run may use that the data may take for threads.
THREAD_MEMORY_FRACTION = 0.25
#: The values of ``cluster.local-workers``.
LOCAL_WORKERS = ("auto", "threads", "processes")


@dataclass(frozen=True)
class ClusterShape:
    """How a local cluster is started.

    Parameters
    ----------
    processes : bool
        Worker processes (True) or one in-process worker of threads (False).
    workers : int or None
        Worker processes (None: as Dask sizes them to the machine); 1 for threads.
    threads_per_worker : int or None
        Threads of each worker (None: as Dask chooses).
    reason : str
        Why, in words (recorded in attrs).
    """

    processes: bool
    workers: int | None
    threads_per_worker: int | None
    reason: str

    def record(self) -> dict:
        """The shape as an output's attrs record it.

        Returns
        -------
        dict
            ``kind`` ("local threads" or "local processes") and the fields.
        """
        return {"kind": "local processes" if self.processes else "local threads", **asdict(self)}


def small_for_threads(data_bytes: int | None, cores: int) -> bool:
    """Whether ``data_bytes`` of raw data is at most :data:`THREAD_BYTES_PER_CORE` per core of ``cores``: the
    size part of the rule that gives a run in-process threads (and, under ``cluster.dashboard: auto``, no
    dashboard: a run of seconds).

    Parameters
    ----------
    data_bytes : int or None
        None (not known) is never small.
    cores : int

    Returns
    -------
    bool
    """
    return data_bytes is not None and data_bytes <= THREAD_BYTES_PER_CORE * cores


def _gib(nbytes: float) -> str:
    return f"{nbytes / 2**30:.2f} GiB"


def local_shape(*, data_bytes: int | None, cores: int, memory: float | None, mode: str = "auto",
                workers: int | None = None, threads_per_worker: int | None = None) -> ClusterShape:
    """Threads or worker processes for a local cluster, by the rule of this module.

    Parameters
    ----------
    data_bytes : int or None
        Bytes of raw data the run reads in a pass (None: not known).
    cores : int
        Cores of the machine (this process's CPU affinity).
    memory : float or None
        Bytes the workers may use together (the memory limit given, times the workers; else the machine's
        available memory); None: not known.
    mode : {"auto", "threads", "processes"}
        ``cluster.local-workers``.
    workers, threads_per_worker : int, optional
        As given (``cluster.workers``, ``cluster.threads-per-worker``).

    Returns
    -------
    ClusterShape

    Examples
    --------
    A 0.32 GB store on a 2-core laptop with 16 GiB free: threads; 5 GB: worker processes.

    >>> local_shape(data_bytes=322_486_272, cores=2, memory=16 * 2**30).processes
    False
    >>> local_shape(data_bytes=5 * 10**9, cores=2, memory=16 * 2**30).processes
    True
    """
    if mode not in LOCAL_WORKERS:
        raise ValueError(f"local-workers must be one of {', '.join(LOCAL_WORKERS)}, got {mode!r}")
    threads = threads_per_worker or cores

    def processes(reason: str) -> ClusterShape:
        per = threads_per_worker
        if per is None and workers is not None:
            per = max(1, cores // workers)
        return ClusterShape(True, workers, per, reason)

    if mode == "processes":
        return processes("cluster.local-workers is 'processes'")
    if mode == "threads":
        if workers not in (None, 1):
            raise ValueError(f"cluster.local-workers 'threads' runs one in-process worker; workers={workers} asks "
                             "for more: give workers 1 (or none), or local-workers 'processes'")
        return ClusterShape(False, 1, threads, "cluster.local-workers is 'threads'")
    if workers is not None and workers > 1:
        return processes(f"{workers} workers asked for")
    if data_bytes is None:
        return processes("the data size is not known")
    if not small_for_threads(data_bytes, cores):
        return processes(f"{_gib(data_bytes)} of data is more than {_gib(THREAD_BYTES_PER_CORE)} per core "
                         f"x {cores} cores")
    if memory is not None and data_bytes > THREAD_MEMORY_FRACTION * memory:
        return processes(f"{_gib(data_bytes)} of data is more than {THREAD_MEMORY_FRACTION:.0%} of the "
                         f"{_gib(memory)} the workers may use")
    return ClusterShape(False, 1, threads,
                        f"{_gib(data_bytes)} of data is at most {_gib(THREAD_BYTES_PER_CORE)} per core x {cores} "
                        f"cores and {THREAD_MEMORY_FRACTION:.0%} of the {_gib(memory) if memory else 'unlimited'} "
                        "memory: in-process threads start at once")
