"""Decoded parts of a compressed BTF written as files: a PNG of one view / light pair (tone-mapped sRGB) or
the values as ``.npy``, atomically (:func:`write_decoded`)."""

from __future__ import annotations
from pathlib import Path
import numpy as np
import xarray as xr
import imageio.v3 as iio
from ..io.output import AtomicOutput, check_output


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
        As :func:`btfdist.io.output.check_output`.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _MAGIC:
        raise ValueError(f"output must end in .npy or .png, got {path.name}")
    return check_output(path, inputs, overwrite=overwrite, kind="file", magic=_MAGIC[suffix])


def write_decoded(decoded: xr.DataArray, path, *, exposure: float | None = None, overwrite: bool = False,
                  inputs=()) -> Path:
    """Write a decoded selection: ``.npy`` (the array as is) or ``.png`` (one view/light pair, RGB channels,
    tone-mapped to sRGB), atomically (see :mod:`btfdist.io.output`).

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
        Linear scale before sRGB encoding (default from the data, :func:`btfdist.viz.show.tone_map`).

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
