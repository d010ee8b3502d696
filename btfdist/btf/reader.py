"""Reading a raw store's chunks with errors that name the store and the chunk.

A damaged chunk (a truncated or overwritten file) makes the codec raise whatever it raises (numcodecs
raises RuntimeError for zstd). Wrapped here, every read error becomes one :class:`StoreReadError` that says
which store and which region, and what to do.
"""

from __future__ import annotations

from pathlib import Path

import dask.array as da
import numpy as np
import zarr
from dask.base import tokenize


class StoreReadError(OSError):
    """A chunk of a store could not be read or decoded."""


class _CheckedArray:
    """Array-like over a Zarr array whose reads raise :class:`StoreReadError`."""

    def __init__(self, path: str, name: str):
        self.path, self.name = path, name
        array = zarr.open_array(str(Path(path) / name), mode="r")
        self.shape, self.dtype, self.ndim = array.shape, array.dtype, array.ndim
        self.chunks = array.chunks
        self._array = array

    def __getitem__(self, key):
        try:
            return self._array[key]
        except Exception as exc:  # any codec or I/O failure of this region is a damaged store
            region = ", ".join(f"{k.start}:{k.stop}" if isinstance(k, slice) else str(k)
                               for k in (key if isinstance(key, tuple) else (key,)))
            cause = " ".join(f"{type(exc).__name__}: {exc}".split())
            raise StoreReadError(f"{self.path}: cannot read {self.name}[{region}] ({cause}); the store is "
                                 "damaged: restore or rewrite it") from None


def checked_variable(path, name: str = "btf") -> da.Array:
    """The variable ``name`` of the Zarr store at ``path`` as a dask array, one task per store chunk, whose
    read errors are :class:`StoreReadError`. Upcasts float16 to float32 (as the linear algebra needs)."""
    checked = _CheckedArray(str(path), name)
    token = tokenize(str(Path(path).resolve()), name, checked.shape, checked.chunks, str(checked.dtype),
                     _mtime(Path(path) / name))
    arr = da.from_array(checked, chunks=checked.chunks, asarray=True, lock=False, name=f"read-{name}-{token}",
                        meta=np.empty((0,) * checked.ndim, dtype=checked.dtype))
    return arr.astype(np.float32) if arr.dtype == np.float16 else arr


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:
        return 0.0
