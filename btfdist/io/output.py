"""Where btfdist writes: the one output check and the one atomic writer that every command uses.

The rules, for every store and file that btfdist writes (``compress``, ``decode``, ``export-dfmf``,
``import-dfmf``, ``import-images``, ``synth``, ``show``, and their Python functions):

1. **Never over an input.** An output that is, contains or lies inside one of the command's inputs, after
   resolving symbolic links, is refused before any work (:class:`OutputError`).
2. **Overwrite only what btfdist wrote.** An existing output is refused unless ``overwrite`` is set, and even
   then only replaced when btfdist wrote it: a store whose root ``zarr.json`` carries the attribute
   :data:`MARKER_ATTR` (``btfdist_written``, the version that wrote it; compressed stores of versions before
   the marker are known by their ``btfdist_version`` attribute) and that holds nothing but Zarr metadata and
   chunks; a file only when it is a regular file of the expected type (its first bytes). Everything else is
   refused with the reason (:class:`FileExistsError`), and nothing is touched.
3. **Atomic.** Every output is written into a hidden sibling folder ``.NAME.partial-<id>/NAME`` and renamed
   onto ``NAME`` once complete, so ``NAME`` is always absent, the old output or the whole new one. A store
   being replaced is first moved to ``.NAME.old-<id>/NAME`` and removed after the rename; working data that
   is not the output (compress's projected V, the image import's staging array) lives in
   ``.NAME.scratch-<id>/``. Each of these folders holds a marker file :data:`WRITER_FILE` naming the writing
   process (host, pid and its start time).
4. **No leftovers.** On an error or an interrupt the writer waits until no task of its computation is still
   running (:func:`compute_writes`, :func:`stop_futures`) and then removes its folders. What a killed process
   (SIGKILL, power loss) leaves is removed by the next write to the same output (:func:`clean_leftovers`),
   which recognises it by the marker of a process that no longer runs, and says so in a
   :class:`LeftoverWarning`. If the kill came between the two renames of a replacement, the next write puts
   the old output back first: the last good copy is never lost.
"""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import socket
import time
import uuid
import warnings
from pathlib import Path
from ..errors import LeftoverWarning, OutputError

__all__ = [
    "LEGACY_MARKER_ATTR", "MARKER_ATTR", "WRITER_FILE", "AtomicOutput",
    "Scratch", "as_write_tasks", "check_output", "checksummed_zstd", "clean_leftovers", "compute_writes", "drain_zarr_writes", "mark",
    "overlap", "write_store",
    "writer_alive", "writer_info",
]

#: Root attribute of every Zarr store btfdist writes; its value is the btfdist version that wrote it.
MARKER_ATTR = "btfdist_written"
#: Compressed stores written before :data:`MARKER_ATTR` existed carry this attribute instead.
LEGACY_MARKER_ATTR = "btfdist_version"
#: Marker file inside every temporary folder: JSON with the writer's host, pid and process start time.
WRITER_FILE = ".btfdist-writer"

_TEMPORARY_KINDS = ("partial", "scratch", "old")
_ID = re.compile(r"[0-9a-f]{12}")
# Names zarr gives chunk files and their folders, for every chunk key encoding: "c/0/1", "c.0.1", "0/1", "0.1".
_CHUNK_NAME = re.compile(r"(c|\d+)(\.\d+)*")


# --------------------------------------------------------------------------------------------------------
# the check


def check_output(out, inputs=(), *, overwrite: bool = False, kind: str = "store", magic: bytes | None = None) -> Path:
    """Refuse an output that would overlap an input or replace something btfdist did not write.

    Runs before any work. It first removes what an earlier killed run left beside ``out``
    (:func:`clean_leftovers`), so the checks see the state that run should have left.

    Parameters
    ----------
    out : str or path-like
        The store (a folder) or file to write.
    inputs : iterable of str, path-like or xarray objects
        What the command reads. xarray objects count by the store they were opened from
        (``encoding["source"]``); None entries and objects without a source are skipped.
    overwrite : bool
        Whether an existing ``out`` may be replaced (only if btfdist wrote it, see the module docstring).
    kind : {"store", "file"}
        A Zarr store, or a single file (DFMF, ``.npy``, ``.png``).
    magic : bytes, optional
        For ``kind="file"``: the first bytes a file of the expected type starts with; an existing file that
        does not is refused.

    Returns
    -------
    pathlib.Path
        ``out`` as a path.

    Raises
    ------
    OutputError
        If ``out`` is, contains or lies inside an input (symbolic links resolved); the message names both.
    NotADirectoryError
        If the parent of ``out`` is a file.
    FileExistsError
        If ``out`` exists and ``overwrite`` is false, or it exists and btfdist did not write it; the message
        says why.

    Examples
    --------
    >>> import tempfile
    >>> raw = Path(tempfile.mkdtemp()) / "raw.zarr"
    >>> check_output(raw / "sub.zarr", [raw])  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    btfdist.errors.OutputError: refusing to write .../raw.zarr/sub.zarr: it lies inside the input .../raw.zarr
    """
    if kind not in ("store", "file"):
        raise ValueError(f"kind must be 'store' or 'file', got {kind!r}")
    out = Path(out)
    how = overlap(out, inputs)
    if how:
        raise OutputError(f"refusing to write {out}: {how}")
    parent = out.parent
    if parent.exists() and not parent.is_dir():
        raise NotADirectoryError(f"cannot write {out}: {parent} is not a directory")
    _check_writable(out)
    clean_leftovers(out)
    if _exists(out):
        if not overwrite:
            raise FileExistsError(f"{out} already exists; pass overwrite=True (CLI: --overwrite) to replace it")
        reason = _store_refusal(out) if kind == "store" else _file_refusal(out, magic)
        if reason:
            raise FileExistsError(f"refusing to overwrite {out}: {reason}")
    return out


def _check_writable(out: Path) -> None:
    """PermissionError before any work if the folder ``out`` goes into (or its nearest existing ancestor, which
    its missing parents would be made in) is not writable: a read-only file system, a folder of another user."""
    folder = out.absolute().parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if folder.is_dir() and not os.access(folder, os.W_OK | os.X_OK):
        how = "is on a read-only file system" if _read_only(folder) else "is not writable for this user"
        raise PermissionError(f"cannot write {out}: {folder} {how}")


def _read_only(folder: Path) -> bool:
    try:
        return bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    except OSError:
        return False


def overlap(path, inputs) -> str | None:
    """How ``path`` overlaps one of ``inputs`` (is, lies inside or contains it, symbolic links resolved), or None.

    Parameters
    ----------
    path : str or path-like
        Something a command writes (or deletes).
    inputs : iterable of str, path-like or xarray objects
        As in :func:`check_output`.

    Returns
    -------
    str or None
        ``"it is the input X"``, ``"it lies inside the input X"``, ... for the first overlap; None if none.

    Raises
    ------
    OutputError
        If a path cannot be resolved (a symbolic link loop).

    Examples
    --------
    >>> overlap("/data/raw.zarr/U", ["/data/raw.zarr"])
    'it lies inside the input /data/raw.zarr'
    >>> overlap("/data/out.zarr", ["/data/raw.zarr"]) is None
    True
    """
    path = Path(path)
    target = _resolve(path)
    for given in _input_paths(inputs):
        source = _resolve(given)
        if target == source:
            return f"it is the input {given}" if path.absolute() == given.absolute() and not path.is_symlink() \
                else f"it resolves to {target}, which is the input {given}"
        if source in target.parents:
            return f"it lies inside the input {given}"
        if target in source.parents:
            return f"it contains the input {given}"
    return None


def _resolve(path: Path) -> Path:
    try:
        return path.resolve()
    except (OSError, RuntimeError) as err:  # a symbolic link loop, an unreadable folder
        raise OutputError(f"cannot resolve {path}: {err}") from None


def _input_paths(inputs):
    for item in inputs or ():
        if item is None:
            continue
        if isinstance(item, (str, os.PathLike)):
            yield Path(item)
            continue
        source = getattr(item, "encoding", {}).get("source")
        if isinstance(source, (str, os.PathLike)):
            yield Path(source)


def _exists(path: Path) -> bool:
    return path.exists() or path.is_symlink()


def _store_refusal(path: Path) -> str | None:
    """Why ``path`` is not a store btfdist wrote, or None if it is one."""
    if path.is_symlink():
        return f"it is a symbolic link (to {os.readlink(path)}); btfdist writes none, so it leaves links alone"
    if not path.is_dir():
        return "it is not a Zarr store (not a folder)"
    meta = _read_json(path / "zarr.json")
    if meta is None or meta.get("zarr_format") != 3:
        return "it is not a Zarr store (no readable Zarr v3 zarr.json inside)"
    attrs = meta.get("attributes") or {}
    if MARKER_ATTR not in attrs and LEGACY_MARKER_ATTR not in attrs:
        return f"btfdist did not write it (its zarr.json has no {MARKER_ATTR!r} attribute); remove it yourself"
    foreign: list[Path] = []
    _foreign_entries(path, meta, foreign)
    if foreign:
        shown = ", ".join(str(p.relative_to(path)) for p in foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        return f"it holds files that are not part of its Zarr store ({shown}); move them out first"
    return None


def _foreign_entries(node: Path, meta: dict, found: list, limit: int = 4) -> None:
    """Collect (up to ``limit``) entries under the Zarr node ``node`` that zarr did not write."""
    node_type = meta.get("node_type")
    with os.scandir(node) as entries:
        for entry in sorted(entries, key=lambda e: e.name):
            if len(found) >= limit:
                return
            path = Path(entry.path)
            if entry.is_symlink():
                found.append(path)
            elif entry.name == "zarr.json" and entry.is_file():
                continue
            elif node_type == "group" and entry.is_dir():
                child = _read_json(path / "zarr.json")
                if child is None or child.get("zarr_format") != 3:
                    found.append(path)
                else:
                    _foreign_entries(path, child, found, limit)
            elif node_type == "array":
                found.extend(_not_chunks(path)[:limit - len(found)])
            else:
                found.append(path)


def _not_chunks(path: Path) -> list[Path]:
    """What under ``path`` (a chunk file or folder of an array) is not a chunk: zarr's names, no links."""
    if not _CHUNK_NAME.fullmatch(path.name) or path.is_symlink() or not (path.is_file() or path.is_dir()):
        return [path]
    if path.is_file():
        return []
    odd = []
    for root, dirs, files in os.walk(path):
        for name in sorted(dirs + files):
            full = Path(root, name)
            if not _CHUNK_NAME.fullmatch(name) or full.is_symlink() or not (full.is_file() or full.is_dir()):
                odd.append(full)
        dirs[:] = [d for d in dirs if _CHUNK_NAME.fullmatch(d) and not Path(root, d).is_symlink()]
    return sorted(odd)


def _file_refusal(path: Path, magic: bytes | None) -> str | None:
    """Why ``path`` is not a file btfdist may replace, or None."""
    if path.is_symlink():
        return f"it is a symbolic link (to {os.readlink(path)}); btfdist writes none, so it leaves links alone"
    if path.is_dir():
        return "it is a directory, not a file"
    if not path.is_file():
        return "it is not a regular file"
    if magic:
        with open(path, "rb") as fh:
            head = fh.read(len(magic))
        if head != magic:
            return f"it is not a {path.suffix or 'file'} of the expected type (it does not start with {magic!r})"
    return None


def _read_json(path: Path):
    try:
        with open(path, "rb") as fh:
            value = json.load(fh)
    except (OSError, ValueError):
        return None
    return value if isinstance(value, dict) else None


def mark(attrs: dict) -> dict:
    """``attrs`` with the :data:`MARKER_ATTR` that makes a store "written by btfdist" (a new dict).

    Parameters
    ----------
    attrs : dict
        A store's root attributes (not modified).

    Returns
    -------
    dict

    Examples
    --------
    >>> sorted(mark({"title": "x"}))
    ['btfdist_written', 'title']
    """
    from .._version import __version__

    return {**attrs, MARKER_ATTR: __version__}


# --------------------------------------------------------------------------------------------------------
# temporary folders and their markers


def writer_info(out, kind: str) -> dict:
    """What a :data:`WRITER_FILE` records of this process: host, pid, process start time, kind and output.

    Parameters
    ----------
    out : str or path-like
        The output being written.
    kind : str
        What the marked folder is (``"partial"``, ``"scratch"``, ``"old"``, ``"checkpoint"``).

    Returns
    -------
    dict
        JSON values.

    Examples
    --------
    >>> info = writer_info("out.zarr", "partial")
    >>> info["pid"] == os.getpid(), writer_alive(info)
    (True, True)
    """
    import psutil

    return {"host": socket.gethostname(), "pid": os.getpid(), "process_started": psutil.Process().create_time(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "kind": kind, "out": str(out)}


_writer_info = writer_info


def _temporary_folder(out: Path, kind: str) -> Path:
    """Create ``.NAME.<kind>-<id>`` beside ``out``, holding the writer marker."""
    out.parent.mkdir(parents=True, exist_ok=True)
    folder = out.with_name(f".{out.name}.{kind}-{uuid.uuid4().hex[:12]}")
    folder.mkdir()
    try:
        (folder / WRITER_FILE).write_text(json.dumps(_writer_info(out, kind)))
    except BaseException:
        _remove(folder)
        raise
    return folder


def _remove(path: Path) -> None:
    """Remove a file, link or folder tree; a missing one is fine."""
    if path.is_symlink() or path.is_file():
        path.unlink(missing_ok=True)
        return
    for _ in range(3):  # a file may appear while the tree is walked: try again
        shutil.rmtree(path, ignore_errors=True)
        if not path.exists():
            return
    shutil.rmtree(path)  # raises with the reason


def writer_alive(writer: dict) -> bool:
    """Whether the process that wrote a :data:`WRITER_FILE` (on this host) still runs.

    Parameters
    ----------
    writer : dict
        The marker's content (:func:`writer_info`).

    Returns
    -------
    bool
        False once that process ended (or its pid belongs to a later process); True while it runs, and when
        it cannot be told (a marker without a pid, a process this user may not inspect).
    """
    import psutil

    try:
        process = psutil.Process(int(writer["pid"]))
        if process.status() == psutil.STATUS_ZOMBIE:  # killed, not yet reaped by its parent
            return False
        started = process.create_time()
    except psutil.NoSuchProcess:
        return False
    except (psutil.Error, KeyError, TypeError, ValueError):
        return True  # cannot tell: treat as running
    # A pid can be reused: it is the same process only if it started when the marker says.
    return abs(started - float(writer.get("process_started", started))) < 1.0


_alive = writer_alive


#: Seconds a marker-less temporary must have been left unchanged before :func:`clean_leftovers` removes it.
ORPHAN_AGE_S = 30.0


def _orphaned(folder: Path) -> bool:
    """Whether a ``partial`` or ``scratch`` folder without its marker is what a failed write left: nothing
    but folders and Zarr files (``zarr.json`` and chunks), no link, and nothing changed for
    :data:`ORPHAN_AGE_S` seconds (a writer creates its marker right after the folder)."""
    newest = 0.0
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            path = Path(root, name)
            if path.is_symlink():
                return False
        for name in files:
            if name != "zarr.json" and not _CHUNK_NAME.fullmatch(name):
                return False
        try:
            newest = max([newest, os.stat(root).st_mtime] + [os.stat(Path(root, f)).st_mtime for f in files])
        except FileNotFoundError:
            return False
    return time.time() - newest > ORPHAN_AGE_S


def clean_leftovers(out) -> list[Path]:
    """Remove the temporaries that killed earlier writers of ``out`` left beside it.

    Looks at the siblings ``.NAME.partial-*``, ``.NAME.scratch-*`` and ``.NAME.old-*`` that hold a
    :data:`WRITER_FILE` of a process on this host that no longer runs, and at ``partial`` and ``scratch``
    folders without a marker that hold nothing but Zarr folders and files and have not changed for
    :data:`ORPHAN_AGE_S` seconds (what writes still in flight after a failed write recreated). When ``out``
    is missing and such an ``.old-*`` folder still holds the previous output (the kill came between the two
    renames of a replacement), that copy is moved back to ``out`` first. Temporaries of running processes,
    of other hosts, ``.old-*`` folders without a marker and anything holding other files are left alone.

    Parameters
    ----------
    out : str or path-like

    Returns
    -------
    list of pathlib.Path
        The temporaries removed (or restored from). A :class:`LeftoverWarning` says the same in one line.
    """
    out = Path(out)
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        return []
    prefix = f".{out.name}."
    dead = []
    for entry in parent.iterdir():
        if not entry.name.startswith(prefix):
            continue
        kind, _, ident = entry.name[len(prefix):].partition("-")
        if kind not in _TEMPORARY_KINDS or not _ID.fullmatch(ident) or entry.is_symlink() or not entry.is_dir():
            continue
        writer = _read_json(entry / WRITER_FILE)
        if writer is None:
            if kind != "old" and _orphaned(entry):
                dead.append((kind, entry, {"pid": "unknown"}))
            continue
        if writer.get("host") != socket.gethostname() or _alive(writer):
            continue
        dead.append((kind, entry, writer))
    if not dead:
        return []
    notes = []
    olds = [(w.get("process_started", 0), e) for k, e, w in dead if k == "old" and _exists(e / out.name)]
    if olds and not _exists(out):
        _, newest = max(olds)
        os.rename(newest / out.name, out)
        notes.append(f"restored {out} from {newest.name}, where a run killed while replacing it had moved it")
    for _, entry, _ in dead:
        _remove(entry)
    pids = sorted({str(w.get("pid")) for _, _, w in dead})
    names = ", ".join(sorted(e.name for _, e, _ in dead))
    notes.insert(0, f"removed {len(dead)} leftover(s) of an earlier interrupted run (pid {', '.join(pids)}): {names}")
    warnings.warn("; ".join(notes), LeftoverWarning, stacklevel=2)
    return [e for _, e, _ in dead]


class Scratch:
    """A marked scratch folder ``.NAME.scratch-<id>/`` beside an output, for working data of one run.

    Parameters
    ----------
    out : str or path-like
        The output the working data belongs to.
    name : str
        Name of the working store inside the folder; :attr:`path` is ``folder / name``.

    Examples
    --------
    >>> import tempfile
    >>> out = Path(tempfile.mkdtemp()) / "out.zarr"
    >>> with Scratch(out, "W.zarr") as path:
    ...     path.parent.name.startswith(".out.zarr.scratch-")
    True
    >>> list(out.parent.iterdir())
    []
    """

    def __init__(self, out, name: str = "scratch.zarr"):
        self.folder = _temporary_folder(Path(out), "scratch")
        self.path = self.folder / name

    def remove(self) -> None:
        """Remove the folder and everything in it (call once nothing writes there any more)."""
        _remove(self.folder)

    def __enter__(self) -> Path:
        return self.path

    def __exit__(self, *exc) -> None:
        self.remove()


# --------------------------------------------------------------------------------------------------------
# the atomic writer


class AtomicOutput:
    """Write an output atomically: into ``.NAME.partial-<id>/NAME``, then renamed onto ``NAME``.

    Checks ``out`` with :func:`check_output` when created, and again when committing (another writer may
    have been quicker). As a context manager it yields the path to write to and commits on a normal exit;
    on any exception, KeyboardInterrupt included, it removes what it wrote and ``out`` stays as it was.

    Parameters
    ----------
    out : str or path-like
        The final store or file.
    inputs : iterable, optional
        As in :func:`check_output`.
    overwrite : bool, default False
        As in :func:`check_output`.
    kind : {"store", "file"}, default "store"
        As in :func:`check_output`.
    magic : bytes, optional
        As in :func:`check_output`.

    Attributes
    ----------
    path : pathlib.Path
        Where to write (it does not exist yet; its parent does).

    Examples
    --------
    >>> import tempfile
    >>> out = Path(tempfile.mkdtemp()) / "a.npy"
    >>> with AtomicOutput(out, kind="file") as tmp:
    ...     _ = tmp.write_bytes(b"data")
    >>> out.read_bytes(), [p.name for p in out.parent.iterdir()]
    (b'data', ['a.npy'])
    """

    def __init__(self, out, inputs=(), *, overwrite: bool = False, kind: str = "store", magic: bytes | None = None):
        self.out = check_output(out, inputs, overwrite=overwrite, kind=kind, magic=magic)
        self.overwrite, self.kind, self.magic = overwrite, kind, magic
        self.folder = _temporary_folder(self.out, "partial")
        self.path = self.folder / self.out.name

    def __enter__(self) -> Path:
        return self.path

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.discard()

    def discard(self) -> None:
        """Remove what was written; ``out`` is untouched."""
        _remove(self.folder)

    def commit(self) -> Path:
        """Move the finished output onto ``out`` and remove every temporary.

        Returns
        -------
        pathlib.Path
            ``out``.

        Raises
        ------
        FileExistsError
            If ``out`` appeared meanwhile (another writer) and may not be replaced; nothing of this writer is
            kept then.
        """
        try:
            if not _exists(self.path):
                raise FileNotFoundError(f"nothing was written to {self.path} before the commit")
            self._check_again()
            if self.kind == "file":
                self._commit_file()
            else:
                self._commit_store()
        finally:
            _remove(self.folder)
        return self.out

    def _check_again(self) -> None:
        if _exists(self.out):
            if not self.overwrite:
                raise FileExistsError(f"{self.out} was created by another writer while this one ran; "
                                      "pass overwrite=True (CLI: --overwrite) to replace it")
            reason = _store_refusal(self.out) if self.kind == "store" else _file_refusal(self.out, self.magic)
            if reason:
                raise FileExistsError(f"refusing to overwrite {self.out}: {reason}")

    def _commit_file(self) -> None:
        if self.overwrite:
            os.replace(self.path, self.out)  # atomic, for a file
            return
        try:
            os.link(self.path, self.out)  # never replaces: fails if another writer was quicker
        except FileExistsError:
            raise FileExistsError(f"{self.out} was created by another writer while this one ran") from None
        except OSError:  # a file system without hard links
            os.rename(self.path, self.out)

    def _commit_store(self) -> None:
        old_folder = old = None
        if _exists(self.out):
            old_folder = _temporary_folder(self.out, "old")
            old = old_folder / self.out.name
            try:
                os.rename(self.out, old)
            except FileNotFoundError:  # another writer moved it away first
                old = None
        try:
            os.rename(self.path, self.out)  # fails on an existing, non-empty folder: never merges two stores
        except BaseException as err:
            if old is not None and not _exists(self.out):
                os.rename(old, self.out)  # put the last good copy back
            if isinstance(err, OSError) and err.errno in (errno.EEXIST, errno.ENOTEMPTY, errno.ENOTDIR):
                raise FileExistsError(f"{self.out} was written by another writer at the same time; this run's "
                                      "result was discarded") from None
            raise
        finally:
            if old_folder is not None:
                _remove(old_folder)  # the replaced store, or only the marker if it was put back


# --------------------------------------------------------------------------------------------------------
# the one store writer


def write_store(ds, out, *, inputs=(), overwrite: bool = False, encoding: dict | None = None,
                before_commit=None, metadata_only: bool = False, compute: bool = True, compute_with=None):
    """Write an xarray Dataset to the Zarr v3 store ``out`` atomically, marked as written by btfdist.

    Every store btfdist writes (raw, compressed, synthetic) goes through here: :class:`AtomicOutput` checks
    ``out`` first, the Dataset (with :func:`mark`'s attribute) goes into the temporary, its dask tasks are
    computed with :func:`compute_writes`, and the temporary is renamed onto ``out``. Chunks are zstd-compressed
    with the frame checksum (:func:`checksummed_zstd`) unless ``encoding`` gives compressors.

    Parameters
    ----------
    ds : xarray.Dataset
        What to write; NumPy- or dask-backed. The store it was opened from counts as an input.
    out : str or path-like
        The store to write.
    inputs : iterable, optional
        Further inputs (as in :func:`check_output`).
    overwrite : bool, default False
        As in :func:`check_output`.
    encoding : dict, optional
        Per-variable Zarr encoding, as :meth:`xarray.Dataset.to_zarr` takes it.
    before_commit : callable, optional
        Called with the temporary store's path once it is written, before the rename (a check that raises
        leaves ``out`` as it was).
    metadata_only : bool, default False
        Write the metadata only and leave the chunks to ``before_commit`` (a writer that fills chunk files
        itself, such as :func:`btfdist.synth.lowrank.write_lowrank`).
    compute : bool, default True
        Write now, or return a ``dask.delayed`` object that writes and commits when computed (until then the
        data sits in a marked temporary that the next write to ``out`` removes if this process has ended).
    compute_with : callable, optional
        Where the write's dask tasks run (:func:`compute_writes`); default this process's threads.

    Returns
    -------
    pathlib.Path or dask.delayed.Delayed
        ``out``, or the delayed write.

    Raises
    ------
    OutputError, FileExistsError, NotADirectoryError
        As :func:`check_output`.

    Examples
    --------
    >>> import tempfile, xarray as xr
    >>> out = Path(tempfile.mkdtemp()) / "a.zarr"
    >>> write_store(xr.Dataset({"a": ("x", [1.0, 2.0])}), out).name
    'a.zarr'
    >>> xr.open_zarr(out, consolidated=False).attrs[MARKER_ATTR] != ""
    True
    """
    import dask

    writer = AtomicOutput(out, [ds, *inputs], overwrite=overwrite)
    try:
        # consolidated=False: consolidated metadata is not part of the Zarr v3 spec (zarr warns about it).
        encoding = _with_checksums(ds, encoding)
        # metadata_only: the lazy variables' chunks are before_commit's, the small in-memory ones (coordinates)
        # xarray writes inside to_zarr (as_write_tasks would leave them to tasks that are never computed).
        prepared = ds if metadata_only else as_write_tasks(ds, encoding)
        delayed = prepared.assign_attrs(mark(ds.attrs)).to_zarr(
            str(writer.path), mode="w-", zarr_format=3, consolidated=False, encoding=encoding, compute=False)
        if metadata_only:
            delayed = None
        if compute:
            if delayed is not None:
                compute_writes(delayed, compute_with=compute_with)
            return _commit(writer, before_commit)
    except BaseException as exc:
        drain_zarr_writes()   # a metadata write that failed may leave others in flight
        writer.discard()
        named = _naming(exc, writer.out)
        if named is exc:
            raise
        raise named from None
    return dask.delayed(_commit_after, pure=False)(delayed, writer, before_commit)


def _naming(exc: BaseException, out) -> BaseException:
    """A write error that names no file (a full disk, as a worker reports it) as one that names ``out``."""
    if isinstance(exc, OSError) and exc.errno and exc.filename is None and "while writing" not in str(exc):
        return OSError(exc.errno, f"{exc.strerror or exc} (while writing {out})")
    return exc


def checksummed_zstd() -> tuple:
    """The zstd compressor list btfdist writes chunks with: level 0 (zarr's default), with the frame's content
    checksum, so that a damaged chunk fails to decode ("damaged chunk") instead of decoding to other numbers.

    Returns
    -------
    tuple of zarr.codecs.ZstdCodec

    Examples
    --------
    >>> checksummed_zstd()[0].checksum
    True
    """
    import zarr.codecs

    return (zarr.codecs.ZstdCodec(level=0, checksum=True),)


def _with_checksums(ds, encoding: dict | None) -> dict:
    """``encoding`` with :func:`checksummed_zstd` for every variable it gives no compressors for (the ones the
    data was read with do not count: what btfdist writes carries checksums)."""
    encoding = {name: dict(value) for name, value in (encoding or {}).items()}
    for name in ds.variables:
        given = encoding.setdefault(name, {})
        if "compressors" not in given and "compressor" not in given:
            given["compressors"] = checksummed_zstd()
    return encoding


def as_write_tasks(ds, encoding: dict | None = None):
    """``ds`` with every variable that xarray would write itself (NumPy-backed data variables and coordinates
    without an index) as a dask array of one chunk per Zarr chunk, so that ``to_zarr(compute=False)`` writes
    only metadata and every chunk is written by a task that :func:`compute_writes` waits for.

    xarray writes in-memory variables through zarr's own concurrent writes inside ``to_zarr``: when one of
    them fails (a full disk), the others are still in flight when the error arrives and recreate the
    temporary after it is removed.

    Parameters
    ----------
    ds : xarray.Dataset
    encoding : dict, optional
        Per-variable encoding, as :meth:`xarray.Dataset.to_zarr` takes it (its ``chunks`` are kept).

    Returns
    -------
    xarray.Dataset

    Examples
    --------
    >>> import numpy as np, xarray as xr
    >>> ds = xr.Dataset({"a": (("x", "y"), np.zeros((4, 6)))}, coords={"x": np.arange(4)})
    >>> as_write_tasks(ds, {"a": {"chunks": (2, 6)}})["a"].chunks
    ((2, 2), (6,))
    """
    import dask.array as da

    encoding = encoding or {}
    changed = {}
    for name, var in ds.variables.items():
        if name in ds.indexes or isinstance(var.data, da.Array) or var.ndim == 0:
            continue
        chunks = (encoding.get(name) or {}).get("chunks") or var.encoding.get("chunks")
        changed[name] = var.chunk(dict(zip(var.dims, chunks)) if chunks else {})
    if not changed:
        return ds
    return ds.assign({n: v for n, v in changed.items() if n in ds.data_vars}).assign_coords(
        {n: v for n, v in changed.items() if n not in ds.data_vars})


def drain_zarr_writes(timeout: float = 60.0) -> bool:
    """Wait until zarr's event loop in this process runs no task: the writes a failed zarr call left in flight.

    zarr gathers the writes of one call concurrently; when one fails, the call raises while the others still
    run on zarr's loop (and create their folders). A writer that removes its temporary after a failure first
    waits here.

    Parameters
    ----------
    timeout : float, default 60
        Seconds to wait at most.

    Returns
    -------
    bool
        True once nothing runs there (or zarr has no loop in this process); False after ``timeout``.
    """
    import asyncio

    try:
        from zarr.core import sync
    except ImportError:   # another zarr: nothing known to wait for
        return True
    loop = sync.loop[0] if getattr(sync, "loop", None) else None
    if loop is None or not loop.is_running():
        return True
    try:
        if asyncio.get_running_loop() is loop:   # called on zarr's own loop: cannot wait for it here
            return False
    except RuntimeError:
        pass

    async def idle():
        me = asyncio.current_task()
        deadline = loop.time() + timeout
        while True:
            pending = [t for t in asyncio.all_tasks() if t is not me and not t.done()]
            if not pending:
                return True
            if loop.time() > deadline:
                return False
            await asyncio.wait(pending, timeout=min(1.0, max(0.0, deadline - loop.time())))

    try:
        return asyncio.run_coroutine_threadsafe(idle(), loop).result(timeout + 5)
    except Exception:
        return False


def _commit(writer: AtomicOutput, before_commit) -> Path:
    try:
        if before_commit is not None:
            before_commit(writer.path)
    except BaseException:
        writer.discard()
        raise
    return writer.commit()


def _commit_after(_written, writer: AtomicOutput, before_commit) -> Path:
    return _commit(writer, before_commit)


# --------------------------------------------------------------------------------------------------------
# computing writes


def compute_writes(*collections, compute_with=None) -> tuple:
    """Compute dask collections that write into temporaries; return only once none of their tasks runs.

    When a task fails (or the user interrupts), dask raises at once while other tasks may still write; they
    would write into a temporary after it is removed, and leave a half folder behind. Here the collections
    run on a private thread pool of this process, whose shutdown waits for the running tasks; a caller that
    runs them on a cluster passes ``compute_with`` (:func:`btfdist.runtime.writes.on_client`, which cancels
    the futures and waits for their running tasks).

    Parameters
    ----------
    *collections : dask collections (e.g. the delayed of ``to_zarr(compute=False)``)
    compute_with : callable, optional
        ``compute_with(*collections) -> tuple`` with the same promise; default this process's threads.

    Returns
    -------
    tuple
        Their computed values.
    """
    import dask

    if compute_with is not None:
        return compute_with(*collections)
    from concurrent.futures import ThreadPoolExecutor

    workers = dask.config.get("num_workers", None) or os.cpu_count() or 1
    try:
        with ThreadPoolExecutor(workers) as pool:  # __exit__ waits for running tasks, also after a failure
            return dask.compute(*collections, scheduler="threads", pool=pool)
    except BaseException:
        drain_zarr_writes()   # and a task's zarr call may have left writes in flight
        raise
