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

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import xarray as xr

from .layout import BTFFormatError, DIRECTION_COORDS, ROW_DIMS, absolute, is_zarr_store
from .output import write_store

__all__ = [
    "KINDS", "KIND_ATTR", "KIND_PCA", "CompressedKind", "WrittenDataError", "build_compressed", "check_written_v", "factors", "kind_of",
    "open_compressed", "register_kind", "v_norm_tolerance", "validate_compressed", "write_compressed",
]

#: Root attribute naming the kind of a compressed store; absent means ``"pca"``.
KIND_ATTR = "compressed_kind"
#: The kind :func:`btfdist.compress` writes.
KIND_PCA = "pca"
#: The coordinates a compressed store carries over from its raw store (where the raw store has them).
RAW_COORDS = (*DIRECTION_COORDS, "channel", "y", "x")
_WHAT = "is it a `btfdist compress` output?"


class WrittenDataError(OSError):
    """What a store holds after writing is not what the run computed (typically: the workers wrote to a
    file system this process does not see)."""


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
        ``check(ds)``: further checks of this kind (raise :class:`~btfdist.btf.layout.BTFFormatError`).
    description : str
        One line for messages and the README.
    """

    name: str
    variables: dict = field(default_factory=dict)
    check: Callable | None = None
    description: str = ""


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


register_kind(CompressedKind(
    KIND_PCA,
    variables={"U": ROW_DIMS + ("component",), "S": ("component",), "V": ("y", "x", "component"),
               "mean": ROW_DIMS},
    description="one factorization of the whole matrix: btf = mean + sum_c U[..., c] * S[c] * V[y, x, c]",
))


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
    btfdist.btf.layout.BTFFormatError: compressed V has shape (4, 4, 2), which does not match the raw BTF (2, 3, 1, 4, 5)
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


def open_compressed(path) -> xr.Dataset:
    """Open a compressed BTF store lazily (read-only) and validate it.

    Parameters
    ----------
    path : str or path-like
        A store written by ``btfdist compress``, ``btfdist import-dfmf`` or :func:`write_compressed`. Made
        absolute first, so workers in another working directory read the same store.

    Returns
    -------
    xarray.Dataset
        Dask-backed; ``encoding["source"]`` is the store, so writers refuse to write over it.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    BTFFormatError
        If it is not a Zarr store, or not a compressed BTF (:func:`validate_compressed`).
    """
    path = absolute(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    if not is_zarr_store(path):
        raise BTFFormatError(f"{path} is not a Zarr store; expected a `btfdist compress` output")
    ds = xr.open_zarr(path, consolidated=False)
    try:
        validate_compressed(ds)
    except BTFFormatError as err:
        raise BTFFormatError(f"{path}: {err}") from None
    return ds


def write_compressed(ds: xr.Dataset, out, *, overwrite: bool = False, before_commit=None, inputs=()) -> Path:
    """Write a compressed BTF Dataset to a Zarr store, atomically (:func:`btfdist.btf.output.write_store`).

    Parameters
    ----------
    ds : xarray.Dataset
        The compressed BTF; the store or file it was read from (``ds.encoding["source"]``) counts as an input.
    out : str or path-like
        The store to write; its root attributes get ``btfdist_written``.
    overwrite : bool, default False
        Replace an existing store that btfdist wrote (and nothing else).
    before_commit : callable, optional
        Called with the temporary store's path once it is written, before it is renamed onto ``out``.
    inputs : iterable, optional
        Further inputs that ``out`` may not be, contain or lie inside.

    Returns
    -------
    pathlib.Path
        ``out``.

    Raises
    ------
    BTFFormatError
        If ``ds`` is not a compressed BTF (nothing is written).
    OutputError, FileExistsError, NotADirectoryError
        As :func:`btfdist.btf.output.check_output`.
    """
    validate_compressed(ds)
    return write_store(ds, out, inputs=[ds, *inputs], overwrite=overwrite, before_commit=before_commit)


# --------------------------------------------------------------------------------------------------------
# checking a distributed write


def v_norm_tolerance(S, dtype) -> np.ndarray:
    """Per component, how far the squared column norm of a written V may be from 1 (S > 0) by rounding.

    V's column j is ``W z_j / s_j`` computed in ``dtype`` from the stored projections W (k columns). Rounding
    ``z_j / s_j`` to ``dtype`` and the k-term products err by at most ``(k + 1) u ||W||_F / s_j`` in norm
    (u = eps / 2; ``||W||_F^2 = sum(S**2)`` up to the zeroed rank-level values), so the squared norm by
    ``(k + 1) eps ||W||_F / s_j``; the bound is twice that, which covers the second-order terms and the
    float64 errors of the small SVD (about eps64 ||W|| / s_j). Components near the rank tolerance get a
    bound above 1: their V column is not determined by the data.

    Parameters
    ----------
    S : array of shape (k,)
        The singular values pass 2 computed (0 where at rank level).
    dtype : numpy dtype
        The compute dtype of the products that made V.

    Returns
    -------
    numpy.ndarray of shape (k,)
        The bound per component (0 where S = 0: that column must be exactly zero).

    Examples
    --------
    In units of eps: ``2 (k + 1) ||S|| / s_j`` with k = 3 and ``||S|| = sqrt(5)``.

    >>> v_norm_tolerance([2.0, 1.0, 0.0], np.float32) / np.finfo(np.float32).eps
    array([ 8.94427191, 17.88854382,  0.        ])
    """
    S = np.asarray(S, dtype=np.float64)
    k = S.shape[0]
    eps = float(np.finfo(np.dtype(dtype)).eps)
    w_norm = math.sqrt(float(np.sum(S**2)))
    with np.errstate(divide="ignore"):
        return np.where(S > 0, 2 * (k + 1) * eps * w_norm / np.where(S > 0, S, 1.0), 0.0)


def check_written_v(path, S, dtype) -> None:
    """Read V back from the store at ``path`` (in this process) and check it is what pass 2 computed.

    Pass 2 measured the error report from the projections W; V is ``W Z / S`` written by the workers. A V
    written where this process cannot read it (a worker-local directory, a relative path resolved in a
    worker's working directory) reads back as fill values, so: every column with S > 0 must have unit norm
    to rounding (:func:`v_norm_tolerance`), every column with S = 0 must be zero, so ``||V||_F^2`` is the
    count of S > 0.

    Parameters
    ----------
    path : str or path-like
        The (temporary) compressed store.
    S : array of shape (k,)
        The singular values pass 2 computed.
    dtype : numpy dtype
        The compute dtype of the products that made V.

    Raises
    ------
    WrittenDataError
        Naming the first component whose norm does not match, and ``||V||_F^2`` read and expected.
    """
    import dask.array as da

    path = Path(path)
    V = da.from_zarr(str(path / "V"))
    sq = np.asarray((V.astype(np.float64) ** 2).sum(axis=(0, 1)).compute(scheduler="threads"))
    S = np.asarray(S, dtype=np.float64)
    expected = (S > 0).astype(np.float64)
    bound = v_norm_tolerance(S, dtype)
    ok = np.abs(sq - expected) <= bound   # NaN (fill values) is never ok
    if ok.all():
        return
    j = int(np.argmin(ok))
    raise WrittenDataError(
        f"V as read back from {path} does not match pass 2: component {j} has squared norm {sq[j]:.6g}, expected "
        f"{expected[j]:g} (to {bound[j]:.1g}); ||V||_F^2 = {np.nansum(sq):.6g}, expected {expected.sum():g}. The "
        f"workers may not write where this process reads: write the output to a file system that every worker "
        f"and this process share (with an absolute path); nothing was committed"
    )


# The other kinds register themselves when imported; import them here so that every reader knows them.
from . import percolor as _percolor  # noqa: E402,F401  (the per-channel kind)
from . import localpca as _localpca  # noqa: E402,F401  (the LocalPCA kind)
