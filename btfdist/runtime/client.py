"""Make a Dask client: a LocalCluster of NumPy workers (default), a LocalCUDACluster with one worker per
GPU, or a connection to a running scheduler (by address or scheduler file). Also what a run needs to know
of the workers (memory, threads) and where a command-line run's cluster logs go."""

from __future__ import annotations

import contextlib
import json
import multiprocessing
from pathlib import Path

from distributed import Client, LocalCluster
from ..errors import ClusterError
from .jobqueue import jobqueue_cluster
from .resources import GPU_THREADS_PER_WORKER
from .tls import _check_security, private_security, security_from


GUARD_MESSAGE = (
    "btfdist was asked to start a LocalCluster while a worker process was importing the main script: the "
    "script starts a cluster at import time. Dask starts its worker processes by importing the main module "
    "again, so put the code that calls btfdist.compress/evaluate under `if __name__ == \"__main__\":` "
    "(see the README's Python example)"
)


def _check_not_bootstrapping() -> None:
    """Raise RuntimeError if this process is a spawned child still importing the parent's main module.

    ``multiprocessing`` marks the current process ``_inheriting`` while a spawn (or forkserver) child runs the
    parent's main script to recreate it; a cluster started then would start children that do the same, and
    the parent waits for workers that never come.
    """
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        raise RuntimeError(GUARD_MESSAGE)


def _scheduler_address(scheduler: str | None, scheduler_file: str | None) -> str | None:
    if scheduler:
        return scheduler
    try:
        return json.loads(Path(scheduler_file).read_text()).get("address")
    except (OSError, ValueError, AttributeError):
        return None  # Client reports an unreadable file itself


def make_client(*, workers: int | None = None, threads_per_worker: int | None = None,
                memory_limit="auto", scheduler: str | None = None, scheduler_file: str | None = None,
                gpu: bool = False, timeout: float = 10, dashboard="auto", host: str = "127.0.0.1",
                dashboard_address: str | None = None, jobqueue: dict | None = None,
                tls_ca_file: str | None = None, tls_cert: str | None = None, tls_key: str | None = None,
                local_workers: str = "auto", private: bool = True, data_bytes: int | None = None) -> Client:
    """Start or connect to a cluster and return a client: the one place where btfdist makes a client.

    Every argument is checked against :data:`btfdist.config.OPTIONS` (as the ``cluster`` section) first.

    Parameters
    ----------
    workers, threads_per_worker : int, optional
        Sizing of a LocalCluster (ignored when connecting). ``workers=None`` lets Dask size it to the machine.
    memory_limit : str, int or None, default "auto"
        Memory limit per LocalCluster worker: ``"auto"``, a size such as ``"4GiB"``, or bytes.
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:8786``). A ``tls://`` address needs the TLS settings of
        the Dask config (``distributed.comm.tls.*``).
    scheduler_file : str, optional
        Scheduler file written by ``dask scheduler --scheduler-file``.
    gpu : bool
        Start a ``dask_cuda.LocalCUDACluster`` (one worker per visible GPU).
    timeout : float
        Seconds to wait for a scheduler: a dead address fails fast instead of hanging.
    dashboard : {"auto", "on", "off"} or bool, default "auto"
        Serve the dashboard of a cluster started here. "auto": on, except for a local cluster of in-process
        threads reading data that is small for the machine by the rule that chose threads (at most
        :data:`~btfdist.runtime.shape.THREAD_BYTES_PER_CORE` per core: a run of seconds, which starting the
        dashboard's server, about a second, would slow by a fifth while nobody could watch it). True/False:
        "on"/"off".
    host : str, default "127.0.0.1"
        Interface a local cluster's scheduler and workers listen on (``"0.0.0.0"``: every interface).
    dashboard_address : str, optional
        ``host:port`` of a local cluster's dashboard; default a free port on ``host``.
    jobqueue : dict, optional
        Workers from a batch system through dask-jobqueue (:func:`jobqueue_cluster`); the scheduler runs in
        this process, on ``host``.
    tls_ca_file, tls_cert, tls_key : str, optional
        TLS files (:func:`security_from`): a ``tls://`` scheduler, or a local or jobqueue cluster that speaks
        TLS.
    local_workers : {"auto", "threads", "processes"}, default "auto"
        A LocalCluster of one in-process worker of threads or of worker processes; "auto" chooses from
        ``data_bytes``, the cores and the memory (:func:`btfdist.runtime.shape.local_shape`).
    private : bool, default True
        A local cluster of worker processes (LocalCluster or LocalCUDACluster) given no TLS files speaks TLS
        with a throw-away certificate made here (:func:`btfdist.runtime.tls.private_security`), so no other
        process than its own can connect to its scheduler or workers; so does an in-process worker on another
        ``host`` than 127.0.0.1. An in-process worker on the loopback interface is reached only through
        ``inproc://`` and needs none. False: plain TCP.
    data_bytes : int, optional
        Bytes of raw data the run reads in a pass (for "auto"; None: worker processes).

    Returns
    -------
    distributed.Client
        Connected to the scheduler given, or to a cluster started here (closed by :func:`close_client`). A
        LocalCluster's client carries its :class:`~btfdist.runtime.shape.ClusterShape` record as
        ``btfdist_cluster`` (what the run records in attrs).

    Raises
    ------
    ClusterError
        No scheduler answered, a scheduler file is missing, or a ``tls://`` address has no TLS settings.
    ValueError
        Both ``scheduler`` and ``scheduler_file``, or ``jobqueue`` with either of them.
    RuntimeError
        Called while a spawned worker process imports the main script (no ``if __name__ == "__main__":``).
    """
    from ..config import validate

    if isinstance(dashboard, bool):
        dashboard = "on" if dashboard else "off"
    validate({"cluster": {"workers": workers, "threads-per-worker": threads_per_worker,
                          "memory-limit": memory_limit, "scheduler": scheduler, "scheduler-file": scheduler_file,
                          "gpu": gpu, "timeout": timeout, "host": host, "dashboard": dashboard,
                          "dashboard-address": dashboard_address,
                          "jobqueue": jobqueue, "tls-ca-file": tls_ca_file, "tls-cert": tls_cert,
                          "tls-key": tls_key, "local-workers": local_workers, "private": private}},
             "make_client")
    if scheduler and scheduler_file:
        raise ValueError("give --scheduler or --scheduler-file, not both")
    if jobqueue and (scheduler or scheduler_file):
        raise ValueError("cluster.jobqueue starts a scheduler of its own: give no --scheduler or --scheduler-file")
    security = security_from(tls_ca_file, tls_cert, tls_key)
    if scheduler or scheduler_file:
        if scheduler_file:
            scheduler_file = str(Path(scheduler_file).expanduser())
        if scheduler_file and not Path(scheduler_file).is_file():
            raise ClusterError(f"scheduler file {scheduler_file} does not exist")
        _check_security(_scheduler_address(scheduler, scheduler_file), security)
        target = scheduler or None
        try:
            return Client(target, scheduler_file=scheduler_file, timeout=f"{timeout}s", security=security)
        except (OSError, TimeoutError) as exc:
            where = scheduler or f"the address in {scheduler_file}"
            raise ClusterError(f"no Dask scheduler answered at {where} within {timeout:g} s ({type(exc).__name__})") from None
    _check_not_bootstrapping()
    # The dashboard listens on this machine's loopback unless dashboard_address says otherwise, whatever host
    # the scheduler and workers listen on (a batch cluster's scheduler listens where the compute nodes reach
    # it; its dashboard is reached by an ssh tunnel). The printed link names where it listens (dashboard_link).
    # Without a dashboard the scheduler's HTTP server (/health, /metrics) still listens: on the same address.
    address = dashboard_address or DEFAULT_DASHBOARD_ADDRESS
    serve = dashboard != "off"
    protocol = {"protocol": "tls://", "security": security} if security is not None else {}
    if jobqueue:
        cluster = jobqueue_cluster(jobqueue, host=host, dashboard_address=address, dashboard=serve, security=security)
        client = Client(cluster, security=security)
        client.btfdist_dashboard_host, client.btfdist_dashboard = link_host(address), serve
        wait = float(jobqueue.get("wait", 600))
        try:
            client.wait_for_workers(1, timeout=wait)
        except TimeoutError:
            close_client(client)
            raise ClusterError(f"no worker of the {jobqueue['system']} jobs joined within {wait:g} s "
                               "(cluster.jobqueue.wait): see the jobs' logs (cluster.jobqueue.log-directory)") from None
        return client
    if gpu:
        try:
            from dask_cuda import LocalCUDACluster
        except ImportError:
            raise ClusterError("--gpu needs dask-cuda and CuPy: pip install 'btfdist[gpu]'") from None
        # Two threads per GPU worker: one block's chunks are read while another's products run (measured on
        # an H200, 28.4 GB store: 4.5 s against 5.4 s with one thread; benchmarks/results/gpu-e2e.md).
        if private and security is None:
            security = private_security()
            protocol = {"protocol": "tls://", "security": security}
        cluster = LocalCUDACluster(memory_limit=memory_limit, dashboard_address=address, host=host,
                                   scheduler_kwargs={"dashboard": serve},
                                   threads_per_worker=threads_per_worker or GPU_THREADS_PER_WORKER, **protocol)
    else:
        from ..linalg.threads import available_cores
        from .shape import small_for_threads

        shape = local_cluster_shape(data_bytes, memory_limit, workers, threads_per_worker, local_workers)
        if dashboard == "auto" and not shape.processes and small_for_threads(data_bytes, available_cores()):
            serve = False
        kwargs = {}
        if shape.workers is not None:
            kwargs["n_workers"] = shape.workers
        if shape.threads_per_worker is not None:
            kwargs["threads_per_worker"] = shape.threads_per_worker
        # In-process workers talk to the scheduler in memory (inproc://), unless TLS or another interface
        # than the loopback one is asked for (then over TCP on it).
        # Private wherever the cluster listens on TCP: worker processes, or in-process workers on another
        # interface than the loopback one.
        if private and security is None and (shape.processes or host != "127.0.0.1"):
            security = private_security()
            protocol = {"protocol": "tls://", "security": security}
        where = {"host": host}
        if not shape.processes and not protocol:
            where = {} if host == "127.0.0.1" else {"host": host, "protocol": "tcp://"}
        if not shape.processes and not where and serve:
            # An in-process worker's address is inproc://, so its HTTP server would take every interface:
            # its dashboard pages (which the scheduler's link to) on a free loopback port instead.
            kwargs["worker_dashboard_address"] = DEFAULT_DASHBOARD_ADDRESS
        cluster = LocalCluster(memory_limit=memory_limit, dashboard_address=address, processes=shape.processes,
                               scheduler_kwargs={"dashboard": serve}, **where, **kwargs, **protocol)
        if not shape.processes and not where and not serve:
            # ... and without a dashboard nothing links to it (it serves /metrics and /health): closed. Starting
            # it on the loopback instead would load the worker's bokeh pages (0.55 s of a run of seconds).
            for worker in cluster.workers.values():
                worker.http_server.stop()
        client = Client(cluster, security=security)
        client.btfdist_cluster = shape.record()
        client.btfdist_dashboard_host, client.btfdist_dashboard = link_host(address), serve
        return client
    client = Client(cluster, security=security)
    client.btfdist_dashboard_host, client.btfdist_dashboard = link_host(address), serve
    return client


def local_cluster_shape(data_bytes, memory_limit, workers, threads_per_worker, local_workers="auto"):
    """The :class:`~btfdist.runtime.shape.ClusterShape` of a LocalCluster for these ``cluster`` options.

    Parameters
    ----------
    data_bytes : int or None
        Bytes of raw data a pass reads.
    memory_limit : str, int or None
        ``cluster.memory-limit`` ("auto": the machine's available memory counts).
    workers, threads_per_worker : int or None
        As given.
    local_workers : {"auto", "threads", "processes"}
        ``cluster.local-workers``.

    Returns
    -------
    btfdist.runtime.shape.ClusterShape
    """
    from ..linalg.threads import available_cores
    from .shape import local_shape

    memory = None
    if memory_limit not in (None, "auto", 0):
        from dask.utils import parse_bytes

        memory = parse_bytes(memory_limit) * (workers or 1)
    elif memory_limit == "auto":
        import psutil

        memory = psutil.virtual_memory().available
    return local_shape(data_bytes=data_bytes, cores=available_cores(), memory=memory, mode=local_workers,
                       workers=workers, threads_per_worker=threads_per_worker)


# Keys of the ``cluster`` section that make_client takes (the others: progress, pause-timeout).
CLIENT_KEYS = ("workers", "threads-per-worker", "memory-limit", "scheduler", "scheduler-file", "gpu", "timeout",
               "host", "dashboard", "dashboard-address", "jobqueue", "tls-ca-file", "tls-cert", "tls-key", "local-workers",
               "private")


def client_from_options(options: dict, data_bytes: int | None = None) -> Client:
    """:func:`make_client` from a resolved ``cluster`` config section (keys as in :data:`btfdist.config.OPTIONS`).

    Parameters
    ----------
    options : dict
        The section, keys with dashes (``threads-per-worker``); keys not in ``CLIENT_KEYS`` are ignored.
    data_bytes : int, optional
        Bytes of raw data a pass reads (a local cluster's shape follows it: :func:`make_client`).

    Returns
    -------
    distributed.Client
        As :func:`make_client` returns it.
    """
    return make_client(**{key.replace("-", "_"): options[key] for key in CLIENT_KEYS if key in options},
                       data_bytes=data_bytes)


def close_client(client: Client) -> None:
    """Close ``client`` and the cluster it started, if it started one.

    Parameters
    ----------
    client : distributed.Client
        The client; its ``cluster`` (if any) is closed even when closing the client fails.
    """
    cluster = getattr(client, "cluster", None)
    try:
        client.close()
    finally:
        if cluster is not None:
            cluster.close()


@contextlib.contextmanager
def use_client(client: Client | None, options: dict, data_bytes: int | None = None):
    """Context manager: ``client`` if given, else the current client, else a new one from ``options``.

    Parameters
    ----------
    client : distributed.Client or None
        A client to use as it is.
    options : dict
        The resolved ``cluster`` section, for :func:`client_from_options`.
    data_bytes : int, optional
        Bytes of raw data a pass reads, for the shape of a new local cluster.

    Yields
    ------
    distributed.Client
        The client; one made here is closed, with the cluster it started, on exit.
    """
    if client is None:
        client = _current_client()
    if client is not None:
        yield client
        return
    made = client_from_options(options, data_bytes)
    try:
        yield made
    finally:
        close_client(made)


def _current_client() -> Client | None:
    """The current client (the default one, or a worker's), or None when there is none.

    Only the lookup is guarded: a ValueError raised by the caller's own work must reach the caller, not
    be taken for "no client" (``get_client`` raises ValueError when there is none).
    """
    from distributed import get_client

    try:
        return get_client()
    except ValueError:
        return None


#: Where the dashboard of a cluster btfdist starts listens unless ``cluster.dashboard-address`` says: a free
#: port on the loopback interface, whatever ``cluster.host`` is.
DEFAULT_DASHBOARD_ADDRESS = "127.0.0.1:0"


def link_host(address: str | None) -> str | None:
    """The host a dashboard link names for a dashboard listening at ``address`` (``host:port``): that host,
    or this machine's address where it listens on every interface (``0.0.0.0``, ``::``, no host).

    Parameters
    ----------
    address : str or None
        The dashboard address given to the cluster; None: no dashboard.

    Returns
    -------
    str or None

    Examples
    --------
    >>> link_host("127.0.0.1:0"), link_host("[::1]:8787"), link_host(None)
    ('127.0.0.1', '::1', None)
    >>> link_host(":8787") == link_host("0.0.0.0:0") == link_host("[::]:0") != "0.0.0.0"
    True
    """
    if address is None:
        return None
    host = address.rsplit(":", 1)[0] if ":" in address else address
    host = host.removeprefix("[").removesuffix("]")
    if host in ("", "0.0.0.0", "::"):
        from distributed.utils import get_ip

        return get_ip()
    return host


def dashboard_link(client: Client) -> str | None:
    """The dashboard URL, if the scheduler serves one (a scheduler started with ``--no-dashboard`` has none).

    One rule for a cluster btfdist started (:func:`make_client`): the link names the host the dashboard
    listens on (:func:`link_host`), so it always works: ``127.0.0.1`` by default, also where ``cluster.host``
    opens the scheduler to other machines. A scheduler started elsewhere: distributed's link.

    Parameters
    ----------
    client : distributed.Client
        A connected client.

    Returns
    -------
    str or None
        The link, or None without a dashboard service or when the scheduler cannot be asked.
    """
    from distributed.utils import format_dashboard_link

    try:
        if getattr(client, "btfdist_dashboard", True) is False:
            return None   # started without one: its scheduler's HTTP server serves /metrics and /health only
        services = client.scheduler_info(n_workers=0).get("services", {})
        if "dashboard" not in services:
            return None
        host = getattr(client, "btfdist_dashboard_host", None)
        if host is None:
            return client.dashboard_link
        return format_dashboard_link(f"[{host}]" if ":" in host else host, services["dashboard"])
    except Exception:  # no dashboard service: not an error for the job
        return None


# ---- where a command-line run's logs go ---------------------------------------------------------------


