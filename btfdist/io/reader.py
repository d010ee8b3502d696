"""What the API reads: a raw BTF from a path or an xarray object (:func:`open_source`), as a cube of
whole-direction chunks (:func:`as_cube`), and the chunk reader for it (:func:`chunk_store_for`). Reads of a
store go through the checked reader (:mod:`btfdist.io.checked`): a damaged chunk is one line."""

from __future__ import annotations

import os

import dask.array as da
import numpy as np

from .checked import checked_dataset, checked_variable  # noqa: F401  (re-exported)
from .stores import absolute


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
