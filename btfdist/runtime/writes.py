"""The distributed side of safe writes: compute writing tasks on a cluster and, when one fails or the user
interrupts, return only once no worker still runs one of them (:func:`on_client`, :func:`stop_futures`).

:func:`btfdist.io.output.compute_writes` takes :func:`on_client`'s callable as ``compute_with``.
"""

from __future__ import annotations
import contextlib
import time


# How long a failed or interrupted computation may take to let its running tasks finish.
STOP_TIMEOUT_S = 60.0


def stop_futures(client, futures, timeout: float = STOP_TIMEOUT_S) -> bool:
    """Cancel ``futures`` and wait until no worker still runs a task of their graphs.

    A cancelled task that is already running cannot be interrupted: its worker finishes it and then drops
    the result. Removing the folder it writes into before then would let it recreate part of it; so would
    the writes a failed zarr call left in flight on a worker, which are waited for too
    (:func:`btfdist.io.output.drain_zarr_writes`).

    Parameters
    ----------
    client : distributed.Client
    futures : list of distributed.Future
    timeout : float
        Seconds to wait at most.

    Returns
    -------
    bool
        True once nothing runs; False after ``timeout`` (or when the workers cannot be asked, e.g. killed).
    """
    keys = [f.key for f in futures]
    try:
        graph = client.run_on_scheduler(_graph_keys, keys=keys)
    except Exception:  # the scheduler is gone: its workers too, or they stop on their own
        graph = keys
    with contextlib.suppress(Exception):
        client.cancel(futures)
    deadline = time.monotonic() + timeout
    while True:
        try:
            running = client.run(_running_keys, keys=graph, on_error="ignore")
        except Exception:
            return False
        if not any(isinstance(v, list) and v for v in running.values()):
            break
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    # A task that failed inside a zarr call may have left that call's other writes in flight on its worker.
    from ..io.output import drain_zarr_writes

    try:
        drained = client.run(drain_zarr_writes, max(1.0, deadline - time.monotonic()), on_error="ignore")
    except Exception:
        return False
    return all(v is True for v in drained.values())


def _graph_keys(dask_scheduler, keys):
    """(On the scheduler) the keys of ``keys`` and of everything they depend on that it still knows."""
    seen, stack = set(), [k for k in keys if k in dask_scheduler.tasks]
    while stack:
        key = stack.pop()
        if key in seen:
            continue
        seen.add(key)
        stack.extend(dep.key for dep in dask_scheduler.tasks[key].dependencies)
    return list(seen)


def _running_keys(dask_worker, keys):
    """(On a worker) which of ``keys`` still occupy a thread, cancelled ones included."""
    wanted = set(keys)
    return [ts.key for ts in dask_worker.state.all_running_tasks if ts.key in wanted]


def on_client(client):
    """A ``compute_with`` for :func:`btfdist.io.output.compute_writes` that runs the writes on ``client``.

    Parameters
    ----------
    client : distributed.Client

    Returns
    -------
    callable
        ``compute(*collections) -> tuple``: the computed values; on a failure or an interrupt the futures
        are cancelled and their running tasks waited for (:func:`stop_futures`) before it raises.
    """
    def compute(*collections):
        futures = client.compute(list(collections))
        try:
            return tuple(client.gather(futures))
        except BaseException:
            stop_futures(client, futures)
            raise
        finally:
            for future in futures:
                future.release()

    return compute
