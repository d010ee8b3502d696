"""The "pca" compressed kind: one factorization of the whole matrix, ``btf = mean + U diag(S) V^T``."""

from __future__ import annotations

import numpy as np
import xarray as xr

from .compressed import KIND_PCA, RAW_COORDS, CompressedKind, register_kind
from .derive import Derivations, TexelMap, _check_k, _derived, refactor
from .decode import decoded_array, selection
from .layout import ROW_DIMS
from .sampling import PCASampler

VARIABLES = {"U": ROW_DIMS + ("component",), "S": ("component",), "V": ("y", "x", "component"), "mean": ROW_DIMS}


def decode_pca(compressed: xr.Dataset, *, view=None, light=None, channel=None, y=None, x=None) -> xr.DataArray:
    """Reconstruct ``btf = mean + sum_c U S V`` on the selected indices only; V is read only where selected.

    Parameters
    ----------
    compressed : xarray.Dataset
        A compressed BTF of the "pca" kind.
    view, light, channel, y, x : None, int, slice or sequence of int
        As in :func:`btfdist.model.decode.decode`.

    Returns
    -------
    xarray.DataArray
        ``btf[view, light, channel, y, x]``, float32.
    """
    sizes = {d: compressed["U"].sizes[d] for d in ("view", "light", "channel")}
    sizes.update({d: compressed["V"].sizes[d] for d in ("y", "x")})
    sel = selection(sizes, view, light, channel, y, x)
    U = compressed["U"].isel(view=sel["view"], light=sel["light"], channel=sel["channel"]).values
    mean = compressed["mean"].isel(view=sel["view"], light=sel["light"], channel=sel["channel"]).values
    S = compressed["S"].values
    V = compressed["V"].isel(y=sel["y"], x=sel["x"]).values
    values = mean[..., None, None] + np.einsum("vlck,yxk->vlcyx", U * S, V, optimize=True)
    return decoded_array(values, compressed, sel)


def remap_pca(ds: xr.Dataset, tmap: TexelMap) -> xr.Dataset:
    """The "pca" store of the mapped texels (:mod:`btfdist.model.derive`): V' = A V, refactored orthonormally.

    Parameters
    ----------
    ds : xarray.Dataset
        A "pca" compressed BTF.
    tmap : btfdist.model.derive.TexelMap

    Returns
    -------
    xarray.Dataset
    """
    U = ds["U"].transpose(*VARIABLES["U"])
    row_shape, k = tuple(U.shape[:3]), int(U.shape[3])
    us = np.asarray(U.values, dtype=np.float64).reshape(-1, k) * np.asarray(ds["S"].values, dtype=np.float64)
    Vn = tmap.apply(ds["V"].transpose(*VARIABLES["V"]).data).reshape(-1, k)
    U2, S2, V2 = refactor(us, Vn)
    dtype = ds["V"].dtype
    r = S2.shape[0]
    coords = {name: ds[name] for name in RAW_COORDS if name in ds.coords and name not in ("y", "x")}
    return xr.Dataset(
        {"U": (ROW_DIMS + ("component",), U2.reshape(*row_shape, r).astype(ds["U"].dtype)),
         "S": (("component",), S2.astype(ds["S"].dtype)),
         "V": (("y", "x", "component"), V2.reshape(*tmap.shape, r).astype(dtype)),
         "mean": ds["mean"].transpose(*ROW_DIMS).variable},
        coords={**coords, "y": tmap.y, "x": tmap.x, "component": np.arange(r)},
        attrs=_derived(ds, tmap.record))


def prefix_pca(ds: xr.Dataset, k) -> xr.Dataset:
    """The first ``k`` components of a "pca" store (lazy where ``ds`` is).

    Parameters
    ----------
    ds : xarray.Dataset
    k : int

    Returns
    -------
    xarray.Dataset
    """
    k = _check_k(k, int(ds.sizes["component"]))
    out = ds.isel(component=slice(0, k))
    out.attrs = _derived(ds, {"op": "prefix", "k": k})
    out.encoding = {}
    return out


PCA = register_kind(CompressedKind(
    KIND_PCA, variables=VARIABLES, decode=decode_pca, sampler=PCASampler,
    derive=Derivations(remap_pca, prefix_pca),
    description="one factorization of the whole matrix: btf = mean + sum_c U[..., c] * S[c] * V[y, x, c]",
))
