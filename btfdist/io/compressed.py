"""Compressed BTF stores on disk: opening and validating one (:func:`open_compressed`), writing one
atomically (:func:`write_compressed`), and the check that V as written by the workers is what pass 2
computed (:func:`check_written_v`)."""

from __future__ import annotations
import math
from pathlib import Path
import numpy as np
import xarray as xr
from ..errors import BTFFormatError
from .checked import checked_dataset
from .stores import absolute, is_zarr_store
from .output import write_store
from ..errors import WrittenDataError
from ..model.compressed import validate_compressed

__all__ = ["check_written_v", "open_any", "open_compressed", "v_norm_tolerance", "write_compressed"]


def open_compressed(path) -> xr.Dataset:
    """Open a compressed BTF store lazily (read-only) and validate it.

    Parameters
    ----------
    path : str or path-like
        A store written by ``btfdist compress``, ``btfdist import-dfmf`` or :func:`write_compressed`. Made
        absolute first, so workers in another working directory read the same store.

    Returns
    -------
    xarray.Dataset
        Dask-backed; ``encoding["source"]`` is the store, so writers refuse to write over it.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    BTFFormatError
        If it is not a Zarr store, or not a compressed BTF (:func:`validate_compressed`).
    """
    path = absolute(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    if not is_zarr_store(path):
        raise BTFFormatError(f"{path} is not a Zarr store; expected a `btfdist compress` output")
    ds = checked_dataset(xr.open_zarr(path, consolidated=False), path)
    try:
        validate_compressed(ds)
    except BTFFormatError as err:
        raise BTFFormatError(f"{path}: {err}") from None
    return ds


def open_any(path) -> xr.Dataset:
    """Open a raw BTF store or a compressed one, whichever ``path`` holds (lazily, validated).

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    xarray.Dataset
        A raw BTF (with ``btf``) or a compressed BTF of any kind.

    Raises
    ------
    FileNotFoundError, BTFFormatError
        As :func:`open_compressed` and :func:`btfdist.io.stores.open_btf`.
    """
    from .stores import open_btf

    path = absolute(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    if not is_zarr_store(path):
        raise BTFFormatError(f"{path} is not a Zarr store; expected a raw or compressed BTF store")
    if (path / "btf").is_dir():
        return open_btf(path)
    return open_compressed(path)


def write_compressed(ds: xr.Dataset, out, *, overwrite: bool = False, before_commit=None, inputs=(),
                     compute_with=None) -> Path:
    """Write a compressed BTF Dataset to a Zarr store, atomically (:func:`btfdist.io.output.write_store`).

    Parameters
    ----------
    ds : xarray.Dataset
        The compressed BTF; the store or file it was read from (``ds.encoding["source"]``) counts as an input.
    out : str or path-like
        The store to write; its root attributes get ``btfdist_written``.
    overwrite : bool, default False
        Replace an existing store that btfdist wrote (and nothing else).
    before_commit : callable, optional
        Called with the temporary store's path once it is written, before it is renamed onto ``out``.
    inputs : iterable, optional
        Further inputs that ``out`` may not be, contain or lie inside.
    compute_with : callable, optional
        Where the write's dask tasks run (:func:`btfdist.io.output.compute_writes`); default this process's
        threads.

    Returns
    -------
    pathlib.Path
        ``out``.

    Raises
    ------
    BTFFormatError
        If ``ds`` is not a compressed BTF (nothing is written).
    OutputError, FileExistsError, NotADirectoryError
        As :func:`btfdist.io.output.check_output`.
    """
    validate_compressed(ds)
    return write_store(ds, out, inputs=[ds, *inputs], overwrite=overwrite, before_commit=before_commit,
                       compute_with=compute_with)


def v_norm_tolerance(S, dtype) -> np.ndarray:
    """Per component, how far the squared column norm of a written V may be from 1 (S > 0) by rounding.

    V's column j is ``W z_j / s_j`` computed in ``dtype`` from the stored projections W (k columns). Rounding
    ``z_j / s_j`` to ``dtype`` and the k-term products err by at most ``(k + 1) u ||W||_F / s_j`` in norm
    (u = eps / 2; ``||W||_F^2 = sum(S**2)`` up to the zeroed rank-level values), so the squared norm by
    ``(k + 1) eps ||W||_F / s_j``; the bound is twice that, which covers the second-order terms and the
    float64 errors of the small SVD (about eps64 ||W|| / s_j). Components near the rank tolerance get a
    bound above 1: their V column is not determined by the data.

    Parameters
    ----------
    S : array of shape (k,)
        The singular values pass 2 computed (0 where at rank level).
    dtype : numpy dtype
        The compute dtype of the products that made V.

    Returns
    -------
    numpy.ndarray of shape (k,)
        The bound per component (0 where S = 0: that column must be exactly zero).

    Examples
    --------
    In units of eps: ``2 (k + 1) ||S|| / s_j`` with k = 3 and ``||S|| = sqrt(5)``.

    >>> v_norm_tolerance([2.0, 1.0, 0.0], np.float32) / np.finfo(np.float32).eps
    array([ 8.94427191, 17.88854382,  0.        ])
    """
    S = np.asarray(S, dtype=np.float64)
    k = S.shape[0]
    eps = float(np.finfo(np.dtype(dtype)).eps)
    w_norm = math.sqrt(float(np.sum(S**2)))
    with np.errstate(divide="ignore"):
        return np.where(S > 0, 2 * (k + 1) * eps * w_norm / np.where(S > 0, S, 1.0), 0.0)


#: V of at most this many bytes is read back whole by :func:`check_written_v` (0.007 s for 64 x 64 texels x 32
#: against 0.023 s through a dask graph, warm); a larger one is summed chunk by chunk on this process's threads.
V_READ_WHOLE_BYTES = 64 * 2**20


def check_written_v(path, S, dtype) -> None:
    """Read V back from the store at ``path`` (in this process) and check it is what pass 2 computed.

    Pass 2 measured the error report from the projections W; V is ``W Z / S`` written by the workers. A V
    written where this process cannot read it (a worker-local directory, a relative path resolved in a
    worker's working directory) reads back as fill values, so: every column with S > 0 must have unit norm
    to rounding (:func:`v_norm_tolerance`), every column with S = 0 must be zero, so ``||V||_F^2`` is the
    count of S > 0.

    Parameters
    ----------
    path : str or path-like
        The (temporary) compressed store.
    S : array of shape (k,)
        The singular values pass 2 computed.
    dtype : numpy dtype
        The compute dtype of the products that made V.

    Raises
    ------
    WrittenDataError
        Naming the first component whose norm does not match, and ``||V||_F^2`` read and expected.
    """
    import zarr

    path = Path(path)
    stored = zarr.open_array(str(path / "V"), mode="r")
    if stored.nbytes <= V_READ_WHOLE_BYTES:   # one read in this process: no graph for a small V
        whole = stored[...].astype(np.float64)
        sq = (whole * whole).sum(axis=(0, 1))
    else:
        import dask.array as da

        V = da.from_zarr(stored)
        sq = np.asarray((V.astype(np.float64) ** 2).sum(axis=(0, 1)).compute(scheduler="threads"))
    S = np.asarray(S, dtype=np.float64)
    expected = (S > 0).astype(np.float64)
    bound = v_norm_tolerance(S, dtype)
    ok = np.abs(sq - expected) <= bound   # NaN (fill values) is never ok
    if ok.all():
        return
    j = int(np.argmin(ok))
    raise WrittenDataError(
        f"V as read back from {path} does not match pass 2: component {j} has squared norm {sq[j]:.6g}, expected "
        f"{expected[j]:g} (to {bound[j]:.1g}); ||V||_F^2 = {np.nansum(sq):.6g}, expected {expected.sum():g}. The "
        f"workers may not write where this process reads: write the output to a file system that every worker "
        f"and this process share (with an absolute path); nothing was committed"
    )
