"""The LocalPCA variant of the compressed BTF: its variables, their checks and decoding.

A LocalPCA store (``attrs["compressed_kind"] == "localpca"``, a kind of :mod:`btfdist.model.compressed`) holds, for C clusters of c components each::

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

from .compressed import KIND_ATTR, RAW_COORDS, CompressedKind, kind_of, register_kind, validate_compressed
from ..errors import BTFFormatError
from .decode import decoded_array, selection
from .layout import ROW_DIMS
from .sampling import Query, Sampler, TexelRows, contract
from .derive import Derivations, TexelMap, _check_k, _derived

__all__ = ["KIND_LOCALPCA", "LocalPCASampler", "check_localpca", "decode_localpca", "is_localpca", "localpca_dataset"]

KIND_LOCALPCA = METHOD = "localpca"
VARIABLES = {
    "cluster_mean": ("cluster_id",) + ROW_DIMS,
    "cluster_U": ("cluster_id",) + ROW_DIMS + ("component",),
    "cluster_S": ("cluster_id", "component"),
    "cluster_size": ("cluster_id",),
    "weights": ("y", "x", "component"),
    "cluster": ("y", "x"),
    "mean": ROW_DIMS,
}
MODEL = "btf = cluster_mean[l] + sum_c cluster_U[l, ..., c] * weights[y, x, c], l = cluster[y, x]"


def is_localpca(ds) -> bool:
    """True if ``ds`` is a LocalPCA compressed BTF (by its kind attribute).

    Parameters
    ----------
    ds : object
        Anything; only an xarray Dataset can be one.

    Returns
    -------
    bool
    """
    return isinstance(ds, xr.Dataset) and kind_of(ds) == KIND_LOCALPCA


def localpca_dataset(raw: xr.Dataset, means, bases, S, counts, weights, labels, global_mean, row_shape, dtype,
                     attrs: dict) -> xr.Dataset:
    """Assemble the LocalPCA Dataset (in memory) from the fitted arrays.

    Parameters
    ----------
    raw : xarray.Dataset
        The raw BTF (for its coordinates).
    means : array of shape (C, m)
        Cluster means.
    bases : array of shape (C, m, c)
        Cluster bases.
    S : array of shape (C, c)
        Their singular values.
    counts : array of shape (C,)
        Texels per cluster.
    weights : array of shape (ny, nx, c)
        Texel weights.
    labels : array of shape (ny, nx)
        Texel clusters.
    global_mean : array of shape (m,)
        The mean of all texels.
    row_shape : tuple of int
        ``(n_view, n_light, n_channel)``.
    dtype : numpy dtype
        Of the stored means, bases and weights.
    attrs : dict
        Recorded as they are, with the kind, ``method`` and ``model`` set.

    Returns
    -------
    xarray.Dataset
    """
    C, m, c = bases.shape
    coords = {name: raw[name] for name in RAW_COORDS if name in raw.coords}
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
        attrs={**attrs, KIND_ATTR: KIND_LOCALPCA, "method": METHOD, "model": MODEL},
    )


def _check_labels(comp: xr.Dataset) -> None:
    """The kind's own check: labels index the clusters (read only when the labels are in memory)."""
    if not hasattr(comp["cluster"].data, "dask") and comp["cluster"].size:
        labels = np.asarray(comp["cluster"].values)
        if labels.min() < 0 or labels.max() >= comp.sizes["cluster_id"]:
            raise BTFFormatError(f"LocalPCA cluster labels must lie in [0, {comp.sizes['cluster_id']}), found "
                                 f"[{labels.min()}, {labels.max()}]")




def check_localpca(comp: xr.Dataset, raw_shape=None) -> None:
    """Raise BTFFormatError unless ``comp`` is a LocalPCA compressed BTF.

    Parameters
    ----------
    comp : xarray.Dataset
        The store to check.
    raw_shape : tuple of 5 int, optional
        The raw BTF's shape it must match (:func:`btfdist.model.compressed.validate_compressed`).
    """
    validate_compressed(comp, raw_shape, kinds=(KIND_LOCALPCA,))


def decode_localpca(compressed: xr.Dataset, *, view=None, light=None, channel=None, y=None, x=None) -> xr.DataArray:
    """Reconstruct ``btf`` from a LocalPCA store on the selected indices only; reads only the selected
    texels' weights and labels.

    Parameters
    ----------
    compressed : xarray.Dataset
        A LocalPCA compressed BTF.
    view, light, channel, y, x : None, int, slice or sequence of int
        As in :func:`btfdist.model.decode.decode`.

    Returns
    -------
    xarray.DataArray
        ``btf[view, light, channel, y, x]``, float32.
    """
    check_localpca(compressed)
    sizes = {d: compressed["cluster_mean"].sizes[d] for d in ("view", "light", "channel")}
    sizes.update({d: compressed["cluster"].sizes[d] for d in ("y", "x")})
    sel = selection(sizes, view, light, channel, y, x)
    rows = dict(view=sel["view"], light=sel["light"], channel=sel["channel"])
    var = {name: compressed[name].transpose(*dims) for name, dims in VARIABLES.items()}   # the kind's dim order
    labels = var["cluster"].isel(y=sel["y"], x=sel["x"]).values
    W = var["weights"].isel(y=sel["y"], x=sel["x"]).values.astype(np.float64)
    values = np.empty((len(sel["view"]), len(sel["light"]), len(sel["channel"])) + labels.shape, dtype=np.float32)
    for j in np.unique(labels):
        mask = labels == j
        U = var["cluster_U"].isel(cluster_id=int(j), **rows).values.astype(np.float64)
        mu = var["cluster_mean"].isel(cluster_id=int(j), **rows).values.astype(np.float64)
        values[..., mask] = mu[..., None] + np.einsum("vlck,pk->vlcp", U, W[mask], optimize=True)
    return decoded_array(values, compressed, sel)


class LocalPCASampler(Sampler):
    """Sampler of a LocalPCA store: each of the 4 texels is decoded with its own cluster's basis.

    Parameters
    ----------
    ds : xarray.Dataset
        A LocalPCA compressed BTF (weights and labels may stay lazy).
    """

    def __init__(self, ds: xr.Dataset):
        self._setup_directions(ds)
        var = {name: ds[name].transpose(*dims) for name, dims in VARIABLES.items()}
        self.channels = [str(c) for c in (ds["channel"].values.tolist() if "channel" in ds.coords
                                          else range(var["mean"].shape[2]))]
        self.ny, self.nx = int(var["cluster"].shape[0]), int(var["cluster"].shape[1])
        U = np.asarray(var["cluster_U"].values, dtype=np.float64)              # (L, v, l, c, k)
        mu = np.asarray(var["cluster_mean"].values, dtype=np.float64)          # (L, v, l, c)
        L = U.shape[0]
        self.rank = int(U.shape[-1])
        self._basis_host = np.concatenate([U, mu[..., None]], axis=-1).reshape(
            L, self.n_view * self.n_light, len(self.channels), self.rank + 1)
        self._W = var["weights"].data
        self._labels = var["cluster"].data
        self._state: dict = {}

    def _evaluate(self, query, rank, dtype, strategy, xp):
        key = (xp.__name__, np.dtype(dtype).str)
        if key not in self._state:
            self._state[key] = xp.asarray(self._basis_host.astype(dtype))
        if xp.__name__ not in self._state:
            self._state[xp.__name__] = (TexelRows(self._W, xp), TexelRows(self._labels, xp))
        basis, (W, labels) = self._state[key], self._state[xp.__name__]
        k = self.rank if rank is None else rank
        if k < self.rank:
            basis = xp.concatenate([basis[..., :k], basis[..., -1:]], axis=3)
        P = query.size
        flat = query.texels.reshape(-1)                                       # (4P,) entries: point-major
        which = labels.take(flat).astype(xp.int64)

        def make_X(order):
            t = flat if order is None else flat[order]
            X = xp.empty((t.shape[0], k + 1), dtype=dtype)
            X[:, :k] = W.take(t)[:, :k]
            X[:, k] = 1
            return X

        rep = Query((4 * P,), query.texels.reshape(-1, 1), query.texel_weights.reshape(-1, 1),
                    *(xp.repeat(getattr(query, f), 4, axis=0) for f in (
                        "view_triangles", "views", "view_weights", "light_triangles", "lights", "light_weights")))
        values = contract(basis, which, make_X, rep, self.n_light, self.light_mesh.n_triangles + 1, strategy, dtype,
                          xp, auto=getattr(self, "_auto", False))
        return (values.reshape(P, 4, -1) * query.texel_weights.astype(dtype)[:, :, None]).sum(axis=1)


def remap_localpca(ds: xr.Dataset, tmap: TexelMap) -> xr.Dataset:
    """The LocalPCA store of the mapped texels (:mod:`btfdist.model.derive`): weights and labels mapped, the
    clusters no texel uses dropped.

    Parameters
    ----------
    ds : xarray.Dataset
        A LocalPCA compressed BTF.
    tmap : btfdist.model.derive.TexelMap

    Returns
    -------
    xarray.Dataset

    Raises
    ------
    BTFFormatError
        If a new texel averages texels of different clusters (a mip box across a cluster border).
    """
    var = {name: ds[name].transpose(*dims) for name, dims in VARIABLES.items()}
    src_labels = tmap.apply(var["cluster"].data[..., None], dtype=np.float64)[..., 0]   # the mean label
    q = tmap.source.shape[2]
    if q > 1:
        labels_q = TexelRows(var["cluster"].data, np).take(tmap.source.reshape(-1)).reshape(tmap.source.shape)
        mixed = int(np.sum(labels_q.min(axis=2) != labels_q.max(axis=2)))
        if mixed:
            raise BTFFormatError(f"{mixed} of {labels_q.shape[0] * labels_q.shape[1]} boxes of this {tmap.record['op']} "
                                 "mix LocalPCA clusters; a LocalPCA texel has one cluster, so their mean is not a "
                                 "LocalPCA texel (use a pca store for mip levels, or crop within clusters)")
    labels = np.rint(src_labels).astype(np.int64)
    weights = tmap.apply(var["weights"].data, dtype=np.float64)
    used, new_labels = np.unique(labels, return_inverse=True)
    new_labels = new_labels.reshape(labels.shape)
    counts = np.bincount(new_labels.ravel(), minlength=used.size)
    dtype = ds["weights"].dtype
    coords = {name: ds[name] for name in RAW_COORDS if name in ds.coords and name not in ("y", "x")}
    return xr.Dataset(
        {"cluster_mean": var["cluster_mean"].isel(cluster_id=used).variable,
         "cluster_U": var["cluster_U"].isel(cluster_id=used).variable,
         "cluster_S": var["cluster_S"].isel(cluster_id=used).variable,
         "cluster_size": (("cluster_id",), counts.astype(np.int64)),
         "weights": (("y", "x", "component"), weights.astype(dtype)),
         "cluster": (("y", "x"), new_labels.astype(np.int32)),
         "mean": var["mean"].variable},
        coords={**coords, "y": tmap.y, "x": tmap.x, "cluster_id": np.arange(used.size),
                "component": np.arange(var["weights"].shape[2])},
        attrs=_derived(ds, tmap.record))


def prefix_localpca(ds: xr.Dataset, k) -> xr.Dataset:
    """The first ``k`` components of every cluster of a LocalPCA store.

    Parameters
    ----------
    ds : xarray.Dataset
    k : int

    Returns
    -------
    xarray.Dataset
    """
    k = _check_k(k, int(ds.sizes["component"]), "components per cluster")
    out = ds.isel(component=slice(0, k))
    out.attrs = _derived(ds, {"op": "prefix", "k": k})
    out.encoding = {}
    return out


register_kind(CompressedKind(
    KIND_LOCALPCA, variables=VARIABLES, check=_check_labels, decode=decode_localpca, sampler=LocalPCASampler,
    derive=Derivations(remap_localpca, prefix_localpca),
    description="LocalPCA: " + MODEL,
))
