"""BLAS threads: every block computation limits its BLAS pool to its share of the cores.

Dask runs several tasks at once (threads of a worker, workers of a host); if each task's BLAS also starts
one thread per core, the cores are oversubscribed and every product slows down, badly so on a machine that
is busy already (a float64 QR of 19683 x 52 took 882 ms with 2 BLAS threads per task against 92 ms with one,
two tasks on two cores). So a task runs inside :func:`limit_blas` with its share: the host's cores over the
tasks the host runs at once.

BLAS libraries keep one thread count per process (OpenBLAS, MKL, BLIS), not per thread, so one task's limit
is every task's. :func:`limit_blas` therefore counts the callers inside it in this process: the first one in
sets the limit (the smallest asked for while several are inside), the last one out restores what was
there before. A process that runs no btfdist task keeps its own setting.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading

__all__ = ["available_cores", "blas_threads", "default_share", "limit_blas", "share"]


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the system tells it, else the CPU count).

    Returns
    -------
    int
        At least 1.
    """
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def share(cores: int, tasks: int) -> int:
    """BLAS threads of one task when ``tasks`` run at once on ``cores`` cores.

    Parameters
    ----------
    cores : int
        Cores of the host.
    tasks : int
        Tasks the host runs at once (threads of all its workers).

    Returns
    -------
    int
        ``max(1, cores // tasks)``.

    Examples
    --------
    Two single-threaded workers on a 2-core laptop, one worker of 2 threads, one of 1 thread:

    >>> share(2, 2), share(2, 2), share(2, 1), share(16, 3)
    (1, 1, 2, 5)
    """
    return max(1, int(cores) // max(1, int(tasks)))


def _set(lib, n: int) -> None:
    """Set one BLAS library's threads. threadpoolctl lets only one "controlling" thread change OpenBLAS's
    process-wide pool (others are ignored while it lives); :class:`_Limiter` coordinates the threads itself,
    so it calls the library's own setter."""
    setter = getattr(lib, "_real_set_num_threads", None) or lib.set_num_threads
    setter(int(n))


class _Limiter:
    """The process-wide count of callers inside :func:`limit_blas` and the limit in force for them."""

    def __init__(self):
        self.lock = threading.Lock()
        self.requests: dict[int, int] = {}
        self.counter = 0
        self.libs = None
        self.modules = -1
        self.original: list = []

    def _blas(self):
        # A controller lists the BLAS libraries loaded when it was made (scipy brings its own OpenBLAS):
        # look again whenever modules were imported since.
        if self.libs is None or self.modules != len(sys.modules):
            from threadpoolctl import ThreadpoolController

            self.libs = list(ThreadpoolController().select(user_api="blas").lib_controllers)
            self.modules = len(sys.modules)
        return self.libs

    def _apply(self, n: int) -> None:
        for lib in self._blas():
            if not any(lib is seen for seen, _ in self.original):   # loaded since the first caller came in
                self.original.append((lib, lib.get_num_threads()))
            _set(lib, n)

    def enter(self, n: int) -> int:
        with self.lock:
            self.counter += 1
            token = self.counter
            if not self.requests:
                self.original = []
            self.requests[token] = n
            # Every caller sets it: where the pool is per thread (OpenBLAS on OpenMP) this is its own.
            self._apply(min(self.requests.values()))
            return token

    def exit(self, token: int) -> None:
        with self.lock:
            self.requests.pop(token, None)
            if self.requests:
                self._apply(min(self.requests.values()))
                return
            for lib, threads in self.original:
                if threads is not None:
                    _set(lib, threads)
            self.original = []

    def active(self) -> int | None:
        with self.lock:
            return min(self.requests.values()) if self.requests else None


_LIMITER = _Limiter()


@contextlib.contextmanager
def limit_blas(threads: int | None):
    """Run the ``with`` body with at most ``threads`` BLAS threads in this process.

    Callers inside at once share the smallest limit asked for; the last one out restores the setting that
    was there before the first came in. ``None`` changes nothing.

    Parameters
    ----------
    threads : int or None
        BLAS threads (at least 1), or None to leave the setting as it is.

    Yields
    ------
    None

    Examples
    --------
    >>> with limit_blas(1):
    ...     blas_threads()
    1
    """
    if threads is None:
        yield
        return
    token = _LIMITER.enter(max(1, int(threads)))
    try:
        yield
    finally:
        _LIMITER.exit(token)


def blas_threads() -> int:
    """BLAS threads in force in this process now (threadpoolctl's answer; the largest over its libraries).

    Returns
    -------
    int
        1 where no BLAS library reports a pool.
    """
    from threadpoolctl import threadpool_info

    counts = [lib["num_threads"] for lib in threadpool_info() if lib.get("user_api") == "blas"]
    return max(counts) if counts else 1


def _tasks_in_process() -> int:
    """Tasks a caller shares this process with: the threads of the Dask workers that run in it when called
    from one of their tasks, else 1."""
    if "distributed" not in sys.modules:
        return 1
    try:
        from distributed import get_worker
        from distributed.worker import Worker

        get_worker()   # raises ValueError outside a worker's task
    except (ImportError, ValueError, AttributeError):
        return 1
    try:   # every worker of this process (distributed keeps them in a WeakSet)
        return max(1, sum(getattr(w, "state", w).nthreads for w in list(Worker._instances)
                          if getattr(getattr(w, "status", None), "name", None) in ("running", "paused")))
    except (AttributeError, TypeError):
        return 1


def default_share() -> int:
    """The BLAS threads an in-memory computation takes when not told (:func:`btfdist.linalg.block_pca`).

    Inside :func:`limit_blas` (a btfdist task calling it), the limit in force; in a task of Dask workers
    running in this process, the cores over their threads; else the cores. Never more than the threads the
    BLAS library has now (a worker process started with ``OPENBLAS_NUM_THREADS=1`` keeps 1).

    Returns
    -------
    int
        At least 1.
    """
    active = _LIMITER.active()
    if active is not None:
        return active
    return max(1, min(blas_threads(), share(available_cores(), _tasks_in_process())))
