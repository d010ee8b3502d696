"""Only the part of a BTF a scene uses: a texel crop and subsets of the views and lights.

Store chunks hold every view, light and channel of a tile of texels (the layout's contract), so:

- a texel crop reads only the chunks that overlap it (a chunk the crop cuts is read whole and sliced);
- a view or light subset cannot save reads in this layout: every chunk read holds all directions, and the
  rows outside the subset are dropped after reading. It still restricts the model (fewer rows: smaller U,
  less compute per block, and the components spent only on the directions the scene renders).

:class:`btfdist.io.crop.CroppedStore` does both on top of :class:`~btfdist.io.chunks.ChunkStore` (host or GPU), and counts
the bytes of the chunk files it reads.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Crop", "parse_indices", "parse_texels"]


def _slice_text(text: str, size: int, what: str) -> slice:
    m = re.fullmatch(r"\s*(-?\d*)\s*:\s*(-?\d*)\s*", text)
    if not m:
        raise ValueError(f"{what} {text!r} is not a range A:B")
    start = int(m.group(1)) if m.group(1) else 0
    stop = int(m.group(2)) if m.group(2) else size
    return _check_slice(slice(start, stop), size, what)


def _check_slice(s: slice, size: int, what: str) -> slice:
    if s.step not in (None, 1):
        raise ValueError(f"{what} {s.start}:{s.stop}:{s.step}: steps are not supported")
    start = 0 if s.start is None else int(s.start)
    stop = size if s.stop is None else int(s.stop)
    if not (0 <= start < stop <= size):
        raise IndexError(f"{what} {start}:{stop} is not a non-empty range inside [0, {size})")
    return slice(start, stop)


def parse_texels(texels, ny: int, nx: int) -> tuple[slice, slice] | None:
    """``"Y0:Y1,X0:X1"`` (or a pair of slices) as two checked slices; None for None.

    Parameters
    ----------
    texels : str, (slice, slice) or None
        The crop: rows, then columns.
    ny, nx : int
        The BTF's texel rows and columns.

    Returns
    -------
    (slice, slice) or None
        Non-empty ranges inside the BTF.

    Raises
    ------
    ValueError, IndexError
        Malformed, or out of range / empty.

    >>> parse_texels("2:6,0:4", 8, 8)
    (slice(2, 6, None), slice(0, 4, None))
    >>> parse_texels("2:6", 8, 8)
    Traceback (most recent call last):
    ...
    ValueError: texels '2:6' must be Y0:Y1,X0:X1 (rows, then columns)
    """
    if texels is None:
        return None
    if isinstance(texels, str):
        parts = texels.split(",")
        if len(parts) != 2:
            raise ValueError(f"texels {texels!r} must be Y0:Y1,X0:X1 (rows, then columns)")
        return _slice_text(parts[0], ny, "texel rows"), _slice_text(parts[1], nx, "texel columns")
    ys, xs = texels
    return _check_slice(ys, ny, "texel rows"), _check_slice(xs, nx, "texel columns")


def parse_indices(selector, size: int, what: str) -> np.ndarray | None:
    """Indices from ``"0:10,20,31"`` (ranges and single indices), a slice or a sequence of ints; None for None.

    They must be increasing without repeats (the order of the rows in the model follows the store's).

    Parameters
    ----------
    selector : str, slice, sequence of int or None
        What to keep.
    size : int
        Length of the axis.
    what : str
        The axis's name, for messages ("views").

    Returns
    -------
    numpy.ndarray of int64 or None
        The indices.

    Raises
    ------
    ValueError, IndexError, TypeError
        Malformed, not increasing, empty or out of range.

    >>> parse_indices("0:3,7", 10, "views").tolist()
    [0, 1, 2, 7]
    >>> parse_indices([3, 1], 10, "views")
    Traceback (most recent call last):
    ...
    ValueError: views must be increasing without repeats, got [3, 1]
    """
    if selector is None:
        return None
    if isinstance(selector, str):
        parts = []
        for piece in selector.split(","):
            piece = piece.strip()
            if ":" in piece:
                s = _slice_text(piece, size, what)
                parts.extend(range(s.start, s.stop))
            elif re.fullmatch(r"\d+", piece):
                parts.append(int(piece))
            else:
                raise ValueError(f"{what} {selector!r}: {piece!r} is not an index or a range A:B")
        idx = np.asarray(parts, dtype=np.int64)
    elif isinstance(selector, slice):
        s = _check_slice(selector, size, what)
        idx = np.arange(s.start, s.stop)
    else:
        idx = np.atleast_1d(np.asarray(selector))
        if idx.dtype.kind not in "iu":
            raise TypeError(f"{what} must be integer indices, got {selector!r}")
        idx = idx.astype(np.int64)
    if idx.size == 0:
        raise ValueError(f"{what} selects nothing")
    bad = idx[(idx < 0) | (idx >= size)]
    if bad.size:
        raise IndexError(f"{what}: index {int(bad[0])} is out of range [0, {size})")
    if np.any(np.diff(idx) <= 0):
        raise ValueError(f"{what} must be increasing without repeats, got {idx.tolist()}")
    return idx


@dataclass(frozen=True)
class Crop:
    """A texel rectangle and view / light subsets of a raw BTF (None: all of that axis).

    Parameters
    ----------
    y, x : slice
        Texel rows and columns (always set; the whole axis when not cropped).
    views, lights : numpy.ndarray or None
        Increasing indices into the raw BTF's views and lights.
    shape : tuple
        The raw BTF's (view, light, channel, y, x) shape.
    raw_tile : tuple of int
        The raw store's chunk tile (ty, tx) (set by :meth:`with_layout`).
    itemsize : int
        Bytes per value of the raw store.
    """

    y: slice
    x: slice
    views: np.ndarray | None
    lights: np.ndarray | None
    shape: tuple = field(default=())
    raw_tile: tuple = field(default=(1, 1), compare=False)
    itemsize: int = field(default=4, compare=False)

    @classmethod
    def from_options(cls, shape, texels=None, views=None, lights=None) -> Crop | None:
        """Checked crop from ``compress``'s options, or None if none is given (or they select everything)."""
        n_view, n_light, _, ny, nx = shape
        tex = parse_texels(texels, ny, nx)
        v = parse_indices(views, n_view, "views")
        l_ = parse_indices(lights, n_light, "lights")
        ys, xs = tex if tex is not None else (slice(0, ny), slice(0, nx))
        if v is not None and v.size == n_view:
            v = None   # every view, in order: no subset
        if l_ is not None and l_.size == n_light:
            l_ = None
        crop = cls(ys, xs, v, l_, tuple(int(s) for s in shape))
        return None if crop.is_everything else crop

    def with_layout(self, ds) -> Crop:
        """The same crop, knowing the raw store's chunk tile and dtype (for :meth:`bytes_read`).

        Parameters
        ----------
        ds : xarray.Dataset
            The raw (uncropped) BTF.

        Returns
        -------
        Crop
        """
        data = ds["btf"].data
        tile = (data.chunks[3][0], data.chunks[4][0]) if hasattr(data, "chunks") and data.chunks else self.shape[3:]
        return dataclasses.replace(self, raw_tile=tuple(int(t) for t in tile), itemsize=int(ds["btf"].dtype.itemsize))

    @classmethod
    def from_attrs(cls, record: dict, shape) -> Crop:
        """The crop a compressed BTF recorded (attrs ``crop``), checked against the raw BTF's shape."""
        if tuple(record["raw_shape"]) != tuple(int(s) for s in shape):
            raise ValueError(f"the compressed BTF was cropped from a raw BTF of shape {tuple(record['raw_shape'])}, "
                             f"not {tuple(shape)}")
        y0, y1, x0, x1 = record["texels"]
        return cls(slice(y0, y1), slice(x0, x1),
                   None if record["views"] is None else np.asarray(record["views"], dtype=np.int64),
                   None if record["lights"] is None else np.asarray(record["lights"], dtype=np.int64),
                   tuple(int(s) for s in shape))

    @property
    def is_everything(self) -> bool:
        _, _, _, ny, nx = self.shape
        return (self.views is None and self.lights is None and self.y == slice(0, ny) and self.x == slice(0, nx))

    def record(self) -> dict:
        """JSON attrs: what was kept, in the raw BTF's indices.

        Returns
        -------
        dict
            ``texels`` [y0, y1, x0, x1], ``views``, ``lights`` (None: all), ``raw_shape``, ``raw_bytes``.
        """
        return {"texels": [self.y.start, self.y.stop, self.x.start, self.x.stop],
                "views": None if self.views is None else self.views.tolist(),
                "lights": None if self.lights is None else self.lights.tolist(),
                "raw_shape": list(self.shape), "raw_bytes": int(np.prod(self.shape)) * self.itemsize}

    def apply(self, ds):
        """The cropped Dataset (lazy; the raw coordinates keep the original positions and directions).

        Parameters
        ----------
        ds : xarray.Dataset
            The raw BTF.

        Returns
        -------
        xarray.Dataset
        """
        sel = {"y": self.y, "x": self.x}
        if self.views is not None:
            sel["view"] = self.views
        if self.lights is not None:
            sel["light"] = self.lights
        return ds.isel(sel)

    def bytes_read(self, store, blocks, ds) -> int:
        """Bytes one pass over ``blocks`` (in crop coordinates) reads: the chunk files it touches (a
        :class:`~btfdist.io.crop.CroppedStore`), else the decoded size of the raw chunks that overlap the crop (what
        zarr-python reads: whole chunks).

        Parameters
        ----------
        store : btfdist.io.crop.CroppedStore or None
            The chunk reader the blocks use, if any.
        blocks : list of btfdist.graph.blocks.Block
            The blocks of one pass.
        ds : xarray.Dataset
            The cropped BTF.

        Returns
        -------
        int
        """
        if store is not None and hasattr(store, "bytes_read"):   # a CroppedStore counts its own reads
            return store.bytes_read(blocks)
        n_view, n_light, n_channel, ny, nx = self.shape
        ty, tx = self.raw_tile
        touched_y = -(-self.y.stop // ty) - self.y.start // ty
        touched_x = -(-self.x.stop // tx) - self.x.start // tx
        return int(touched_y * touched_x * n_view * n_light * n_channel * ty * tx * self.itemsize)

    def rows(self) -> np.ndarray | None:
        """Rows of the raw matrix M (view, light, channel in C order) that the crop keeps.

        Returns
        -------
        numpy.ndarray or None
            None: all rows.
        """
        if self.views is None and self.lights is None:
            return None
        n_view, n_light, n_channel = self.shape[:3]
        v = np.arange(n_view) if self.views is None else self.views
        l_ = np.arange(n_light) if self.lights is None else self.lights
        return ((v[:, None, None] * n_light + l_[None, :, None]) * n_channel
                + np.arange(n_channel)[None, None, :]).ravel()


