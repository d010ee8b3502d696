"""The "pca" method: one factorization of the whole matrix, ``btf ~ mean + U diag(S) V^T``."""

from __future__ import annotations

import json
import time

import dask
import numpy as np
import xarray as xr

from ..io.compressed import check_written_v, write_compressed
from ..io.output import Scratch
from ..model.compressed import KIND_PCA, build_compressed
from ..pipeline.evaluate import evaluate_pca
from ..pipeline.pca import run_pca, w_in_memory
from ..pipeline.record import output_attrs
from ..profiling import stage
from ..runtime.checkpoint import DiscardOnBadInput
from ..runtime.writes import on_client
from .registry import Method, register_method

__all__ = ["PCA", "compressed_dataset", "finish_timings", "run", "summary"]


def compressed_dataset(inputs, fac, **extra) -> xr.Dataset:
    """The compressed BTF of a :class:`~btfdist.pipeline.pca.Factorization` (lazy where V is).

    Parameters
    ----------
    inputs : btfdist.pipeline.inputs.Inputs
    fac : btfdist.pipeline.pca.Factorization
    **extra
        Further attrs (:func:`btfdist.pipeline.record.output_attrs`).

    Returns
    -------
    xarray.Dataset
    """
    attrs = output_attrs(inputs, title="btfdist compressed BTF", parameters=fac.parameters,
                         timings=fac.timings, passes=fac.passes, bytes_read=fac.bytes_read, error_report=fac.report,
                         backend=fac.backend, rank_selection=fac.rank_selection, **extra)
    return build_compressed(inputs.ds, fac.U, fac.S, fac.V, fac.mean, fac.dtype, attrs)


def finish_timings(path, t_write_start: float, t0: float) -> None:
    """Record the write's and the whole run's seconds in a written (not yet committed) store's attrs.

    Parameters
    ----------
    path : path
        The temporary store.
    t_write_start, t0 : float
        ``time.perf_counter()`` when the write and the run began.
    """
    import zarr

    group = zarr.open_group(str(path), mode="r+")
    timings = dict(group.attrs["timings_s"])
    timings["finish_write"] = time.perf_counter() - t_write_start
    timings["total"] = time.perf_counter() - t0
    group.attrs["timings_s"] = timings


def run(inputs, options, client, *, progress: bool = False, pause_timeout=None) -> xr.Dataset:
    """Compress ``inputs`` by the block method; write ``inputs.out`` atomically when it is set.

    Parameters
    ----------
    inputs : btfdist.pipeline.inputs.Inputs
    options : btfdist.options.CompressOptions
    client : distributed.Client
    progress : bool, default False
        Draw progress bars on stderr.
    pause_timeout : float, optional
        ``cluster.pause-timeout``.

    Returns
    -------
    xarray.Dataset
        The compressed BTF: in memory without an output, else opened lazily from it.
    """
    out = inputs.out
    _, ny, nx = inputs.cube.shape
    keep_w = out is None or w_in_memory(ny * nx, options.k, options.dtype)
    scratch = None if keep_w else Scratch(out, "W.zarr")  # marked: a killed run's is cleaned up later
    with DiscardOnBadInput() as guard:
        try:
            fac = run_pca(inputs, options, client, progress=progress, pause_timeout=pause_timeout,
                          scratch=scratch, guard=guard)
            if out is not None and fac.passes == 2:
                fac.report["computed_in"] += "; V as written checked against it (column norms read back)"
            fac.timings["total"] = None   # filled in once written
            result = compressed_dataset(inputs, fac)
            t2 = time.perf_counter()
            if out is None:
                result = result.compute(scheduler=client)   # this run's cluster, not the newest client
                inputs.check_unchanged("at the end of the run")
                if fac.passes == 2:
                    result.attrs["timings_s"]["finish"] = time.perf_counter() - t2
                result.attrs["timings_s"]["total"] = time.perf_counter() - fac.started
                return result

            def before_commit(path):
                inputs.check_unchanged("before the output was committed")
                with stage("client: V read back and checked"):
                    check_written_v(path, np.asarray(fac.S), fac.dtype)
                finish_timings(path, t2, fac.started)

            # Unfused, V's tasks keep their rotate-v prefix on the dashboard (da.store fuses its sources).
            with dask.config.set({"optimization.fuse.active": False}), stage("client: output write (V, U, S, mean)"):
                write_compressed(result, out, overwrite=options.overwrite, inputs=[inputs.source],
                                 before_commit=before_commit, compute_with=on_client(client))
            if fac.checkpoint is not None:   # committed: nothing left to resume
                fac.checkpoint.remove()
        except OSError as exc:
            if exc.errno is None or exc.filename is not None or "while writing" in str(exc):
                raise
            # A worker's write error (a full disk) names no file: say which output it was.
            raise OSError(exc.errno, f"{exc.strerror} (while writing {out})") from None
        finally:
            if scratch is not None:  # _progress.compute and write_compressed return once no task writes there
                scratch.remove()
    return xr.open_zarr(out, consolidated=False)


def _span(values) -> str:
    """``3`` or ``3-7``: the range of a list of counts."""
    lo, hi = min(values), max(values)
    return str(lo) if lo == hi else f"{lo}-{hi}"


def summary(ds: xr.Dataset, out, as_json: bool = False) -> str:
    """What ``btfdist compress`` prints for a "pca" output: one line, or the JSON summary.

    Parameters
    ----------
    ds : xarray.Dataset
        The compressed BTF written to ``out``.
    out : path
        Where it was written.
    as_json : bool, default False
        The JSON summary (out, parameters, timings, bytes read, error report, rank selection).

    Returns
    -------
    str
    """
    summary = {"out": str(out), "parameters": ds.attrs["parameters"], "timings_s": ds.attrs["timings_s"],
               "bytes_read": ds.attrs["bytes_read"], "error_report": ds.attrs["error_report"]}
    if "rank_selection" in ds.attrs:
        summary["rank_selection"] = ds.attrs["rank_selection"]
    if as_json:
        return json.dumps(summary, indent=2, allow_nan=False)
    p, e, t = summary["parameters"], summary["error_report"], summary["timings_s"]
    blocks = (f"1 block of {p['largest_block_cols']} texels" if p["n_blocks"] == 1
              else f"{p['n_blocks']} blocks of <= {p['largest_block_cols']} texels")
    chosen = (f"k={ds.sizes['component']} (chosen by target; at most {p['k']})" if "rank_selection" in summary
              else f"k={p['k']}")
    second = (f"pass 2 {t['pass2_project']:.1f} s" if "pass2_project" in t
              else f"V in one pass {t['one_pass_v']:.1f} s")
    return (f"wrote {out}: {chosen}, {blocks}, {p['backend']}; iterations per block {_span(p['block_iterations'])}; "
            f"pass 1 {t['pass1_fit']:.1f} s, {second}, total {t['total']:.1f} s; ABRDF RMSE {e['abrdf_rmse']:.4g}, "
            f"relative Frobenius error {e['relative_frobenius_error']:.4g}")


PCA = register_method(Method(
    KIND_PCA, run=run, summary=summary, evaluate=evaluate_pca, checkpoints=True,
    description="the block factorization of the whole matrix",
))
