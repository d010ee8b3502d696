"""Rechunk a BTF stored the acquisition way (one image per chunk) into column tiles, out of core.

An acquisition store has chunks of one view and one light (all texels); the PCA needs chunks of all
views, lights and channels for a tile of texels. Every output chunk then needs a piece of every input
chunk: rechunked in one dask graph, nothing bounds how many images are held at once. So it goes in two
passes through an intermediate Zarr array beside the target:

1. groups of whole input chunks (as many views x lights as fit in ``max_mem`` / 3) are read, cut into the
   target's (y, x) tiles and written as intermediate chunks (group views, group lights, channels, tile);
2. each target chunk concatenates the intermediate chunks of its tile (exactly its own data) and is written
   by :func:`~btfdist.io.stores.write_btf` (atomically).

Each input and intermediate chunk is read once; memory is bounded by ``max_mem`` and a few target chunks.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import dask.array as da
import numpy as np
import xarray as xr
from dask.utils import format_bytes, parse_bytes

from ..model.layout import DIMS, check_tile, choose_tile, validate_dataset
from .stores import open_btf, write_btf
from .output import Scratch, check_output, compute_writes

__all__ = ["rechunk_to_columns"]


def rechunk_to_columns(src, dst, *, tile=None, max_mem="1GB", overwrite: bool = False, dtype=None) -> Path:
    """Copy a raw BTF into a store chunked in column tiles (whole view, light and channel extent).

    Parameters
    ----------
    src : str, path-like or xarray.Dataset
        A raw BTF in any chunking, typically a store with one image per chunk.
    dst : str or path-like
        The new store (written atomically; see :func:`~btfdist.io.stores.write_btf`).
    tile : (int, int), optional
        (y, x) tile of the output chunks; default :func:`~btfdist.model.layout.choose_tile`.
    max_mem : str or int
        Memory budget of the first pass, e.g. ``"1GB"``: a third of it for the input chunks in hand.
    overwrite : bool
        Replace an existing store at ``dst``.
    dtype : optional
        On-disk dtype of the output (default: the input's).

    Returns
    -------
    pathlib.Path
        ``dst``.

    Raises
    ------
    FileNotFoundError, BTFFormatError
        If ``src`` is missing or not a raw BTF (its chunking aside).
    OutputError
        If ``dst`` is, contains or lies inside ``src``.
    FileExistsError
        If ``dst`` exists and ``overwrite`` is false, or exists and is not a store btfdist wrote.
    """
    ds = src if isinstance(src, xr.Dataset) else open_btf(src, check_chunks=False)
    validate_dataset(ds, check_chunks=False)
    dst = Path(dst)
    check_output(dst, [src, ds], overwrite=overwrite)  # fail before the long first pass
    limit = parse_bytes(max_mem) if isinstance(max_mem, str) else int(max_mem)
    data = ds["btf"].data
    shape = data.shape
    out_dtype = np.dtype(data.dtype if dtype is None else dtype)
    tile = choose_tile(shape, out_dtype.itemsize) if tile is None else check_tile(tile, *shape[3:])
    if not isinstance(data, da.Array) or all(len(c) == 1 for c in data.chunks[:3]):
        # Already whole (view, light, channel) per chunk: regrouping tiles needs no intermediate.
        return write_btf(ds, dst, overwrite=overwrite, tile=tile, dtype=dtype)

    group = _group_shape(data, limit // 3)
    with Scratch(dst, "rechunk.zarr") as inter_path:
        inter = _first_pass(data, inter_path, group, tile)
        merged = da.from_zarr(inter).rechunk(tuple(shape[:3]) + tuple(tile))
        out = ds.copy()
        out["btf"] = (DIMS, merged, ds["btf"].attrs)
        return write_btf(out, dst, overwrite=overwrite, tile=tile, dtype=dtype)


def _group_shape(data: da.Array, budget: int) -> tuple[int, int]:
    """Views and lights per first-pass group: whole input chunks along both, all channels and texels."""
    n_view, n_light = data.shape[:2]
    cv, cl = data.chunks[0][0], data.chunks[1][0]
    image = int(np.prod(data.shape[2:])) * data.dtype.itemsize  # one view-light pair, all channels
    per_budget = max(1, budget // image)  # view-light pairs that fit
    if cv * cl > per_budget:
        warnings.warn(
            f"one input chunk group ({cv} views x {cl} lights, {format_bytes(cv * cl * image)}) exceeds "
            "the memory budget; using it anyway", UserWarning, stacklevel=3,
        )
        return cv, cl
    # Prefer whole light rows (fewer, larger intermediate chunks), then as many views as fit.
    lights = min(n_light, max(cl, (per_budget // cv) // cl * cl))
    views = min(n_view, max(cv, (per_budget // lights) // cv * cv))
    return views, lights


def _first_pass(data: da.Array, path: Path, group: tuple[int, int], tile: tuple[int, int]):
    """Write ``data`` into a Zarr array chunked (group views, group lights, channels, tile), group by group."""
    import zarr

    gv, gl = group
    n_view, n_light, n_channel = data.shape[:3]
    chunks = (gv, gl, n_channel) + tuple(tile)
    inter = zarr.create_array(store=str(path), shape=data.shape, chunks=chunks, dtype=data.dtype,
                              fill_value=0, zarr_format=3)
    for v0 in range(0, n_view, gv):
        for l0 in range(0, n_light, gl):
            region = (slice(v0, min(v0 + gv, n_view)), slice(l0, min(l0 + gl, n_light)))
            # One group at a time: its input chunks are all that is held, and each is read once. The pieces
            # line up with whole intermediate chunks, so the writes need no lock.
            piece = data[region].rechunk(chunks)
            compute_writes(da.store(piece, inter, regions=region + (slice(None),) * 3, lock=False, compute=False))
    return inter
