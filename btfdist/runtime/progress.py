"""Progress of the passes, and the watch that fails a pass whose workers all stay paused on memory.

Progress comes from distributed's public API: the per-block tasks and merge nodes of a pass are computed
as futures of their own beside the pass's results, and :func:`distributed.as_completed` reports each as it
finishes. On a terminal, a tqdm bar shows blocks done, GB/s and the time left; without one (a batch job's
log), one line per finished block and per finished merge level.
"""

from __future__ import annotations

import sys
import threading
import time
from concurrent.futures import CancelledError

from dask.utils import format_time, key_split

# Prefixes of the tree nodes whose levels are reported (btfdist.graph.compress names them by level).
TREE_PREFIXES = ("merge-", "r-merge-")


def _is_tree_node(prefix: str) -> bool:
    return prefix.startswith(TREE_PREFIXES)


class PassProgress:
    """What one pass has done: blocks finished (with GB/s and an estimate of the time left) and merge levels
    finished.

    Parameters
    ----------
    label : str
        The pass, as the lines name it (``"pass 1"``).
    prefix : str
        Task prefix of the per-block tasks (``"empca-block"``, ``"project"``).
    n_blocks : int
    block_bytes : float
        Bytes one block reads (the rate is blocks done x this / seconds).
    levels : dict, optional
        Nodes per tree level, by prefix (``{"merge-one": 4, "merge-two": 2}``).
    stream : file, optional
        Where to write (standard error by default).
    live : bool, optional
        Draw a bar that redraws in place (tqdm); default: whether ``stream`` is a terminal. Otherwise each
        finished block and each finished level is one line ``pass 1 [3/8 empca-block] ...``.
    clock : callable, optional
        Seconds, monotonic (``time.perf_counter``); tests pass their own.
    """

    def __init__(self, label: str, prefix: str, n_blocks: int, block_bytes: float, levels=None, *, stream=None,
                 live: bool | None = None, clock=time.perf_counter):
        self.label, self.prefix, self.n_blocks, self.block_bytes = label, prefix, int(n_blocks), float(block_bytes)
        self.levels = dict(levels or {})
        self.stream = stream if stream is not None else sys.stderr
        self.live = bool(getattr(self.stream, "isatty", lambda: False)()) if live is None else live
        self.clock = clock
        self.start = clock()
        self.done = 0
        self.nodes_done = dict.fromkeys(self.levels, 0)
        self._bar = None
        self.released: set = set()
        if not self.live:
            self._line(f"0/{self.n_blocks} {prefix}", "started")
        if self.live:
            import shutil

            from tqdm import tqdm

            # A terminal that reports no size (a pty without one) would get no bar from tqdm at all. The bar
            # takes what the text leaves of the line (at most 100 columns in all): a fixed width would push
            # "left" off an 80-column terminal, where tqdm cuts the line.
            size = shutil.get_terminal_size((120, 24))
            self._bar = tqdm(total=self.n_blocks, desc=label, unit="block", file=self.stream, leave=True,
                             ncols=min(size.columns, 100), nrows=size.lines,
                             bar_format="{desc} [{bar}] {n_fmt}/{total_fmt} " + prefix
                                        + " | {postfix[0]} | {elapsed}, {remaining} left", postfix=["0.00 GB/s"])

    @property
    def elapsed(self) -> float:
        """Seconds since the pass started."""
        return self.clock() - self.start

    def rate(self) -> float:
        """GB/s of data read by the finished blocks, over the whole time so far.

        Returns
        -------
        float
            ``done * block_bytes / elapsed`` in 1e9 bytes per second.
        """
        return self.done * self.block_bytes / max(self.elapsed, 1e-9) / 1e9

    def eta(self) -> float | None:
        """Seconds left at the rate so far (None before the first block).

        Returns
        -------
        float or None
            ``elapsed / done * (n_blocks - done)``.
        """
        if not self.done:
            return None
        return self.elapsed / self.done * (self.n_blocks - self.done)

    def block_done(self):
        """Count one finished per-block task (and draw it)."""
        self.done += 1
        if self._bar is not None:
            self._bar.postfix[0] = f"{self.rate():.2f} GB/s"
            self._bar.update(1)
            return
        eta = self.eta()
        # The last block's line says the pass's blocks are done (not "0.00 us left").
        left = "all done" if self.done >= self.n_blocks else f"{'?' if eta is None else format_time(eta)} left"
        self._line(f"{self.done}/{self.n_blocks} {self.prefix}",
                   f"{self.rate():.2f} GB/s | {format_time(self.elapsed)} | {left}")

    def node_done(self, prefix: str) -> None:
        """One node of the tree level ``prefix`` finished; the level's line comes once all its nodes did.

        Parameters
        ----------
        prefix : str
            The level's task prefix (its key name, as :func:`dask.utils.key_split` gives it).
        """
        self.nodes_done[prefix] = self.nodes_done.get(prefix, 0) + 1
        total = self.levels.get(prefix, self.nodes_done[prefix])
        if self.nodes_done[prefix] == total:
            self._line(f"{prefix} {total}/{total}", f"level done | {format_time(self.elapsed)}")

    def _line(self, what: str, rest: str) -> None:
        text = f"{self.label} [{what}] {rest}"
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            self.stream.write(text + "\n")
            self.stream.flush()

    def close(self) -> None:
        """End the bar (a terminal's line stays)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def watch(self, futures, results=()) -> None:
        """Count ``futures`` (of per-block tasks and tree nodes) as they finish.

        Returns once all are done, erred or cancelled (erred ones are not counted: the pass's own results
        raise their error). Each is released once counted, so that a block's result lives no longer than its
        merge needs it, except the keys in ``results``; :attr:`released` holds the released keys.

        Parameters
        ----------
        futures : iterable of distributed.Future
            The pass's per-block tasks and tree nodes.
        results : iterable of key
            Keys not to release: the pass's own results, e.g. the root of pass 2's R tree.
        """
        from distributed import as_completed

        results = set(results)
        self.released = set()
        for future in as_completed(futures):
            name = key_split(future.key)
            if future.status == "finished":
                if name == self.prefix:
                    self.block_done()
                elif _is_tree_node(name):
                    self.node_done(name)
            if future.key not in results:
                future.release()   # the merges hold what they need; this process needs none of it
                self.released.add(future.key)


def tracked_keys(collections, prefix: str) -> tuple[list, dict]:
    """Keys of the per-block tasks and of the tree nodes in the graphs of ``collections``, and that graph.

    Parameters
    ----------
    collections : list of dask collections
    prefix : str
        Task prefix of the per-block tasks.

    Returns
    -------
    (list, dict)
        The keys, and the graph they are in.
    """
    graph = graph_of(collections)
    return [k for k in graph if key_split(k) == prefix or _is_tree_node(key_split(k))], graph


def graph_of(collections) -> dict:
    """The task graph of ``collections`` (dask collections, or tuples and lists of them).

    Parameters
    ----------
    collections : list

    Returns
    -------
    dict
        Key to task.
    """
    from dask.base import collections_to_expr
    from dask.core import flatten

    # Unoptimized, as the passes compute them (optimize_graph=False): wrapping the collections in
    # dask.delayed would fuse a dask array's chunk tasks with the tasks they read (pass 2's V assembled from
    # the project tasks), and futures tracked from such a graph ran every projection a second time.
    flat = list(flatten(collections, container=(list, tuple)))
    return dict(collections_to_expr(flat, optimize_graph=False).__dask_graph__())


class PauseWatch:
    """Cancels ``futures`` once every worker has been paused (on memory) for ``timeout`` seconds.

    distributed pauses a worker whose process memory passes its ``pause`` threshold and resumes it only when
    the memory goes down: memory that no task owns never does, so without this a pass would wait forever.
    Polls the scheduler from a daemon thread, started on construction; :attr:`reason` says what happened
    once it cancelled.

    Parameters
    ----------
    client : distributed.Client
        The pass's client.
    futures : list of distributed.Future or callable
        The futures to cancel, or a callable that returns them at that time.
    timeout : float
        Seconds every worker must have been paused.
    interval : float, optional
        Seconds between polls; default ``min(2, timeout / 4)``.
    """

    def __init__(self, client, futures, timeout: float, interval: float | None = None):
        self.client, self.futures, self.timeout = client, futures, float(timeout)
        self.interval = interval if interval is not None else min(2.0, self.timeout / 4)
        self.reason: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="btfdist-pause-watch", daemon=True)
        self._thread.start()

    def _run(self):
        from dask.utils import format_bytes

        since = None
        while not self._stop.wait(self.interval):
            try:
                workers = self.client.scheduler_info(n_workers=-1)["workers"]
            except Exception:  # the scheduler is gone: the pass fails by itself
                return
            paused = [w for w in workers.values() if w.get("status") == "paused"]
            if not workers or len(paused) < len(workers):
                since = None
                continue
            since = since or time.monotonic()
            if time.monotonic() - since >= self.timeout:
                w = paused[0]
                self.reason = (
                    f"every worker has been paused on memory for {self.timeout:g} s (cluster.pause-timeout), e.g. "
                    f"one at {format_bytes((w.get('metrics') or {}).get('memory', 0))} of its "
                    f"{format_bytes(w.get('memory_limit') or 0)} limit: raise --memory-limit or use smaller blocks "
                    "(--block-cols)")
                self.client.cancel(self.futures() if callable(self.futures) else self.futures, reason=self.reason)
                return

    def stop(self):
        """End the watch (the pass is over)."""
        self._stop.set()


def compute(client, collections, *, label: str, prefix: str, n_blocks: int, block_bytes: float,
            show: bool = True, pause_timeout: float | None = None):
    """Compute ``collections`` on ``client`` and return their values, reporting a :class:`PassProgress`.

    Parameters
    ----------
    client : distributed.Client
    collections : list of dask collections
    label, prefix : str
        The bar's label, and the key prefix of the per-block tasks whose completion it counts.
    n_blocks : int
    block_bytes : float
        Bytes of data one block reads (for the rate).
    show : bool
        Report progress (a bar on a terminal, else a line per finished block and merge level).
    pause_timeout : float, optional
        Fail once every worker has been paused on memory this long (:class:`PauseWatch`).

    Returns
    -------
    (values, seconds)

    Raises
    ------
    WorkerMemoryError
        Every worker stayed paused on memory for ``pause_timeout`` seconds.
    ClusterError
        The connection to the scheduler was lost during the pass.

    Notes
    -----
    On an error or an interrupt the futures are cancelled and this returns (raises) only once no task of
    theirs still runs, so that the caller may remove what they were writing into
    (:func:`btfdist.runtime.writes.stop_futures`).
    """
    from dask.delayed import Delayed
    from distributed.comm.core import CommClosedError

    from .writes import stop_futures
    from ..errors import ClusterError, WorkerMemoryError

    start = time.perf_counter()
    # Taken now: once the connection is lost the client drops its scheduler handle (client.scheduler is None).
    address = getattr(client.scheduler, "address", None) or "its address"
    tracked = []
    if show:
        keys, graph = tracked_keys(collections, prefix)
        tracked = [Delayed(key, graph) for key in keys]
    # No graph optimization: these graphs are built by hand, and fusing renames shared tasks (pass 2 would
    # then run every projection twice, once for the stored W and once for R and the error terms).
    everything = client.compute([*collections, *tracked], optimize_graph=False)
    futures, watched = everything[:len(collections)], everything[len(collections):]
    bar = None

    def live():
        """The futures not released yet (the scheduler fails an assertion on a cancel of keys no client
        wants)."""
        released = getattr(bar, "released", set())
        return [f for f in everything if f.key not in released]

    watch = PauseWatch(client, live, pause_timeout) if pause_timeout else None
    try:
        if show:
            levels = {}
            for future in watched:
                name = key_split(future.key)
                if _is_tree_node(name):
                    levels[name] = levels.get(name, 0) + 1
            bar = PassProgress(label, prefix, n_blocks, block_bytes, levels)
            bar.watch(watched, results=[f.key for f in futures])
        values = client.gather(futures)
    except BaseException as exc:
        stop_futures(client, live())
        if isinstance(exc, CancelledError) and watch is not None and watch.reason:
            raise WorkerMemoryError(f"{label}: {watch.reason}") from None
        lost = getattr(exc, "reason", None) == "scheduler-connection-lost" or client.status in ("closing", "closed")
        if isinstance(exc, CancelledError) and lost:
            raise ClusterError(f"{label}: lost the connection to the scheduler at {address} "
                               "(it stopped answering: the scheduler was lost, and the run's work with it)") from None
        if isinstance(exc, CommClosedError):
            raise ClusterError(f"{label}: lost the connection to the scheduler at {address} "
                               f"({' '.join(str(exc).split())})") from None
        raise
    finally:
        if bar is not None:
            bar.close()
        if watch is not None:
            watch.stop()
        for f in everything:
            f.release()
    return values, time.perf_counter() - start
