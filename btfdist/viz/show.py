"""Looking at a raw BTF: a contact sheet of a few view/light pairs and the direction sets, as one PNG."""

from __future__ import annotations

import math
from pathlib import Path

import dask
import numpy as np

from ..model.directions import DirectionSet, to_vectors
from .directions import draw_directions
from ..io.stores import open_btf
from ..model.layout import validate_dataset
from ..io.output import AtomicOutput, check_output

__all__ = ["contact_sheet", "default_pairs", "srgb_encode", "tone_map"]

# (view theta, view phi), (light theta, light phi), caption: frontal view under a light walking around and
# down to grazing (shadows lengthen and turn), then oblique views, one of them in the mirror direction.
_TARGETS = (
    ((0, 0), (0, 0), "frontal light"),
    ((0, 0), (45, 0), "light from +x"),
    ((0, 0), (60, 90), "light from +y"),
    ((0, 0), (75, 180), "grazing from -x"),
    ((0, 0), (75, 270), "grazing from -y"),
    ((45, 0), (0, 0), "oblique view"),
    ((60, 180), (45, 90), "oblique, side light"),
    ((60, 180), (60, 0), "mirror direction"),
)


def _nearest(theta, phi, target) -> int:
    """Index of the direction closest (in angle) to ``target = (theta, phi)``."""
    return int(np.argmax(to_vectors(theta, phi) @ to_vectors(*target)))


def default_pairs(ds) -> list[tuple[int, int, str]]:
    """(view index, light index, caption) of the contact sheet's panels: the nearest directions to
    ``_TARGETS`` in this BTF's sampling, duplicates dropped.

    Parameters
    ----------
    ds : xarray.Dataset
        A raw BTF (its direction coordinates).

    Returns
    -------
    list of (int, int, str)
    """
    vt, vp = ds["view_theta"].values, ds["view_phi"].values
    lt, lp = ds["light_theta"].values, ds["light_phi"].values
    pairs, seen = [], set()
    for view, light, caption in _TARGETS:
        key = (_nearest(vt, vp, view), _nearest(lt, lp, light))
        if key not in seen:
            seen.add(key)
            pairs.append((*key, caption))
    return pairs


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer function on linear values in [0, 1] (clipped).

    Parameters
    ----------
    linear : numpy.ndarray
        Linear values.

    Returns
    -------
    numpy.ndarray
        sRGB-encoded values in [0, 1].

    Examples
    --------
    >>> srgb_encode(np.array([0.0, 0.0031308, 1.0, 2.0])).round(6)
    array([0.     , 0.04045, 1.     , 1.     ])
    """
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def tone_map(images: np.ndarray, exposure: float | None = None) -> tuple[np.ndarray, float]:
    """Scale linear HDR images by one common exposure and sRGB-encode them.

    The default exposure puts the 99.5th percentile of all values at 0.9, so every panel shares one scale
    and a dim light looks dim.

    Parameters
    ----------
    images : numpy.ndarray
        Linear HDR values (NaN and Inf count as 0 after scaling).
    exposure : float, optional
        The linear scale; default from the data.

    Returns
    -------
    encoded : numpy.ndarray
        sRGB values in [0, 1], the shape of ``images``.
    exposure : float
        The scale used.
    """
    finite = images[np.isfinite(images)]
    if exposure is None:
        top = float(np.percentile(finite, 99.5)) if finite.size else 0.0
        exposure = 0.9 / top if top > 0 else 1.0
    return srgb_encode(np.nan_to_num(images * exposure)), float(exposure)


def contact_sheet(source, out_path, *, pairs=None, max_texels: int = 256, exposure: float | None = None):
    """Write a PNG contact sheet: a few view/light pairs, tone-mapped to sRGB, and the direction sets.

    Parameters
    ----------
    source : str, path-like or xarray.Dataset
        A raw BTF store or Dataset.
    out_path : str or path-like
        The PNG to write.
    pairs : list of (view index, light index) or (view, light, caption), optional
        Default :func:`default_pairs`.
    max_texels : int
        Images are decimated to at most this many texels along each side.
    exposure : float, optional
        Linear scale before sRGB encoding; default from the data (see :func:`tone_map`).

    Returns
    -------
    pathlib.Path

    Raises
    ------
    OutputError
        If ``out_path`` is or lies inside the BTF store.
    FileExistsError
        If ``out_path`` is a folder (an existing file is replaced, atomically).

    Notes
    -----
    All panels are computed in one dask pass, so each chunk of the store is read once.
    """
    from matplotlib.figure import Figure

    ds = open_btf(source) if not hasattr(source, "data_vars") else source
    # An existing file is replaced (as always); a folder, or a path over or inside the BTF, is refused.
    check_output(out_path, [source], overwrite=True, kind="file")
    validate_dataset(ds, check_chunks=False)
    if pairs is None:
        pairs = default_pairs(ds)
    pairs = [(int(p[0]), int(p[1]), p[2] if len(p) > 2 else "") for p in pairs]
    if not pairs:
        raise ValueError("contact_sheet needs at least one (view, light) pair")
    n_view, n_light, _, ny, nx = ds["btf"].shape
    for iv, il, _ in pairs:
        if not (0 <= iv < n_view and 0 <= il < n_light):
            raise ValueError(f"pair ({iv}, {il}) is outside {n_view} views x {n_light} lights")
    stride = max(1, math.ceil(max(ny, nx) / max_texels))
    btf = ds["btf"][..., ::stride, ::stride]
    images = dask.compute(*[btf.isel(view=iv, light=il).data for iv, il, _ in pairs])
    images = np.stack([np.asarray(im, dtype=np.float64) for im in images])  # (P, C, y, x)
    channels = [str(c) for c in ds["channel"].values.tolist()]
    if images.shape[1] >= 3 and channels[:3] == ["R", "G", "B"]:
        images = images[:, :3]
    else:  # not RGB: show the first channel in gray
        images = np.repeat(images[:, :1], 3, axis=1)
    encoded, exposure = tone_map(images, exposure)

    cols = min(4, len(pairs))
    rows = math.ceil(len(pairs) / cols)
    fig = Figure(figsize=(3.0 * cols, 3.1 * rows + 3.4), dpi=100)
    grid = fig.add_gridspec(rows + 1, cols, height_ratios=[1.0] * rows + [1.15])
    vt, vp = ds["view_theta"].values, ds["view_phi"].values
    lt, lp = ds["light_theta"].values, ds["light_phi"].values
    for k, (iv, il, caption) in enumerate(pairs):
        ax = fig.add_subplot(grid[k // cols, k % cols])
        # Image row 0 is texel row y = 0, at the top: the convention of decode, render and the viewer.
        ax.imshow(np.moveaxis(encoded[k], 0, -1), origin="upper", interpolation="nearest")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{k + 1}: v({vt[iv]:g}°, {vp[iv]:g}°) l({lt[il]:g}°, {lp[il]:g}°)\n{caption}", fontsize=8)
    views = DirectionSet(vt, vp, "views")
    lights = DirectionSet(lt, lp, "lights")
    half = max(1, cols // 2)
    ax = fig.add_subplot(grid[rows, :half])
    draw_directions(ax, views, highlight=_labels(pairs, 0), title=f"views ({n_view}), parabolic map")
    ax = fig.add_subplot(grid[rows, half:] if cols > 1 else grid[rows, 0])
    draw_directions(ax, lights, highlight=_labels(pairs, 1), title=f"lights ({n_light}), parabolic map")
    sampling = ds.attrs.get("sampling", "?")
    fig.suptitle(f"{ds.attrs.get('source', '') or 'BTF'}\n{n_view} views x {n_light} lights x "
                 f"{len(channels)} channels x {ny} x {nx} texels, sampling {sampling}, exposure {exposure:.3g}",
                 fontsize=9)
    fig.tight_layout()
    out_path = Path(out_path)
    with AtomicOutput(out_path, [source], overwrite=True, kind="file") as tmp:
        fig.savefig(tmp)
    return out_path


def _labels(pairs, which: int):
    """Highlight entries: one per distinct direction, labelled with the panel numbers that use it."""
    panels: dict[int, list[str]] = {}
    for k, pair in enumerate(pairs):
        panels.setdefault(pair[which], []).append(str(k + 1))
    return [(index, ",".join(nums)) for index, nums in panels.items()]
