"""``python -m btfdist.runtime.cuda_worker ARGS`` runs ``dask cuda worker ARGS``: one Dask worker per visible GPU.

dask-jobqueue starts a job's workers as ``python -m MODULE`` (its ``worker_command``), and dask-cuda's CLI
module has no ``__main__``; this is that entry point. It needs the GPU extra (``pip install 'btfdist[gpu]'``).
"""

from __future__ import annotations

import sys


def known_arguments(argv: list[str], known: set[str]) -> tuple[list[str], list[str]]:
    """``argv`` without the options not in ``known`` (and their values), and the dropped option names.

    dask-jobqueue writes options for ``dask worker`` (``--death-timeout``, ...) that ``dask cuda worker``
    may not have; it would take them for preload arguments and stop.

    Parameters
    ----------
    argv : list of str
        Command-line arguments; an option not in ``known`` drops its following value too, unless written
        ``--name=value`` or followed by another option.
    known : set of str
        Option names the command has (``--nthreads``).

    Returns
    -------
    kept : list of str
        ``argv`` without the unknown options.
    dropped : list of str
        Names of the unknown options, in order.

    Examples
    --------
    >>> known_arguments(["tcp://s:1", "--nthreads", "2", "--death-timeout", "60", "--x=1"], {"--nthreads"})
    (['tcp://s:1', '--nthreads', '2'], ['--death-timeout', '--x'])
    """
    kept, dropped, i = [], [], 0
    while i < len(argv):
        arg = argv[i]
        name = arg.split("=", 1)[0]
        if arg.startswith("--") and name not in known:
            dropped.append(name)
            takes_value = "=" not in arg and i + 1 < len(argv) and not argv[i + 1].startswith("--")
            i += 2 if takes_value else 1
            continue
        kept.append(arg)
        i += 1
    return kept, dropped


def main(argv=None) -> None:
    """Run ``dask cuda worker`` with ``argv``, dropping options it does not have (:func:`known_arguments`).

    Parameters
    ----------
    argv : list of str, optional
        Arguments after the program name; default ``sys.argv[1:]``.

    Raises
    ------
    SystemExit
        If dask-cuda is not installed, or when the worker exits.
    """
    try:
        from dask_cuda.cli import cuda
    except ImportError:
        sys.exit("error: GPU workers need dask-cuda and CuPy: pip install 'btfdist[gpu]'")
    command = cuda.commands["worker"]
    known = {opt for param in command.params for opt in (*param.opts, *param.secondary_opts)}
    args, dropped = known_arguments(list(sys.argv[1:] if argv is None else argv), known)
    if dropped:
        print(f"btfdist.runtime.cuda_worker: dask cuda worker has no {', '.join(dropped)}; ignored", file=sys.stderr)
    cuda.main(["worker", *args], prog_name="dask cuda")


if __name__ == "__main__":
    main()
