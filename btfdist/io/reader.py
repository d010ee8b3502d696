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
        ds = open_btf(source, check_chunks=False)
        ds["btf"] = (ds["btf"].dims, whole_direction_tiles(checked_variable(source, "btf"), source), ds["btf"].attrs)
        return ds, str(source)
    if isinstance(source, xr.DataArray):
        source = source.to_dataset(name="btf")
    if not isinstance(source, xr.Dataset):
        raise TypeError(f"source must be a path, an xarray Dataset or DataArray; got {type(source).__name__}")
    validate_dataset(source)
    return source, "<in-memory dataset>"


def whole_direction_tiles(data: da.Array, name) -> da.Array:
    """``data`` (a raw BTF, dask) in chunks that each hold every view, light and channel of a texel tile, as
    the blocks need.

    A store written by btfdist has them already. One whose chunks split the direction axes (zarr's default
    chunks, as plain ``xarray.Dataset.to_zarr`` writes them) is read directly: a task reads all the chunks
    of its texel tile. Only where such a tile would exceed :data:`~btfdist.model.layout.MAX_CHUNK_BYTES` are
    the texels rechunked too, to :func:`~btfdist.model.layout.choose_tile`'s tile, and a
    :class:`~btfdist.errors.RechunkWarning` says so (each chunk is then read more than once).

    Parameters
    ----------
    data : dask.array.Array of shape (view, light, channel, y, x)
    name : str or path-like
        The store, for the warning.

    Returns
    -------
    dask.array.Array
    """
    import warnings

    from ..errors import RechunkWarning
    from ..model import layout

    if all(len(c) == 1 for c in data.chunks[:3]):
        return data
    rows = int(np.prod(data.shape[:3]))
    ty, tx = max(data.chunks[3]), max(data.chunks[4])
    tile = layout.choose_tile(data.shape, data.dtype.itemsize, target_bytes=layout.TARGET_CHUNK_BYTES)
    if rows * ty * tx * data.dtype.itemsize <= layout.MAX_CHUNK_BYTES or tile[0] * tile[1] >= ty * tx:
        return data.rechunk({0: -1, 1: -1, 2: -1})
    warnings.warn(f"{name}: its chunks split the direction axes and span {ty} x {tx} texels, more than a block "
                  f"holds with every direction; rechunking on the fly to {tile[0]} x {tile[1]} texel tiles (each "
                  "chunk is read more than once): btfdist.io.rechunk.rechunk_to_columns writes a store that "
                  "reads once", RechunkWarning, stacklevel=2)
    return data.rechunk({0: -1, 1: -1, 2: -1, 3: tile[0], 4: tile[1]})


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
