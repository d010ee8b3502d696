"""Reading a raw store's chunks with errors that name the store and the chunk.

A damaged chunk (a truncated or overwritten file) makes the codec raise whatever it raises (numcodecs
raises RuntimeError for zstd). Wrapped here, every read error becomes one :class:`StoreReadError` that says
which store and which region, and what to do.
"""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import dask.array as da
import numpy as np
import zarr
from dask.base import tokenize

from .stores import absolute
from ..errors import StoreReadError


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


def checked_variable(path, name: str = "btf") -> da.Array:
    """The variable ``name`` of the Zarr store at ``path`` as a dask array, one task per store chunk, whose
    read errors are :class:`StoreReadError`. Upcasts float16 to float32 (as the linear algebra needs).

    Parameters
    ----------
    path : str or path-like
        The Zarr store.
    name : str, default "btf"
        The array inside it.

    Returns
    -------
    dask.array.Array
    """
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


# --------------------------------------------------------------------------------------------------------
# what the API reads: a raw BTF from a path or an xarray object, as a cube of whole-direction chunks


def open_source(source) -> tuple:
    """A raw BTF from a path, Dataset or DataArray, validated, and a name for it.

    Parameters
    ----------
    source : str, path-like, xarray.Dataset or xarray.DataArray
        A path is made absolute and opened through the checked reader (:func:`checked_variable`), so a
        damaged chunk is a one-line :class:`StoreReadError`, not a codec's error. A DataArray is the ``btf``
        variable.

    Returns
    -------
    ds : xarray.Dataset
    name : str
        The absolute path, or ``"<in-memory dataset>"``.

    Raises
    ------
    TypeError
        For any other kind of ``source``.
    FileNotFoundError, BTFFormatError
        As :func:`btfdist.io.stores.open_btf` and :func:`btfdist.model.layout.validate_dataset`.
    """
    import xarray as xr

    from .stores import open_btf
    from ..model.layout import validate_dataset

    if isinstance(source, (str, os.PathLike)):
        source = absolute(source)
        # open_btf reads the coordinates in this process (not as tasks of a cluster a current client points
        # to), without dask.config.set: that is process-wide and would undo a client's setting made meanwhile.
        ds = open_btf(source)
        ds["btf"] = (ds["btf"].dims, checked_variable(source, "btf"), ds["btf"].attrs)
        return ds, str(source)
    if isinstance(source, xr.DataArray):
        source = source.to_dataset(name="btf")
    if not isinstance(source, xr.Dataset):
        raise TypeError(f"source must be a path, an xarray Dataset or DataArray; got {type(source).__name__}")
    validate_dataset(source)
    return source, "<in-memory dataset>"


def chunk_store_for(source, reader: str = "auto"):
    """The raw store's chunk files when ``source`` is a store whose layout :mod:`btfdist.io.chunks` reads
    itself (and ``reader`` is "auto"), else None: dask then reads through zarr-python.

    Parameters
    ----------
    source : str, path-like or xarray object
        What :func:`open_source` was given.
    reader : {"auto", "zarr"}, default "auto"

    Returns
    -------
    btfdist.io.chunks.ChunkStore or None
    """
    if reader not in ("auto", "zarr"):
        raise ValueError(f"reader must be 'auto' or 'zarr', got {reader!r}")
    if reader == "zarr" or not isinstance(source, (str, os.PathLike)):
        return None
    from .chunks import ChunkStore

    return ChunkStore.open(absolute(source), "btf")


def as_cube(ds) -> tuple:
    """The raw BTF as a dask cube ``(m, ny, nx)`` (rows in (view, light, channel) C order) and its row shape.

    Parameters
    ----------
    ds : xarray.Dataset
        A raw BTF; float16 data is upcast to float32.

    Returns
    -------
    cube : dask.array.Array of shape (m, ny, nx)
    row_shape : tuple of int
        ``(n_view, n_light, n_channel)``.
    """
    data = ds["btf"].data
    if not isinstance(data, da.Array):
        from ..model.layout import as_matrix

        data = as_matrix(ds).reshape(-1, ds.sizes["y"], ds.sizes["x"])
    if data.dtype == np.float16:
        data = data.astype(np.float32)
    n_view, n_light, n_channel, ny, nx = ds["btf"].shape
    return data.reshape(n_view * n_light * n_channel, ny, nx), (n_view, n_light, n_channel)
