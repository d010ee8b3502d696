"""The raw BTF data model: one xarray Dataset on Zarr v3, and the matrix view of it.

A raw BTF is a Dataset with one data variable ``btf[view, light, channel, y, x]`` (float32; float16 or
float64 allowed), per-direction coordinates ``view_theta``, ``view_phi`` (on ``view``) and ``light_theta``,
``light_phi`` (on ``light``) in degrees, ``channel`` names and texel indices ``y``, ``x``. Its attributes are
:data:`REQUIRED_ATTRS`.

Chunks hold the whole (view, light, channel) extent and tile (y, x): a chunk is a set of whole matrix
columns, so a column block of the PCA never reads half a chunk.

The matrix ``M`` (m x n) is ``btf`` reshaped in C order: row = (view, light, channel), column = (y, x). The
default tiles (:func:`choose_tile`) are whole image rows or pieces of one image row, so every chunk is also a
contiguous range of matrix columns and :func:`as_matrix` is a reshape without data movement.
"""

from __future__ import annotations


import dask.array as da
import numpy as np
import xarray as xr

from .directions import check_angles
from ..errors import BTFFormatError

__all__ = [ "COLUMN_ORDER", "DIMS", "REQUIRED_ATTRS", "ROW_ORDER", "as_matrix", "check_tile", "choose_tile",
    "columns_to_image", "from_matrix", "make_dataset", "rows_to_directions",
    "validate_dataset",
]

DIMS = ("view", "light", "channel", "y", "x")
ROW_DIMS = DIMS[:3]
COLUMN_DIMS = DIMS[3:]
ROW_ORDER = "view,light,channel"
COLUMN_ORDER = "y,x"
DIRECTION_COORDS = {"view_theta": "view", "view_phi": "view", "light_theta": "light", "light_phi": "light"}
REQUIRED_COORDS = {**DIRECTION_COORDS, "channel": "channel", "y": "y", "x": "x"}
REQUIRED_ATTRS = ("sampling", "color_space", "cosine_in_data", "units", "source", "row_order", "column_order")
FLOAT_DTYPES = (np.dtype(np.float16), np.dtype(np.float32), np.dtype(np.float64))


# Default chunk size: aim at 96 MiB, accept up to 128 MiB before splitting an image row.
TARGET_CHUNK_BYTES = 96 * 2**20
MAX_CHUNK_BYTES = 128 * 2**20

_HOW_TO_BUILD = "build the dataset with btfdist.model.layout.make_dataset(...)"


# --------------------------------------------------------------------------------------------------------
# building and checking


def make_dataset(data, view_theta, view_phi, light_theta, light_phi, channels=("R", "G", "B"), *,
                 sampling: str = "custom", color_space: str = "linear sRGB", cosine_in_data: bool = False,
                 units: str = "relative radiance", source: str = "", attrs: dict | None = None) -> xr.Dataset:
    """Wrap a (view, light, channel, y, x) array and its directions into a raw BTF Dataset.

    Parameters
    ----------
    data : numpy.ndarray or dask.array.Array of shape (n_view, n_light, n_channel, ny, nx)
        Linear radiance, float16/32/64. Any chunking is accepted here; :func:`write_btf` writes column
        tiles (for stores chunked one image per chunk use :func:`btfdist.io.rechunk.rechunk_to_columns`).
    view_theta, view_phi : array-like of shape (n_view,)
        View directions, degrees (theta in [0, 90]).
    light_theta, light_phi : array-like of shape (n_light,)
        Light directions, degrees.
    channels : sequence of str, length n_channel, default ("R", "G", "B")
        Channel names.
    sampling, color_space : str
        The dataset's attributes (see the module docstring); defaults "custom" and "linear sRGB".
    cosine_in_data : bool, default False
        Whether the radiance includes the cosine of the light's incidence angle (an attribute).
    units, source : str
        Attributes; defaults "relative radiance" and "".
    attrs : dict, optional
        Further attributes to carry (JSON-serialisable); they cannot change ``row_order``/``column_order``.

    Returns
    -------
    xarray.Dataset
        Validated (chunking excepted).

    Raises
    ------
    BTFFormatError
        If shapes, angles, channels or the dtype do not fit.
    """
    if not hasattr(data, "ndim"):
        data = np.asarray(data)
    if data.ndim != 5:
        raise BTFFormatError(f"data must have 5 axes (view, light, channel, y, x), got shape {tuple(data.shape)}")
    n_view, n_light, n_channel = data.shape[:3]
    views = _angles(view_theta, view_phi, "view directions")
    lights = _angles(light_theta, light_phi, "light directions")
    for what, (theta, _), count, axis in (("view", views, n_view, 0), ("light", lights, n_light, 1)):
        if theta.size != count:
            raise BTFFormatError(
                f"{theta.size} {what} directions were given but the data has {count} {what}s (axis {axis}); "
                f"pass one {what}_theta/{what}_phi pair per {what}"
            )
    if isinstance(channels, str):
        channels = list(channels)
    channels = [str(c) for c in channels]
    if len(channels) != n_channel:
        raise BTFFormatError(
            f"{len(channels)} channel names {channels} were given but the data has {n_channel} channels (axis 2)"
        )
    ny, nx = data.shape[3:]
    coords = {
        "view_theta": ("view", views[0]), "view_phi": ("view", views[1]),
        "light_theta": ("light", lights[0]), "light_phi": ("light", lights[1]),
        # object dtype: Zarr v3 stores it as its variable-length "string" type, which has a spec (numpy's
        # fixed-width '<U1' does not, and zarr warns about it).
        "channel": ("channel", np.array(channels, dtype=object)),
        "y": ("y", np.arange(ny)), "x": ("x", np.arange(nx)),
    }
    extra = dict(attrs or {})
    for key, expected in (("row_order", ROW_ORDER), ("column_order", COLUMN_ORDER)):
        if extra.get(key, expected) != expected:
            raise BTFFormatError(f"attrs[{key!r}] = {extra[key]!r}, but btfdist's convention is {expected!r}")
    ds_attrs = {
        **extra,
        "sampling": str(sampling), "color_space": str(color_space), "cosine_in_data": bool(cosine_in_data),
        "units": str(units), "source": str(source), "row_order": ROW_ORDER, "column_order": COLUMN_ORDER,
    }
    ds = xr.Dataset({"btf": (DIMS, data)}, coords=coords, attrs=ds_attrs)
    validate_dataset(ds, check_chunks=False)
    return ds


def validate_dataset(ds, *, check_chunks: bool = True) -> None:
    """Check that ``ds`` follows the raw BTF layout.

    Parameters
    ----------
    ds : xarray.Dataset (or a DataArray named ``btf``)
    check_chunks : bool
        Also require that dask chunks hold the whole (view, light, channel) extent.

    Raises
    ------
    BTFFormatError
        With one line naming what is wrong and how to fix it.
    """
    ds = as_dataset(ds)
    if "btf" not in ds.data_vars:
        found = ", ".join(map(str, ds.data_vars)) or "none"
        hint = f"; rename yours with ds.rename({{{next(iter(ds.data_vars))!r}: 'btf'}})" if ds.data_vars else ""
        raise BTFFormatError(f"no data variable 'btf' (found: {found}){hint}")
    btf = ds["btf"]
    if btf.dims != DIMS:
        if set(btf.dims) == set(DIMS):
            raise BTFFormatError(
                f"btf has dims {btf.dims}, expected {DIMS}; reorder with ds.transpose{DIMS}"
            )
        raise BTFFormatError(
            f"btf has dims {btf.dims}, expected {DIMS}; rename the axes with ds.rename(...) or {_HOW_TO_BUILD}"
        )
    empty = [d for d in DIMS if btf.sizes[d] == 0]
    if empty:
        raise BTFFormatError(f"btf is empty along {', '.join(empty)}")
    dtype = np.dtype(btf.dtype)
    if dtype not in FLOAT_DTYPES:
        raise BTFFormatError(
            f"btf has dtype {dtype}; a BTF holds real float16/float32/float64 radiance: "
            "convert with ds['btf'] = ds['btf'].astype('float32')"
        )
    for name, dim in REQUIRED_COORDS.items():
        if name not in ds.coords:
            raise BTFFormatError(f"missing coordinate {name!r} (on dim {dim!r}); {_HOW_TO_BUILD}")
        if ds[name].dims != (dim,):
            raise BTFFormatError(f"coordinate {name!r} is on dims {ds[name].dims}, expected ({dim!r},)")
    for what in ("view", "light"):
        _angles(ds[f"{what}_theta"].values, ds[f"{what}_phi"].values, f"{what} directions")
    channels = ds["channel"].values
    if not all(isinstance(c, str) for c in channels.tolist()):
        raise BTFFormatError(f"channel names must be strings, got {channels.tolist()}")
    if len(set(channels.tolist())) != channels.size:
        raise BTFFormatError(f"channel names must be unique, got {channels.tolist()}")
    for key in REQUIRED_ATTRS:
        if key not in ds.attrs:
            raise BTFFormatError(f"missing attribute {key!r}; {_HOW_TO_BUILD}")
    for key, expected in (("row_order", ROW_ORDER), ("column_order", COLUMN_ORDER)):
        if ds.attrs[key] != expected:
            raise BTFFormatError(f"attribute {key}={ds.attrs[key]!r}; btfdist's convention is {expected!r}")
    if not isinstance(ds.attrs["cosine_in_data"], (bool, np.bool_)):
        raise BTFFormatError(f"attribute cosine_in_data must be true or false, got {ds.attrs['cosine_in_data']!r}")
    if check_chunks and btf.chunks is not None:
        for dim, chunks in zip(DIMS[:3], btf.chunks[:3]):
            if len(chunks) > 1:
                raise BTFFormatError(
                    f"chunks split the {dim} axis ({len(chunks)} chunks); every chunk must hold all views, lights "
                    "and channels: rechunk with btfdist.io.rechunk.rechunk_to_columns(src, dst)"
                )


def _angles(theta, phi, what):
    try:
        return check_angles(theta, phi, what)
    except ValueError as err:
        raise BTFFormatError(str(err)) from None


def as_dataset(obj) -> xr.Dataset:
    if isinstance(obj, xr.Dataset):
        return obj
    if isinstance(obj, xr.DataArray):
        if obj.name not in (None, "btf"):
            raise BTFFormatError(f"expected the DataArray 'btf', got one named {obj.name!r}")
        return obj.to_dataset(name="btf")
    raise BTFFormatError(f"expected an xarray Dataset with a 'btf' variable, got {type(obj).__name__}")


# --------------------------------------------------------------------------------------------------------
# chunks


def choose_tile(shape, itemsize: int = 4, target_bytes: int = TARGET_CHUNK_BYTES) -> tuple[int, int]:
    """Default (y, x) tile of a chunk holding the whole (view, light, channel) extent.

    Whole image rows while a row fits in :data:`MAX_CHUNK_BYTES`, else a piece of one image row; either way
    a chunk is a contiguous range of matrix columns. The count of chunks is the one ``target_bytes`` makes
    (rows, or columns of a piece, rounded to the nearest); the image is then cut into that many as even
    chunks as whole rows (or columns) allow, so that the last chunk is not a remainder a fraction of the others'
    size: column blocks are unions of whole chunks, and a runt leaves one worker with more columns than
    another (a 64-row image of 5 MB rows: 4 chunks of 16 rows, not 20, 20, 20 and 4). Chunks come out at most
    :data:`MAX_CHUNK_BYTES` and, unless the whole BTF is smaller, at least about half of ``target_bytes``.

    Parameters
    ----------
    shape : tuple of 5 ints
        (view, light, channel, y, x).
    itemsize : int, default 4
        Bytes per value (4 for float32, 2 for float16).
    target_bytes : int, default TARGET_CHUNK_BYTES
        Chunk size to aim at.

    Returns
    -------
    tuple of (int, int)
        The (y, x) extent of a chunk.

    Examples
    --------
    UBO2003's 81 x 81 directions, RGB, 256 x 256 texels, float32: a row of texels is 19.2 MiB, so a chunk
    holds 5 whole rows (96 MiB).

    >>> choose_tile((81, 81, 3, 256, 256))
    (5, 256)

    A 64 x 64 texel brick (rows of 5 MB): 4 even chunks of 16 rows (80 MB) instead of 20, 20, 20 and 4.

    >>> choose_tile((81, 81, 3, 64, 64))
    (16, 64)
    """
    n_view, n_light, n_channel, ny, nx = (int(s) for s in shape)
    column = n_view * n_light * n_channel * itemsize
    row = column * nx
    if row <= MAX_CHUNK_BYTES:
        return _even(ny, round(target_bytes / row)), nx
    return 1, _even(nx, round(target_bytes / column))


def _even(extent: int, per_chunk: int) -> int:
    """The chunk length that cuts ``extent`` into as many chunks as ``per_chunk`` would, as evenly as whole
    units allow (never longer than ``per_chunk``)."""
    per_chunk = max(1, min(extent, per_chunk))
    return -(-extent // -(-extent // per_chunk))


def check_tile(tile, ny: int | None = None, nx: int | None = None) -> tuple[int, int]:
    """A chunk tile as a ``(y, x)`` pair of positive ints, cut to the image size ``(ny, nx)`` where given.

    Parameters
    ----------
    tile : pair of int
        The (y, x) extent of a chunk.
    ny, nx : int, optional
        The image size; a larger tile is cut to it.

    Returns
    -------
    tuple of (int, int)

    Raises
    ------
    ValueError
        If ``tile`` is not a pair of positive integers.

    Examples
    --------
    >>> check_tile((64, 512), 32, 32)
    (32, 32)
    >>> check_tile((0, 4))
    Traceback (most recent call last):
    ...
    ValueError: tile must be a (y, x) pair of positive integers, got (0, 4)
    """
    if isinstance(tile, (str, bytes)) or any(isinstance(t, bool) for t in _iterable(tile)):
        raise ValueError(f"tile must be a (y, x) pair of positive integers, got {tile!r}")
    try:
        ty, tx = (int(t) for t in tile)
    except (TypeError, ValueError):
        raise ValueError(f"tile must be a (y, x) pair of positive integers, got {tile!r}") from None
    if ty < 1 or tx < 1 or (ty, tx) != tuple(tile):
        raise ValueError(f"tile must be a (y, x) pair of positive integers, got {tile!r}")
    return (ty if ny is None else min(ty, ny)), (tx if nx is None else min(tx, nx))


def _iterable(value):
    try:
        return tuple(value)
    except TypeError:
        return ()


def column_chunked(data, tile):
    """``data`` as a dask array chunked (all views, all lights, all channels, tile)."""
    chunks = tuple(data.shape[:3]) + tuple(tile)
    if isinstance(data, da.Array):
        return data.rechunk(chunks)
    return da.from_array(data, chunks=chunks)


# --------------------------------------------------------------------------------------------------------
# Zarr I/O


# --------------------------------------------------------------------------------------------------------
# the matrix view


def as_matrix(obj) -> da.Array:
    """The BTF as a dask matrix M (m x n): rows (view, light, channel), columns (y, x), C order.

    Parameters
    ----------
    obj : xarray.Dataset or xarray.DataArray
        A raw BTF, or its ``btf`` variable.

    Returns
    -------
    dask.array.Array of shape (n_view * n_light * n_channel, ny * nx)
        float32 or float64 (float16 on disk is upcast to float32, since the linear algebra needs at least
        float32). Each chunk is one store chunk when tiles are whole image rows or pieces of one row (the
        defaults); other tiles are not contiguous in C order and dask regroups them.

    Raises
    ------
    BTFFormatError
        If ``obj`` is not a raw BTF or its chunks split (view, light, channel).
    """
    if isinstance(obj, xr.DataArray) and obj.dims != DIMS:
        raise BTFFormatError(f"btf has dims {obj.dims}, expected {DIMS}")
    ds = as_dataset(obj)
    if isinstance(obj, xr.Dataset):
        validate_dataset(ds, check_chunks=True)
    elif ds["btf"].chunks is not None and any(len(c) > 1 for c in ds["btf"].chunks[:3]):
        validate_dataset(ds, check_chunks=True)  # raises the chunk message
    data = ds["btf"].data
    if not isinstance(data, da.Array):
        data = column_chunked(data, choose_tile(data.shape, data.dtype.itemsize))
    if data.dtype == np.float16:
        data = data.astype(np.float32)
    n_view, n_light, n_channel, ny, nx = data.shape
    shape = (n_view * n_light * n_channel, ny * nx)
    y_chunks, x_chunks = data.chunks[3:]
    if len(x_chunks) == 1 or all(c == 1 for c in y_chunks):
        # Whole rows or pieces of one row: every chunk is a contiguous column range and the chunks come in
        # C order, so reshaping block by block is the C-order reshape, one task per chunk. (da.reshape
        # would regroup uneven row pieces.)
        return da.reshape_blockwise(data, shape)
    return data.reshape(shape)


def _sizes(like) -> dict:
    sizes = dict(like.sizes)
    missing = [d for d in DIMS if d not in sizes]
    if missing:
        raise BTFFormatError(f"'like' has no {', '.join(missing)} dims; pass the raw BTF Dataset")
    return sizes


def _coords(like, dims) -> dict:
    return {name: like[name] for name, dim in REQUIRED_COORDS.items() if dim in dims and name in like.coords}


def from_matrix(matrix, like, *, name: str = "btf") -> xr.DataArray:
    """Inverse of :func:`as_matrix`: an (m x n) matrix back to ``btf[view, light, channel, y, x]``.

    Parameters
    ----------
    matrix : array of shape (m, n)
        NumPy, CuPy or dask; e.g. a reconstruction.
    like : xarray.Dataset or DataArray
        The raw BTF that gives sizes and coordinates.
    name : str, default "btf"
        Name of the result.

    Returns
    -------
    xarray.DataArray
        ``btf[view, light, channel, y, x]`` with ``like``'s coordinates.
    """
    sizes = _sizes(like)
    shape = tuple(sizes[d] for d in DIMS)
    m, n = shape[0] * shape[1] * shape[2], shape[3] * shape[4]
    if tuple(matrix.shape) != (m, n):
        raise ValueError(f"matrix has shape {tuple(matrix.shape)}, expected (m, n) = ({m}, {n}) for this BTF")
    return xr.DataArray(matrix.reshape(shape), dims=DIMS, coords=_coords(like, DIMS), name=name)


def columns_to_image(columns, like, *, name: str = "V") -> xr.DataArray:
    """Per-column results (n,) or (n, k), e.g. V, as an image ``[y, x]`` or ``[y, x, component]``.

    Parameters
    ----------
    columns : array of shape (n,) or (n, k)
        One value (or row) per matrix column, in (y, x) C order.
    like : xarray.Dataset or DataArray
        The raw BTF that gives sizes and coordinates.
    name : str, default "V"
        Name of the result.

    Returns
    -------
    xarray.DataArray
    """
    sizes = _sizes(like)
    ny, nx = sizes["y"], sizes["x"]
    if columns.ndim not in (1, 2) or columns.shape[0] != ny * nx:
        raise ValueError(f"expected shape (n,) or (n, k) with n = ny * nx = {ny * nx}, got {tuple(columns.shape)}")
    dims = COLUMN_DIMS + (("component",) if columns.ndim == 2 else ())
    coords = _coords(like, COLUMN_DIMS)
    if columns.ndim == 2:
        coords["component"] = np.arange(columns.shape[1])
    return xr.DataArray(columns.reshape((ny, nx) + tuple(columns.shape[1:])), dims=dims, coords=coords, name=name)


def rows_to_directions(rows, like, *, name: str = "U") -> xr.DataArray:
    """Per-row results (m,) or (m, k), e.g. the mean or U, as ``[view, light, channel(, component)]``.

    Parameters
    ----------
    rows : array of shape (m,) or (m, k)
        One value (or row) per matrix row, in (view, light, channel) C order.
    like : xarray.Dataset or DataArray
        The raw BTF that gives sizes and coordinates.
    name : str, default "U"
        Name of the result.

    Returns
    -------
    xarray.DataArray
    """
    sizes = _sizes(like)
    shape = tuple(sizes[d] for d in ROW_DIMS)
    m = shape[0] * shape[1] * shape[2]
    if rows.ndim not in (1, 2) or rows.shape[0] != m:
        raise ValueError(f"expected shape (m,) or (m, k) with m = {m}, got {tuple(rows.shape)}")
    dims = ROW_DIMS + (("component",) if rows.ndim == 2 else ())
    coords = _coords(like, ROW_DIMS)
    if rows.ndim == 2:
        coords["component"] = np.arange(rows.shape[1])
    return xr.DataArray(rows.reshape(shape + tuple(rows.shape[1:])), dims=dims, coords=coords, name=name)
