"""Texels of a compressed or raw BTF: bilinear weights of texture points (wrapping or clamped) and rows of a
per-texel array read chunk by chunk (:class:`TexelRows`)."""

from __future__ import annotations

import threading

import numpy as np

from .mesh import namespace_of

__all__ = ["ADDRESS_MODES", "TEXEL_SNAP", "TexelRows", "texel_weights"]

#: How a texture coordinate outside [0, 1) is read: ``"wrap"`` (tiling) or ``"clamp"`` (to the edge).
ADDRESS_MODES = ("wrap", "clamp")
#: A bilinear weight within this of 0 or 1 is snapped to it (texel centres decode exactly).
TEXEL_SNAP = 1e-9


def texel_weights(uv, ny: int, nx: int, address: str = "wrap"):
    """The 4 texels and bilinear weights of each texture point.

    Parameters
    ----------
    uv : array of shape (P, 2)
        Texture coordinates (u along x, v along y), NumPy or CuPy; finite.
    ny, nx : int
        The texture's size in texels.
    address : {"wrap", "clamp"}
        ``"wrap"``: the texture tiles the plane (coordinates are taken modulo 1, and the texels next to an
        edge blend with the opposite edge); ``"clamp"``: coordinates are clamped to the texel centres of the
        edge.

    Returns
    -------
    texels : array of int64, shape (P, 4)
        Flat texel indices ``y * nx + x`` of (y0, x0), (y0, x1), (y1, x0), (y1, x1).
    weights : array of float64, shape (P, 4)
        Non-negative, summing to 1.

    Examples
    --------
    >>> t, w = texel_weights(np.array([[0.5 / 4, 0.5 / 2], [0.0, 0.25]]), 2, 4)
    >>> t.tolist(), w.tolist()
    ([[0, 1, 4, 5], [3, 0, 7, 4]], [[1.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.0, 0.0]])
    """
    if address not in ADDRESS_MODES:
        raise ValueError(f"address must be one of {ADDRESS_MODES}, got {address!r}")
    xp = namespace_of(uv)
    uv = xp.asarray(uv, dtype=xp.float64)

    def axis(coord, size):
        pos = coord * size - 0.5
        if address == "clamp":
            pos = xp.clip(pos, 0.0, size - 1.0)
        i0 = xp.floor(pos)
        f = pos - i0
        up = f > 1.0 - TEXEL_SNAP
        i0 = xp.where(up, i0 + 1, i0)
        f = xp.where(up | (f < TEXEL_SNAP), 0.0, f)
        i0 = i0.astype(xp.int64)
        if address == "wrap":
            i0 = i0 % size
            i1 = (i0 + 1) % size
        else:
            i0 = xp.minimum(i0, size - 1)
            i1 = xp.minimum(i0 + 1, size - 1)
        return i0, i1, f

    x0, x1, fx = axis(uv[:, 0], nx)
    y0, y1, fy = axis(uv[:, 1], ny)
    texels = xp.stack([y0 * nx + x0, y0 * nx + x1, y1 * nx + x0, y1 * nx + x1], axis=1)
    weights = xp.stack([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx], axis=1)
    return texels, weights


class TexelRows:
    """Rows of a per-texel array ``A[y, x, ...]`` (NumPy, CuPy or dask), read only where asked, each chunk once.

    Parameters
    ----------
    data : array of shape (ny, nx, ...)
        V, weights or labels; a dask array is read chunk by chunk as queries touch its chunks.
    xp : module
        The namespace the rows are returned in.
    dtype : numpy dtype, optional
        Cast the rows to it.
    """

    def __init__(self, data, xp, dtype=None):
        self.ny, self.nx = int(data.shape[0]), int(data.shape[1])
        self.tail = tuple(int(s) for s in data.shape[2:])
        self.xp, self.dtype = xp, dtype
        self._data = data
        self._full = None
        self._cache: dict = {}
        self._lock = threading.Lock()   # threads of one decode may ask for chunks at once
        if not hasattr(data, "dask"):
            self._full = self._convert(data).reshape((self.ny * self.nx,) + self.tail)
        else:
            self._ybounds = np.cumsum((0,) + tuple(data.chunks[0]))
            self._xbounds = np.cumsum((0,) + tuple(data.chunks[1]))
        self.chunks_read = 0

    def _convert(self, block):
        block = self.xp.asarray(block)
        return block if self.dtype is None else block.astype(self.dtype, copy=False)

    @property
    def loaded(self) -> bool:
        """Whether every chunk is in memory."""
        return self._full is not None

    def load(self) -> TexelRows:
        """Read every chunk now (a render that covers the whole texture does).

        Returns
        -------
        TexelRows
            ``self``.
        """
        if self._full is None:
            self.take(self.xp.arange(self.ny * self.nx))
        return self

    def take(self, flat):
        """The rows of the flat texel indices ``flat`` (any shape), reading the chunks they need.

        Parameters
        ----------
        flat : array of int
            ``y * nx + x``.

        Returns
        -------
        array of shape ``flat.shape + tail``
        """
        if self._full is not None:
            return self._full[flat]
        with self._lock:
            return self._take_chunked(flat)

    def _take_chunked(self, flat):
        xp = self.xp
        if self._full is not None:
            return self._full[flat]
        import dask

        host = np.asarray(flat.get() if hasattr(flat, "get") else flat).ravel()
        iy = np.searchsorted(self._ybounds, host // self.nx, side="right") - 1
        ix = np.searchsorted(self._xbounds, host % self.nx, side="right") - 1
        n_x = len(self._xbounds) - 1
        touched = np.unique(iy * n_x + ix)
        missing = [int(c) for c in touched if int(c) not in self._cache]
        if missing:
            blocks = [self._data.blocks[c // n_x, c % n_x] for c in missing]
            for c, block in zip(missing, dask.compute(*blocks)):
                self._cache[c] = self._convert(block)
            self.chunks_read += len(missing)
        n_chunks = (len(self._ybounds) - 1) * n_x
        if len(self._cache) == n_chunks:       # everything read: one array, and no more bookkeeping
            rows = [xp.concatenate([self._cache[i * n_x + j] for j in range(n_x)], axis=1)
                    for i in range(len(self._ybounds) - 1)]
            self._full = xp.concatenate(rows, axis=0).reshape((self.ny * self.nx,) + self.tail)
            self._cache.clear()
            return self._full[flat]
        offsets, parts, start = {}, [], 0
        for c in touched.tolist():
            block = self._cache[c]
            offsets[c] = start
            parts.append(block.reshape((-1,) + self.tail))
            start += parts[-1].shape[0]
        compact = xp.concatenate(parts, axis=0)
        base = np.array([offsets[int(c)] for c in touched])
        chunk = iy * n_x + ix
        pos = np.searchsorted(touched, chunk)
        width = (self._xbounds[ix + 1] - self._xbounds[ix])
        local = base[pos] + (host // self.nx - self._ybounds[iy]) * width + (host % self.nx - self._xbounds[ix])
        return compact[xp.asarray(local.reshape(np.shape(flat)))]
