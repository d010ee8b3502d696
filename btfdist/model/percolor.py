"""Per-channel factors after a colour decorrelation (as Bonn's DFMF files store them): fewer components
for chroma than for luma.

The raw RGB BTF is mapped to a luma / chroma space by a 3 x 3 matrix ``T`` (``YCoCg``: Y = R/4 + G/2 + B/4,
Co = R/2 - B/2, Cg = -R/4 + G/2 - B/4), and each decorrelated channel c gets its own factorization
``mean_c + U_c diag(S_c) V_c^T`` with ``k_c`` components. The stored model (a "per-channel" compressed
BTF) holds, per channel name c:

    U_<c>[view, light, component_<c>], S_<c>[component_<c>], V_<c>[y, x, component_<c>], mean_<c>[view, light]

and attrs ``compressed_kind = "per-channel"`` (:data:`KIND_PER_CHANNEL`), ``color_model``, ``color_channels`` (the names), ``to_rgb``
(``T^-1``, 3 x 3, row-major) and ``channel_ranks``. :func:`as_joint` rewrites it exactly as the joint
RGB form ``mean + (U S) V^T`` (U no longer orthonormal, S = 1), which :func:`btfdist.evaluate` and
:func:`btfdist.model.decode.decode` use.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from .compressed import KIND_ATTR, CompressedKind, kind_of, register_kind
from ..errors import BTFFormatError
from .pca import decode_pca
from .sampling import PCASampler
from .derive import Derivations, TexelMap, _check_k, _derived, refactor

__all__ = ["COLOR_MODELS", "KIND_PER_CHANNEL", "as_joint", "is_per_channel", "storage_values", "to_color",
           "per_channel_dataset"]

#: The kind (:data:`btfdist.model.compressed.KIND_ATTR`) of a per-channel compressed BTF.
KIND_PER_CHANNEL = "per-channel"

# Forward matrices (RGB -> decorrelated), rows = output channels.
COLOR_MODELS = {
    "ycocg": (("Y", "Co", "Cg"), np.array([[0.25, 0.5, 0.25], [0.5, 0.0, -0.5], [-0.25, 0.5, -0.25]])),
    # ITU-R BT.601 YCbCr without offsets (linear data; chroma centred on 0).
    "ycbcr": (("Y", "Cb", "Cr"), np.array([[0.299, 0.587, 0.114], [-0.168736, -0.331264, 0.5],
                                           [0.5, -0.418688, -0.081312]])),
}


def check_color(color: str) -> tuple[tuple[str, ...], np.ndarray]:
    """The channel names and forward matrix of a colour model.

    Parameters
    ----------
    color : str
        A key of :data:`COLOR_MODELS`.

    Returns
    -------
    names : tuple of str
        The decorrelated channels, luma first.
    forward : numpy.ndarray of shape (3, 3)
        RGB to those channels (rows = output channels).

    Raises
    ------
    ValueError
        An unknown model; the message names the choices.
    """
    if color not in COLOR_MODELS:
        raise ValueError(f"color must be one of {sorted(COLOR_MODELS)}, got {color!r}")
    return COLOR_MODELS[color]


def to_color(ds: xr.Dataset, color: str) -> xr.Dataset:
    """The raw BTF with its R, G, B channels mapped to ``color``'s channels (lazy for dask data).

    Parameters
    ----------
    ds : xarray.Dataset
        The raw BTF, channels R, G, B.
    color : {"ycocg", "ycbcr"}
        The colour model (:data:`COLOR_MODELS`).

    Returns
    -------
    xarray.Dataset
        The same BTF with channels named by the colour model.

    Raises
    ------
    ValueError
        If the BTF's channels are not exactly R, G, B.
    """
    names, forward = check_color(color)
    channels = [str(c) for c in ds["channel"].values.tolist()]
    if channels != ["R", "G", "B"]:
        raise ValueError(f"a colour decorrelation needs channels R, G, B; this BTF has {channels}")
    btf = ds["btf"]
    dtype = np.promote_types(btf.dtype, np.float32)
    matrix = xr.DataArray(forward.astype(dtype), dims=("out", "channel"), coords={"out": list(names)})
    mapped = xr.dot(matrix, btf.astype(dtype), dim="channel").rename(out="channel").transpose(*btf.dims)
    out = ds.copy()
    out = out.drop_vars("btf").drop_vars("channel").assign_coords(channel=list(names))
    out["btf"] = mapped.assign_coords(channel=list(names))
    out.attrs = {**ds.attrs, "color_space": f"{color} of {ds.attrs.get('color_space', 'RGB')}"}
    return out


def is_per_channel(comp) -> bool:
    """Whether a compressed BTF is the per-channel kind.

    Parameters
    ----------
    comp : xarray.Dataset
        A compressed BTF.

    Returns
    -------
    bool
    """
    return kind_of(comp) == KIND_PER_CHANNEL


def _check_per_channel(ds) -> None:
    """The per-channel kind's variables, named by attrs ``color_channels``, with consistent sizes."""
    names = ds.attrs.get("color_channels")
    to_rgb = ds.attrs.get("to_rgb")
    if not isinstance(names, (list, tuple)) or len(names) != 3 or np.shape(to_rgb) != (3, 3):
        raise BTFFormatError("per-channel compressed BTF needs attrs color_channels (3 names) and to_rgb (3 x 3)")
    sizes = {}
    for name in names:
        comp = f"component_{name}"
        for var, dims in ((f"U_{name}", ("view", "light", comp)), (f"S_{name}", (comp,)),
                          (f"V_{name}", ("y", "x", comp)), (f"mean_{name}", ("view", "light"))):
            if var not in ds.variables:
                raise BTFFormatError(f"per-channel compressed BTF has no {var}")
            if tuple(ds[var].dims) != dims:
                raise BTFFormatError(f"per-channel compressed {var} has dims {ds[var].dims}, expected {dims}")
            for dim in dims:
                if sizes.setdefault(dim, ds[var].sizes[dim]) != ds[var].sizes[dim]:
                    raise BTFFormatError(f"per-channel compressed {var} has {dim} of size {ds[var].sizes[dim]}, "
                                         f"others {sizes[dim]}")




def per_channel_dataset(parts: dict, color: str, attrs: dict) -> xr.Dataset:
    """Assemble one per-channel compressed BTF from a joint compressed Dataset per decorrelated channel
    (each compressed from that channel alone), in the order of ``color``'s channels.

    Parameters
    ----------
    parts : dict of str to xarray.Dataset
        Per channel name, its one-channel ``"pca"`` compressed BTF.
    color : str
        The colour model.
    attrs : dict
        The store's attributes (parameters, reports, ...).

    Returns
    -------
    xarray.Dataset
        The per-channel compressed BTF.
    """
    names, forward = check_color(color)
    data_vars, coords = {}, {}
    for name in names:
        part = parts[name]
        comp_dim = f"component_{name}"
        data_vars[f"U_{name}"] = (("view", "light", comp_dim), part["U"].values[:, :, 0, :])
        data_vars[f"S_{name}"] = ((comp_dim,), part["S"].values)
        data_vars[f"V_{name}"] = (("y", "x", comp_dim), part["V"].values)
        data_vars[f"mean_{name}"] = (("view", "light"), part["mean"].values[:, :, 0])
        coords[comp_dim] = np.arange(part.sizes["component"])
    first = parts[names[0]]
    for name in ("view_theta", "view_phi", "light_theta", "light_phi", "y", "x"):
        if name in first.coords:
            coords[name] = first[name]
    ranks = {name: int(parts[name].sizes["component"]) for name in names}
    return xr.Dataset(data_vars, coords=coords, attrs={
        **attrs, KIND_ATTR: KIND_PER_CHANNEL, "color_model": color, "color_channels": list(names),
        "to_rgb": np.linalg.inv(forward).tolist(), "channel_ranks": ranks,
        "model": "rgb = to_rgb @ [mean_c + sum_j U_c[..., j] S_c[j] V_c[y, x, j] for c in color_channels]",
    })


def as_joint(comp: xr.Dataset) -> xr.Dataset:
    """The per-channel model as an exactly equal joint RGB model ``U[view, light, channel, component]``
    (with S folded in: S = 1), ``V[y, x, component]`` (components of all channels side by side) and
    ``mean[view, light, channel]``. Lazy in V; U and the mean are small.

    RGB channel r is ``sum_c to_rgb[r, c] (mean_c + U_c S_c V_c^T)``, so component j of channel c enters
    channel r's rows of U with the weight ``to_rgb[r, c] S_c[j]``.

    Parameters
    ----------
    comp : xarray.Dataset
        A per-channel compressed BTF.

    Returns
    -------
    xarray.Dataset
        A ``"pca"``-shaped compressed BTF (U, S, V, mean) that reconstructs the same RGB values.
    """
    names = list(comp.attrs["color_channels"])
    to_rgb = np.asarray(comp.attrs["to_rgb"], dtype=np.float64)
    us, vs, means = [], [], []
    for name in names:
        U = np.asarray(comp[f"U_{name}"].values, dtype=np.float64)            # (view, light, k_c)
        S = np.asarray(comp[f"S_{name}"].values, dtype=np.float64)
        us.append(U * S)
        vs.append(comp[f"V_{name}"].rename({f"component_{name}": "component"}))
        means.append(np.asarray(comp[f"mean_{name}"].values, dtype=np.float64))
    n_view, n_light = means[0].shape
    total = sum(u.shape[2] for u in us)
    U = np.zeros((n_view, n_light, 3, total))
    start = 0
    for c, u in enumerate(us):
        for r in range(3):
            U[:, :, r, start:start + u.shape[2]] = to_rgb[r, c] * u
        start += u.shape[2]
    mean = np.einsum("rc,cvl->vlr", to_rgb, np.stack(means))
    V = xr.concat(vs, dim="component")
    coords = {name: comp[name] for name in ("view_theta", "view_phi", "light_theta", "light_phi", "y", "x")
              if name in comp.coords}
    joint = xr.Dataset({"U": (("view", "light", "channel", "component"), U),
                        "S": (("component",), np.ones(total)),
                        "V": V.drop_vars([d for d in V.coords if d == "component"]).transpose("y", "x", "component"),
                        "mean": (("view", "light", "channel"), mean)},
                       coords={**coords, "channel": ["R", "G", "B"], "component": np.arange(total)},
                       attrs={key: v for key, v in comp.attrs.items() if key != KIND_ATTR})
    joint.encoding.update(comp.encoding)
    return joint


def storage_values(comp: xr.Dataset) -> int:
    """Numbers a compressed BTF stores (U, S, V and the mean), joint or per-channel: the storage measure
    against which per-channel ranks are compared.

    Parameters
    ----------
    comp : xarray.Dataset
        A compressed BTF.

    Returns
    -------
    int
    """
    names = ["U", "S", "V", "mean"]
    if is_per_channel(comp):
        names = [f"{v}_{c}" for c in comp.attrs["color_channels"] for v in ("U", "S", "V", "mean")]
    return int(sum(comp[n].size for n in names))


def decode_per_channel(compressed: xr.Dataset, **selection) -> xr.DataArray:
    """Decode a per-channel store through its exactly equal joint RGB form (:func:`as_joint`).

    Parameters
    ----------
    compressed : xarray.Dataset
        A per-channel compressed BTF.
    **selection
        ``view``, ``light``, ``channel``, ``y``, ``x`` as in :func:`btfdist.model.decode.decode`.

    Returns
    -------
    xarray.DataArray
    """
    return decode_pca(as_joint(compressed), **selection)


def sampler_per_channel(compressed: xr.Dataset) -> PCASampler:
    """Interpolated decoding of a per-channel store, through its exactly equal joint RGB form (:func:`as_joint`).

    Parameters
    ----------
    compressed : xarray.Dataset
        A per-channel compressed BTF.

    Returns
    -------
    btfdist.model.sampling.PCASampler
    """
    return PCASampler(as_joint(compressed))


def remap_per_channel(ds: xr.Dataset, tmap: TexelMap) -> xr.Dataset:
    """The per-channel store of the mapped texels (:mod:`btfdist.model.derive`): each channel refactored.

    Parameters
    ----------
    ds : xarray.Dataset
        A per-channel compressed BTF.
    tmap : btfdist.model.derive.TexelMap

    Returns
    -------
    xarray.Dataset
    """
    data_vars, coords, ranks = {}, {}, {}
    for name in ds.attrs["color_channels"]:
        comp = f"component_{name}"
        U = np.asarray(ds[f"U_{name}"].values, dtype=np.float64)              # (view, light, k)
        n_view, n_light, k = U.shape
        us = U.reshape(-1, k) * np.asarray(ds[f"S_{name}"].values, dtype=np.float64)
        U2, S2, V2 = refactor(us, tmap.apply(ds[f"V_{name}"].transpose("y", "x", comp).data).reshape(-1, k))
        r = S2.shape[0]
        data_vars[f"U_{name}"] = (("view", "light", comp), U2.reshape(n_view, n_light, r).astype(ds[f"U_{name}"].dtype))
        data_vars[f"S_{name}"] = ((comp,), S2.astype(ds[f"S_{name}"].dtype))
        data_vars[f"V_{name}"] = (("y", "x", comp), V2.reshape(*tmap.shape, r).astype(ds[f"V_{name}"].dtype))
        data_vars[f"mean_{name}"] = ds[f"mean_{name}"].variable
        coords[comp] = np.arange(r)
        ranks[name] = r
    for name in ("view_theta", "view_phi", "light_theta", "light_phi"):
        if name in ds.coords:
            coords[name] = ds[name]
    attrs = _derived(ds, tmap.record)
    attrs["channel_ranks"] = ranks
    return xr.Dataset(data_vars, coords={**coords, "y": tmap.y, "x": tmap.x}, attrs=attrs)


def prefix_per_channel(ds: xr.Dataset, k) -> xr.Dataset:
    """The first components of each channel: ``min(k, k_c)`` for an int, ``k[c]`` for a dict.

    Parameters
    ----------
    ds : xarray.Dataset
    k : int or dict of str to int

    Returns
    -------
    xarray.Dataset
    """
    names = list(ds.attrs["color_channels"])
    sizes = {name: int(ds.sizes[f"component_{name}"]) for name in names}
    if isinstance(k, dict):
        unknown = sorted(set(k) - set(names))
        if unknown:
            raise ValueError(f"k names channels {unknown}; this store has {names}")
        keep = {name: _check_k(k.get(name, sizes[name]), sizes[name], f"components of {name}") for name in names}
    else:
        _check_k(k, max(sizes.values()))
        keep = {name: min(int(k), sizes[name]) for name in names}
    out = ds.isel({f"component_{name}": slice(0, keep[name]) for name in names})
    out.attrs = _derived(ds, {"op": "prefix", "k": keep})
    out.attrs["channel_ranks"] = keep
    out.encoding = {}
    return out


register_kind(CompressedKind(
    KIND_PER_CHANNEL, variables={}, check=_check_per_channel, decode=decode_per_channel,
    sampler=sampler_per_channel, derive=Derivations(remap_per_channel, prefix_per_channel),
    description="per-channel ranks after a colour decorrelation: rgb = to_rgb @ [mean_c + U_c S_c V_c^T]",
))
