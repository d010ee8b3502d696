"""Compressed-domain operations: smaller compressed stores of the same kind, made from the factors alone.

- :func:`crop`: a rectangle of texels;
- :func:`tile`: a window of the periodically continued texture (it may cross the edges, and be larger than
  the texture: a repetition);
- :func:`mip`: a mip level, each texel the box filter (mean) of ``2**level x 2**level`` texels, for rendering
  at a distance;
- :func:`prefix`: the first k components.

Each commutes with decoding: the crop, the tile and the mip level decode at their texel centres to exactly
(to rounding) what the source decodes to at the corresponding texel centres, or to the mean of its ``4**level``
texels; a prefix decodes to the source's rank-k reconstruction. None of them reads the raw BTF.

For the ``"pca"`` kind a texel map turns V into ``V' = A V`` (A selects or averages texels), which is no longer
orthonormal, so the factors are re-orthonormalized exactly: ``V' = Q R`` (QR), ``(U S) R^T = U'' S'' W^T``
(SVD), giving ``U'' S'' (Q W)^T = (U S) V'^T``, float64, with components of zero weight dropped (a crop of
fewer texels than components keeps at most as many components as texels). The mean is kept. A LocalPCA
store keeps its cluster bases and maps the weights and labels (clusters no texel uses any more are dropped);
its mip level exists only where every box lies in one cluster. A per-channel store maps each channel.

The kind's operations are registered with it (:attr:`btfdist.model.compressed.CompressedKind.derive`);
write a result with :func:`btfdist.io.compressed.write_compressed`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import xarray as xr

from ..errors import BTFFormatError
from .compressed import KINDS, validate_compressed
from .texels import TexelRows

__all__ = ["Derivations", "TexelMap", "crop", "mip", "mip_levels", "prefix", "tile"]


@dataclass(frozen=True)
class TexelMap:
    """Each new texel as a weighted sum of old texels.

    Parameters
    ----------
    source : numpy.ndarray of int64, shape (ny', nx', q)
        Flat old texel indices ``y * nx + x`` of each new texel.
    weights : numpy.ndarray of float64, shape (ny', nx', q)
        Their weights (1 for a crop or a tile, ``1 / q`` for a mip level).
    y, x : numpy.ndarray
        The new texels' ``y`` and ``x`` coordinates.
    record : dict
        What was done, for the store's attrs (``derived``).
    """

    source: np.ndarray
    weights: np.ndarray
    y: np.ndarray
    x: np.ndarray
    record: dict

    @property
    def shape(self) -> tuple[int, int]:
        """(ny', nx')."""
        return int(self.source.shape[0]), int(self.source.shape[1])

    def apply(self, data, dtype=np.float64) -> np.ndarray:
        """The mapped per-texel array ``A'[y', x', ...] = sum_q w_q A[source_q, ...]``.

        Reads only the chunks of ``data`` that hold source texels.

        Parameters
        ----------
        data : array of shape (ny, nx, ...)
            NumPy or dask.
        dtype : numpy dtype

        Returns
        -------
        numpy.ndarray of shape (ny', nx', ...)
        """
        rows = TexelRows(data, np, dtype).take(self.source.reshape(-1))       # (n' q, ...)
        q = self.source.shape[2]
        rows = rows.reshape((-1, q) + rows.shape[1:])
        w = self.weights.reshape(-1, q).reshape((-1, q) + (1,) * (rows.ndim - 2))
        return (rows * w).sum(axis=1).reshape(self.shape + rows.shape[2:])


@dataclass(frozen=True)
class Derivations:
    """A compressed kind's compressed-domain operations.

    Parameters
    ----------
    remap : callable
        ``remap(ds, texel_map: TexelMap) -> xarray.Dataset`` of the same kind.
    prefix : callable
        ``prefix(ds, k) -> xarray.Dataset`` of the same kind, with the first k components.
    """

    remap: Callable
    prefix: Callable


def _kind(ds: xr.Dataset):
    kind = KINDS[validate_compressed(ds)]
    if kind.derive is None:
        raise BTFFormatError(f"the compressed kind {kind.name!r} has no compressed-domain operations")
    return kind


def texel_shape(ds: xr.Dataset) -> tuple[int, int]:
    """(ny, nx) of a compressed BTF of any kind.

    Parameters
    ----------
    ds : xarray.Dataset

    Returns
    -------
    (int, int)
    """
    for name in ("V", "weights", "cluster"):
        if name in ds.variables:
            return int(ds[name].sizes["y"]), int(ds[name].sizes["x"])
    names = ds.attrs.get("color_channels") or []
    if names:
        v = ds[f"V_{names[0]}"]
        return int(v.sizes["y"]), int(v.sizes["x"])
    raise BTFFormatError("compressed BTF has no per-texel variable (V, weights)")


def _coord(ds, name, size):
    return np.asarray(ds[name].values) if name in ds.coords else np.arange(size)


def _derived(ds: xr.Dataset, record: dict) -> dict:
    attrs = dict(ds.attrs)
    attrs["derived"] = [*attrs.get("derived", []), record]
    return attrs


def crop(ds: xr.Dataset, y=None, x=None) -> xr.Dataset:
    """The texels ``y`` x ``x`` of a compressed BTF, as a compressed BTF of the same kind.

    Parameters
    ----------
    ds : xarray.Dataset
        A compressed BTF of any kind.
    y, x : slice, optional
        Non-empty ranges inside the texture (step 1); None: the whole axis.

    Returns
    -------
    xarray.Dataset
        The crop; its ``y`` and ``x`` coordinates keep the source's positions; attrs ``derived`` records it.

    Raises
    ------
    IndexError
        A range outside the texture or empty.
    """
    from .crop import _check_slice

    ny, nx = texel_shape(ds)
    ys = _check_slice(slice(None) if y is None else y, ny, "texel rows")
    xs = _check_slice(slice(None) if x is None else x, nx, "texel columns")
    yy, xx = np.meshgrid(np.arange(ys.start, ys.stop), np.arange(xs.start, xs.stop), indexing="ij")
    tmap = TexelMap((yy * nx + xx)[..., None], np.ones(yy.shape + (1,)), _coord(ds, "y", ny)[ys],
                    _coord(ds, "x", nx)[xs], {"op": "crop", "y": [ys.start, ys.stop], "x": [xs.start, xs.stop]})
    return _kind(ds).derive.remap(ds, tmap)


def tile(ds: xr.Dataset, shape, origin=(0, 0)) -> xr.Dataset:
    """A window of the tiled texture: texel ``(i, j)`` is the source's ``((y0 + i) % ny, (x0 + j) % nx)``.

    Parameters
    ----------
    ds : xarray.Dataset
        A compressed BTF of any kind.
    shape : (int, int)
        The window's texels (ny', nx'), positive; larger than the texture repeats it.
    origin : (int, int)
        Its first texel (y0, x0) in the source (any integers: they wrap).

    Returns
    -------
    xarray.Dataset
        Of the same kind; ``y`` and ``x`` coordinates count from 0; attrs ``derived`` records it.

    Raises
    ------
    ValueError
        A shape that is not two positive integers.
    """
    ny, nx = texel_shape(ds)
    h, w = (int(s) for s in shape)
    if h < 1 or w < 1:
        raise ValueError(f"tile shape must be two positive integers, got {tuple(shape)}")
    y0, x0 = (int(o) for o in origin)
    yy, xx = np.meshgrid((y0 + np.arange(h)) % ny, (x0 + np.arange(w)) % nx, indexing="ij")
    tmap = TexelMap((yy * nx + xx)[..., None], np.ones(yy.shape + (1,)), np.arange(h), np.arange(w),
                    {"op": "tile", "shape": [h, w], "origin": [y0, x0]})
    return _kind(ds).derive.remap(ds, tmap)


def mip(ds: xr.Dataset, level: int = 1) -> xr.Dataset:
    """Mip level ``level``: each texel the mean of a ``2**level x 2**level`` box of the source's texels.

    Parameters
    ----------
    ds : xarray.Dataset
        A compressed BTF of any kind.
    level : int, default 1
        0 returns ``ds`` itself.

    Returns
    -------
    xarray.Dataset
        Of the same kind, ``ny / 2**level`` x ``nx / 2**level`` texels; attrs ``derived`` records it.

    Raises
    ------
    ValueError
        A negative level, or a texture whose sides 2**level does not divide.
    BTFFormatError
        A LocalPCA store whose boxes mix clusters (their mean is not a LocalPCA texel).
    """
    level = int(level)
    if level < 0:
        raise ValueError(f"mip level must be >= 0, got {level}")
    if level == 0:
        return ds
    ny, nx = texel_shape(ds)
    f = 2 ** level
    if ny % f or nx % f:
        raise ValueError(f"mip level {level} boxes {f} x {f} texels, which does not divide the texture's {ny} x {nx}")
    by, bx = np.meshgrid(np.arange(ny // f), np.arange(nx // f), indexing="ij")
    dy, dx = np.meshgrid(np.arange(f), np.arange(f), indexing="ij")
    src = ((by[..., None] * f + dy.ravel()) * nx + bx[..., None] * f + dx.ravel())
    tmap = TexelMap(src, np.full(src.shape, 1.0 / (f * f)), np.arange(ny // f), np.arange(nx // f),
                    {"op": "mip", "level": level})
    return _kind(ds).derive.remap(ds, tmap)


def mip_levels(ds: xr.Dataset, levels: int | None = None) -> list[xr.Dataset]:
    """The mip chain ``[ds, mip(ds, 1), ..., mip(ds, levels)]``.

    Parameters
    ----------
    ds : xarray.Dataset
        A compressed BTF of any kind.
    levels : int, optional
        Deepest level; default as deep as 2 divides both sides.

    Returns
    -------
    list of xarray.Dataset
    """
    ny, nx = texel_shape(ds)
    if levels is None:
        levels = 0
        while ny % 2 ** (levels + 1) == 0 and nx % 2 ** (levels + 1) == 0:
            levels += 1
    return [ds] + [mip(ds, level) for level in range(1, int(levels) + 1)]


def prefix(ds: xr.Dataset, k) -> xr.Dataset:
    """The first ``k`` components of a compressed BTF (its rank-k model), of the same kind.

    Parameters
    ----------
    ds : xarray.Dataset
        A compressed BTF of any kind.
    k : int or dict of str to int
        Components to keep (per colour channel for a per-channel store: an int keeps ``min(k, k_c)`` of
        each).

    Returns
    -------
    xarray.Dataset

    Raises
    ------
    ValueError
        ``k`` below 1 or above the store's components.
    """
    return _kind(ds).derive.prefix(ds, k)


# --------------------------------------------------------------------------------------------------------
# the factor algebra shared by the "pca" and per-channel kinds


def refactor(us: np.ndarray, V_new: np.ndarray):
    """Orthonormal factors of ``us @ V_new^T`` (``us`` = U S, m x k; ``V_new``, n' x k), exactly.

    Parameters
    ----------
    us : numpy.ndarray of shape (m, k)
    V_new : numpy.ndarray of shape (n', k)

    Returns
    -------
    U : numpy.ndarray of shape (m, r)
        Orthonormal columns.
    S : numpy.ndarray of shape (r,)
        Descending, positive.
    V : numpy.ndarray of shape (n', r)
        Orthonormal columns; ``U diag(S) V^T = us V_new^T`` to rounding, r <= min(m, n', k) (components of
        zero weight dropped).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> us, Vn = rng.standard_normal((6, 3)), rng.standard_normal((2, 3))
    >>> U, S, V = refactor(us, Vn)
    >>> S.shape, bool(np.allclose(U * S @ V.T, us @ Vn.T))
    ((2,), True)
    """
    Q, R = np.linalg.qr(V_new)
    Uh, S, Wt = np.linalg.svd(us @ R.T, full_matrices=False)
    keep = S > S[0] * max(us.shape[0], V_new.shape[0]) * np.finfo(np.float64).eps if S.size and S[0] > 0 else S > 0
    return Uh[:, keep], S[keep], Q @ Wt[keep].T


def _check_k(k, available: int, what: str = "components") -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise TypeError(f"k must be an integer, got {k!r}")
    if not 1 <= int(k) <= available:
        raise ValueError(f"k must be in [1, {available}] (the store's {what}), got {k}")
    return int(k)
