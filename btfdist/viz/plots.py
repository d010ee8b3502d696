"""Figures of a compressed BTF's errors: spectrum, error against rank, per-texel map, per-direction error.

Drawn with matplotlib's object API (``matplotlib.figure.Figure``; no pyplot, no global backend change) and
written atomically through :mod:`btfdist.io.output`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io.output import AtomicOutput, check_output

PLOT_NAMES = ("spectrum.png", "error_vs_rank.png", "texel_error.png", "direction_error.png")

__all__ = ["PLOT_NAMES", "check_plot_dir", "write_evaluation_plots"]


def check_plot_dir(out_dir, inputs=()) -> Path:
    """Refuse a plot folder that is a file, or whose PNGs would overlap an input, before any work.

    Existing PNGs of these names are replaced (as ``btfdist show`` does); anything else in the folder stays.

    Parameters
    ----------
    out_dir : str or path-like
        The folder.
    inputs : iterable
        Paths the PNGs may not overlap.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    NotADirectoryError, OutputError
        ``out_dir`` is a file, or a PNG would lie inside an input.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise NotADirectoryError(f"cannot write plots to {out_dir}: it is not a directory")
    for name in PLOT_NAMES:
        check_output(out_dir / name, inputs, overwrite=True, kind="file", magic=b"\x89PNG")
    return out_dir


def _save(fig, path: Path, inputs) -> Path:
    fig.tight_layout()
    with AtomicOutput(path, inputs, overwrite=True, kind="file", magic=b"\x89PNG") as tmp:
        fig.savefig(tmp, format="png")
    return path


def write_evaluation_plots(out_dir, *, S, prefix_rmse, texel_rmse, direction_rmse, view_theta=None,
                           light_theta=None, energy: float | None = None, title: str = "", inputs=(),
                           texel_origin=(0, 0)) -> list[Path]:
    """Write the four evaluation figures into ``out_dir`` (created if missing).

    Parameters
    ----------
    out_dir : path
        Folder for ``spectrum.png``, ``error_vs_rank.png``, ``texel_error.png``, ``direction_error.png``.
    S : array of shape (k,)
        Singular values of the compressed BTF.
    prefix_rmse : array of shape (k + 1,)
        ABRDF RMSE of every prefix k' = 0..k (k' = 0: the mean alone).
    texel_rmse : array of shape (ny, nx)
        Per texel, ``sqrt(||r_j||^2 / m)`` at the full rank.
    direction_rmse : array of shape (n_view, n_light)
        Per view and light, the RMSE over texels and channels at the full rank.
    view_theta, light_theta : array, optional
        Polar angles (degrees) per view and light, for the per-angle panel.
    energy : float, optional
        ``||M - mean||_F^2``: the spectrum figure then also shows the captured energy fraction.
    title : str
        Put above every figure (e.g. the store's name and k).
    inputs : iterable
        Paths the PNGs may not overlap (the raw and compressed stores).
    texel_origin : (int, int)
        Raw texel (y, x) of the map's first texel (a cropped BTF's map is drawn at its raw positions).

    Returns
    -------
    list of pathlib.Path
        The files written.
    """
    from matplotlib.figure import Figure

    out_dir = check_plot_dir(out_dir, inputs)
    out_dir.mkdir(parents=True, exist_ok=True)
    S = np.asarray(S, dtype=np.float64)
    prefix_rmse = np.asarray(prefix_rmse, dtype=np.float64)
    written = []

    fig = Figure(figsize=(6.4, 4.2), dpi=100)
    ax = fig.add_subplot()
    ranks = np.arange(1, S.size + 1)
    ax.semilogy(ranks, np.where(S > 0, S, np.nan), "o-", ms=3, lw=1, color="C0", label="singular value $s_i$")
    ax.set_xlabel("component i")
    ax.set_ylabel("singular value $s_i$")
    ax.grid(True, which="both", alpha=0.3)
    if energy:
        twin = ax.twinx()
        twin.plot(ranks, np.cumsum(S**2) / energy, color="C1", lw=1.2, label="captured energy")
        twin.set_ylabel("captured energy fraction $\\sum_{j \\leq i} s_j^2 / \\|M - \\bar m\\|_F^2$")
        twin.set_ylim(0, 1.02)
        twin.legend(loc="center right", fontsize=8)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"singular value spectrum\n{title}", fontsize=9)
    written.append(_save(fig, out_dir / "spectrum.png", inputs))

    fig = Figure(figsize=(6.4, 4.2), dpi=100)
    ax = fig.add_subplot()
    ks = np.arange(prefix_rmse.size)
    ax.semilogy(ks, np.where(prefix_rmse > 0, prefix_rmse, np.nan), "o-", ms=3, lw=1)
    ax.set_xlabel("components kept k'")
    ax.set_ylabel("ABRDF RMSE of the first k' components")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(f"error against rank (k' = 0: the mean alone)\n{title}", fontsize=9)
    written.append(_save(fig, out_dir / "error_vs_rank.png", inputs))

    fig = Figure(figsize=(5.6, 4.6), dpi=100)
    ax = fig.add_subplot()
    texel_rmse = np.asarray(texel_rmse, dtype=np.float64)
    y0, x0 = texel_origin
    extent = (x0 - 0.5, x0 + texel_rmse.shape[1] - 0.5, y0 - 0.5, y0 + texel_rmse.shape[0] - 0.5)
    image = ax.imshow(texel_rmse, origin="lower", interpolation="nearest", cmap="magma", extent=extent)
    ax.set_xlabel("texel x")
    ax.set_ylabel("texel y")
    fig.colorbar(image, ax=ax, label="RMSE over all directions and channels")
    ax.set_title(f"per-texel error at k = {S.size} (mean {np.nanmean(texel_rmse):.3g})\n{title}", fontsize=9)
    written.append(_save(fig, out_dir / "texel_error.png", inputs))

    direction_rmse = np.asarray(direction_rmse, dtype=np.float64)
    with_angles = view_theta is not None and light_theta is not None
    fig = Figure(figsize=(11.0 if with_angles else 6.0, 4.6), dpi=100)
    ax = fig.add_subplot(1, 2 if with_angles else 1, 1)
    image = ax.imshow(direction_rmse, origin="lower", aspect="auto", interpolation="nearest", cmap="viridis")
    ax.set_xlabel("light index")
    ax.set_ylabel("view index")
    fig.colorbar(image, ax=ax, label="RMSE over texels and channels")
    ax.set_title(f"per-direction error at k = {S.size}", fontsize=9)
    if with_angles:
        ax = fig.add_subplot(1, 2, 2)
        for angles, values, label, marker in ((np.asarray(view_theta), direction_rmse, "view", "o"),
                                              (np.asarray(light_theta), direction_rmse.T, "light", "s")):
            thetas = np.unique(angles)
            # Mean square over the other direction and every direction of this ring, then the root.
            ring = [np.sqrt(np.mean(np.square(values[angles == t]))) for t in thetas]
            ax.plot(thetas, ring, marker + "-", label=f"by {label} elevation")
        ax.set_xlabel("elevation theta (degrees)")
        ax.set_ylabel("RMSE over texels, channels and the other direction")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title("error by elevation", fontsize=9)
    fig.suptitle(title, fontsize=9)
    written.append(_save(fig, out_dir / "direction_error.png", inputs))
    return written
