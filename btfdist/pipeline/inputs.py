"""What a compress run reads and writes, opened and checked once, before any cluster work."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import dask.array as da
import xarray as xr

from ..errors import SourceChangedError
from ..io.crop import apply_crop
from ..io.fingerprint import source_fingerprint
from ..io.output import check_output
from ..io.reader import as_cube, chunk_store_for, open_source
from ..io.stores import absolute
from ..model.crop import Crop
from ..runtime.checkpoint import check_before_start

__all__ = ["Inputs", "open_inputs"]


@dataclass(frozen=True)
class Inputs:
    """The raw BTF of a run, as the method reads it, and where the run writes.

    Parameters
    ----------
    source : path, xarray.Dataset or xarray.DataArray
        What the caller gave (a path made absolute); outputs may not overlap it.
    ds : xarray.Dataset
        The raw BTF, restricted to ``crop``.
    source_name : str
        The absolute path of the raw store, or ``"<in-memory dataset>"``.
    cube : dask.array.Array of shape (m, ny, nx)
        ``ds`` as a cube of whole-direction chunks (:func:`btfdist.io.reader.as_cube`).
    row_shape : tuple of int
        ``(n_view, n_light, n_channel)``.
    store : btfdist.io.chunks.ChunkStore or None
        The chunk files blocks read directly (reader "auto"), or None (through dask and zarr-python).
    out : pathlib.Path or None
        The absolute output path, checked (:func:`btfdist.io.output.check_output`).
    crop : btfdist.model.crop.Crop or None
        The texel crop and view / light subsets (``ds``, ``cube`` and ``store`` are restricted to it).
    checkpoint : btfdist.runtime.checkpoint.Checkpoint or None
        Where the run saves its block eigenspaces (None: checkpoints off, or no output).
    fingerprint : str or None
        The raw store's :func:`~btfdist.io.fingerprint.source_fingerprint` when it was opened (None for an
        in-memory source): :meth:`check_unchanged` compares it again.
    """

    source: object
    ds: xr.Dataset
    source_name: str
    cube: da.Array
    row_shape: tuple
    store: object
    out: Path | None
    crop: Crop | None = None
    checkpoint: object = None
    fingerprint: str | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """``(m, n)``: rows and columns of the matrix."""
        m, ny, nx = self.cube.shape
        return m, ny * nx

    def with_dataset(self, ds: xr.Dataset) -> Inputs:
        """Other data of the same run (a colour channel, say), read through dask (no chunk store), no output.

        Parameters
        ----------
        ds : xarray.Dataset
            A raw BTF.

        Returns
        -------
        Inputs
        """
        cube, row_shape = as_cube(ds)
        return Inputs(self.source, ds, self.source_name, cube, row_shape, None, None, None, None)

    def check_unchanged(self, when: str) -> None:
        """Raise if the raw store's files changed since it was opened (a rewrite while the run read it).

        Parameters
        ----------
        when : str
            Where the run is, for the message (``"after pass 1"``).

        Raises
        ------
        SourceChangedError
            Naming the store: the passes may have read different data, so nothing is written.
        """
        if self.fingerprint is None or source_fingerprint(self.source) == self.fingerprint:
            return
        raise SourceChangedError(f"{self.source_name} changed while it was compressed (its files were rewritten; "
                                 f"found {when}): the passes may have read different data, so nothing was "
                                 "written; compress it again once it is complete")


def open_inputs(source, out, options):
    """Open and check the raw BTF and the output of a run, with the options checked against its matrix.

    Parameters
    ----------
    source : path, xarray.Dataset or xarray.DataArray
        The raw BTF (:func:`btfdist.io.reader.open_source`).
    out : path or None
        Where the run writes.
    options : btfdist.options.CompressOptions
        The resolved options (their crop and reader are applied here).

    Returns
    -------
    inputs : Inputs
    options : btfdist.options.CompressOptions
        ``options.for_matrix(m, n)``: k checked, keep filled in, the method's own options checked.

    Raises
    ------
    FileNotFoundError, BTFFormatError
        A source that is missing or not a raw BTF.
    ValueError, IndexError
        A crop outside the data, options the matrix cannot take.
    OutputError, FileExistsError, CheckpointError
        As :func:`btfdist.io.output.check_output` and :func:`btfdist.runtime.checkpoint.check_before_start`.
    """
    fingerprint = source_fingerprint(absolute(source)) if isinstance(source, (str, Path)) else None
    ds, source_name = open_source(source)
    store = chunk_store_for(source, options.reader)
    ds, store, crop = apply_crop(ds, store, Crop.from_options(ds["btf"].shape, options.texels, options.views,
                                                              options.lights))
    cube, row_shape = as_cube(ds)
    m, ny, nx = cube.shape
    options = options.for_matrix(m, ny * nx)
    if out is not None:
        out = absolute(out)
        check_output(out, [source], overwrite=options.overwrite)
    checkpoint = check_before_start(out, checkpoint=options.checkpoint, resume=options.resume,
                                    overwrite=options.overwrite, inputs=[source])
    source = absolute(source) if isinstance(source, (str, Path)) else source
    return Inputs(source, ds, source_name, cube, row_shape, store, out, crop, checkpoint, fingerprint), options
