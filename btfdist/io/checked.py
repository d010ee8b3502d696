"""Reading a Zarr store's variables with errors that name the store, the variable and the region.

A damaged chunk (a truncated or overwritten file) makes the codec raise whatever it raises (numcodecs
raises RuntimeError for zstd). Wrapped here, every read error becomes one :class:`StoreReadError` that says
which store and which region, and what to do. :func:`btfdist.io.stores.open_btf` (raw stores) and
:func:`btfdist.io.compressed.open_compressed` read every variable through it.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import dask.array as da
import numpy as np
import zarr
from dask.base import tokenize

from ..errors import StoreReadError

__all__ = ["checked_dataset", "checked_variable"]


class _CheckedArray:
    """Array-like over a Zarr array whose reads raise :class:`StoreReadError`."""

    def __init__(self, path: str, name: str):
        self.path, self.name = path, name
        array = zarr.open_array(str(Path(path) / name), mode="r")
        self.shape, self.dtype, self.ndim = array.shape, array.dtype, array.ndim
        self.chunks = array.chunks
        self._array = array

    def __getitem__(self, key):
        key = key if isinstance(key, tuple) else (key,)
        region = ", ".join(f"{k.start}:{k.stop}" if isinstance(k, slice) else str(k) for k in key)
        missing = self._missing_chunk(key)
        if missing is not None:
            raise StoreReadError(f"{self.path}: chunk missing: {self.name}/{missing} (of {self.name}[{region}]); "
                                 "the store is incomplete: restore or rewrite it")
        try:
            return self._array[key]
        except Exception as exc:  # any codec or I/O failure of this region is a damaged store
            cause = " ".join(f"{type(exc).__name__}: {exc}".split())
            raise StoreReadError(f"{self.path}: cannot read {self.name}[{region}] ({cause}); the store is "
                                 "damaged: restore or rewrite it") from None

    def _missing_chunk(self, key) -> str | None:
        """Key of the first chunk of the region ``key`` that is not in the store, or None.

        zarr-python reads an absent chunk as the fill value (0 unless the writer said otherwise), which
        would be a silent wrong answer here.
        """
        from zarr.core.sync import sync

        ranges = []
        for k, size, chunk in zip(key, self.shape, self.chunks):
            start, stop, _ = (k if isinstance(k, slice) else slice(k, k + 1)).indices(size)
            ranges.append(range(start // chunk, -(-stop // chunk)) if stop > start else range(0))
        store_path = self._array.store_path
        for coords in itertools.product(*ranges):
            chunk_key = self._array.metadata.encode_chunk_key(coords)
            full = f"{store_path.path}/{chunk_key}" if store_path.path else chunk_key
            if not sync(store_path.store.exists(full)):
                return chunk_key
        return None


def checked_variable(path, name: str = "btf", *, chunks=None, upcast: bool = True) -> da.Array:
    """The variable ``name`` of the Zarr store at ``path`` as a dask array whose read errors are
    :class:`StoreReadError` (naming the store, the variable and its region).

    Parameters
    ----------
    path : str or path-like
        The Zarr store.
    name : str, default "btf"
        The array inside it.
    chunks : tuple, optional
        The dask chunks (as ``dask.array.Array.chunks``, e.g. those xarray chose); default one task per store
        chunk.
    upcast : bool, default True
        Upcast float16 to float32 (as the linear algebra needs); False keeps the stored dtype.

    Returns
    -------
    dask.array.Array
    """
    checked = _CheckedArray(str(path), name)
    chunks = checked.chunks if chunks is None else chunks
    token = tokenize(str(Path(path).resolve()), name, checked.shape, chunks, str(checked.dtype),
                     _mtime(Path(path) / name))
    arr = da.from_array(checked, chunks=chunks, asarray=True, lock=False, name=f"read-{name}-{token}",
                        meta=np.empty((0,) * checked.ndim, dtype=checked.dtype))
    return arr.astype(np.float32) if upcast and arr.dtype == np.float16 else arr


def checked_dataset(ds, path):
    """``ds`` (opened lazily from the Zarr store at ``path``) with every dask-backed variable read through the
    checked reader, in the chunks ``ds`` has: a damaged chunk is one :class:`StoreReadError` naming the store,
    the variable and the region, wherever it is computed (this process or a worker).

    Parameters
    ----------
    ds : xarray.Dataset
        As ``xarray.open_zarr(path)`` returned it.
    path : str or path-like
        The store (absolute, so that workers in another working directory read the same one).

    Returns
    -------
    xarray.Dataset
        The same variables, dtypes (no upcast), attributes and encodings.
    """
    for name, var in ds.variables.items():
        if isinstance(var.data, da.Array):
            ds[name] = var.copy(data=checked_variable(path, str(name), chunks=var.data.chunks, upcast=False))
    return ds


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:
        return 0.0
