"""Direction sets drawn: the parabolic map of a set with its theta rings (:func:`draw_directions`,
:func:`plot_directions`)."""

from __future__ import annotations
import numpy as np
from ..model.directions import DirectionSet, direction_set


def draw_directions(ax, dirset: DirectionSet, *, highlight=(), title: str | None = None, size: float = 12.0):
    """Draw ``dirset`` on a matplotlib axis as a parabolic-map scatter with theta rings every 15 degrees.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        Where to draw.
    dirset : btfdist.model.directions.DirectionSet
        The directions.
    highlight : sequence of (int, str)
        Directions ``(index, label)`` marked and labelled on top.
    title : str, optional
        The axis title.
    size : float, default 12.0
        Marker size.
    """
    circle = np.linspace(0.0, 2.0 * np.pi, 361)
    for t in (15, 30, 45, 60, 75, 90):
        r = np.tan(np.deg2rad(t) / 2.0)
        ax.plot(r * np.cos(circle), r * np.sin(circle), color="0.85" if t < 90 else "0.4", lw=0.8, zorder=0)
        if t < 90:
            ax.text(r * np.cos(np.pi / 4), r * np.sin(np.pi / 4), f"{t}°", fontsize=6, color="0.55")
    uv = dirset.parabolic()
    ax.scatter(uv[:, 0], uv[:, 1], s=size, c=dirset.theta, cmap="viridis", vmin=0, vmax=90, zorder=2)
    for index, label in highlight:
        ax.scatter(uv[index, 0], uv[index, 1], s=size * 5, facecolors="none", edgecolors="red", lw=1.2, zorder=3)
        ax.annotate(label, uv[index], xytext=(4, 4), textcoords="offset points", fontsize=7, color="red")
    ax.set_xlim(-1.08, 1.08)
    ax.set_ylim(-1.08, 1.08)
    ax.set_aspect("equal")
    ax.set_xlabel("u = x / (1 + z)")
    ax.set_ylabel("v = y / (1 + z)")
    ax.set_title(title or f"{dirset.name} ({len(dirset)} directions)", fontsize=9)


def plot_directions(dirset, path) -> None:
    """Write a PNG of a direction set on the parabolic map of the hemisphere.

    Parameters
    ----------
    dirset : DirectionSet or str
        The set, or a shipped name.
    path : str or path-like
        Output PNG.
    """
    from matplotlib.figure import Figure  # the object API needs no GUI backend (Agg)

    dirset = direction_set(dirset)
    fig = Figure(figsize=(4.5, 4.5), dpi=120)
    ax = fig.add_subplot()
    draw_directions(ax, dirset)
    fig.tight_layout()
    fig.savefig(path)
