"""Reading only the part of a store a crop needs (:class:`CroppedStore`), and the crop applied to an opened
raw BTF and its chunk reader (:func:`apply_crop`)."""

from __future__ import annotations
import os
from dataclasses import dataclass
from ..model.crop import Crop


@dataclass(frozen=True)
class CroppedStore:
    """A :class:`~btfdist.io.chunks.ChunkStore` seen through a :class:`Crop`: blocks are given in the
    crop's texel coordinates, read as whole chunks of the store and cut to the crop's texels and rows.

    Parameters
    ----------
    base : btfdist.io.chunks.ChunkStore
        The raw store's chunk files.
    crop : Crop
        What to keep.
    """

    base: object
    crop: Crop

    def __dask_tokenize__(self):
        return ("btfdist.CroppedStore", self.base.__dask_tokenize__(), self.crop.record())

    @property
    def dtype(self):
        """The store's dtype on disk."""
        return self.base.dtype

    def _aligned(self, ys: slice, xs: slice):
        ty, tx = self.base.chunk_shape[3:]
        ny, nx = self.base.shape[3:]
        gy = slice(self.crop.y.start + ys.start, self.crop.y.start + ys.stop)
        gx = slice(self.crop.x.start + xs.start, self.crop.x.start + xs.stop)
        ay = slice(gy.start // ty * ty, min(-(-gy.stop // ty) * ty, ny))
        ax = slice(gx.start // tx * tx, min(-(-gx.stop // tx) * tx, nx))
        return gy, gx, ay, ax

    def read_block(self, ys: slice, xs: slice, *, device: bool = False, threads: int | None = None):
        """The block of cropped texels ``ys`` x ``xs`` as an (m', by * bx) matrix (m' rows of the crop).

        Parameters
        ----------
        ys, xs : slice
            Texel rows and columns in the crop's coordinates.
        device : bool
            Return a CuPy array (read as :meth:`btfdist.io.chunks.ChunkStore.read_block` does).
        threads : int, optional
            Concurrent chunk reads.

        Returns
        -------
        numpy.ndarray or cupy.ndarray
        """
        gy, gx, ay, ax = self._aligned(ys, xs)
        block = self.base.read_block(ay, ax, device=device, threads=threads)
        block = block.reshape(block.shape[0], ay.stop - ay.start, ax.stop - ax.start)
        block = block[:, gy.start - ay.start:gy.stop - ay.start, gx.start - ax.start:gx.stop - ax.start]
        rows = self.crop.rows()
        if rows is not None:
            block = block[rows if not device else _on_device(rows)]
        by, bx = ys.stop - ys.start, xs.stop - xs.start
        return block.reshape(block.shape[0], by * bx)

    def bytes_read(self, blocks) -> int:
        """Bytes of the chunk files that reading ``blocks`` (crop coordinates) once touches, from their sizes
        on disk (a compressed chunk counts its compressed size).

        Parameters
        ----------
        blocks : list of btfdist.graph.blocks.Block
            Blocks in the crop's coordinates.

        Returns
        -------
        int
        """
        seen = set()
        total = 0
        for b in blocks:
            _, _, ay, ax = self._aligned(b.y, b.x)
            for ref in self.base.chunk_refs(ay, ax):
                if ref.path not in seen:
                    seen.add(ref.path)
                    total += os.stat(ref.path).st_size
        return total


def apply_crop(ds, store, crop: Crop | None):
    """``(ds, store, crop)`` restricted to ``crop`` (unchanged for None): the store, if any, becomes a
    :class:`CroppedStore`, the crop learns the raw layout (:meth:`Crop.with_layout`).

    Parameters
    ----------
    ds : xarray.Dataset
        The raw BTF.
    store : btfdist.io.chunks.ChunkStore or None
        Its chunk reader, if any.
    crop : Crop or None
        What to keep.

    Returns
    -------
    (xarray.Dataset, CroppedStore or None, Crop or None)
    """
    if crop is None:
        return ds, store, None
    crop = crop.with_layout(ds)
    return crop.apply(ds), None if store is None else CroppedStore(store, crop), crop


def _on_device(rows):
    import cupy

    return cupy.asarray(rows)


def store_bytes(path, name: str = "btf") -> int:
    """Bytes of all chunk files of the array ``name`` in the store at ``path`` (what an uncropped pass reads).

    Parameters
    ----------
    path : str or path-like
        The store.
    name : str
        The array.

    Returns
    -------
    int
    """
    total = 0
    for root, _, files in os.walk(os.path.join(path, name)):
        total += sum(os.stat(os.path.join(root, f)).st_size for f in files if f != "zarr.json")
    return total
