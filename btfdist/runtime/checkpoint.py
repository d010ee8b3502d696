"""Checkpoints of pass 1, so that a compression whose client or scheduler died resumes without recomputing a
finished block (``btfdist compress --resume``).

Every finished block eigenspace and every merge-tree node is written, by the task that made it, into
``.NAME.checkpoint/`` beside the output ``NAME`` (a folder every worker can write, since they write the
output there too). The folder is removed once the output is committed, and kept after a failure, an
interrupt or a kill.

How this stays apart from the output-safety rules of :mod:`btfdist.io.output`:

- The folder's name has no writer id (``.NAME.checkpoint``, not ``.NAME.<kind>-<id>``): the leftover
  cleaning of dead writers' temporaries (:func:`~btfdist.io.output.clean_leftovers`) never matches it, so
  a run that cleans up after a killed one keeps what ``--resume`` needs.
- A run without ``--resume`` that finds a checkpoint refuses to start (one line naming it), so that hours of
  blocks are not thrown away by a forgotten flag; with ``--overwrite`` it discards the checkpoint instead.
- ``run.json`` records what determines the blocks' numbers (the source, its shape, k, iters, keep,
  split-every, seed, dtype, backend, TF32 and the block size); ``--resume`` with anything else is refused.
- Each file is written to a temporary name and renamed, so a task killed mid-write leaves no half file that
  a resume would read.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np

from ..linalg.eigenspace import Eigenspace
from ..errors import CheckpointError

RUN_FILE = "run.json"


def checkpoint_path(out) -> Path:
    """The checkpoint folder of an output: ``.NAME.checkpoint`` beside it.

    Parameters
    ----------
    out : str or path-like
        The output store.

    Returns
    -------
    pathlib.Path
    """
    out = Path(out)
    return out.with_name(f".{out.name}.checkpoint")


class Checkpoint:
    """The checkpoint folder of one output.

    Parameters
    ----------
    folder : path
        Usually :func:`checkpoint_path` of the output.

    Examples
    --------
    >>> import tempfile
    >>> folder = Path(tempfile.mkdtemp()) / ".out.zarr.checkpoint"
    >>> ck = Checkpoint(folder)
    >>> ck.start({"k": 2})
    >>> space = Eigenspace(3, np.zeros(2), np.eye(2), np.ones(2), 2.0)
    >>> ck.save("block-0", space)
    >>> ck.names(), ck.load("block-0").n
    (['block-0'], 3)
    >>> ck.remove(); folder.exists()
    False
    """

    def __init__(self, folder):
        self.folder = Path(folder)

    def exists(self) -> bool:
        """Whether an earlier run left this checkpoint.

        Returns
        -------
        bool
        """
        return (self.folder / RUN_FILE).is_file()

    def identity(self) -> dict:
        """What the run that made it recorded (``run.json``).

        Returns
        -------
        dict
        """
        return json.loads((self.folder / RUN_FILE).read_text())

    def start(self, identity: dict) -> None:
        """Create the folder and record a new run's identity.

        Parameters
        ----------
        identity : dict
            What determines the blocks' numbers (JSON values).
        """
        self.folder.mkdir(parents=True, exist_ok=True)
        _write_atomically(self.folder / RUN_FILE, json.dumps(identity, indent=1, sort_keys=True).encode())

    def check(self, identity: dict) -> None:
        """Check that a resumed run is the recorded one.

        Parameters
        ----------
        identity : dict
            The resuming run's identity, as :meth:`start` takes it.

        Raises
        ------
        CheckpointError
            Naming each value that differs.
        """
        recorded = self.identity()
        differ = sorted(k for k in set(recorded) | set(identity) if recorded.get(k) != identity.get(k))
        if differ:
            what = ", ".join(f"{k} {recorded.get(k)!r} then, {identity.get(k)!r} now" for k in differ)
            raise CheckpointError(f"the checkpoint {self.folder} is of another run ({what}): resume with the same "
                                  "options, or start afresh with --overwrite (which discards it)")

    def names(self) -> list[str]:
        """Names of the eigenspaces saved (``block-<i>``, ``node-<first>-<last>``).

        Returns
        -------
        list of str
        """
        if not self.folder.is_dir():
            return []
        return sorted(p.name[:-len(".npz")] for p in self.folder.glob("*.npz") if ".tmp-" not in p.name)

    def save(self, name: str, space: Eigenspace) -> None:
        """Write an eigenspace (host or device arrays), atomically.

        Parameters
        ----------
        name : str
            ``block-<i>`` or ``node-<first>-<last>``.
        space : btfdist.linalg.Eigenspace
        """
        from ..linalg._backend import to_numpy
        from ..profiling import stage

        # A worker whose file system is not this process's makes its own folder: the run then fails where the
        # output is checked (btfdist.io.compressed.check_written_v), with the reason.
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / f"{name}.npz"
        temporary = path.with_name(f"{name}.tmp-{uuid.uuid4().hex}.npz")
        try:
            with stage("checkpoint write"):
                np.savez(temporary, n=np.asarray(space.n), mean=to_numpy(space.mean), U=to_numpy(space.U),
                         S=to_numpy(space.S), energy=np.asarray(float(to_numpy(space.energy))),
                         iterations=np.asarray(space.iterations, dtype=np.int64))
                os.replace(temporary, path)
        except BaseException:   # a full disk: no half file stays behind
            temporary.unlink(missing_ok=True)
            raise

    def load(self, name: str) -> Eigenspace:
        """An eigenspace saved earlier.

        Parameters
        ----------
        name : str
            As given to :meth:`save`.

        Returns
        -------
        btfdist.linalg.Eigenspace
            With NumPy arrays.
        """
        with np.load(self.folder / f"{name}.npz") as f:
            return Eigenspace(int(f["n"]), f["mean"], f["U"], f["S"], float(f["energy"]),
                              tuple(int(i) for i in f["iterations"]))

    def saving(self, func, name: str):
        """A task function that saves what ``func`` returns (an eigenspace) before returning it: the task that
        made it writes it, so nothing more goes through the scheduler.

        Parameters
        ----------
        func : callable
            The task's function.
        name : str
            Name to save the result as.

        Returns
        -------
        callable
        """
        def task(*args):
            space = func(*args)
            self.save(name, space)
            return space

        task.__name__ = getattr(func, "__name__", "task")
        return task

    def load_on(self, name: str, backend: str = "numpy") -> Eigenspace:
        """(A task) an eigenspace saved earlier, on the backend's device.

        Parameters
        ----------
        name : str
        backend : {"numpy", "cupy"}

        Returns
        -------
        btfdist.linalg.Eigenspace
        """
        space = self.load(name)
        if backend == "cupy":
            import cupy

            return Eigenspace(space.n, cupy.asarray(space.mean), cupy.asarray(space.U), cupy.asarray(space.S),
                              space.energy, space.iterations)
        return space

    def remove(self) -> None:
        """Delete the folder (the output is committed)."""
        shutil.rmtree(self.folder, ignore_errors=True)


def _write_atomically(path: Path, data: bytes) -> None:
    temporary = path.with_name(f"{path.name}.tmp-{uuid.uuid4().hex}")
    temporary.write_bytes(data)
    os.replace(temporary, path)


def check_before_start(out, *, checkpoint: bool, resume: bool, overwrite: bool) -> "Checkpoint | None":
    """The checkpoint a compress to ``out`` will use, after the rule for one left by an earlier run:
    ``resume`` continues it; else ``overwrite`` discards it (with a
    :class:`~btfdist.errors.LeftoverWarning` line); else the run is refused.

    Parameters
    ----------
    out : path or None
        The output (None: computed into memory, no checkpoint).
    checkpoint : bool
        Whether the run keeps checkpoints (``compress.checkpoint``).
    resume : bool
        ``--resume``.
    overwrite : bool
        ``--overwrite``.

    Returns
    -------
    Checkpoint or None
        None without an output or with checkpoints off.

    Raises
    ------
    CheckpointError
        A checkpoint exists and neither ``resume`` nor ``overwrite`` is given.
    """
    if out is None or not checkpoint:
        return None
    ck = Checkpoint(checkpoint_path(out))
    if not ck.exists() or resume:
        return ck
    if overwrite:
        import warnings

        from ..errors import LeftoverWarning

        warnings.warn(f"discarded the checkpoint of an earlier interrupted run: {ck.folder}", LeftoverWarning,
                      stacklevel=2)
        ck.remove()
        return ck
    raise CheckpointError(f"{out} has a checkpoint of an interrupted run ({ck.folder}, {len(ck.names())} "
                          "eigenspaces saved): continue it with --resume, or start afresh with --overwrite "
                          "(which discards it)")


def source_fingerprint(source) -> str:
    """A token of the data a run reads, so that ``--resume`` refuses blocks made from other data.

    Parameters
    ----------
    source : path, xarray.Dataset or xarray.DataArray
        A store path: the names, sizes and modification times of its files (no data is read); an in-memory
        dataset: dask's token of it.

    Returns
    -------
    str
    """
    import hashlib

    if isinstance(source, (str, os.PathLike)):
        root = Path(source)
        digest = hashlib.sha256()
        for path in sorted(p for p in root.rglob("*") if p.is_file()):
            stat = path.stat()
            digest.update(f"{path.relative_to(root)}\0{stat.st_size}\0{stat.st_mtime_ns}\n".encode())
        return digest.hexdigest()
    from dask.base import tokenize

    return tokenize(source)


def worth_resuming(exc: BaseException) -> bool:
    """Whether a run that failed with ``exc`` leaves blocks a ``--resume`` can use: it died or was stopped
    (an interrupt, a lost scheduler or connection, killed or paused workers, a full disk), rather than
    failing on its input (non-finite values, a damaged chunk: the same blocks would fail again).

    Parameters
    ----------
    exc : BaseException

    Returns
    -------
    bool
    """
    import errno
    from concurrent.futures import CancelledError

    from distributed.scheduler import KilledWorker

    from ..errors import ClusterError, WorkerMemoryError

    if isinstance(exc, (KeyboardInterrupt, ClusterError, WorkerMemoryError, KilledWorker, CancelledError,
                        TimeoutError)):
        return True
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)


class DiscardOnBadInput:
    """A context manager around a run: a checkpoint the run created is removed again when the run fails on
    its input (:func:`worth_resuming` is False), and kept for ``--resume`` otherwise.

    Examples
    --------
    >>> import tempfile
    >>> ck = Checkpoint(Path(tempfile.mkdtemp()) / ".out.zarr.checkpoint")
    >>> guard = DiscardOnBadInput()
    >>> try:
    ...     with guard:
    ...         ck.start({})
    ...         guard.watch(ck, created=True)
    ...         raise ValueError("block 1 contains NaN")
    ... except ValueError:
    ...     pass
    >>> ck.exists()
    False
    """

    def __init__(self):
        self.checkpoint, self.created = None, False

    def watch(self, checkpoint: "Checkpoint | None", created: bool) -> None:
        """From now on, guard ``checkpoint``.

        Parameters
        ----------
        checkpoint : Checkpoint or None
        created : bool
            Whether this run created it (one that a resume continues is never removed here).
        """
        self.checkpoint, self.created = checkpoint, created

    def __enter__(self) -> "DiscardOnBadInput":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc is not None and self.checkpoint is not None and self.created and not worth_resuming(exc):
            self.checkpoint.remove()
        return False
