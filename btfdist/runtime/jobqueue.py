"""Batch-system workers through dask-jobqueue (SLURM, PBS): the ``cluster.jobqueue`` options checked and
completed, the cluster started, and the job script it would submit (``deploy/job-script.py``)."""

from __future__ import annotations
import math
import sys
from pathlib import Path
from .resources import GPU_THREADS_PER_WORKER
from .tls import security_from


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
    from ..errors import ConfigError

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


#: The commands dask-jobqueue runs per batch system: submit a job, cancel it.
BATCH_COMMANDS = {"slurm": ("sbatch", "scancel"), "pbs": ("qsub", "qdel")}


def check_batch_commands(system: str) -> None:
    """Raise ClusterError naming the first of ``system``'s batch commands (:data:`BATCH_COMMANDS`) that is
    not on ``PATH``: without it no job is submitted and a run would wait ``cluster.jobqueue.wait`` for
    nothing.

    Parameters
    ----------
    system : {"slurm", "pbs"}

    Raises
    ------
    ClusterError
        Naming the missing command.
    """
    import shutil

    from ..errors import ClusterError

    for command in BATCH_COMMANDS[system]:
        if shutil.which(command) is None:
            raise ClusterError(f"cluster.jobqueue.system is {system}, but {command} is not on PATH: run on a node "
                               f"that submits {system.upper()} jobs (a login node), or use a config without jobqueue")


def jobqueue_cluster(spec: dict, *, host: str = "127.0.0.1", dashboard_address: str | None = None,
                     dashboard: bool = True,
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
        ``host:port`` of the dashboard (and of the scheduler's HTTP server without one).
    dashboard : bool, default True
        Serve the dashboard.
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
    ClusterError
        With ``scale``, if a batch command is not on ``PATH`` (:func:`check_batch_commands`).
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
                                     "dashboard_address": dashboard_address, "dashboard": dashboard,
                                     "interface": o["interface"]})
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
    if scale:
        check_batch_commands(o["system"])   # before the scheduler starts: nothing to wait for without them
    cluster = cls(**kwargs)
    if scale:
        cluster.scale(jobs=o["jobs"])
    return cluster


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
    from ..errors import ConfigError
    from ..config import resolve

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
CUDA_WORKER_MODULE = "btfdist.runtime.cuda_worker"
