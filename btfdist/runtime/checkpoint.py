"""Checkpoints of pass 1, so that a compression whose client or scheduler died resumes without recomputing a
finished block (``btfdist compress --resume``).

Every finished block eigenspace and every merge-tree node is written, by the task that made it, into
``.NAME.checkpoint/`` beside the output ``NAME`` (a folder every worker can write, since they write the
output there too). The folder is removed once the output is committed, and kept after a failure, an
interrupt or a kill, if it holds a finished eigenspace.

The folder is an output like every other (:mod:`btfdist.io.output`), checked before any work:

- **Never an input, never a link, never a folder btfdist did not make.** A checkpoint path that is, lies
  inside or contains an input (a raw store that happens to be called ``.out.zarr.checkpoint``), that is a
  symbolic link, or that holds any file btfdist does not write there, is refused with one line; nothing in
  it is read, written or deleted. Workers write through a descriptor of the folder opened with
  ``O_NOFOLLOW``, so a link planted after the check is not followed either.
- **Delete only what it wrote.** Removing a checkpoint unlinks the files of btfdist's own names
  (``run.json``, ``block-<i>.npz``, ``node-<a>-<b>.npz``, their temporaries, the writer marker) and then the
  empty folder, never a tree.
- **A live writer is not an interrupted one.** The run that uses a checkpoint holds a writer marker in it
  (:data:`~btfdist.io.output.WRITER_FILE`: host, pid and process start time). A second run of the same
  output is refused while that process runs (``--overwrite`` and ``--resume`` included); the marker of a
  process that has ended marks an interrupted run, which ``--resume`` continues.
- **Damaged files cost only themselves.** ``--resume`` reads every saved file first: a damaged eigenspace
  is named in a warning and recomputed; a damaged ``run.json`` is restored from the run record that every
  eigenspace file carries.

The rest:

- The folder's name has no writer id (``.NAME.checkpoint``, not ``.NAME.<kind>-<id>``): the leftover
  cleaning of dead writers' temporaries (:func:`~btfdist.io.output.clean_leftovers`) never matches it, so
  a run that cleans up after a killed one keeps what ``--resume`` needs.
- A run without ``--resume`` that finds a checkpoint refuses to start (one line naming it), so that hours of
  blocks are not thrown away by a forgotten flag; with ``--overwrite`` it discards the checkpoint instead.
- ``run.json`` records what determines the blocks' numbers (the source and a fingerprint of its content,
  its shape, k, iters, keep, split-every, seed, dtype, backend, TF32 and the block size); ``--resume`` with
  anything else is refused.
- Each file is written to a temporary name and renamed, so a task killed mid-write leaves no half file that
  a resume would read.
"""

from __future__ import annotations

import json
import os
import re
import socket
import uuid
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..errors import CheckpointError, CheckpointWarning, LeftoverWarning
from ..io.fingerprint import content_fingerprint, source_fingerprint
from ..io.output import WRITER_FILE, overlap, writer_alive, writer_info
from ..linalg.eigenspace import Eigenspace

__all__ = ["RUN_FILE", "Checkpoint", "DiscardOnBadInput", "check_before_start", "checkpoint_path",
           "content_fingerprint", "source_fingerprint", "worth_resuming"]

RUN_FILE = "run.json"
_HEX = "[0-9a-f]{1,32}"
_SPACE = r"(block-\d+|node-\d+-\d+)"
# Every name btfdist writes into a checkpoint folder (and nothing else is ever removed from it).
_OWN_NAMES = re.compile(rf"{re.escape(RUN_FILE)}(\.tmp-{_HEX})?|{_SPACE}\.npz|{_SPACE}\.tmp-{_HEX}\.npz|"
                        rf"{re.escape(WRITER_FILE)}(\.(dead|tmp)-{_HEX})?")
_SPACE_FILE = re.compile(rf"{_SPACE}\.npz")
_KEYS = ("n", "mean", "U", "S", "energy", "iterations")


def checkpoint_path(out) -> Path:
    """The checkpoint folder of an output: ``.NAME.checkpoint`` beside it.

    Parameters
    ----------
    out : str or path-like
        The output store.

    Returns
    -------
    pathlib.Path

    Examples
    --------
    >>> checkpoint_path("/data/out.zarr").as_posix()
    '/data/.out.zarr.checkpoint'
    """
    out = Path(out)
    return out.with_name(f".{out.name}.checkpoint")


def _canonical(identity: dict) -> str:
    return json.dumps(identity, sort_keys=True, separators=(",", ":"))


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
        self.run = None   # the run record (canonical JSON) every saved eigenspace carries

    # -- state -------------------------------------------------------------------------------------------

    def exists(self) -> bool:
        """Whether an earlier run left this checkpoint (a folder, not a link, with its ``run.json``).

        Returns
        -------
        bool
        """
        run = self.folder / RUN_FILE
        return not self.folder.is_symlink() and not run.is_symlink() and run.is_file()

    def identity(self) -> dict:
        """What the run that made it recorded (``run.json``).

        Returns
        -------
        dict

        Raises
        ------
        CheckpointError
            If ``run.json`` cannot be read or is not a JSON object (naming the file).
        """
        path = self.folder / RUN_FILE
        try:
            value = json.loads(_read_no_follow(path))
        except (OSError, ValueError) as exc:
            raise CheckpointError(f"{path} is damaged ({_cause(exc)})") from None
        if not isinstance(value, dict):
            raise CheckpointError(f"{path} is damaged (not a JSON object)")
        return value

    def refusal(self, inputs=()) -> str | None:
        """Why this folder may not be used (read, written or deleted) as a checkpoint, or None.

        Parameters
        ----------
        inputs : iterable
            The run's inputs (paths or xarray objects, as :func:`btfdist.io.output.check_output` takes them).

        Returns
        -------
        str or None
        """
        folder = self.folder
        if folder.is_symlink():
            return (f"it is a symbolic link (to {os.readlink(folder)}); btfdist keeps checkpoints only in a "
                    "folder it made: remove the link")
        how = overlap(folder, inputs)
        if how:
            return how
        if not folder.exists():
            return None
        if not folder.is_dir():
            return "it is not a folder; move it away"
        foreign = []
        with os.scandir(folder) as entries:
            for entry in sorted(entries, key=lambda e: e.name):
                if not _OWN_NAMES.fullmatch(entry.name) or entry.is_symlink() or not entry.is_file():
                    foreign.append(entry.name)
        if foreign:
            shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
            return f"it holds files btfdist does not write there ({shown}); move them out first"
        return None

    def writer(self) -> dict | None:
        """The writer marker of the run that uses (or last used) this checkpoint, or None.

        Returns
        -------
        dict or None
        """
        try:
            value = json.loads(_read_no_follow(self.folder / WRITER_FILE))
        except (OSError, ValueError):
            return None
        return value if isinstance(value, dict) else None

    def live_writer(self) -> dict | None:
        """The marker of a run that may still write here: its process runs (or runs on another host, where
        this machine cannot tell), or None when no run does.

        Returns
        -------
        dict or None
        """
        writer = self.writer()
        if writer is None:
            return None
        if writer.get("host") != socket.gethostname() or writer_alive(writer):
            return writer
        return None

    def busy_message(self, out, writer: dict) -> str:
        """The one line that refuses a second writer of ``out`` while ``writer`` runs.

        Parameters
        ----------
        out : path
            The output.
        writer : dict
            :meth:`live_writer`.

        Returns
        -------
        str
        """
        where = f"pid {writer.get('pid')} on {writer.get('host')}, started {writer.get('started', '?')}"
        if writer.get("host") != socket.gethostname():
            return (f"{out} is being written by another btfdist run ({where}; this machine cannot tell whether "
                    f"it still runs): if it has ended, delete {self.folder / WRITER_FILE} and retry")
        return (f"{out} is being written by a running btfdist ({where}), which uses the checkpoint {self.folder}: "
                "wait for it to end, or stop it first")

    # -- the run that uses it ---------------------------------------------------------------------------

    def claim(self, out=None) -> None:
        """Make this process the checkpoint's writer (create the folder if needed, write the marker).

        Parameters
        ----------
        out : path, optional
            The output (recorded in the marker).

        Raises
        ------
        CheckpointError
            If the folder became unusable (:meth:`refusal`) or another run claimed it first.
        """
        try:
            os.mkdir(self.folder)
        except FileExistsError:
            pass
        reason = self.refusal()
        if reason:
            raise CheckpointError(f"refusing to use {self.folder} as a checkpoint: {reason}")
        with _Folder(self.folder) as fd:
            previous = self.live_writer()
            if previous is not None:
                raise CheckpointError(self.busy_message(out or self.folder, previous))
            dead = f"{WRITER_FILE}.dead-{uuid.uuid4().hex}"
            try:
                os.rename(WRITER_FILE, dead, src_dir_fd=fd, dst_dir_fd=fd)
            except FileNotFoundError:
                dead = None
            data = json.dumps(writer_info(out or self.folder, "checkpoint")).encode()
            try:
                _write_new(fd, WRITER_FILE, data)
            except FileExistsError:
                raise CheckpointError(self.busy_message(out or self.folder, self.writer() or {})) from None
            finally:
                if dead:
                    os.unlink(dead, dir_fd=fd)

    def release(self) -> None:
        """Remove this process's writer marker (the run ended: the checkpoint is an interrupted run's now)."""
        writer = self.writer()
        if writer and writer.get("pid") == os.getpid() and writer.get("host") == socket.gethostname():
            try:
                with _Folder(self.folder) as fd:
                    os.unlink(WRITER_FILE, dir_fd=fd)
            except OSError:
                pass

    def start(self, identity: dict) -> None:
        """Create the folder if needed and record a new run's identity.

        Parameters
        ----------
        identity : dict
            What determines the blocks' numbers (JSON values).
        """
        try:
            os.mkdir(self.folder)
        except FileExistsError:
            pass
        self.run = _canonical(identity)
        with _Folder(self.folder) as fd:
            _replace(fd, RUN_FILE, json.dumps(identity, indent=1, sort_keys=True).encode())

    def check(self, identity: dict) -> None:
        """Check that a resumed run is the recorded one.

        Parameters
        ----------
        identity : dict
            The resuming run's identity, as :meth:`start` takes it.

        Raises
        ------
        CheckpointError
            Naming each value that differs (or the damaged ``run.json``).
        """
        recorded = self.identity()
        differ = sorted(k for k in set(recorded) | set(identity) if recorded.get(k) != identity.get(k))
        if differ:
            what = ", ".join(f"{k} {recorded.get(k)!r} then, {identity.get(k)!r} now" for k in differ)
            raise CheckpointError(f"the checkpoint {self.folder} is of another run ({what}): resume with the same "
                                  "options, or start afresh with --overwrite (which discards it)")
        self.run = _canonical(recorded)

    def names(self) -> list[str]:
        """Names of the eigenspaces saved (``block-<i>``, ``node-<first>-<last>``).

        Returns
        -------
        list of str
        """
        if self.folder.is_symlink() or not self.folder.is_dir():
            return []
        return sorted(p.name[:-len(".npz")] for p in self.folder.iterdir() if _SPACE_FILE.fullmatch(p.name))

    def save(self, name: str, space: Eigenspace) -> None:
        """Write an eigenspace (host or device arrays), atomically, with the run record.

        Parameters
        ----------
        name : str
            ``block-<i>`` or ``node-<first>-<last>``.
        space : btfdist.linalg.Eigenspace
        """
        import io

        from ..linalg._backend import to_numpy
        from ..profiling import stage

        # A worker whose file system is not this process's makes its own folder: the run then fails where the
        # output is checked (btfdist.io.compressed.check_written_v), with the reason.
        if not self.folder.is_symlink():
            self.folder.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.mkdir(self.folder)
            except FileExistsError:
                pass
        buffer = io.BytesIO()
        np.savez(buffer, n=np.asarray(space.n), mean=to_numpy(space.mean), U=to_numpy(space.U),
                 S=to_numpy(space.S), energy=np.asarray(float(to_numpy(space.energy))),
                 iterations=np.asarray(space.iterations, dtype=np.int64), run=np.asarray(self.run or ""))
        try:
            with stage("checkpoint write"), _Folder(self.folder) as fd:
                _replace(fd, f"{name}.npz", buffer.getvalue(), temporary=f"{name}.tmp-{uuid.uuid4().hex}.npz")
        except OSError as exc:   # a full disk: say which file (the worker's error names none)
            if exc.errno is None or exc.filename is not None:
                raise
            raise OSError(exc.errno, f"{exc.strerror} (while writing the checkpoint file "
                                     f"{self.folder / (name + '.npz')})") from None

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

        Raises
        ------
        CheckpointError
            If the file is damaged (naming it): ``--resume`` again recomputes only it.
        """
        return self._read(name)[0]

    def _read(self, name: str):
        """(eigenspace, run record) of a saved file; CheckpointError naming it if it is damaged."""
        import io

        path = self.folder / f"{name}.npz"
        try:
            with np.load(io.BytesIO(_read_no_follow(path)), allow_pickle=False) as f:
                values = {key: f[key] for key in _KEYS}
                run = str(f["run"]) if "run" in f.files else None
            space = Eigenspace(int(values["n"]), values["mean"], values["U"], values["S"], float(values["energy"]),
                               tuple(int(i) for i in values["iterations"]))
            m, c = space.U.shape
            if space.mean.shape != (m,) or space.S.shape != (c,) or space.n < 1 or not (
                    np.isfinite(space.U).all() and np.isfinite(space.S).all() and np.isfinite(space.mean).all()):
                raise ValueError("its arrays do not fit together")
        except Exception as exc:   # zipfile, NumPy and the checks raise many types for a damaged file
            raise CheckpointError(f"the checkpoint file {path} is damaged ({_cause(exc)}): run again with --resume "
                                  "(only it is recomputed)") from None
        return space, run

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

    def repair(self) -> list[str]:
        """Before a resume: read every saved file; remove the damaged ones (a :class:`CheckpointWarning` names
        each: they are recomputed) and restore a damaged ``run.json`` from the run record the eigenspaces
        carry (or, when none is intact, start afresh).

        Returns
        -------
        list of str
            The warnings given.
        """
        notes = []
        names = self.names()
        with ThreadPoolExecutor(min(8, max(1, len(names)))) as pool:
            results = list(pool.map(self._try_read, names))
        try:
            recorded = _canonical(self.identity())
        except CheckpointError as exc:
            recorded = None
            runs = [run for _, run, error in results if error is None and run]
            if runs:
                with _Folder(self.folder) as fd:
                    _replace(fd, RUN_FILE, json.dumps(json.loads(runs[0]), indent=1, sort_keys=True).encode())
                recorded = runs[0]
                notes.append(f"{exc}: restored from the run record of the saved eigenspaces")
            else:
                with _Folder(self.folder) as fd:
                    os.unlink(RUN_FILE, dir_fd=fd)
                notes.append(f"{exc}, and no saved eigenspace records the run: it starts afresh")
        for name, run, error in results:
            if error is None and run and recorded is not None and run != recorded:
                error = f"the checkpoint file {self.folder / (name + '.npz')} is of another run"
            if error is None and recorded is not None:
                continue
            with _Folder(self.folder) as fd:
                os.unlink(f"{name}.npz", dir_fd=fd)
            if error is not None:
                notes.append(f"{error.split(': run again with --resume')[0]}: removed, it is recomputed")
        for note in notes:
            warnings.warn(note, CheckpointWarning, stacklevel=2)
        return notes

    def _try_read(self, name: str):
        try:
            return name, self._read(name)[1], None
        except CheckpointError as exc:
            return name, None, str(exc)

    def remove(self) -> None:
        """Delete the files btfdist wrote into the folder, then the folder (if nothing else is left in it).

        A symbolic link in the folder's place is left alone, and so is anything of another name.
        """
        folder = self.folder
        if folder.is_symlink() or not folder.is_dir():
            return
        try:
            with _Folder(folder) as fd:
                for name in os.listdir(fd):
                    if _OWN_NAMES.fullmatch(name):
                        try:
                            os.unlink(name, dir_fd=fd)
                        except (FileNotFoundError, IsADirectoryError, PermissionError):
                            pass
            os.rmdir(folder)
        except FileNotFoundError:
            pass
        except OSError as exc:
            warnings.warn(f"kept {folder}: {_cause(exc)} (it holds files btfdist did not write)", LeftoverWarning,
                          stacklevel=2)


class _Folder:
    """A descriptor of a folder opened without following a symbolic link in its place."""

    def __init__(self, path: Path):
        self.path = path

    def __enter__(self) -> int:
        try:
            self.fd = os.open(self.path, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW)
        except OSError as exc:
            if self.path.is_symlink():
                raise CheckpointError(f"refusing to use {self.path} as a checkpoint: it was replaced by a symbolic "
                                      f"link (to {os.readlink(self.path)})") from None
            raise
        return self.fd

    def __exit__(self, *exc) -> None:
        os.close(self.fd)


def _read_no_follow(path: Path) -> bytes:
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    with os.fdopen(fd, "rb") as f:
        return f.read()


def _write_new(dir_fd: int, name: str, data: bytes) -> None:
    """Create ``name`` in the folder exclusively (never through a link) and write ``data``."""
    fd = os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644, dir_fd=dir_fd)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
    except BaseException:
        os.unlink(name, dir_fd=dir_fd)
        raise


def _replace(dir_fd: int, name: str, data: bytes, temporary: str | None = None) -> None:
    """Write ``data`` to a new temporary in the folder and rename it onto ``name`` (no half file stays)."""
    temporary = temporary or f"{name}.tmp-{uuid.uuid4().hex}"
    _write_new(dir_fd, temporary, data)
    try:
        os.replace(temporary, name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
    except BaseException:
        os.unlink(temporary, dir_fd=dir_fd)
        raise


def _cause(exc: BaseException) -> str:
    return " ".join(f"{type(exc).__name__}: {exc}".split())


def check_before_start(out, *, checkpoint: bool, resume: bool, overwrite: bool, inputs=()) -> "Checkpoint | None":
    """The checkpoint a compress to ``out`` will use, after the rules for the folder and for one an earlier run
    left: the folder must be usable (:meth:`Checkpoint.refusal`) and no running process may write it;
    ``resume`` continues it (after :meth:`Checkpoint.repair`); else ``overwrite`` discards it (with a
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
    inputs : iterable, optional
        The run's inputs: the checkpoint folder may not be, contain or lie inside one.

    Returns
    -------
    Checkpoint or None
        None without an output or with checkpoints off.

    Raises
    ------
    CheckpointError
        The folder may not be used, a running process writes it, or a checkpoint exists and neither
        ``resume`` nor ``overwrite`` is given.
    """
    if out is None or not checkpoint:
        return None
    ck = Checkpoint(checkpoint_path(out))
    reason = ck.refusal(inputs)
    if reason:
        raise CheckpointError(f"refusing to use {ck.folder} as the checkpoint of {out}: {reason}")
    live = ck.live_writer()
    if live is not None:
        raise CheckpointError(ck.busy_message(out, live))
    if not ck.exists():
        return ck
    if resume:
        ck.repair()
        return ck
    if overwrite:
        warnings.warn(f"discarded the checkpoint of an earlier interrupted run: {ck.folder}", LeftoverWarning,
                      stacklevel=2)
        ck.remove()
        if ck.folder.exists():
            raise CheckpointError(f"could not discard the checkpoint {ck.folder}: remove it yourself")
        return ck
    raise CheckpointError(f"{out} has a checkpoint of an interrupted run ({ck.folder}, {len(ck.names())} "
                          "eigenspaces saved): continue it with --resume, or start afresh with --overwrite "
                          "(which discards it)")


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
    its input (:func:`worth_resuming` is False) or before any eigenspace was saved, and kept for ``--resume``
    otherwise; the run's writer marker is released in every case.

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
        ck = self.checkpoint
        if ck is None:
            return False
        if exc is not None and self.created and (not worth_resuming(exc) or not ck.names()):
            ck.remove()
        else:
            ck.release()
        return False

