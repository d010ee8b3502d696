"""Text progress for the passes: blocks done / total and GB/s on stderr, from the scheduler's task counts."""

from __future__ import annotations

import sys
import time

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


def compute(client, collections, *, label: str, prefix: str, n_blocks: int, block_bytes: float,
            show: bool = True):
    """Compute ``collections`` on ``client`` and return their values, drawing a :class:`PassProgressBar`.

    ``prefix`` is the key prefix of the per-block tasks whose completion the bar counts. On an error or an
    interrupt the futures are cancelled and this returns (raises) only once no task of theirs still runs, so
    that the caller may remove what they were writing into (:func:`btfdist.btf.output.stop_futures`).
    """
    from .btf.output import stop_futures

    start = time.perf_counter()
    # No graph optimization: these graphs are built by hand, and fusing renames shared tasks (pass 2 would
    # then run every projection twice, once for the stored W and once for R and the error terms).
    futures = client.compute(list(collections), optimize_graph=False)
    try:
        if show:
            bar = PassProgressBar(futures, label=label, prefix=prefix, block_bytes=block_bytes,
                                  scheduler=client.scheduler.address)
            LoopRunner(loop=client.loop).run_sync(bar.listen)
        values = client.gather(futures)
    except BaseException:
        stop_futures(client, futures)
        raise
    finally:
        for f in futures:
            f.release()
    return values, time.perf_counter() - start
