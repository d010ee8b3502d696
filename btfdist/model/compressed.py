"""The compressed BTF: its data model, validation, building, opening and writing.

A compressed BTF is an xarray Dataset on Zarr v3. Every kind holds ``mean[view, light, channel]`` and the
raw store's coordinates; what else it holds depends on its kind, named by the root attribute
:data:`KIND_ATTR`:

``"pca"`` (the default, and every store written before the attribute existed)
    one factorization of the whole matrix, ``btf ~ mean + sum_c U[..., c] * S[c] * V[y, x, c]``, with
    ``U[view, light, channel, component]`` (orthonormal columns once reshaped to m x k), ``S[component]``
    (descending) and ``V[y, x, component]`` (orthonormal columns once reshaped to n x k).

Other kinds (per-cluster bases, per-channel ranks after a colour transform) register a
:class:`CompressedKind` in :data:`KINDS` with their variables and checks; :func:`validate_compressed` then
checks them by the same rules and every reader (evaluate, decode, DFMF) asks :func:`kind_of` which one it
holds.

Everything that reads or writes a compressed store goes through this module: :func:`open_compressed`,
:func:`validate_compressed`, :func:`build_compressed`, :func:`write_compressed` and, after a distributed
write, :func:`check_written_v`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import xarray as xr

from ..errors import BTFFormatError
from .layout import DIRECTION_COORDS, ROW_DIMS

__all__ = [
    "KINDS", "KIND_ATTR", "KIND_PCA", "CompressedKind", "build_compressed", "factors", "kind_of", "register_kind", "validate_compressed",
]

#: Root attribute naming the kind of a compressed store; absent means ``"pca"``.
KIND_ATTR = "compressed_kind"
#: The kind :func:`btfdist.compress` writes.
KIND_PCA = "pca"
#: The coordinates a compressed store carries over from its raw store (where the raw store has them).
RAW_COORDS = (*DIRECTION_COORDS, "channel", "y", "x")
_WHAT = "is it a `btfdist compress` output?"


# --------------------------------------------------------------------------------------------------------
# kinds


@dataclass(frozen=True)
class CompressedKind:
    """What one kind of compressed BTF holds.

    Parameters
    ----------
    name : str
        The value of :data:`KIND_ATTR` that marks it.
    variables : dict of str to tuple of str
        Each required data variable and its dims. A dim of the raw BTF (view, light, channel, y, x) must
        have the raw size wherever it appears (other dims, such as component or cluster, agree between
        variables by xarray's own rule).
    check : callable, optional
        ``check(ds)``: further checks of this kind (raise :class:`~btfdist.errors.BTFFormatError`).
    description : str
        One line for messages and the README.
    decode : callable, optional
        ``decode(ds, view=, light=, channel=, y=, x=) -> xarray.DataArray``: the kind's reconstruction on
        the selected indices (:func:`btfdist.model.decode.decode` dispatches to it).
    sampler : callable, optional
        ``sampler(ds) -> btfdist.model.sampling.Sampler``: interpolated decoding at texture points and
        directions (:func:`btfdist.model.sampling.sampler_for` dispatches to it).
    derive : object, optional
        The kind's compressed-domain operations (:class:`btfdist.model.derive.Derivations`: texel maps and
        rank prefixes that return a store of the same kind).
    """

    name: str
    variables: dict = field(default_factory=dict)
    check: Callable | None = None
    description: str = ""
    decode: Callable | None = None
    sampler: Callable | None = None
    derive: object | None = None


#: The known kinds, by name. Add one with :func:`register_kind`.
KINDS: dict[str, CompressedKind] = {}


def register_kind(kind: CompressedKind) -> CompressedKind:
    """Make ``kind`` known to :func:`validate_compressed` and :func:`kind_of`.

    Parameters
    ----------
    kind : CompressedKind

    Returns
    -------
    CompressedKind
        ``kind`` (so a module can keep it: ``LOCALPCA = register_kind(CompressedKind(...))``).

    Raises
    ------
    ValueError
        If another kind of that name is registered.
    """
    if kind.name in KINDS and KINDS[kind.name] != kind:
        raise ValueError(f"a compressed kind named {kind.name!r} is registered already")
    KINDS[kind.name] = kind
    return kind


def kind_of(ds: xr.Dataset) -> str:
    """The kind of the compressed BTF ``ds`` (its :data:`KIND_ATTR`, ``"pca"`` if absent).

    Parameters
    ----------
    ds : xarray.Dataset

    Returns
    -------
    str

    Raises
    ------
    BTFFormatError
        If the attribute names no known kind.

    Examples
    --------
    >>> kind_of(xr.Dataset())
    'pca'
    """
    name = ds.attrs.get(KIND_ATTR, KIND_PCA)
    if name not in KINDS:
        raise BTFFormatError(f"compressed BTF of unknown kind {name!r} (attrs[{KIND_ATTR!r}]); this btfdist "
                             f"reads {sorted(KINDS)}")
    return name


# --------------------------------------------------------------------------------------------------------
# validation


def validate_compressed(ds: xr.Dataset, raw_shape: tuple | None = None, *, kinds=None) -> str:
    """Check that ``ds`` is a compressed BTF (of one of ``kinds``) and, given ``raw_shape``, that it fits it.

    Parameters
    ----------
    ds : xarray.Dataset
        The compressed BTF (NumPy- or dask-backed; nothing is computed).
    raw_shape : tuple of 5 int, optional
        ``(n_view, n_light, n_channel, ny, nx)`` of the raw BTF it must match (evaluate); None: the sizes
        must only agree between its variables.
    kinds : iterable of str, optional
        The kinds the caller can handle (default: every registered kind).

    Returns
    -------
    str
        Its kind.

    Raises
    ------
    BTFFormatError
        Naming the missing variable, the dims or the shape that does not match.

    Examples
    --------
    >>> ds = xr.Dataset({"U": (("view", "light", "channel", "component"), np.zeros((2, 3, 1, 2))),
    ...                  "S": (("component",), np.ones(2)), "V": (("y", "x", "component"), np.zeros((4, 4, 2))),
    ...                  "mean": (("view", "light", "channel"), np.zeros((2, 3, 1)))})
    >>> validate_compressed(ds, (2, 3, 1, 4, 4))
    'pca'
    >>> validate_compressed(ds, (2, 3, 1, 4, 5))
    Traceback (most recent call last):
    ...
    btfdist.errors.BTFFormatError: compressed V has shape (4, 4, 2), which does not match the raw BTF (2, 3, 1, 4, 5)
    """
    if not isinstance(ds, xr.Dataset):
        raise TypeError(f"a compressed BTF is an xarray Dataset, got {type(ds).__name__}")
    name = kind_of(ds)
    if kinds is not None and name not in kinds:
        raise BTFFormatError(f"compressed BTF of kind {name!r}; this operation handles {sorted(kinds)}")
    kind = KINDS[name]
    raw_sizes = {} if raw_shape is None else dict(zip(("view", "light", "channel", "y", "x"), map(int, raw_shape)))
    for var, dims in kind.variables.items():
        if var not in ds.variables:
            raise BTFFormatError(f"compressed BTF has no {var}; {_WHAT}")
        got = ds[var]
        if set(got.dims) != set(dims) or len(got.dims) != len(dims):
            raise BTFFormatError(f"compressed {var} has dims {got.dims}, expected {dims}; {_WHAT}")
        for dim in dims:
            size = int(got.sizes[dim])
            if dim in raw_sizes and size != raw_sizes[dim]:
                raise BTFFormatError(f"compressed {var} has shape {tuple(got.shape)}, which does not match the "
                                     f"raw BTF {tuple(raw_shape)}")
    if kind.check is not None:
        kind.check(ds)
    return name


def _row_major(ds: xr.Dataset, var: str) -> xr.DataArray:
    """``ds[var]`` with its dims in the kind's order (a store may hold them in another order)."""
    return ds[var].transpose(*KINDS[kind_of(ds)].variables[var])


def factors(ds: xr.Dataset, dtype=np.float64):
    """The factors of a ``"pca"`` compressed BTF as NumPy arrays, in the kind's dim order.

    Reads everything (the factors are small next to the raw BTF).

    Parameters
    ----------
    ds : xarray.Dataset
        A ``"pca"`` compressed BTF (its variables may be stored in another dim order).
    dtype : numpy dtype, default float64

    Returns
    -------
    U : numpy.ndarray of shape (n_view, n_light, n_channel, k)
    S : numpy.ndarray of shape (k,)
    V : numpy.ndarray of shape (ny, nx, k)
    mean : numpy.ndarray of shape (n_view, n_light, n_channel)
    """
    validate_compressed(ds, kinds=(KIND_PCA,))
    return tuple(np.asarray(_row_major(ds, v).values, dtype=dtype) for v in ("U", "S", "V", "mean"))


# --------------------------------------------------------------------------------------------------------
# building, opening, writing


def build_compressed(raw: xr.Dataset, U, S, V, mean, dtype, attrs: dict) -> xr.Dataset:
    """The ``"pca"`` compressed BTF Dataset of a raw BTF's factors.

    Parameters
    ----------
    raw : xarray.Dataset
        The raw BTF; its coordinates (:data:`RAW_COORDS`) are carried over.
    U : array of shape (m, k) or (n_view, n_light, n_channel, k)
        Left singular vectors, rows in (view, light, channel) C order.
    S : array of shape (k,)
    V : array of shape (ny, nx, k), NumPy or dask
        Right singular vectors per texel (a dask array stays lazy).
    mean : array of shape (m,) or (n_view, n_light, n_channel)
    dtype : numpy dtype
        Stored dtype of every variable.
    attrs : dict
        The store's attributes (parameters, versions, timings, error report).

    Returns
    -------
    xarray.Dataset
        ``U``, ``S``, ``V``, ``mean``, the raw coordinates and ``component``.
    """
    row_shape = tuple(raw["btf"].shape[:3])
    S = np.asarray(S, dtype=dtype)
    k = S.shape[0]
    coords = {name: raw[name] for name in RAW_COORDS if name in raw.coords}
    return xr.Dataset(
        {
            "U": (ROW_DIMS + ("component",), np.asarray(U, dtype=dtype).reshape(*row_shape, k)),
            "S": (("component",), S),
            "V": (("y", "x", "component"), V.astype(dtype)),
            "mean": (ROW_DIMS, np.asarray(mean, dtype=dtype).reshape(row_shape)),
        },
        coords={**coords, "component": np.arange(k)},
        attrs=attrs,
    )


# --------------------------------------------------------------------------------------------------------
# checking a distributed write

