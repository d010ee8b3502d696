"""Angular interpolation over a sampled direction set: a Delaunay triangulation in parabolic coordinates.

A direction set (the views or the lights of a BTF) is mapped to the unit disc by the parabolic map
``(x, y) / (1 + z)`` (:func:`btfdist.model.directions.to_parabolic`) and triangulated (Delaunay, once per set,
cached). A ring of :data:`RING_POINTS` virtual points just outside the unit circle, at radius
``1 / cos(pi / RING_POINTS)`` so that the polygon they span contains the whole disc, closes the mesh: every
direction of the upper hemisphere (the horizon included) lies in a triangle. A ring point takes the value of
the sampled direction nearest to the horizon direction at its azimuth, so beyond the last sampled elevation
the BTF is extended by the values of its outermost samples (a clamp toward the horizon, never an
extrapolation).

A query is located with a uniform grid of cells over the mesh: each cell lists the triangles whose bounding
box meets it, and the query takes, of its cell's candidates, the triangle in which its smallest barycentric
weight is largest (inside the triangle that weight is >= 0; on an edge two triangles give the same weights).
Weights are then clamped to >= 0, snapped to exactly 0 or 1 within :data:`SNAP` and renormalized to sum 1,
so at a sampled direction the weights are exactly one 1 and two 0. The browser viewer
(:mod:`btfdist.viz.viewer`) ships the same tables to its shader and applies the same rule.

The arrays work with NumPy or CuPy: :meth:`DirectionMesh.locate` computes in the namespace of its input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..errors import QueryError
from .directions import to_parabolic, to_vectors

__all__ = ["GRID_CELLS", "RING_POINTS", "SNAP", "DirectionMesh", "check_directions", "mesh_for", "namespace_of"]

#: Virtual points of the closing ring beyond the horizon.
RING_POINTS = 36
#: Cells of the lookup grid along each axis.
GRID_CELLS = 128
#: Barycentric weights within this of 0 (or of 1) are snapped to it.
SNAP = 1e-9
#: A query counts as inside a triangle when its smallest barycentric weight is at least ``-INSIDE``.
INSIDE = 1e-12
#: A direction's length may differ from 1 by this much (it is then normalized); more is an error.
UNIT_TOLERANCE = 1e-3
#: A direction with z down to -HORIZON_TOLERANCE counts as on the horizon (rounding of a grazing vector).
HORIZON_TOLERANCE = 1e-6


def namespace_of(array):
    """``cupy`` for a CuPy array, else ``numpy``.

    Parameters
    ----------
    array : array-like

    Returns
    -------
    module
    """
    if type(array).__module__.startswith("cupy"):
        import cupy

        return cupy
    return np


def check_directions(dirs, what: str = "directions", *, horizon: str = "error"):
    """Directions as float64 unit vectors of shape (..., 3), checked.

    Parameters
    ----------
    dirs : array-like of shape (..., 3)
        Vectors in the surface frame (z = normal), NumPy or CuPy.
    what : str
        Their name, for messages ("light_dirs").
    horizon : {"error", "clamp"}
        A direction below the horizon (z < 0): an error, or moved onto the horizon (z set to 0 and the
        vector renormalized; straight down stays an error).

    Returns
    -------
    array of shape (..., 3), float64, in the input's namespace
        Normalized (lengths within :data:`UNIT_TOLERANCE` of 1 are accepted and normalized).

    Raises
    ------
    QueryError
        A wrong shape, a NaN or infinite entry, a length not within :data:`UNIT_TOLERANCE` of 1, or (with
        ``horizon="error"``) z below ``-HORIZON_TOLERANCE``; the message names the first such entry.

    Examples
    --------
    >>> check_directions([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]]).tolist()
    [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]]
    >>> check_directions([[0.0, 0.0, 2.0]], "light_dirs")
    Traceback (most recent call last):
    ...
    btfdist.errors.QueryError: light_dirs[0] = [0, 0, 2] has length 2, not 1 (give unit vectors)
    """
    if horizon not in ("error", "clamp"):
        raise ValueError(f"horizon must be 'error' or 'clamp', got {horizon!r}")
    xp = namespace_of(dirs)
    d = xp.asarray(dirs, dtype=xp.float64)
    if d.ndim == 0 or d.shape[-1] != 3:
        raise QueryError(f"{what} must have shape (..., 3) (x, y, z vectors), got {tuple(d.shape)}")
    flat = d.reshape(-1, 3)
    if flat.shape[0] == 0:
        return d

    def first(mask) -> tuple[int, str]:
        i = int(xp.argmax(mask))
        index = np.unravel_index(i, d.shape[:-1]) if d.ndim > 1 else ()
        label = f"{what}[{', '.join(str(int(j)) for j in index)}]" if index else what
        return i, label

    bad = ~xp.isfinite(flat).all(axis=1)
    if bool(bad.any()):
        i, label = first(bad)
        raise QueryError(f"{label} = {_fmt(flat[i])} is not finite (NaN or infinite)")
    norm = xp.sqrt((flat * flat).sum(axis=1))
    bad = xp.abs(norm - 1.0) > UNIT_TOLERANCE
    if bool(bad.any()):
        i, label = first(bad)
        raise QueryError(f"{label} = {_fmt(flat[i])} has length {float(norm[i]):.6g}, not 1 (give unit vectors)")
    flat = flat / norm[:, None]
    below = flat[:, 2] < -HORIZON_TOLERANCE
    if bool(below.any()):
        if horizon == "error":
            i, label = first(below)
            raise QueryError(f"{label} = {_fmt(flat[i])} is below the horizon (z < 0); directions are in the "
                             f"surface frame with z the normal (or pass horizon='clamp')")
        xy = xp.sqrt((flat[:, :2] ** 2).sum(axis=1))
        straight = below & (xy < 1e-12)
        if bool(straight.any()):
            i, label = first(straight)
            raise QueryError(f"{label} = {_fmt(flat[i])} points straight down: no horizon direction to clamp to")
        clamped = xp.concatenate([flat[:, :2] / xp.where(xy > 0, xy, 1.0)[:, None], xp.zeros_like(flat[:, 2:])], 1)
        flat = xp.where(below[:, None], clamped, flat)
    flat = xp.concatenate([flat[:, :2], xp.maximum(flat[:, 2:], 0.0)], axis=1)
    return flat.reshape(d.shape)


def _fmt(vector) -> str:
    return "[" + ", ".join(f"{float(v):.6g}" for v in vector.tolist()) + "]"


@dataclass(frozen=True, eq=False)
class DirectionMesh:
    """The triangulated direction set of one axis (views or lights) and its lookup grid.

    Build it with :func:`mesh_for` (cached per set).

    Parameters
    ----------
    points : numpy.ndarray of shape (n_vertices, 2)
        Parabolic coordinates of the vertices: the samples, then the ring.
    source : numpy.ndarray of int, shape (n_vertices,)
        The sample whose value each vertex takes (itself for a sample, the nearest one for a ring point).
    triangles : numpy.ndarray of int, shape (n_triangles, 3)
        Vertex indices of each triangle.
    origin : numpy.ndarray of shape (n_triangles + 1, 2)
        The first vertex of each triangle, then a far-away sentinel (the padding of :attr:`cells`).
    inverse : numpy.ndarray of shape (n_triangles + 1, 4)
        Per triangle, the inverse of ``[b - a, c - a]``, row-major: ``(w_b, w_c) = inverse @ (q - a)``,
        ``w_a = 1 - w_b - w_c``.
    cells : numpy.ndarray of int32, shape (GRID_CELLS * GRID_CELLS, n_candidates)
        Per cell (row-major, y then x), its candidate triangles, most of the cell covered first, padded with
        the sentinel ``n_triangles``.
    lo, step : float
        The grid covers ``[lo, lo + GRID_CELLS * step)`` along both axes.
    n_samples : int
        Sampled directions (vertices ``0 .. n_samples - 1``).
    """

    points: np.ndarray
    source: np.ndarray
    triangles: np.ndarray
    origin: np.ndarray
    inverse: np.ndarray
    cells: np.ndarray
    lo: float
    step: float
    n_samples: int

    @property
    def n_triangles(self) -> int:
        """Triangles of the mesh (without the sentinel)."""
        return int(self.triangles.shape[0])

    def _device(self, xp):
        """The lookup arrays in namespace ``xp`` (copied to the device once per mesh)."""
        if xp is np:
            return self.origin, self.inverse, self.cells, self.triangles, self.source
        cache = self.__dict__.setdefault("_on_device", {})
        if "arrays" not in cache:
            cache["arrays"] = tuple(xp.asarray(a) for a in (self.origin, self.inverse, self.cells, self.triangles,
                                                             self.source))
        return cache["arrays"]

    def locate(self, vectors):
        """The triangle and the barycentric weights of each direction.

        Of the candidates of the query's grid cell (ordered by how much of the cell each covers), the first
        in which every weight is >= ``-INSIDE`` wins; where none is, the one whose smallest weight is largest.

        Parameters
        ----------
        vectors : array of shape (P, 3)
            Unit vectors of the upper hemisphere (:func:`check_directions`), NumPy or CuPy.

        Returns
        -------
        triangle : array of int, shape (P,)
        weights : array of float64, shape (P, 3)
            Non-negative, summing to 1, on the triangle's vertices in order.
        """
        xp = namespace_of(vectors)
        origin, inverse, cells, _, _ = self._device(xp)
        v = xp.asarray(vectors, dtype=xp.float64)
        q = v[:, :2] / (1.0 + v[:, 2:3])
        cell = xp.clip(xp.floor((q - self.lo) / self.step).astype(xp.int64), 0, GRID_CELLS - 1)
        cand = cells[cell[:, 1] * GRID_CELLS + cell[:, 0]]                      # (P, C)
        n, width = cand.shape
        if xp is np:   # candidate by candidate, only for the queries not yet inside one (most are after one)
            tri = cand[:, 0].astype(np.int64)
            w = _bary(q, origin[tri], inverse[tri], xp)
            best = w.min(axis=1)
            todo = np.flatnonzero(best < -INSIDE)
            for c in range(1, width):
                if todo.size == 0:
                    break
                t = cand[todo, c].astype(np.int64)
                wc = _bary(q[todo], origin[t], inverse[t], xp)
                score = wc.min(axis=1)
                better = score > best[todo]
                sel = todo[better]
                tri[sel], w[sel], best[sel] = t[better], wc[better], score[better]
                todo = todo[score < -INSIDE]
        else:          # every candidate at once: first inside, else largest smallest weight (the same choice)
            t = cand.astype(xp.int64)
            d = q[:, None, :] - origin[t]
            inv = inverse[t]
            wb = inv[..., 0] * d[..., 0] + inv[..., 1] * d[..., 1]
            wc = inv[..., 2] * d[..., 0] + inv[..., 3] * d[..., 1]
            wa = 1.0 - wb - wc
            score = xp.minimum(xp.minimum(wa, wb), wc)
            order = xp.arange(width, 0, -1, dtype=xp.float64)[None, :]
            key = xp.where(score >= -INSIDE, 10.0 + order, score)
            pick = xp.argmax(key, axis=1)
            rows = xp.arange(n)
            w = xp.stack([wa[rows, pick], wb[rows, pick], wc[rows, pick]], axis=1)
            tri = t[rows, pick]
        return tri, _normalize(w, xp)

    def weights(self, vectors):
        """The three samples and their weights for each direction (a ring vertex counts as its source sample).

        Parameters
        ----------
        vectors : array of shape (P, 3)
            Unit vectors of the upper hemisphere, NumPy or CuPy.

        Returns
        -------
        samples : array of int64, shape (P, 3)
            Indices into the direction set (two may be equal where a ring point stands in for a sample).
        weights : array of float64, shape (P, 3)
            Non-negative, summing to 1.
        """
        xp = namespace_of(vectors)
        _, _, _, triangles, source = self._device(xp)
        tri, w = self.locate(vectors)
        return source[triangles[tri]].astype(xp.int64), w

    def dense_weights(self, vectors):
        """The weight of every sample for each direction (zeros but for at most three).

        Parameters
        ----------
        vectors : array of shape (P, 3)
            Unit vectors (NumPy).

        Returns
        -------
        numpy.ndarray of shape (P, n_samples)
        """
        samples, w = self.weights(np.asarray(vectors))
        out = np.zeros((samples.shape[0], self.n_samples))
        np.add.at(out, (np.arange(samples.shape[0])[:, None], samples), w)
        return out

    def tables(self) -> dict:
        """The lookup tables as plain lists (what the browser viewer's shader reads).

        Returns
        -------
        dict
            ``origin``, ``inverse`` (row-major 2 x 2 per triangle), ``samples`` (the three source samples of
            each triangle), ``cells``, ``n_candidates``, ``lo``, ``step``, ``grid`` and ``n_triangles``
            (sentinel included in the arrays).
        """
        samples = self.source[self.triangles]
        samples = np.vstack([samples, np.zeros((1, 3), dtype=samples.dtype)])
        return {"origin": self.origin.ravel().tolist(), "inverse": self.inverse.ravel().tolist(),
                "samples": samples.ravel().astype(int).tolist(), "cells": self.cells.ravel().astype(int).tolist(),
                "n_candidates": int(self.cells.shape[1]), "lo": self.lo, "step": self.step, "grid": GRID_CELLS,
                "n_triangles": self.n_triangles + 1}


def _bary(q, origin, inverse, xp):
    """Barycentric weights (P, 3) of points ``q`` in triangles given by their first vertex and inverse edges."""
    d = q - origin
    wb = inverse[:, 0] * d[:, 0] + inverse[:, 1] * d[:, 1]
    wc = inverse[:, 2] * d[:, 0] + inverse[:, 3] * d[:, 1]
    return xp.stack([1.0 - wb - wc, wb, wc], axis=1)


def _normalize(w, xp):
    """Clamp to [0, 1], snap within SNAP of 0 or 1, renormalize to sum 1."""
    w = xp.clip(w, 0.0, 1.0)
    w = xp.where(w < SNAP, 0.0, w)
    w = xp.where(w > 1.0 - SNAP, 1.0, w)
    return w / w.sum(axis=1, keepdims=True)


@lru_cache(maxsize=32)
def _cached(theta: tuple, phi: tuple) -> DirectionMesh:
    from scipy.spatial import Delaunay

    samples = to_parabolic(np.asarray(theta), np.asarray(phi)).reshape(-1, 2)
    n = samples.shape[0]
    radius = 1.0 / math.cos(math.pi / RING_POINTS)
    angles = (np.arange(RING_POINTS) + 0.5) * (2 * math.pi / RING_POINTS)
    ring = radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    horizon = np.stack([np.cos(angles), np.sin(angles), np.zeros(RING_POINTS)], axis=1)
    nearest = np.argmax(horizon @ to_vectors(np.asarray(theta), np.asarray(phi)).reshape(-1, 3).T, axis=1)
    points = np.vstack([samples, ring])
    source = np.concatenate([np.arange(n), nearest]).astype(np.int64)
    triangles = Delaunay(points).simplices.astype(np.int64)
    a, b, c = (points[triangles[:, i]] for i in range(3))
    edges = np.stack([b - a, c - a], axis=2)                     # columns b - a, c - a
    det = np.linalg.det(edges)
    keep = np.abs(det) > 1e-14                                   # Qhull never returns flat triangles; be safe
    triangles, a, edges = triangles[keep], a[keep], edges[keep]
    inverse = np.linalg.inv(edges).reshape(-1, 4)
    # the sentinel: far away, so its smallest weight is hugely negative for any query
    origin = np.vstack([a, [[1e6, 1e6]]])
    inverse = np.vstack([inverse, [[1.0, 0.0, 0.0, 1.0]]])
    lo = -radius * (1 + 1e-6)
    step = -2 * lo / GRID_CELLS
    pts = points[triangles]                                      # (T, 3, 2)
    cmin = np.clip(np.floor((pts.min(axis=1) - lo) / step - 1e-9).astype(int), 0, GRID_CELLS - 1)
    cmax = np.clip(np.floor((pts.max(axis=1) - lo) / step + 1e-9).astype(int), 0, GRID_CELLS - 1)
    sub = (np.arange(8) + 0.5) / 8                               # 8 x 8 probes per cell rank the candidates
    lists = [[] for _ in range(GRID_CELLS * GRID_CELLS)]
    for t in range(triangles.shape[0]):
        ys, xs = np.arange(cmin[t, 1], cmax[t, 1] + 1), np.arange(cmin[t, 0], cmax[t, 0] + 1)
        py = lo + step * (ys[:, None] + sub[None, :]).ravel()
        px = lo + step * (xs[:, None] + sub[None, :]).ravel()
        grid = np.stack(np.meshgrid(px, py), axis=-1).reshape(-1, 2)
        w = _bary(grid, origin[t:t + 1], inverse[t:t + 1], np)
        inside = (w.min(axis=1) >= -1e-12).reshape(ys.size, 8, xs.size, 8).sum(axis=(1, 3))
        for iy, cy in enumerate(ys):
            for ix, cx in enumerate(xs):
                lists[cy * GRID_CELLS + cx].append((-int(inside[iy, ix]), t))
    width = max(len(lst) for lst in lists)
    cells = np.full((GRID_CELLS * GRID_CELLS, width), triangles.shape[0], dtype=np.int32)
    for i, lst in enumerate(lists):
        cells[i, :len(lst)] = [t for _, t in sorted(lst)]
    for arr in (points, source, triangles, origin, inverse, cells):
        arr.flags.writeable = False
    return DirectionMesh(points, source, triangles, origin, inverse, cells, float(lo), float(step), n)


def mesh_for(theta, phi) -> DirectionMesh:
    """The (cached) mesh of a direction set given by its angles in degrees.

    Parameters
    ----------
    theta, phi : array-like of shape (n,)
        The sampled directions, degrees (theta from the normal, phi from +x).

    Returns
    -------
    DirectionMesh

    Examples
    --------
    >>> from btfdist.model.directions import UBO2003
    >>> mesh = mesh_for(UBO2003.theta, UBO2003.phi)
    >>> samples, w = mesh.weights(UBO2003.vectors()[5:6])
    >>> int(samples[0][w[0] == 1.0][0]), float(w.sum())
    (5, 1.0)
    """
    theta = tuple(float(t) for t in np.asarray(theta, dtype=np.float64).ravel())
    phi = tuple(float(p) for p in np.asarray(phi, dtype=np.float64).ravel())
    if len(theta) != len(phi) or not theta:
        raise ValueError(f"a direction set needs as many theta as phi values (got {len(theta)} and {len(phi)})")
    return _cached(theta, phi)
