"""A store's pages in the operating system's page cache: count them (``mincore``) and drop them
(``posix_fadvise(POSIX_FADV_DONTNEED)``), so that a read is measured from the disk, not from memory.

Neither needs root: ``posix_fadvise`` on a file one may read asks the kernel to forget its clean cached
pages (dirty ones are written back first, :func:`drop`), and ``mincore`` on a read-only mapping of the file
tells which of its pages are resident without reading them. Linux (and other systems with both calls) only;
a file system that keeps files in memory (tmpfs) cannot drop them, which :func:`drop` reports.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import mmap
import os
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Residency", "drop", "files_of", "residency"]

_PAGE = mmap.PAGESIZE


@dataclass(frozen=True)
class Residency:
    """How much of a set of files is in the page cache.

    Parameters
    ----------
    files : int
        Files counted.
    pages : int
        Their pages (of :data:`mmap.PAGESIZE` bytes).
    resident : int
        Pages in the page cache.
    nbytes : int
        Bytes of the files.
    """

    files: int
    pages: int
    resident: int
    nbytes: int

    @property
    def fraction(self) -> float:
        """Resident pages over all pages (0 for no pages).

        Returns
        -------
        float
        """
        return self.resident / self.pages if self.pages else 0.0


def files_of(path) -> list[Path]:
    """Every regular file under ``path`` (a store folder), or ``[path]`` for a file.

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    list of pathlib.Path
        Sorted.
    """
    path = Path(path)
    if path.is_file():
        return [path]
    return sorted(p for p in path.rglob("*") if p.is_file() and not p.is_symlink())


def _libc():
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    libc.mmap.restype = ctypes.c_void_p
    libc.mmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_long]
    libc.munmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t]
    libc.mincore.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.POINTER(ctypes.c_ubyte)]
    return libc


def _resident_pages(libc, path: Path) -> tuple[int, int, int]:
    """(pages, resident pages, bytes) of one file, by ``mincore`` on a read-only shared mapping."""
    size = path.stat().st_size
    pages = -(-size // _PAGE)
    if size == 0:
        return 0, 0, 0
    fd = os.open(path, os.O_RDONLY)
    try:
        addr = libc.mmap(None, size, mmap.PROT_READ, mmap.MAP_SHARED, fd, 0)
        if addr in (None, ctypes.c_void_p(-1).value):
            err = ctypes.get_errno()
            raise OSError(err, f"mmap of {path} failed: {os.strerror(err)}")
        try:
            vec = (ctypes.c_ubyte * pages)()
            if libc.mincore(addr, size, vec) != 0:
                err = ctypes.get_errno()
                raise OSError(err, f"mincore of {path} failed: {os.strerror(err)}")
            resident = sum(1 for v in vec if v & 1)
        finally:
            libc.munmap(addr, size)
    finally:
        os.close(fd)
    return pages, resident, size


def residency(path) -> Residency:
    """Pages of the files under ``path`` that are in the page cache now (``mincore``; reads nothing).

    Parameters
    ----------
    path : str or path-like
        A store folder or a file.

    Returns
    -------
    Residency

    Examples
    --------
    >>> import tempfile
    >>> with tempfile.NamedTemporaryFile() as f:
    ...     _ = f.write(b"x" * 3 * mmap.PAGESIZE); f.flush()
    ...     residency(f.name).pages
    3
    """
    libc = _libc()
    files = pages = resident = nbytes = 0
    for f in files_of(path):
        p, r, b = _resident_pages(libc, f)
        files, pages, resident, nbytes = files + 1, pages + p, resident + r, nbytes + b
    return Residency(files, pages, resident, nbytes)


def drop(path, *, sync: bool = True) -> Residency:
    """Ask the kernel to drop the cached pages of every file under ``path``; what is still resident after.

    Each file is opened read-only, written back if ``sync`` (``fsync``: dirty pages cannot be dropped) and
    advised ``POSIX_FADV_DONTNEED`` over its whole length. Pages another process has mapped and locked, and
    files of a memory file system (tmpfs), stay: check :attr:`Residency.fraction` of the result.

    Parameters
    ----------
    path : str or path-like
        A store folder or a file.
    sync : bool, default True
        Write back dirty pages first.

    Returns
    -------
    Residency
        Of the files after the advice (:func:`residency`).
    """
    for f in files_of(path):
        fd = os.open(f, os.O_RDONLY)
        try:
            if sync:
                os.fsync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)
    return residency(path)
