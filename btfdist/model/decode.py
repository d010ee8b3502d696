"""Decoding only what is asked for: a sub-block of ``btf[view, light, channel, y, x]`` from a compressed BTF."""

from __future__ import annotations


import numpy as np
import xarray as xr


from ..errors import BTFFormatError
from .compressed import KINDS, validate_compressed
from .directions import to_vectors

SELECTABLE = ("view", "light", "channel", "y", "x")


def indices(selector, size: int, dim: str) -> np.ndarray:
    """Indices along ``dim`` for a selector.

    Parameters
    ----------
    selector : None, int, slice or sequence of int
        None selects all of the axis.
    size : int
        The axis's size.
    dim : str
        Its name, for messages.

    Returns
    -------
    numpy.ndarray of int

    Raises
    ------
    IndexError
        An index or range outside ``[0, size)``, or a range that selects nothing.
    TypeError
        Indices that are not integers.
    """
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


def selection(sizes: dict, view=None, light=None, channel=None, y=None, x=None) -> dict:
    """The index arrays of a decode's selectors, checked against the sizes of the five dims.

    Parameters
    ----------
    sizes : dict of str to int
        The size of each of :data:`SELECTABLE`.
    view, light, channel, y, x : None, int, slice or sequence of int
        As in :func:`decode`.

    Returns
    -------
    dict of str to numpy.ndarray
    """
    return {d: indices(s, sizes[d], d) for d, s in zip(SELECTABLE, (view, light, channel, y, x))}


def decoded_array(values, compressed: xr.Dataset, sel: dict) -> xr.DataArray:
    """The decoded values ``btf[view, light, channel, y, x]`` with the compressed BTF's coordinates of the
    selection, as float32, and the store it came from in ``encoding["source"]``.

    Parameters
    ----------
    values : numpy.ndarray of shape (n_view, n_light, n_channel, ny, nx)
    compressed : xarray.Dataset
    sel : dict
        :func:`selection`'s index arrays.

    Returns
    -------
    xarray.DataArray
    """
    coords = {d: compressed[d].values[sel[d]] for d in SELECTABLE if d in compressed.coords}
    for name, dim in (("view_theta", "view"), ("view_phi", "view"), ("light_theta", "light"),
                      ("light_phi", "light")):
        if name in compressed.coords:
            coords[name] = (dim, compressed[name].values[sel[dim]])
    decoded = xr.DataArray(np.asarray(values, dtype=np.float32), dims=SELECTABLE, coords=coords, name="btf")
    if "source" in compressed.encoding:  # so that write_decoded knows the store it came from
        decoded.encoding["source"] = compressed.encoding["source"]
    return decoded


def decode(compressed: xr.Dataset, *, view=None, light=None, channel=None, y=None, x=None) -> xr.DataArray:
    """Reconstruct ``btf`` on the selected indices only, for every compressed kind.

    Parameters
    ----------
    compressed : xarray.Dataset
        A compressed BTF of any registered kind (:data:`btfdist.model.compressed.KINDS`), e.g.
        ``xarray.open_zarr("out.zarr")``; its texel-side variables are read only where selected.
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
        If ``compressed`` is not a compressed BTF (:func:`btfdist.model.compressed.validate_compressed`).
    """
    kind = KINDS[validate_compressed(compressed)]
    if kind.decode is None:
        raise BTFFormatError(f"btfdist cannot decode the compressed kind {kind.name!r}")
    return kind.decode(compressed, view=view, light=light, channel=channel, y=y, x=x)
