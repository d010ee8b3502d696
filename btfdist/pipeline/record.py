"""The one builder of the attrs every compressed output carries: what was run, on what, how long, how well."""

from __future__ import annotations

import numpy as np

from .._version import __version__
from ..model.layout import COLUMN_ORDER, ROW_ORDER

__all__ = ["output_attrs", "versions"]

MODEL_PCA = "btf = mean + sum_c U[..., c] * S[c] * V[y, x, c]"


def versions(backend: str = "numpy") -> dict:
    """The versions of btfdist and the libraries that made an output.

    Parameters
    ----------
    backend : {"numpy", "cupy"}
        CuPy's version is added for "cupy".

    Returns
    -------
    dict of str to str
    """
    import dask
    import distributed
    import xarray as xr
    import zarr

    found = {"btfdist": __version__, "dask": dask.__version__, "distributed": distributed.__version__,
             "numpy": np.__version__, "xarray": xr.__version__, "zarr": zarr.__version__}
    if backend == "cupy":
        import cupy

        found["cupy"] = cupy.__version__
    return found


def output_attrs(inputs, *, title: str, parameters: dict, timings: dict, passes: int, bytes_read: int,
                 error_report: dict, backend: str = "numpy", model: str | None = MODEL_PCA,
                 row_order: str = ROW_ORDER, **extra) -> dict:
    """The root attributes of a compressed output.

    Parameters
    ----------
    inputs : btfdist.pipeline.inputs.Inputs
        What the run read (its source, raw attributes and crop are recorded).
    title : str
        One line saying what the store holds.
    parameters : dict
        Every option of the run (attrs ``parameters``).
    timings : dict
        Seconds per stage (attrs ``timings_s``).
    passes : int
        Passes over the data.
    bytes_read : int
        Bytes read from the raw store.
    error_report : dict
        The error report.
    backend : str, default "numpy"
        Where the blocks ran (for the versions).
    model : str or None
        The reconstruction formula (None: left out).
    row_order : str
        How the matrix rows run.
    **extra
        Further attrs of the method (``rank_selection``, ``clustering_rounds``, ...); None values are left
        out.

    Returns
    -------
    dict
        JSON-ready attrs.
    """
    ds = inputs.ds
    attrs = {
        "title": title,
        "btfdist_version": __version__,
        "parameters": parameters,
        "versions": versions(backend),
        "timings_s": timings,
        "passes_over_data": int(passes),
        "bytes_read": int(bytes_read),
        **({} if inputs.crop is None else {"crop": inputs.crop.record()}),
        "source": inputs.source_name,
        "error_report": error_report,
        "raw_attrs": {key: value for key, value in ds.attrs.items() if isinstance(value, (str, int, float, bool))},
        "row_order": row_order, "column_order": COLUMN_ORDER,
        **({} if model is None else {"model": model}),
    }
    attrs.update({key: value for key, value in extra.items() if value is not None})
    return attrs
