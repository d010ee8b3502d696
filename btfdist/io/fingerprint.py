"""Fingerprints of a store on disk: whether a run's input changed while it ran (:func:`source_fingerprint`),
and whether a checkpoint's blocks were computed from the data a resumed run reads (:func:`content_fingerprint`).

:func:`source_fingerprint` is the files' state: names, sizes, modification and status-change times and inode
numbers, no data read. Anything that rewrites a file or replaces the store (``btfdist synth --overwrite``, a
copy over it, ``cp -p`` included: it cannot keep the status-change time) changes it. A compress takes it
when it opens the input and compares it after pass 1 and before it commits the output.

:func:`content_fingerprint` is what the files hold: each file's name and size and the bytes of
:data:`SAMPLES` windows of :data:`WINDOW` bytes spread evenly over it (the first and the last included),
files up to ``2 * SAMPLES * WINDOW`` bytes whole. Copying other data over a store with ``cp -p`` changes it;
copying the same data back (a restore from a backup) does not. For zstd chunks written by btfdist the
last window holds the frame's checksum of the whole decoded chunk, so every byte counts; for uncompressed
chunks an edit that misses every window is not seen. It reads ``SAMPLES * WINDOW`` = 64 KiB per chunk file
(the cost, measured, is in ``docs/cluster.md``: under a second for a store of a few hundred chunk files).
"""

from __future__ import annotations

import hashlib
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

__all__ = ["SAMPLES", "WINDOW", "content_fingerprint", "source_fingerprint", "store_files"]

#: Windows read per file by :func:`content_fingerprint`.
SAMPLES = 16
#: Bytes per window.
WINDOW = 4096


def store_files(root) -> list[Path]:
    """Every regular file under ``root`` (links to files count, linked folders are not entered), sorted.

    Parameters
    ----------
    root : str or path-like
        A store folder.

    Returns
    -------
    list of pathlib.Path
    """
    root = Path(root)
    found = []
    for folder, dirs, files in os.walk(root):
        dirs.sort()
        found.extend(Path(folder, name) for name in files)
    return sorted(found)


def source_fingerprint(source) -> str:
    """A token of the state of the files a run reads: any rewrite of them changes it.

    Parameters
    ----------
    source : path, xarray.Dataset or xarray.DataArray
        A store path: each file's name, size, modification and status-change time and inode (no data is
        read); an in-memory dataset: dask's token of it.

    Returns
    -------
    str

    Examples
    --------
    >>> import tempfile
    >>> store = Path(tempfile.mkdtemp())
    >>> _ = (store / "zarr.json").write_text("{}")
    >>> before = source_fingerprint(store)
    >>> _ = (store / "zarr.json").write_text("{ }")
    >>> source_fingerprint(store) == before
    False
    """
    if not isinstance(source, (str, os.PathLike)):
        from dask.base import tokenize

        return tokenize(source)
    root = Path(source)
    digest = hashlib.sha256()
    for path in store_files(root):
        try:
            st = path.stat()
        except FileNotFoundError:
            continue
        digest.update(f"{path.relative_to(root)}\0{st.st_size}\0{st.st_mtime_ns}\0{st.st_ctime_ns}\0"
                      f"{st.st_ino}\n".encode())
    return digest.hexdigest()


def _sample(path: Path) -> bytes:
    """The size and sampled bytes of one file (see the module docstring)."""
    with open(path, "rb", buffering=0) as f:
        size = os.fstat(f.fileno()).st_size
        if size <= 2 * SAMPLES * WINDOW:
            data = f.read()
        else:
            step = (size - WINDOW) / (SAMPLES - 1)
            data = b"".join(os.pread(f.fileno(), WINDOW, round(i * step)) for i in range(SAMPLES))
    return size.to_bytes(8, "little") + hashlib.sha256(data).digest()


def content_fingerprint(source, threads: int = 8) -> str:
    """A token of what the files a run reads hold (sampled, see the module docstring).

    Parameters
    ----------
    source : path, xarray.Dataset or xarray.DataArray
        A store path, or an in-memory dataset (dask's token of it).
    threads : int, default 8
        Files read at once (a network file system answers many small reads faster in parallel).

    Returns
    -------
    str

    Examples
    --------
    >>> import os, tempfile
    >>> store = Path(tempfile.mkdtemp())
    >>> _ = (store / "c0").write_bytes(b"1234")
    >>> before = content_fingerprint(store)
    >>> os.utime(store / "c0", ns=(1, 1))            # touched, same bytes: the same data
    >>> content_fingerprint(store) == before
    True
    >>> _ = (store / "c0").write_bytes(b"1235")
    >>> content_fingerprint(store) == before
    False
    """
    if not isinstance(source, (str, os.PathLike)):
        from dask.base import tokenize

        return tokenize(source)
    root = Path(source)
    files = store_files(root)
    with ThreadPoolExecutor(max(1, min(threads, len(files)))) as pool:
        samples = list(pool.map(_sample, files))
    digest = hashlib.sha256()
    for path, sample in zip(files, samples):
        digest.update(str(path.relative_to(root)).encode() + b"\0" + sample)
    return digest.hexdigest()
