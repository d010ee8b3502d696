"""Where a command-line run's log records go: a private file, named on failure, so that the terminal shows
one line per error (:class:`RunLog`)."""

from __future__ import annotations
import contextlib
import logging
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path
from distributed import Client, LocalCluster
from distributed.diagnostics.plugin import WorkerPlugin

from ..errors import CheckpointWarning, LeftoverWarning, RechunkWarning


#: How the workers and the resource tracker open the log file that :meth:`RunLog.__enter__` created: no
#: creating, no following a symbolic link put in its place.
_APPEND_EXISTING = os.O_WRONLY | os.O_APPEND | os.O_NOFOLLOW


def _create_private(path: Path) -> Path:
    """Create a new empty file for the log at ``path`` (or, if that name is taken, ``<stem>-1.log``, ...),
    readable by its owner only; return the path made.

    ``O_EXCL`` with ``O_CREAT`` fails on any existing name, a symbolic link included (which it never
    follows; ``O_NOFOLLOW`` says so twice): a link planted in a shared temporary folder under the name a
    run will use cannot redirect the run's records into another file.
    """
    flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW
    for n in range(100):
        candidate = path if n == 0 else path.with_name(f"{path.stem}-{n}{path.suffix}")
        try:
            os.close(os.open(candidate, flags, 0o600))
            return candidate
        except FileExistsError:
            continue
    raise FileExistsError(f"cannot create a run log beside {path}: 100 names are taken")


class _AppendHandler(logging.FileHandler):
    """A FileHandler that appends to the existing log file and never follows a symbolic link to another."""

    def _open(self):
        return os.fdopen(os.open(self.baseFilename, _APPEND_EXISTING), "a", encoding="utf-8")


class _StderrToFile(WorkerPlugin):
    """Points a local worker process's standard error (its log records, tracebacks, warnings) at a file."""

    name = "btfdist-stderr-to-file"

    def __init__(self, path: str, client_pid: int):
        self.path, self.client_pid = path, client_pid

    def setup(self, worker):
        if os.getpid() == self.client_pid:  # a worker thread in the client's own process: leave its stderr
            return
        sys.stderr.flush()
        fd = os.open(self.path, _APPEND_EXISTING)   # the run's own file (RunLog made it), never a link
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
    fd = os.open(path, _APPEND_EXISTING)
    try:
        os.dup2(fd, 2)
        resource_tracker.ensure_running()
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(fd)


#: Warnings shown as they were while a RunLog holds the others' records (a missed rank target is told by
#: the command after the run, from the output's attrs).
USER_NOTES = (CheckpointWarning, LeftoverWarning, RechunkWarning)

# Folder of RunLog files; None: the system's temporary folder (tempfile.gettempdir()).
LOG_FOLDER: str | None = None


class RunLog:
    """Where the log records of a command-line run go.

    A file (``btfdist-<time>-<pid>.log`` in the system temporary folder), so that the terminal shows one line
    per failure; with ``verbose`` they stay on standard error. The file is created anew (``O_EXCL``, mode
    0600; another name if that one is taken, by a file or a planted symbolic link, which is never followed).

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

        self.path = _create_private(self.path)
        self._handler = _AppendHandler(self.path, delay=True)
        self._handler.setFormatter(logging.Formatter(dask.config.get("distributed.admin.log-format")))
        for logger, handler in _stderr_handlers():
            logger.removeHandler(handler)
            logger.addHandler(self._handler)
            self._swapped.append((logger, handler))
        _start_resource_tracker(self.path)
        # Python warnings raised here (e.g. by distributed) go to the file too.
        # Except the notes meant for the user (a leftover removed, a damaged checkpoint file): they keep the
        # handler they had (the CLI's one line), from whichever thread warns (the input is checked in one of
        # its own while the cluster starts).
        shown = warnings.showwarning
        logging.captureWarnings(True)
        logged = warnings.showwarning

        def show(message, category, *args, **kwargs):
            (shown if issubclass(category, USER_NOTES) else logged)(message, category, *args, **kwargs)

        warnings.showwarning = show
        self._warnings = True
        # So do asyncio's records: an interrupted gather leaves "Task exception was never retrieved" (AllExit)
        # on the client's event loop, which logging's last-resort handler would print on the terminal.
        for name in ("py.warnings", "asyncio"):
            logging.getLogger(name).addHandler(self._handler)
            logging.getLogger(name).propagate = False
        if _LATE_LOOP_HANDLER is not None:   # an earlier run's, in this process
            logging.getLogger("asyncio").removeHandler(_LATE_LOOP_HANDLER)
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
            logging.captureWarnings(False)   # back to the handler before __enter__
        self._handler.close()
        kept = exc_type is not None and self.has_records()
        if not kept:
            with contextlib.suppress(OSError):
                self.path.unlink()
        _route_late_loop_records(self._handler, self.path if kept else None)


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


#: Where asyncio's records go once a run is over (see :func:`_route_late_loop_records`).
_LATE_LOOP_HANDLER: logging.Handler | None = None


def _route_late_loop_records(run_handler: logging.Handler, kept_log: Path | None) -> None:
    """After a run, asyncio's records go to the kept log file of a failed run, or nowhere.

    They come late: a future the interrupted run left on the client's event loop ("Future exception was never
    retrieved", a close that timed out) is reported when it is garbage collected, often at the exit of the
    process, after the one-line error; logging's last-resort handler would print it on the terminal.
    """
    global _LATE_LOOP_HANDLER
    logger = logging.getLogger("asyncio")
    logger.removeHandler(run_handler)
    if _LATE_LOOP_HANDLER is not None:
        logger.removeHandler(_LATE_LOOP_HANDLER)
        _LATE_LOOP_HANDLER.close()
    _LATE_LOOP_HANDLER = logging.NullHandler() if kept_log is None else _AppendHandler(kept_log, delay=True)
    if kept_log is not None:
        _LATE_LOOP_HANDLER.setFormatter(run_handler.formatter)
    logger.addHandler(_LATE_LOOP_HANDLER)
    logger.propagate = False
