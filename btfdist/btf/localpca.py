"""The LocalPCA variant of the compressed BTF: its variables, their checks and decoding.

A LocalPCA store (``attrs["method"] == "localpca"``) holds, for C clusters of c components each::

    cluster_mean[cluster_id, view, light, channel]           float32
    cluster_U[cluster_id, view, light, channel, component]   float32, orthonormal columns per cluster (m x c)
    cluster_S[cluster_id, component]                         float64, singular values of the cluster's merge
    cluster_size[cluster_id]                                 int64, texels per cluster
    weights[y, x, component]                                 float32
    cluster[y, x]                                            int32, the cluster index of each texel
    mean[view, light, channel]                               float32, the global mean (for the error report)

and the model ``btf[..., y, x] = cluster_mean[l] + sum_c cluster_U[l, ..., c] * weights[y, x, c]`` with
``l = cluster[y, x]``.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from .layout import BTFFormatError, ROW_DIMS

METHOD = "localpca"
VARIABLES = ("cluster_mean", "cluster_U", "weights", "cluster")
MODEL = "btf = cluster_mean[l] + sum_c cluster_U[l, ..., c] * weights[y, x, c], l = cluster[y, x]"


def is_localpca(ds) -> bool:
    """True if ``ds`` is a LocalPCA compressed BTF (by its ``method`` attribute or its variables)."""
    return isinstance(ds, xr.Dataset) and (ds.attrs.get("method") == METHOD or "cluster_U" in ds)


def localpca_dataset(raw: xr.Dataset, means, bases, S, counts, weights, labels, global_mean, row_shape, dtype,
                     attrs: dict) -> xr.Dataset:
    """Assemble the LocalPCA Dataset (in memory) from the fitted arrays.

    Parameters
    ----------
    raw : xarray.Dataset
        The raw BTF (for its coordinates).
    means : (C, m)    bases : (C, m, c)    S : (C, c)    counts : (C,)
    weights : (ny, nx, c)    labels : (ny, nx)    global_mean : (m,)
    row_shape : (n_view, n_light, n_channel)
    dtype : numpy dtype of the stored means, bases and weights
    attrs : dict
        Recorded as they are, with ``method`` and ``model`` set.
    """
    C, m, c = bases.shape
    coords = {name: raw[name] for name in ("view_theta", "view_phi", "light_theta", "light_phi", "channel", "y", "x")
              if name in raw.coords}
    return xr.Dataset(
        {
            "cluster_mean": (("cluster_id",) + ROW_DIMS, np.asarray(means, dtype=dtype).reshape(C, *row_shape)),
            "cluster_U": (("cluster_id",) + ROW_DIMS + ("component",),
                          np.asarray(bases, dtype=dtype).reshape(C, *row_shape, c)),
            "cluster_S": (("cluster_id", "component"), np.asarray(S, dtype=np.float64)),
            "cluster_size": (("cluster_id",), np.asarray(counts, dtype=np.int64)),
            "weights": (("y", "x", "component"), np.asarray(weights, dtype=dtype)),
            "cluster": (("y", "x"), np.asarray(labels, dtype=np.int32)),
            "mean": (ROW_DIMS, np.asarray(global_mean, dtype=dtype).reshape(row_shape)),
        },
        coords={**coords, "cluster_id": np.arange(C), "component": np.arange(c)},
        attrs={**attrs, "method": METHOD, "model": MODEL},
    )


def check_localpca(comp: xr.Dataset, raw_shape=None) -> None:
    """Raise BTFFormatError unless ``comp`` has every LocalPCA variable with consistent shapes (and, given the
    raw BTF's shape, the same directions, channels and texels)."""
    for name in VARIABLES:
        if name not in comp:
            raise BTFFormatError(f"LocalPCA compressed BTF has no {name}; is it a `btfdist compress --method "
                                 f"localpca` output?")
    C = comp.sizes["cluster_id"]
    rows = tuple(comp["cluster_mean"].shape[1:])
    texels = tuple(comp["cluster"].shape)
    expected = {"cluster_U": (C, *rows, comp.sizes["component"]), "weights": (*texels, comp.sizes["component"])}
    if raw_shape is not None:
        if rows != tuple(raw_shape[:3]) or texels != tuple(raw_shape[3:]):
            raise BTFFormatError(f"compressed cluster_mean {comp['cluster_mean'].shape} / cluster {texels} do not "
                                 f"match the raw BTF {tuple(raw_shape)}")
    for name, shape in expected.items():
        if tuple(comp[name].shape) != shape:
            raise BTFFormatError(f"compressed {name} has shape {comp[name].shape}, expected {shape}")


def decode_localpca(compressed: xr.Dataset, *, view=None, light=None, channel=None, y=None, x=None) -> xr.DataArray:
    """Reconstruct ``btf`` from a LocalPCA store on the selected indices only (as
    :func:`btfdist.btf.decode.decode`); reads only the selected texels' weights and labels."""
    from .decode import SELECTABLE, _indices

    check_localpca(compressed)
    sizes = {d: compressed["cluster_mean"].sizes[d] for d in ("view", "light", "channel")}
    sizes.update({d: compressed["cluster"].sizes[d] for d in ("y", "x")})
    sel = {d: _indices(s, sizes[d], d) for d, s in zip(SELECTABLE, (view, light, channel, y, x))}
    rows = dict(view=sel["view"], light=sel["light"], channel=sel["channel"])
    labels = compressed["cluster"].isel(y=sel["y"], x=sel["x"]).values
    W = compressed["weights"].isel(y=sel["y"], x=sel["x"]).values.astype(np.float64)
    values = np.empty((len(sel["view"]), len(sel["light"]), len(sel["channel"])) + labels.shape, dtype=np.float32)
    for j in np.unique(labels):
        mask = labels == j
        U = compressed["cluster_U"].isel(cluster_id=int(j), **rows).values.astype(np.float64)
        mu = compressed["cluster_mean"].isel(cluster_id=int(j), **rows).values.astype(np.float64)
        values[..., mask] = mu[..., None] + np.einsum("vlck,pk->vlcp", U, W[mask], optimize=True)
    coords = {d: compressed[d].values[sel[d]] for d in SELECTABLE if d in compressed.coords}
    for name, dim in (("view_theta", "view"), ("view_phi", "view"), ("light_theta", "light"),
                      ("light_phi", "light")):
        if name in compressed.coords:
            coords[name] = (dim, compressed[name].values[sel[dim]])
    decoded = xr.DataArray(values, dims=SELECTABLE, coords=coords, name="btf")
    if "source" in compressed.encoding:
        decoded.encoding["source"] = compressed.encoding["source"]
    return decoded
