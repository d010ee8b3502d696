"""Text progress for the passes: blocks done / total and GB/s on stderr, from the scheduler's task counts;
and the watch that fails a pass whose workers all stay paused on memory."""

from __future__ import annotations

import sys
import threading
import time
from concurrent.futures import CancelledError

from dask.utils import format_time, key_split
from distributed.diagnostics.progressbar import MultiProgressBar
from distributed.utils import LoopRunner


class PassProgressBar(MultiProgressBar):
    """One line per pass: ``pass 1 [####    ] 12/64 empca-block | 3.1 GB/s | 12.0s``."""

    def __init__(self, futures, *, label: str, prefix: str, block_bytes: float, stream=None, **kwargs):
        super().__init__(futures, group_by=key_split, complete=True, **kwargs)
        self.label, self.prefix, self.block_bytes = label, prefix, block_bytes
        self.stream = stream or sys.stderr
        self.width = 30
        # On a terminal the bar redraws in place; in a log it prints a line each time a block finishes.
        self.live = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_done = None

    def _draw_bar(self, remaining, all, status, **kwargs):
        total = all.get(self.prefix, 0)
        done = total - remaining.get(self.prefix, 0)
        if not self.live and done == self._last_done:
            return
        self._last_done = done
        frac = done / total if total else 1.0
        rate = done * self.block_bytes / max(self.elapsed, 1e-9) / 1e9
        bar = "#" * int(self.width * frac)
        line = (f"{self.label} [{bar:<{self.width}}] {done}/{total} {self.prefix} | {rate:.2f} GB/s | "
                f"{format_time(self.elapsed)}")
        self.stream.write(f"\r{line}" if self.live else f"{line}\n")
        self.stream.flush()

    def _draw_stop(self, **kwargs):
        if self.live:
            self.stream.write("\n")
            self.stream.flush()


class PauseWatch:
    """Cancels ``futures`` once every worker has been paused (on memory) for ``timeout`` seconds.

    distributed pauses a worker whose process memory passes its ``pause`` threshold and resumes it only when
    the memory goes down: memory that no task owns never does, so without this a pass would wait forever.
    Polls the scheduler from a daemon thread; :attr:`reason` says what happened once it cancelled.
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
                self.client.cancel(self.futures, reason=self.reason)
                return

    def stop(self):
        """End the watch (the pass is over)."""
        self._stop.set()


def compute(client, collections, *, label: str, prefix: str, n_blocks: int, block_bytes: float,
            show: bool = True, pause_timeout: float | None = None):
    """Compute ``collections`` on ``client`` and return their values, drawing a :class:`PassProgressBar`.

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
        Draw the bar.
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
    (:func:`btfdist.btf.output.stop_futures`).
    """
    from distributed.comm.core import CommClosedError

    from .btf.output import stop_futures
    from .cluster import ClusterError, WorkerMemoryError

    start = time.perf_counter()
    # No graph optimization: these graphs are built by hand, and fusing renames shared tasks (pass 2 would
    # then run every projection twice, once for the stored W and once for R and the error terms).
    futures = client.compute(list(collections), optimize_graph=False)
    watch = PauseWatch(client, futures, pause_timeout) if pause_timeout else None
    try:
        if show:
            bar = PassProgressBar(futures, label=label, prefix=prefix, block_bytes=block_bytes,
                                  scheduler=client.scheduler.address)
            LoopRunner(loop=client.loop).run_sync(bar.listen)
        values = client.gather(futures)
    except BaseException as exc:
        stop_futures(client, futures)
        if isinstance(exc, CancelledError) and watch is not None and watch.reason:
            raise WorkerMemoryError(f"{label}: {watch.reason}") from None
        if isinstance(exc, CancelledError) and getattr(exc, "reason", None) == "scheduler-connection-lost":
            raise ClusterError(f"{label}: lost the connection to the scheduler at {client.scheduler.address} "
                               "(its futures were cancelled)") from None
        if isinstance(exc, CommClosedError):
            raise ClusterError(f"{label}: lost the connection to the scheduler at {client.scheduler.address} "
                               f"({' '.join(str(exc).split())})") from None
        raise
    finally:
        if watch is not None:
            watch.stop()
        for f in futures:
            f.release()
    return values, time.perf_counter() - start
