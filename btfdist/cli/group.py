"""The ``btfdist`` command group and its contract, shared by every command (:mod:`btfdist.cli`).

Contract: ``--help`` on every command; exit 0 on success; bad input exits non-zero with one line
``error: ...`` on stderr and no traceback. SIGINT (Ctrl-C) and SIGTERM stop a command the same way, after
its temporaries are removed: one line ``error: interrupted`` (exit 130) or ``error: interrupted (SIGTERM)``
(exit 143 = 128 + 15).
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import os
import signal
import sys
import threading
import warnings

import click

from .options import option

# Errors that mean "bad input" (a missing file, an invalid store, a bad option value); anything else is a bug
# and keeps its traceback.
_INPUT_ERRORS = (ValueError, OSError, IndexError)

# The log of the cluster run in progress (btfdist.runtime.runlog.RunLog), so that an error line can name it.
_RUN_LOG = None


def _log_hint() -> str:
    return _RUN_LOG.hint() if _RUN_LOG is not None else ""


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that the same cleanup runs."""


def _on_sigterm(signum, frame):
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second SIGTERM ends the process at once
    raise _Terminated()


def _interrupted(err: KeyboardInterrupt):
    if isinstance(err, _Terminated):
        click.echo("error: interrupted (SIGTERM)", err=True)
        sys.exit(128 + signal.SIGTERM)
    click.echo("error: interrupted", err=True)
    sys.exit(128 + signal.SIGINT)


def _show_warning(message, category, filename, lineno, file=None, line=None, *, default):
    from ..errors import CheckpointWarning, LeftoverWarning, RechunkWarning, TargetWarning

    if issubclass(category, (CheckpointWarning, LeftoverWarning, RechunkWarning, TargetWarning)):  # a note for the user, not a developer: one line
        click.echo(f"warning: {message}", err=True)
    else:
        default(message, category, filename, lineno, file, line)


class _Group(click.Group):
    """A click group that reports every usage or input error as a single ``error: ...`` line."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        global _RUN_LOG
        _RUN_LOG = None
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        entry = args is None   # the process's own command line (console script, python -m), not a caller's list
        main_thread = threading.current_thread() is threading.main_thread()  # signal handlers live there
        previous = signal.signal(signal.SIGTERM, _on_sigterm) if main_thread else None
        try:
            with warnings.catch_warnings():
                warnings.showwarning = functools.partial(_show_warning, default=warnings.showwarning)
                rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except KeyboardInterrupt as err:  # raised outside click's own handling
            _interrupted(err)
        except click.exceptions.Exit as stop:
            sys.exit(stop.exit_code)
        except click.ClickException as err:
            message = " ".join(err.format_message().split())
            hint = ""
            ctx = getattr(err, "ctx", None)
            if isinstance(err, click.UsageError) and ctx is not None:
                hint = f" (see '{ctx.command_path} --help')"
            click.echo(f"error: {message}{hint}", err=True)
            sys.exit(err.exit_code)
        except click.exceptions.Abort as err:
            if isinstance(err.__cause__, KeyboardInterrupt):  # click turns Ctrl-C into Abort
                _interrupted(err.__cause__)
            click.echo("error: aborted", err=True)
            sys.exit(1)
        except _INPUT_ERRORS as err:
            click.echo(f"error: {' '.join(str(err).split())}{_log_hint()}", err=True)
            sys.exit(1)
        finally:
            if main_thread:
                signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)
        # --help and friends return an exit code; commands return None on success.
        code = rv if isinstance(rv, int) else 0
        if entry and main_thread:
            _leave(code)
        sys.exit(code)


def _leave(code: int):
    """End the process after a command that succeeded: flush, run the exit handlers, and skip the teardown.

    The interpreter's own teardown after the exit handlers (every module, then a last collection of the
    objects dask, distributed, xarray and pandas made) took 1.0-1.4 s of a 9-11 s ``btfdist compress`` on a
    2-core laptop (issue 20). Nothing is left to do by then: the command has written and committed its outputs
    and closed its cluster. What an ordinary exit does before that teardown still happens, in its order:
    threads that are not daemons are joined (``threading._shutdown``, which also stops idle executor
    threads), then the exit handlers run (distributed's, zarr's, logging's, temporary files'). Failures leave
    through ``sys.exit`` as before.
    """
    try:
        for stream in (sys.stdout, sys.stderr):
            stream.flush()
        threading._shutdown()
        atexit._run_exitfuncs()
        for stream in (sys.stdout, sys.stderr):
            stream.flush()
    except BaseException:   # a closed pipe or a failing handler: leave the ordinary way, which reports it
        sys.exit(code)
    os._exit(code)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="btfdist")
def main():
    """btfdist: distributed block PCA compression of Bidirectional Texture Functions."""


def cluster_options(func):
    """Options that choose the cluster (shared by every command that runs on one).

    Parameters
    ----------
    func : callable
        A click command function.

    Returns
    -------
    callable
        ``func`` with the options ``--workers``, ``--threads-per-worker``, ``--local-workers``,
        ``--private/--no-private``, ``--memory-limit``, ``--scheduler``, ``--scheduler-file``, ``--gpu``,
        ``--timeout``, ``--dashboard``, ``--config`` and ``--verbose`` added, in that order.
    """
    options = [
        option("cluster", "workers"),
        option("cluster", "threads-per-worker"),
        option("cluster", "local-workers"),
        option("cluster", "private", negatable=True),
        option("cluster", "memory-limit", metavar="SIZE"),
        option("cluster", "scheduler", metavar="ADDRESS"),
        option("cluster", "scheduler-file", type=click.Path(dir_okay=False)),
        option("cluster", "gpu"),
        option("cluster", "timeout"),
        option("cluster", "dashboard"),
        click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
                     help="YAML file of options (sections compress, cluster, job; the keys of the options table)."),
        click.option("-v", "--verbose", is_flag=True, default=False,
                     help="Show the cluster's log records on stderr (default: a log file, named on failure)."),
    ]
    return _apply(options, func)


def start_client(config_file, verbose=False, *, data_bytes=None, meanwhile=None, **given):
    """A client from the cluster options, with the run's log records routed to a file unless ``verbose``.

    Parameters
    ----------
    config_file : str or None
        The ``--config`` file.
    verbose : bool, default False
        Keep the log records on stderr.
    data_bytes : int, optional
        Bytes of raw data a pass reads: a local cluster is one in-process worker of threads or worker
        processes by it (:mod:`btfdist.runtime.shape`).
    meanwhile : callable, optional
        Work to do while the cluster starts (opening and checking the input), in another thread; its
        result is returned as a third value. If it raises, the cluster is closed and its error raised (an
        input error comes before a cluster's).
    **given
        The cluster options given on the command line.

    Returns
    -------
    client : distributed.Client
    progress : bool
        Whether to draw progress bars (``cluster.progress``).
    result : object
        Only with ``meanwhile``: what it returned.
    """
    global _RUN_LOG
    from ..runtime.runlog import RunLog
    from ..runtime.client import client_from_options, close_client, dashboard_link
    from ..config import resolve

    c = resolve("cluster", given, config_file=config_file)
    job = _Meanwhile(meanwhile) if meanwhile is not None else None
    _RUN_LOG = RunLog(verbose).__enter__()
    client = None
    try:
        try:
            with _signals_ignored():
                client = client_from_options(c, data_bytes)
        except BaseException:
            if job is not None:
                try:
                    job.result()
                except BaseException:   # an input error is the one to report
                    _discard_run_log()
                    raise
            raise
        if job is not None:
            try:
                result = job.result()
            except BaseException:
                close_client(client)
                _discard_run_log()
                raise
    except BaseException:
        if _RUN_LOG is not None:
            _RUN_LOG.__exit__(*sys.exc_info())
        raise
    try:
        _RUN_LOG.attach(client)
    except BaseException as exc:   # a worker that ended as the cluster started: close it all, then one line
        close(client)
        if isinstance(exc, Exception):
            from ..errors import ClusterError

            raise ClusterError(f"a worker of the local cluster ended while it started ({' '.join(str(exc).split())}); "
                               "a --memory-limit below what a worker process needs does this") from None
        raise
    link = dashboard_link(client)
    if link:
        click.echo(f"dashboard: {link}", err=True)
    elif c["dashboard"] == "auto" and getattr(client, "btfdist_cluster", None):
        click.echo("dashboard: not started for a run this small (--dashboard on starts it)", err=True)
    return (client, c["progress"]) if job is None else (client, c["progress"], result)


def _discard_run_log():
    """Close the run log as after a clean run (its file removed), and point no error line to it.

    For an input error found while the cluster started: whatever the log holds by then came from the cluster's
    start or close (a busy dashboard port, a slow close under load), not from the error being reported.
    """
    global _RUN_LOG
    if _RUN_LOG is not None:
        _RUN_LOG.__exit__(None, None, None)
        _RUN_LOG = None


class _Meanwhile:
    """Runs a function in a daemon thread; :meth:`result` waits for it and returns or raises what it did."""

    def __init__(self, func):
        self._value, self._error = None, None
        self._thread = threading.Thread(target=self._run, args=(func,), name="btfdist-check-inputs", daemon=True)
        self._thread.start()

    def _run(self, func):
        try:
            self._value = func()
        except BaseException as exc:   # handed to the main thread
            self._error = exc

    def result(self):
        self._thread.join()
        if self._error is not None:
            error, self._error = self._error, None
            raise error
        return self._value


@contextlib.contextmanager
def _signals_ignored():
    """Ignore SIGINT and SIGTERM while a LocalCluster starts its worker processes, which keep that setting.

    Ctrl-C (or a SIGTERM to the process group) then reaches only this process, which cancels the work, waits
    for running tasks, removes its temporaries and closes the cluster, instead of workers dying mid-write.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)


def job_paths(raw, out, config_file):
    """RAW and OUT as given, else from the config's ``job`` section; a usage error names what is missing.

    Parameters
    ----------
    raw : str or None
        The RAW argument (input store); None takes ``job.input``.
    out : str or None
        The OUT argument (output store); None takes ``job.output``.
    config_file : str or None
        The ``--config`` file.

    Returns
    -------
    raw : str
        The input store's path.
    out : str
        The output store's path.

    Raises
    ------
    click.UsageError
        If either is given neither on the command line nor in the config.
    """
    from ..config import resolve

    job = resolve("job", {"input": raw, "output": out}, config_file=config_file)
    missing = [name for name, value in (("RAW", job["input"]), ("OUT", job["output"])) if not value]
    if missing:
        raise click.UsageError(f"missing {' and '.join(missing)}: give {' and '.join(missing)} on the command line "
                               "or job.input / job.output in the --config file")
    return job["input"], job["output"]


def close(client):
    """Close the client and a cluster it started; then stop routing logs (the file stays after a failure).

    Parameters
    ----------
    client : distributed.Client
    """
    from ..runtime.client import close_client

    failure = sys.exc_info()
    try:
        close_client(client)
    finally:
        if _RUN_LOG is not None:
            _RUN_LOG.__exit__(*failure)


def _apply(decorators, func):
    for decorator in reversed(decorators):
        func = decorator(func)
    return func
