"""Raw BTF stores on disk: opening one lazily and validated (:func:`open_btf`), writing one atomically and
chunk by chunk (:func:`write_btf`), and the paths every worker resolves the same (:func:`absolute`)."""

from __future__ import annotations
import os
from pathlib import Path
import numpy as np
import xarray as xr
from .checked import checked_dataset
from .output import checksummed_zstd, write_store
from ..errors import BTFFormatError
from ..model.layout import (DIMS, FLOAT_DTYPES, as_dataset, check_tile, choose_tile, column_chunked,
                                  validate_dataset)


# Chunks are stored uncompressed unless asked: see write_btf.
DEFAULT_COMPRESSOR = "none"


COMPRESSORS = ("none", "zstd")


def is_zarr_store(path) -> bool:
    """True if ``path`` is a directory holding Zarr group metadata (v3 ``zarr.json`` or v2 ``.zgroup``).

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    bool
    """
    path = Path(path)
    return path.is_dir() and ((path / "zarr.json").is_file() or (path / ".zgroup").is_file())


def write_btf(ds, path, *, overwrite: bool = False, tile=None, dtype=None, compressor: str | None = None,
              compute: bool = True):
    """Write a raw BTF to a Zarr v3 store, atomically and chunk by chunk.

    The store is written into a hidden sibling folder and renamed into place once complete, so ``path``
    never holds a half-written store: after a failure it is as before (see :mod:`btfdist.io.output`). Its
    root attributes carry ``btfdist_written`` (the btfdist version), which later ``overwrite=True`` writes
    require.

    Parameters
    ----------
    ds : xarray.Dataset
        A raw BTF (see :func:`make_dataset`); NumPy- or dask-backed, any chunking. When it was opened from a
        store, ``path`` may not be, contain or lie inside that store.
    path : str or path-like
        Target directory (``*.zarr`` by convention). Missing parent directories are created.
    overwrite : bool
        Replace an existing store at ``path``, if btfdist wrote it and it holds nothing else.
    tile : (int, int), optional
        (y, x) extent of a chunk; default :func:`choose_tile` (64-128 MiB chunks).
    dtype : {None, "float16", "float32", "float64"}
        On-disk dtype; default the data's.
    compressor : {None, "none", "zstd"}
        Chunk compression; default :data:`DEFAULT_COMPRESSOR`. Measured BTF data saves only ~10 % with zstd
        while decoding it caps reads (docs/performance.md, "On-disk layout"), so chunks are stored uncompressed by default.
    compute : bool
        Write now (default) or return a ``dask.delayed`` object that writes and renames when computed (until
        then the data sits in a marked temporary that the next write to ``path`` removes if this process has
        ended).

    Returns
    -------
    pathlib.Path or dask.delayed.Delayed
        The written store's path, or the delayed write.

    Raises
    ------
    BTFFormatError
        If ``ds`` is not a raw BTF.
    OutputError
        If ``path`` is, contains or lies inside the store ``ds`` was opened from.
    FileExistsError
        If ``path`` exists and ``overwrite`` is false, or exists and is not a store btfdist wrote.
    """
    ds = as_dataset(ds)
    validate_dataset(ds, check_chunks=False)
    path = Path(path)
    out_dtype = np.dtype(ds["btf"].dtype if dtype is None else dtype)
    if out_dtype not in FLOAT_DTYPES:
        raise ValueError(f"dtype must be float16, float32 or float64, got {out_dtype}")
    shape = ds["btf"].shape
    tile = choose_tile(shape, out_dtype.itemsize) if tile is None else check_tile(tile, *shape[3:])
    data = column_chunked(ds["btf"].data, tile).astype(out_dtype)
    out = ds.drop_encoding()  # encodings of an opened store (old chunks, dtype) must not leak into the new one
    out["btf"] = (DIMS, data, ds["btf"].attrs)
    encoding = {"btf": {"chunks": data.chunksize, "compressors": _compressors(compressor)}}
    return write_store(out, path, inputs=[ds], overwrite=overwrite, encoding=encoding, compute=compute)


def _compressors(name: str | None):
    """The Zarr v3 compressor list for a ``compressor`` name."""
    name = DEFAULT_COMPRESSOR if name is None else name
    if name == "none":
        return None
    if name == "zstd":
        return list(checksummed_zstd())
    raise ValueError(f"compressor must be 'none' or 'zstd', got {name!r}")


def absolute(path) -> Path:
    """``path`` as an absolute, normalized path (symbolic links kept): workers in another working directory
    must read and write the same files as this process.

    Parameters
    ----------
    path : str or path-like
        A path; ``~`` is expanded.

    Returns
    -------
    pathlib.Path

    Examples
    --------
    >>> absolute("/data/../data/raw.zarr").as_posix()
    '/data/raw.zarr'
    """
    return Path(os.path.abspath(Path(path).expanduser()))


def open_btf(path, *, check_chunks: bool = True) -> xr.Dataset:
    """Open a raw BTF store lazily (dask-backed, one dask chunk per Zarr chunk) and validate it.

    The store is opened read-only and never modified.

    Parameters
    ----------
    path : str or path-like
        A Zarr store written by :func:`write_btf` (or any Zarr store in the same layout).
    check_chunks : bool
        Require column-tile chunks (default). :func:`~btfdist.io.rechunk.rechunk_to_columns` opens stores chunked
        one image per chunk with ``False``.

    Returns
    -------
    xarray.Dataset
        Dask-backed, one dask chunk per Zarr chunk, read through the checked reader
        (:func:`btfdist.io.checked.checked_dataset`: a damaged chunk is one ``StoreReadError``); coordinates
        in memory.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    BTFFormatError
        If it is not a Zarr store or not in the raw BTF layout; the message names the path and the problem.
    """
    path = absolute(path)  # the dataset's dask tasks may run on workers in another working directory
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    if not is_zarr_store(path):
        raise BTFFormatError(
            f"{path} is not a Zarr store (no zarr.json inside); write one with btfdist.io.stores.write_btf or `btfdist synth`"
        )
    try:
        ds = xr.open_zarr(path, chunks={}, consolidated=False)  # read-only by default
    except Exception as err:  # zarr/xarray raise many types for unreadable metadata
        raise BTFFormatError(f"{path}: cannot be opened as an xarray Zarr store ({type(err).__name__}: {err})") from err
    # Coordinates are a few hundred numbers: hold them in memory rather than compute them on every use.
    # Small reads of this process, never tasks of a cluster that happens to be the current one (a command
    # opens its input while its cluster starts).
    ds = ds.assign_coords({name: ds[name].compute(scheduler="sync") for name in ds.coords
                           if ds[name].chunks is not None})
    try:
        validate_dataset(ds, check_chunks=check_chunks)
    except BTFFormatError as err:
        raise BTFFormatError(f"{path}: {err}") from None
    return checked_dataset(ds, path)  # a damaged chunk is one line naming the store, wherever it is read
