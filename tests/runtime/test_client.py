"""btfdist.runtime.client on real LocalClusters: the dashboard, where the cluster listens, the memory check, the
watch on paused workers, and where a command-line run's logs go."""

import logging
import os
import sys
import time
import urllib.error
import urllib.request
from urllib.parse import urlparse

import numpy as np
import psutil
import pytest
from distributed import Client, LocalCluster
from distributed.diagnostics.plugin import WorkerPlugin

import btfdist
from btfdist.io.stores import write_btf
from btfdist.runtime.runlog import RunLog
from btfdist.errors import WorkerMemoryError
from btfdist.runtime.resources import WorkerResources
from btfdist.linalg.threads import available_cores
from btfdist.runtime.client import dashboard_link, make_client
from btfdist.runtime.shape import THREAD_BYTES_PER_CORE
from _helpers import low_rank_btf


def _listening(pid):
    return [c.laddr for c in psutil.Process(pid).net_connections("inet") if c.status == psutil.CONN_LISTEN]


def test_dashboard_serves_the_bokeh_status_page_on_localhost_only():
    client = make_client(workers=1, threads_per_worker=1)
    try:
        link = dashboard_link(client)
        assert urlparse(link).hostname == "127.0.0.1", link
        running = client.submit(time.sleep, 3, pure=False)
        deadline = time.monotonic() + 30
        while not any(client.processing().values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        with urllib.request.urlopen(link, timeout=60) as page:
            assert page.status == 200
            body = page.read().decode()
        assert "bokeh" in body and "needs bokeh" not in body.lower(), body[:500]
        assert "<title>Dask" in body
        assert not running.done(), "the page was fetched while a task ran"
        # Every socket the scheduler (this process) and the workers listen on is bound to 127.0.0.1.
        port = urlparse(link).port
        mine = _listening(os.getpid())
        assert any(a.port == port for a in mine), mine
        for pid in [os.getpid(), *client.run(os.getpid).values()]:
            addresses = _listening(pid)
            assert addresses and all(a.ip == "127.0.0.1" for a in addresses), (pid, addresses)
        running.result()
    finally:
        cluster = client.cluster
        client.close()
        cluster.close()


@pytest.mark.parametrize("local_workers", ["threads", "processes"])
@pytest.mark.parametrize("host, dashboard_address, listens", [
    ("127.0.0.1", None, "127.0.0.1"),   # in-process workers talk inproc://: the link named the machine's address
    ("0.0.0.0", None, "127.0.0.1"),     # the rule: loopback only, also with cluster.host 0.0.0.0 (issue 19 item 13)
    ("0.0.0.0", "0.0.0.0:0", "0.0.0.0"),  # asked for: every interface; the link names this machine's address
])
def test_the_dashboard_listens_where_configured_and_the_link_works(local_workers, host, dashboard_address, listens):
    from distributed.utils import get_ip

    client = make_client(workers=1, threads_per_worker=1, host=host, dashboard_address=dashboard_address,
                         local_workers=local_workers)
    try:
        link = dashboard_link(client)
        port = client.scheduler_info(n_workers=0)["services"]["dashboard"]
        dashboard = [a for a in _listening(os.getpid()) if a.port == port]
        assert dashboard and {a.ip for a in dashboard} == {listens}, dashboard
        assert urlparse(link).hostname == ("127.0.0.1" if listens == "127.0.0.1" else get_ip()), link
        assert urlparse(link).port == port
        with urllib.request.urlopen(link, timeout=60) as page:   # the printed link is live
            assert page.status == 200
    finally:
        cluster = client.cluster
        client.close()
        cluster.close()


@pytest.mark.parametrize("dashboard, data_bytes, local_workers, served", [
    ("auto", 10**6, "threads", False),          # a run of seconds on in-process threads: no dashboard
    ("auto", "large", "threads", True),         # more than threads are chosen for: long enough to watch
    ("auto", 10**6, "processes", True),         # worker processes: on
    ("on", 10**6, "threads", True),
    ("off", 10**6, "processes", False),
])
def test_the_dashboard_is_started_by_the_rule(dashboard, data_bytes, local_workers, served):
    if data_bytes == "large":   # 1 GiB a core of this machine, and a byte more
        data_bytes = THREAD_BYTES_PER_CORE * available_cores() + 1
    client = make_client(workers=1, threads_per_worker=1, dashboard=dashboard, data_bytes=data_bytes,
                         local_workers=local_workers)
    try:
        link = dashboard_link(client)
        assert (link is not None) == served, link
        if served:
            with urllib.request.urlopen(link, timeout=60) as page:
                assert page.status == 200 and "bokeh" in page.read().decode()
        else:   # the scheduler's HTTP server (/health) serves no status page: bokeh's server was never started
            port = client.scheduler_info(n_workers=0)["services"]["dashboard"]
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=60) as page:
                assert page.status == 200
            with pytest.raises(urllib.error.HTTPError):
                urllib.request.urlopen(f"http://127.0.0.1:{port}/status", timeout=60)
        # with or without a dashboard, it listens on the loopback interface, on a free port (not 8787 of all)
        assert {a.ip for a in _listening(os.getpid())} == {"127.0.0.1"}
    finally:
        cluster = client.cluster
        client.close()
        cluster.close()


def test_check_fits_names_the_limit_needed():
    res = WorkerResources(memory_limit=100 * 2**20, available=0.8 * 100 * 2**20 - 60 * 2**20, in_use=60 * 2**20,
                          threads=2, total_threads=4, gpu_memory=None, fraction=0.8, tightest="tcp://w:1")
    res.check_fits(10 * 2**20, "a block")          # 2 x 10 MiB fit the 20 MiB left below the pause threshold
    with pytest.raises(WorkerMemoryError, match=r"a block needs about 11.00 MiB of worker memory per task; worker "
                                                r"tcp://w:1 runs 2 task\(s\) at once and its process already uses "
                                                r"60.00 MiB, so it needs a memory limit of at least 103.00 MiB"):
        res.check_fits(11 * 2**20, "a block")      # (60 + 22) / 0.8 = 102.5 MiB, rounded up
    WorkerResources(None, None, 0, 2, 4, None, 0.8, "tcp://w:1").check_fits(2**40, "a block")  # no limit


_HELD = []


class _LeakOnFirstBlock(WorkerPlugin):
    """Once the first pass-1 block starts, holds memory no task owns, up to 90 % of the worker's limit (as a
    leaking library would): distributed pauses the worker (80 %) and, since the memory never goes, for ever."""

    def setup(self, worker):
        self.worker, self.done = worker, False

    def transition(self, key, start, finish, **kwargs):
        if not self.done and finish == "executing" and "empca-block" in str(key):
            self.done = True
            limit = self.worker.memory_manager.memory_limit
            rss = psutil.Process().memory_info().rss
            _HELD.append(np.ones(max(int((0.9 * limit - rss) / 8), 1)))


@pytest.mark.timeout(240)
@pytest.mark.parametrize("progress", [False, True], ids=["quiet", "with-progress"])
def test_workers_paused_on_memory_fail_the_run_after_the_timeout(tmp_path, rng, progress):
    _, ds = low_rank_btf(rng)
    raw = write_btf(ds, tmp_path / "raw.zarr", tile=(4, 20))
    with LocalCluster(n_workers=1, threads_per_worker=1, memory_limit="600MiB", processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as c:
        c.register_plugin(_LeakOnFirstBlock())
        start = time.monotonic()
        with pytest.raises(WorkerMemoryError, match=r"pass 1: every worker has been paused on memory for 3 s "
                                                    r"\(cluster.pause-timeout\)"):
            btfdist.compress(raw, tmp_path / "out.zarr", k=3, client=c, cluster={"pause-timeout": 3},
                             progress=progress)
        assert time.monotonic() - start < 120
    # No output; pass 1's checkpoint stays for --resume (btfdist.runtime.checkpoint).
    assert sorted(p.name for p in tmp_path.iterdir()) == [".out.zarr.checkpoint", "raw.zarr"]


def test_run_log_routes_and_restores_stderr_handlers(tmp_path):
    logger = logging.getLogger("distributed.btfdist-test")
    handler = logging.StreamHandler(sys.stderr)
    logger.addHandler(handler)
    logger.propagate = False
    try:
        with pytest.raises(ValueError), RunLog(folder=tmp_path) as log:
            assert handler not in logger.handlers
            logger.warning("a record for the file")
            raise ValueError("failed")
        assert handler in logger.handlers, "the terminal's handler is back"
        assert "a record for the file" in log.path.read_text() and log.hint() == f" (log: {log.path})"
        with RunLog(folder=tmp_path) as ok:
            logger.warning("a record of a run that succeeds")
        assert not ok.path.exists(), "a run that succeeded leaves no log"
        with RunLog(verbose=True) as verbose:
            assert handler in logger.handlers and verbose.path is None and verbose.hint() == ""
    finally:
        logger.removeHandler(handler)
