"""Per-stage timings inside worker processes, for benchmarks: off unless switched on.

When on (:func:`enable`; on a cluster ``client.run(btfdist.profiling.enable)``), each :func:`stage` waits for
the GPU before and after (so asynchronous work is charged to the stage that issued it) and adds its wall time
to a process-wide table that :func:`snapshot` returns (``client.run(btfdist.profiling.snapshot)`` collects it
from every worker). Synchronizing removes the overlap of reading and copying, so a profiled run is slower
than a plain one: benchmarks report both.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import defaultdict

_ENABLED = False
_TOTALS: dict[str, float] = defaultdict(float)
_COUNTS: dict[str, int] = defaultdict(int)
_BLAS: dict[str, int] = {}
_LOCK = threading.Lock()


def enable(on: bool = True) -> None:
    """Switch stage timing on or off in this process.

    Parameters
    ----------
    on : bool
        On (True) or off.
    """
    global _ENABLED
    _ENABLED = bool(on)


def enabled() -> bool:
    """Whether stage timing is on in this process.

    Returns
    -------
    bool
        As last set by :func:`enable`.
    """
    return _ENABLED


def _sync(device: bool) -> None:
    if device:
        import cupy

        cupy.cuda.Device().synchronize()


@contextlib.contextmanager
def stage(name: str, *, device: bool = False, blas: bool = False):
    """Charge the wall time of the ``with`` body to ``name`` (GPU synchronized around it when ``device``).

    Does nothing while timing is off (:func:`enable`).

    Parameters
    ----------
    name : str
        The stage.
    device : bool
        Synchronize the current GPU before and after, so its queued work is charged too.
    blas : bool
        Also record the BLAS threads in force as the body starts (asked of threadpoolctl from inside the
        task; the largest seen is the stage's ``blas_threads`` in :func:`snapshot`).

    Yields
    ------
    None
    """
    if not _ENABLED:
        yield
        return
    if blas:
        from threadpoolctl import threadpool_info

        threads = max([lib["num_threads"] for lib in threadpool_info() if lib.get("user_api") == "blas"] or [1])
        with _LOCK:
            _BLAS[name] = max(_BLAS.get(name, 0), threads)
    _sync(device)
    start = time.perf_counter()
    try:
        yield
    finally:
        _sync(device)
        with _LOCK:
            _TOTALS[name] += time.perf_counter() - start
            _COUNTS[name] += 1


def snapshot(reset: bool = False) -> dict[str, dict[str, float]]:
    """``{stage: {"seconds": s, "count": n}}`` of this process (and clear it with ``reset``); stages timed with
    ``blas=True`` also hold ``"blas_threads"``, the most BLAS threads in force at their start.

    Parameters
    ----------
    reset : bool
        Clear the totals after reading them.

    Returns
    -------
    dict
        Per stage name, its total wall time in seconds and the number of timed ``with`` bodies.
    """
    with _LOCK:
        out = {k: {"seconds": _TOTALS[k], "count": _COUNTS[k]} for k in _TOTALS}
        for k, threads in _BLAS.items():
            out.setdefault(k, {"seconds": 0.0, "count": 0})["blas_threads"] = threads
        if reset:
            _TOTALS.clear()
            _COUNTS.clear()
            _BLAS.clear()
    return out
