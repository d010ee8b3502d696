"""The "pca" compressed kind: one factorization of the whole matrix, ``btf = mean + U diag(S) V^T``."""

from __future__ import annotations

import numpy as np
import xarray as xr

from .compressed import KIND_PCA, CompressedKind, register_kind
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


PCA = register_kind(CompressedKind(
    KIND_PCA, variables=VARIABLES, decode=decode_pca, sampler=PCASampler,
    description="one factorization of the whole matrix: btf = mean + sum_c U[..., c] * S[c] * V[y, x, c]",
))
