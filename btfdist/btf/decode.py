"""Decoding only what is asked for: a sub-block of ``btf[view, light, channel, y, x]`` from a compressed BTF."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr

import imageio.v3 as iio

from .compressed import KIND_PCA, validate_compressed
from .directions import to_vectors
from .output import AtomicOutput, check_output

SELECTABLE = ("view", "light", "channel", "y", "x")


def _indices(selector, size: int, dim: str) -> np.ndarray:
    """Indices along ``dim`` for None (all), an int, a slice or a sequence of ints; IndexError if out of range."""
    if selector is None:
        return np.arange(size)
    if isinstance(selector, slice):
        start, stop = selector.start, selector.stop
        for bound in (start, stop):
            if bound is not None and not -size <= bound <= size:
                raise IndexError(f"{dim} range {start}:{stop} is out of range [0, {size})")
        idx = np.arange(size)[selector]
        if idx.size == 0:
            raise IndexError(f"{dim} range {start}:{stop} selects nothing (size {size})")
        return idx
    idx = np.atleast_1d(np.asarray(selector))
    if idx.dtype.kind not in "iu":
        raise TypeError(f"{dim} must be given by integer indices, got {selector!r}")
    bad = idx[(idx < 0) | (idx >= size)]
    if bad.size:
        raise IndexError(f"{dim} {int(bad[0])} is out of range [0, {size})")
    return idx


def nearest_direction(ds: xr.Dataset, which: str, theta: float, phi: float) -> int:
    """Index of the view (``which="view"``) or light closest in angle to (theta, phi), in degrees.

    Parameters
    ----------
    ds : xarray.Dataset
        A raw or compressed BTF with direction coordinates.
    which : {"view", "light"}
    theta, phi : float
        The direction, degrees (theta in [0, 90]).

    Returns
    -------
    int
    """
    if which not in ("view", "light"):
        raise ValueError(f"which must be 'view' or 'light', got {which!r}")
    if not (0 <= theta <= 90 and np.isfinite(phi)):
        raise ValueError(f"{which} direction theta={theta}, phi={phi} is not on the upper hemisphere")
    vectors = to_vectors(ds[f"{which}_theta"].values, ds[f"{which}_phi"].values)
    return int(np.argmax(vectors @ to_vectors(np.array([theta]), np.array([phi]))[0]))


def decode(compressed: xr.Dataset, *, view=None, light=None, channel=None, y=None, x=None) -> xr.DataArray:
    """Reconstruct ``btf = mean + sum_c U S V`` on the selected indices only.

    Parameters
    ----------
    compressed : xarray.Dataset
        A compressed BTF (``U``, ``S``, ``V``, ``mean``), e.g. ``xarray.open_zarr("out.zarr")``; V is read
        only where selected.
    view, light, channel, y, x : None, int, slice or sequence of int
        What to decode along each axis (None: all of it).

    Returns
    -------
    xarray.DataArray ``btf[view, light, channel, y, x]`` (all five dims kept), float32; its
    ``encoding["source"]`` is the compressed store's, when it was opened from one.

    Raises
    ------
    IndexError
        A selector out of range, naming the axis and its size.
    BTFFormatError
        If ``compressed`` is not a compressed BTF this function decodes
        (:func:`btfdist.btf.compressed.validate_compressed`).
    """
    from .percolor import as_joint, is_per_channel

    if is_per_channel(compressed):   # per-channel factors (colour decorrelated): the equal joint RGB form
        compressed = as_joint(compressed)
    from .localpca import decode_localpca, is_localpca

    if is_localpca(compressed):   # per-cluster bases
        return decode_localpca(compressed, view=view, light=light, channel=channel, y=y, x=x)
    validate_compressed(compressed, kinds=(KIND_PCA,))
    sizes = {d: compressed["U"].sizes[d] for d in ("view", "light", "channel")}
    sizes.update({d: compressed["V"].sizes[d] for d in ("y", "x")})
    sel = {d: _indices(s, sizes[d], d) for d, s in zip(SELECTABLE, (view, light, channel, y, x))}
    U = compressed["U"].isel(view=sel["view"], light=sel["light"], channel=sel["channel"]).values
    mean = compressed["mean"].isel(view=sel["view"], light=sel["light"], channel=sel["channel"]).values
    S = compressed["S"].values
    V = compressed["V"].isel(y=sel["y"], x=sel["x"]).values
    values = mean[..., None, None] + np.einsum("vlck,yxk->vlcyx", U * S, V, optimize=True)
    coords = {d: compressed[d].values[sel[d]] for d in SELECTABLE if d in compressed.coords}
    for name, dim in (("view_theta", "view"), ("view_phi", "view"), ("light_theta", "light"),
                      ("light_phi", "light")):
        if name in compressed.coords:
            coords[name] = (dim, compressed[name].values[sel[dim]])
    decoded = xr.DataArray(values.astype(np.float32), dims=SELECTABLE, coords=coords, name="btf")
    if "source" in compressed.encoding:  # so that write_decoded knows the store it came from
        decoded.encoding["source"] = compressed.encoding["source"]
    return decoded


# First bytes of each kind of file write_decoded writes: an existing file is replaced only if it is one.
_MAGIC = {".npy": b"\x93NUMPY", ".png": b"\x89PNG\r\n\x1a\n"}


def check_decoded_output(path, inputs=(), *, overwrite: bool = False) -> Path:
    """Check a :func:`write_decoded` target before decoding: its suffix, the inputs, an existing file.

    Parameters
    ----------
    path : str or path-like
        The ``.npy`` or ``.png`` file to write.
    inputs : iterable
        The compressed store (path or Dataset opened from it); ``path`` may not lie inside it.
    overwrite : bool
        Replace an existing file of the same type.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ValueError
        If ``path`` does not end in ``.npy`` or ``.png``.
    OutputError, FileExistsError, NotADirectoryError
        As :func:`btfdist.btf.output.check_output`.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _MAGIC:
        raise ValueError(f"output must end in .npy or .png, got {path.name}")
    return check_output(path, inputs, overwrite=overwrite, kind="file", magic=_MAGIC[suffix])


def write_decoded(decoded: xr.DataArray, path, *, exposure: float | None = None, overwrite: bool = False,
                  inputs=()) -> Path:
    """Write a decoded selection: ``.npy`` (the array as is) or ``.png`` (one view/light pair, RGB channels,
    tone-mapped to sRGB), atomically (see :mod:`btfdist.btf.output`).

    Parameters
    ----------
    decoded : xarray.DataArray
        What :func:`decode` returned; the compressed store it came from counts as an input.
    path : str or path-like
        ``.npy`` or ``.png`` file.
    exposure : float, optional
        PNG only: linear scale before sRGB encoding (default from the data).
    overwrite : bool
        Replace an existing file of the same type (never a folder).
    inputs : iterable, optional
        Further inputs ``path`` may not be or lie inside.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ValueError
        A wrong suffix, or a PNG of more than one view/light pair.
    OutputError, FileExistsError
        As :func:`check_decoded_output`.
    """
    inputs = [decoded, *inputs]
    path = check_decoded_output(path, inputs, overwrite=overwrite)
    suffix = path.suffix.lower()
    with AtomicOutput(path, inputs, overwrite=overwrite, kind="file", magic=_MAGIC[suffix]) as tmp:
        if suffix == ".npy":
            np.save(tmp, decoded.values)
        else:
            if decoded.sizes["view"] != 1 or decoded.sizes["light"] != 1 or decoded.sizes["channel"] not in (1, 3):
                raise ValueError("a PNG holds one view/light pair with 1 or 3 channels; select one --view and "
                                 "one --light, or write .npy")
            iio.imwrite(tmp, png_pixels(decoded, exposure), extension=".png")
    return path


def png_pixels(decoded: xr.DataArray, exposure: float | None = None) -> np.ndarray:
    """The 8-bit pixels :func:`write_decoded` puts in a PNG: one view/light pair tone-mapped to sRGB.

    Parameters
    ----------
    decoded : xarray.DataArray
        A :func:`decode` result of one view and one light, 1 or 3 channels.
    exposure : float, optional
        Linear scale before sRGB encoding (default from the data, :func:`btfdist.btf.show.tone_map`).

    Returns
    -------
    numpy.ndarray of uint8, shape (ny, nx, 3) or (ny, nx)
        ``round(255 * srgb(exposure * value))``.
    """
    from .show import tone_map

    image = np.moveaxis(decoded.values[0, 0], 0, -1)
    encoded, _ = tone_map(image, exposure)
    pixels = np.round(255.0 * encoded).astype(np.uint8)
    return pixels[..., 0] if pixels.shape[-1] == 1 else pixels
