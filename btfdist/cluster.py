"""Make a Dask client: a LocalCluster of NumPy workers (default), a LocalCUDACluster with one worker per
GPU, or a connection to a running scheduler (by address or scheduler file). Also what a run needs to know
of the workers (memory, threads) and where a command-line run's cluster logs go."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import multiprocessing
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from distributed import Client, LocalCluster
from distributed.diagnostics.plugin import WorkerPlugin


GPU_THREADS_PER_WORKER = 2


class ClusterError(ConnectionError):
    """No cluster could be made or reached (a ConnectionError, so callers treat it as bad input)."""


class WorkerMemoryError(ValueError):
    """The workers' memory cannot hold one block (a ValueError: the memory limit given is bad input), or every
    worker stayed paused on memory for longer than ``cluster.pause-timeout``."""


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


def security_from(tls_ca_file: str | None = None, tls_cert: str | None = None, tls_key: str | None = None):
    """distributed's :class:`~distributed.security.Security` from the config's TLS files, or None.

    The one certificate and key serve every role this process plays: the client, and the scheduler and
    workers of a cluster it starts.

    Parameters
    ----------
    tls_ca_file : str, optional
        CA certificate file.
    tls_cert : str, optional
        Certificate file.
    tls_key : str, optional
        Private key file.

    Returns
    -------
    distributed.security.Security or None
        Requiring encryption; None when no file is given (then distributed's own ``distributed.comm.tls.*``
        settings apply).

    Raises
    ------
    ClusterError
        Only some of the three files are given, or one does not exist.
    """
    files = {"tls-ca-file": tls_ca_file, "tls-cert": tls_cert, "tls-key": tls_key}
    if not any(files.values()):
        return None
    missing = [key for key, value in files.items() if not value]
    if missing:
        raise ClusterError(f"TLS needs cluster.tls-ca-file, cluster.tls-cert and cluster.tls-key; "
                           f"{', '.join('cluster.' + m for m in missing)} not given")
    for key, value in files.items():
        if not Path(value).expanduser().is_file():
            raise ClusterError(f"cluster.{key}: {value} does not exist")
    from distributed.security import Security

    ca, cert, key = (str(Path(v).expanduser()) for v in files.values())
    return Security(tls_ca_file=ca, tls_client_cert=cert, tls_client_key=key, tls_scheduler_cert=cert,
                    tls_scheduler_key=key, tls_worker_cert=cert, tls_worker_key=key, require_encryption=True)


def _check_security(address: str | None, security=None) -> None:
    """A ``tls://`` address needs TLS settings in the Dask config, or distributed fails with a TypeError."""
    if not address or not address.startswith("tls://") or security is not None:
        return
    from distributed.security import Security

    if Security().get_connection_args("client")["ssl_context"] is None:
        raise ClusterError(
            f"the scheduler at {address} speaks TLS, but no TLS security configuration was found: set "
            "distributed.comm.tls.ca-file, distributed.comm.tls.client.cert and distributed.comm.tls.client.key "
            "in the Dask config (e.g. DASK_DISTRIBUTED__COMM__TLS__CA_FILE=ca.pem, ...)"
        )


def make_client(*, workers: int | None = None, threads_per_worker: int | None = None,
                memory_limit="auto", scheduler: str | None = None, scheduler_file: str | None = None,
                gpu: bool = False, timeout: float = 10, dashboard: bool = True, host: str = "127.0.0.1",
                dashboard_address: str | None = None, jobqueue: dict | None = None,
                tls_ca_file: str | None = None, tls_cert: str | None = None, tls_key: str | None = None) -> Client:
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
    dashboard : bool
        Serve the dashboard of a local cluster.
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

    Returns
    -------
    distributed.Client
        Connected to the scheduler given, or to a cluster started here (closed by :func:`close_client`).

    Raises
    ------
    ClusterError
        No scheduler answered, a scheduler file is missing, or a ``tls://`` address has no TLS settings.
    ValueError
        Both ``scheduler`` and ``scheduler_file``, or ``jobqueue`` with either of them.
    RuntimeError
        Called while a spawned worker process imports the main script (no ``if __name__ == "__main__":``).
    """
    from .config import validate

    validate({"cluster": {"workers": workers, "threads-per-worker": threads_per_worker,
                          "memory-limit": memory_limit, "scheduler": scheduler, "scheduler-file": scheduler_file,
                          "gpu": gpu, "timeout": timeout, "host": host, "dashboard-address": dashboard_address,
                          "jobqueue": jobqueue, "tls-ca-file": tls_ca_file, "tls-cert": tls_cert,
                          "tls-key": tls_key}},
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
    # A batch cluster's scheduler listens where the compute nodes reach it (host), its dashboard stays on this
    # node's loopback unless configured (an ssh tunnel reaches it).
    address = (dashboard_address or ("127.0.0.1:0" if jobqueue else f"{host}:0")) if dashboard else None
    protocol = {"protocol": "tls://", "security": security} if security is not None else {}
    if jobqueue:
        cluster = jobqueue_cluster(jobqueue, host=host, dashboard_address=address, security=security)
        client = Client(cluster, security=security)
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
        cluster = LocalCUDACluster(memory_limit=memory_limit, dashboard_address=address, host=host,
                                   threads_per_worker=threads_per_worker or GPU_THREADS_PER_WORKER, **protocol)
    else:
        kwargs = {}
        if workers is not None:
            kwargs["n_workers"] = workers
        if threads_per_worker is not None:
            kwargs["threads_per_worker"] = threads_per_worker
        elif workers is not None:
            kwargs["threads_per_worker"] = max(1, (os.cpu_count() or 1) // workers)
        cluster = LocalCluster(memory_limit=memory_limit, dashboard_address=address, host=host, processes=True,
                               **kwargs, **protocol)
    return Client(cluster, security=security)


# Keys of the ``cluster`` section that make_client takes (the others: progress, pause-timeout).
CLIENT_KEYS = ("workers", "threads-per-worker", "memory-limit", "scheduler", "scheduler-file", "gpu", "timeout",
               "host", "dashboard-address", "jobqueue", "tls-ca-file", "tls-cert", "tls-key")


def client_from_options(options: dict) -> Client:
    """:func:`make_client` from a resolved ``cluster`` config section (keys as in btfdist.yaml).

    Parameters
    ----------
    options : dict
        The section, keys with dashes (``threads-per-worker``); keys not in ``CLIENT_KEYS`` are ignored.

    Returns
    -------
    distributed.Client
        As :func:`make_client` returns it.
    """
    return make_client(**{key.replace("-", "_"): options[key] for key in CLIENT_KEYS if key in options})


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
def use_client(client: Client | None, options: dict):
    """Context manager: ``client`` if given, else the current client, else a new one from ``options``.

    Parameters
    ----------
    client : distributed.Client or None
        A client to use as it is.
    options : dict
        The resolved ``cluster`` section, for :func:`client_from_options`.

    Yields
    ------
    distributed.Client
        The client; one made here is closed, with the cluster it started, on exit.
    """
    if client is not None:
        yield client
        return
    from distributed import get_client

    with contextlib.suppress(ValueError):
        yield get_client()
        return
    made = client_from_options(options)
    try:
        yield made
    finally:
        close_client(made)


# ---- batch-system workers (dask-jobqueue) ---------------------------------------------------------------

# What cluster.jobqueue accepts, and its defaults (deploy/README.md explains each).
JOBQUEUE_DEFAULTS = {
    "system": None,             # slurm or pbs
    "jobs": 1,                  # batch jobs (one node each)
    "gpus-per-job": 0,          # one `dask cuda worker` per GPU; 0: CPU workers
    "workers-per-job": 1,       # CPU workers (processes) per job, when gpus-per-job is 0
    "cores-per-job": 1,
    "threads-per-worker": None,  # default: 2 per GPU worker, cores / workers for CPU workers
    "memory-per-worker": "4GiB",  # host memory limit of each worker
    "device-memory-limit": None,  # GPU workers: where dask-cuda starts spilling device memory (e.g. 70GiB)
    "walltime": None,
    "queue": None,
    "account": None,
    "environment": [],          # shell lines that prepare the job's environment (module load, activate ...)
    "python": None,             # the workers' python; default: this process's
    "log-directory": None,
    "local-directory": None,    # the workers' scratch (spilled data); default: the job's working directory
    "interface": None,          # network interface the workers (and the scheduler) use, e.g. ib0
    "extra-directives": [],     # more #SBATCH / #PBS lines, without the prefix
    "wait": 600,                # seconds to wait for the first worker before failing
}
JOBQUEUE_SYSTEMS = ("slurm", "pbs")
# The module GPU jobs run as `python -m MODULE`: `dask cuda worker` (one worker per visible GPU).
CUDA_WORKER_MODULE = "btfdist.cuda_worker"


def jobqueue_options(spec: dict) -> dict:
    """``cluster.jobqueue`` checked (unknown keys, the system) and completed with :data:`JOBQUEUE_DEFAULTS`.

    Parameters
    ----------
    spec : dict
        The section as given; keys with ``_`` or ``-``.

    Returns
    -------
    dict
        Every key of :data:`JOBQUEUE_DEFAULTS`, with dashes; ``environment`` and ``extra-directives`` as lists.

    Raises
    ------
    ConfigError
        An unknown key, a missing or unknown ``system``, or a count below its minimum.
    """
    from .config import ConfigError

    given = {str(k).replace("_", "-"): v for k, v in spec.items()}
    unknown = sorted(set(given) - set(JOBQUEUE_DEFAULTS))
    if unknown:
        raise ConfigError(f"unknown key cluster.jobqueue.{unknown[0]}; known: {', '.join(JOBQUEUE_DEFAULTS)}")
    options = {**JOBQUEUE_DEFAULTS, **given}
    if options["system"] not in JOBQUEUE_SYSTEMS:
        raise ConfigError(f"cluster.jobqueue.system must be one of {', '.join(JOBQUEUE_SYSTEMS)}, "
                          f"got {options['system']!r}")
    for key, least in (("jobs", 1), ("gpus-per-job", 0), ("workers-per-job", 1), ("cores-per-job", 1)):
        if not isinstance(options[key], int) or isinstance(options[key], bool) or options[key] < least:
            raise ConfigError(f"cluster.jobqueue.{key} must be an integer of at least {least}, got {options[key]!r}")
    for key in ("environment", "extra-directives"):
        if isinstance(options[key], str):
            options[key] = [options[key]]
    return options


def jobqueue_cluster(spec: dict, *, host: str = "127.0.0.1", dashboard_address: str | None = None,
                     security=None, scale: bool = True):
    """A dask-jobqueue ``SLURMCluster`` or ``PBSCluster`` from ``cluster.jobqueue`` (:func:`jobqueue_options`).

    GPU jobs (``gpus-per-job`` > 0) ask the batch system for that many GPUs and run one ``dask cuda worker``
    (:data:`CUDA_WORKER_MODULE`), which starts one worker per GPU of the job, each with
    ``threads-per-worker`` threads (default 2), ``memory-per-worker`` of host memory and
    ``device-memory-limit``. ``environment`` lines run first in each job (install or activate btfdist with
    its GPU extra there). ``scale``: submit the ``jobs`` at once (False: only build the cluster, e.g. to read
    its ``job_script()``).

    Parameters
    ----------
    spec : dict
        The ``cluster.jobqueue`` section.
    host : str
        Interface the scheduler listens on (unless ``interface`` is set in ``spec``).
    dashboard_address : str, optional
        ``host:port`` of the dashboard.
    security : distributed.security.Security, optional
        TLS for the scheduler and workers (:func:`security_from`).
    scale : bool
        Submit the jobs now.

    Returns
    -------
    dask_jobqueue.SLURMCluster or dask_jobqueue.PBSCluster
        The cluster, per ``system``.

    Raises
    ------
    ConfigError
        If ``spec`` is invalid (:func:`jobqueue_options`).
    """
    from dask.utils import format_bytes, parse_bytes

    o = jobqueue_options(spec)
    gpus = o["gpus-per-job"]
    memory = parse_bytes(o["memory-per-worker"])
    workers = gpus or o["workers-per-job"]
    threads = o["threads-per-worker"] or (GPU_THREADS_PER_WORKER if gpus else max(1, o["cores-per-job"] // workers))
    per_worker = format_bytes(memory).replace(" ", "")
    # Batch systems do not expand ~ in their directives.
    folder = {key: str(Path(o[key]).expanduser()) if o[key] else None for key in ("log-directory", "local-directory")}
    kwargs = dict(cores=o["cores-per-job"], memory=f"{memory * workers}B", processes=1 if gpus else workers,
                  walltime=o["walltime"], queue=o["queue"], account=o["account"], log_directory=folder["log-directory"],
                  local_directory=folder["local-directory"], python=o["python"] or sys.executable,
                  job_script_prologue=list(o["environment"]), interface=o["interface"], security=security,
                  protocol="tls://" if security is not None else None,
                  scheduler_options={"host": host if o["interface"] is None else None,
                                     "dashboard_address": dashboard_address, "interface": o["interface"]})
    if gpus:
        # dask-jobqueue passes --nthreads and --memory-limit for the whole job; the later values here are the
        # ones click keeps: per GPU worker.
        extra = ["--nthreads", threads, "--memory-limit", per_worker]
        if o["device-memory-limit"]:
            extra += ["--device-memory-limit", format_bytes(parse_bytes(o["device-memory-limit"])).replace(" ", "")]
        kwargs.update(worker_command=CUDA_WORKER_MODULE, worker_extra_args=[str(x) for x in extra])
    directives = list(o["extra-directives"])
    if o["system"] == "slurm":
        from dask_jobqueue import SLURMCluster as cls

        if gpus:
            directives.append(f"--gres=gpu:{gpus}")
        kwargs["job_extra_directives"] = directives
    else:
        from dask_jobqueue import PBSCluster as cls

        gib = math.ceil(memory * workers / 2**30)
        kwargs["resource_spec"] = f"select=1:ncpus={o['cores-per-job']}:mem={gib}gb" + (f":ngpus={gpus}" if gpus else "")
        kwargs["job_extra_directives"] = directives
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    kwargs["scheduler_options"] = {k: v for k, v in kwargs["scheduler_options"].items() if v is not None}
    cluster = cls(**kwargs)
    if scale:
        cluster.scale(jobs=o["jobs"])
    return cluster


def _gpu_memory():
    """Total memory of this worker's GPU, or None if the worker has no CuPy or no GPU."""
    try:
        import cupy

        return int(cupy.cuda.runtime.memGetInfo()[1]) if cupy.cuda.runtime.getDeviceCount() else None
    except Exception:  # no cupy, no driver: a CPU worker
        return None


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
        Smallest total GPU memory of a worker (None: NumPy workers).
    fraction : float
        :func:`pause_fraction`.
    tightest : str
        Address of the worker with least available memory.
    """

    memory_limit: int | None
    available: float | None
    in_use: int
    threads: int
    total_threads: int
    gpu_memory: int | None
    fraction: float
    tightest: str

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
    gpus = [] if starved else [g for g in client.run(_gpu_memory).values() if g]
    return WorkerResources(
        memory_limit=min(limits) if all(limits) else None,
        available=room[tightest] if limited else None,
        in_use=in_use,
        threads=max((w.get("nthreads") or 1) for w in info.values()),
        total_threads=sum((w.get("nthreads") or 1) for w in info.values()),
        gpu_memory=min(gpus) if gpus else None,
        fraction=fraction,
        tightest=tightest,
    )


def dashboard_link(client: Client) -> str | None:
    """The dashboard URL, if the scheduler serves one (a scheduler started with ``--no-dashboard`` has none).

    Parameters
    ----------
    client : distributed.Client
        A connected client.

    Returns
    -------
    str or None
        ``client.dashboard_link``, or None without a dashboard service or when the scheduler cannot be asked.
    """
    try:
        if "dashboard" not in client.scheduler_info(n_workers=0).get("services", {}):
            return None
        return client.dashboard_link
    except Exception:  # no dashboard service: not an error for the job
        return None


# ---- where a command-line run's logs go ---------------------------------------------------------------

class _StderrToFile(WorkerPlugin):
    """Points a local worker process's standard error (its log records, tracebacks, warnings) at a file."""

    name = "btfdist-stderr-to-file"

    def __init__(self, path: str, client_pid: int):
        self.path, self.client_pid = path, client_pid

    def setup(self, worker):
        if os.getpid() == self.client_pid:  # a worker thread in the client's own process: leave its stderr
            return
        sys.stderr.flush()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        os.dup2(fd, 2)
        os.close(fd)


def _stderr_handlers():
    """(logger, handler) pairs of this process's handlers that write to standard error."""
    streams = {id(sys.stderr), id(sys.__stderr__)}
    loggers = [logging.getLogger()] + [logging.getLogger(name) for name, obj in
                                       list(logging.Logger.manager.loggerDict.items())
                                       if isinstance(obj, logging.Logger)]
    return [(lg, h) for lg in loggers for h in lg.handlers
            if type(h) is logging.StreamHandler and id(getattr(h, "stream", None)) in streams]


def _start_resource_tracker(path) -> None:
    """Start multiprocessing's resource tracker (one per process, started on first use) with its standard
    error on ``path``: at exit it reports the semaphores of worker processes the nanny killed, which is a
    log record, not a message for the terminal."""
    from multiprocessing import resource_tracker

    if getattr(resource_tracker._resource_tracker, "_fd", None) is not None:  # already running
        return
    sys.stderr.flush()
    saved = os.dup(2)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.dup2(fd, 2)
        resource_tracker.ensure_running()
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(fd)


# Folder of RunLog files; None: the system's temporary folder (tempfile.gettempdir()).
LOG_FOLDER: str | None = None


class RunLog:
    """Where the log records of a command-line run go.

    A file (``btfdist-<time>-<pid>.log`` in the system temporary folder), so that the terminal shows one line
    per failure; with ``verbose`` they stay on standard error.

    Use as a context manager around the run; :meth:`attach` also sends the standard error of a LocalCluster's
    worker processes to the file. On a clean exit the file is removed; after a failure it is kept, and
    :meth:`hint` names it.

    Parameters
    ----------
    verbose : bool
        Leave the records on standard error (no file).
    folder : str or path-like, optional
        Folder of the log file; default ``LOG_FOLDER``, else the system temporary folder.
    """

    def __init__(self, verbose: bool = False, folder=None):
        self.path = None
        if not verbose:
            stamp = time.strftime("%Y%m%d-%H%M%S")
            self.path = Path(folder or LOG_FOLDER or tempfile.gettempdir()) / f"btfdist-{stamp}-{os.getpid()}.log"
        self._swapped: list = []
        self._handler = None
        self._warnings = False

    def __enter__(self) -> "RunLog":
        if self.path is None:
            return self
        import dask

        self._handler = logging.FileHandler(self.path, delay=True)
        self._handler.setFormatter(logging.Formatter(dask.config.get("distributed.admin.log-format")))
        for logger, handler in _stderr_handlers():
            logger.removeHandler(handler)
            logger.addHandler(self._handler)
            self._swapped.append((logger, handler))
        _start_resource_tracker(self.path)
        # Python warnings raised here (e.g. by distributed) go to the file too.
        logging.captureWarnings(True)
        self._warnings = True
        logging.getLogger("py.warnings").addHandler(self._handler)
        logging.getLogger("py.warnings").propagate = False
        return self

    def attach(self, client: Client) -> None:
        """Send the standard error of the client's local worker processes to the file.

        No effect with ``verbose``, on a cluster this process did not start, or on batch jobs: their workers
        log where they were started.

        Parameters
        ----------
        client : distributed.Client
            The run's client; only a LocalCluster's (or LocalCUDACluster's) workers are redirected.
        """
        # Only a LocalCluster's (a LocalCUDACluster is one): batch jobs' workers run on other nodes and keep
        # their output in the jobs' logs.
        if self.path is not None and isinstance(getattr(client, "cluster", None), LocalCluster):
            client.register_plugin(_StderrToFile(str(self.path), os.getpid()))

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.path is None or self._handler is None:
            return
        for logger, handler in self._swapped:
            logger.removeHandler(self._handler)
            logger.addHandler(handler)
        self._swapped.clear()
        if self._warnings:
            logging.getLogger("py.warnings").removeHandler(self._handler)
            logging.getLogger("py.warnings").propagate = True
            logging.captureWarnings(False)
        self._handler.close()
        if exc_type is None or not self.has_records():
            with contextlib.suppress(OSError):
                self.path.unlink()

    def has_records(self) -> bool:
        """Whether the file exists and holds anything.

        Returns
        -------
        bool
            False with ``verbose`` (no file) or when the file is missing or empty.
        """
        try:
            return self.path is not None and self.path.stat().st_size > 0
        except OSError:
            return False

    def hint(self) -> str:
        """`` (log: PATH)`` when the file holds the failure's records, else ``""``.

        Returns
        -------
        str
            The suffix for a failure's one-line message.
        """
        return f" (log: {self.path})" if self.has_records() else ""


def jobqueue_script(config_file) -> str:
    """The job script that the ``cluster.jobqueue`` section of ``config_file`` submits (nothing is submitted).

    Parameters
    ----------
    config_file : str or path-like
        A YAML config file.

    Returns
    -------
    str
        The batch script of one job.

    Raises
    ------
    ConfigError
        The file has no ``cluster.jobqueue`` section, or it is invalid.
    """
    from .config import ConfigError, resolve

    options = resolve("cluster", config_file=config_file)
    if not options["jobqueue"]:
        raise ConfigError(f"{config_file} has no cluster.jobqueue section")
    security = security_from(options["tls-ca-file"], options["tls-cert"], options["tls-key"])
    cluster = jobqueue_cluster(options["jobqueue"], host=options["host"], dashboard_address=None,
                               security=security, scale=False)
    try:
        return cluster.job_script()
    finally:
        cluster.close()
