"""The "per-channel" method: a colour decorrelation, then each channel compressed with its own rank."""

from __future__ import annotations

import json

import xarray as xr

from ..io.compressed import write_compressed
from ..model.percolor import KIND_PER_CHANNEL, check_color, per_channel_dataset, to_color
from ..options import ColorOptions
from ..pipeline.pca import run_pca
from ..runtime.writes import on_client
from .pca import compressed_dataset
from .registry import Method, register_method

__all__ = ["PER_CHANNEL", "run", "summary"]


def run(inputs, options, client, *, progress: bool = False, pause_timeout=None) -> xr.Dataset:
    """Compress ``inputs`` after the colour decorrelation of ``options.method_options``.

    The luma channel gets ``k`` components, each chroma channel ``chroma_k``; every channel is compressed
    on its own by the block method, so the data is read twice per channel (six passes in all).

    Parameters
    ----------
    inputs : btfdist.pipeline.inputs.Inputs
        The raw BTF (channels R, G, B); ``inputs.out`` is written when set.
    options : btfdist.options.CompressOptions
        ``options.method_options`` is the :class:`~btfdist.options.ColorOptions`.
    client : distributed.Client
    progress : bool, default False
    pause_timeout : float, optional

    Returns
    -------
    xarray.Dataset
        The per-channel compressed BTF (opened from ``inputs.out`` when given). attrs ``error_report`` holds
        each channel's report in its own (decorrelated) units; :func:`btfdist.evaluate` measures the RGB
        error.
    """
    color, chroma_k = options.method_options.color, options.method_options.chroma_k
    names, _ = check_color(color)
    mapped = to_color(inputs.ds, color)   # checks the channels are R, G, B
    parts = {}
    for i, name in enumerate(names):
        channel = inputs.with_dataset(mapped.isel(channel=[i]))
        rank = options.k if i == 0 else chroma_k
        m, n = channel.shape
        channel_options = options.replace(k=rank, keep=None, method="pca", method_options=None).for_matrix(m, n)
        fac = run_pca(channel, channel_options, client, progress=progress, pause_timeout=pause_timeout)
        parts[name] = compressed_dataset(channel, fac).compute(scheduler=client)
    first = parts[names[0]]
    attrs = {
        "title": "btfdist compressed BTF (per-channel ranks)",
        "btfdist_version": first.attrs["btfdist_version"],
        "parameters": {"color": color, "k": options.k, "chroma_k": int(chroma_k),
                       **{name: parts[name].attrs["parameters"] for name in names}},
        "versions": first.attrs["versions"],
        "timings_s": {name: parts[name].attrs["timings_s"] for name in names},
        "passes_over_data": int(sum(parts[name].attrs["passes_over_data"] for name in names)),
        "bytes_read": int(sum(parts[name].attrs["bytes_read"] for name in names)),
        "source": str(inputs.source_name),
        "error_report": {"per_channel": {name: parts[name].attrs["error_report"] for name in names},
                         "note": f"errors of each {color} channel in its own units; `btfdist evaluate` "
                                 "gives the RGB error"},
        "raw_attrs": first.attrs["raw_attrs"],
        "row_order": "view,light", "column_order": "y,x",
        **({} if inputs.crop is None else {"crop": inputs.crop.record()}),
    }
    result = per_channel_dataset(parts, color, attrs)
    if inputs.out is None:
        inputs.check_unchanged("at the end of the run")
        return result
    write_compressed(result, inputs.out, overwrite=options.overwrite, inputs=[inputs.source],
                     before_commit=lambda _: inputs.check_unchanged("before the output was committed"),
                     compute_with=on_client(client))
    return xr.open_zarr(inputs.out, consolidated=False)


def summary(ds: xr.Dataset, out, as_json: bool = False) -> str:
    """What ``btfdist compress --color ...`` prints: one line, or the JSON summary.

    Parameters
    ----------
    ds : xarray.Dataset
        The per-channel compressed BTF written to ``out``.
    out : path
        Where it was written.
    as_json : bool, default False

    Returns
    -------
    str
    """
    if as_json:
        return json.dumps({"out": str(out), "parameters": ds.attrs["parameters"], "timings_s": ds.attrs["timings_s"],
                           "bytes_read": ds.attrs["bytes_read"], "error_report": ds.attrs["error_report"],
                           "channel_ranks": ds.attrs["channel_ranks"]}, indent=2, allow_nan=False)
    ranks = ", ".join(f"{c} {r}" for c, r in ds.attrs["channel_ranks"].items())
    return (f"wrote {out}: {ds.attrs['color_model']} with per-channel ranks {ranks}; "
            f"{ds.attrs['passes_over_data']} passes; `btfdist evaluate` gives the RGB error")


def _evaluate(raw, comp, client, **kwargs) -> dict:
    """The RGB error of a per-channel store: that of its exactly equal joint form."""
    from ..model.percolor import as_joint
    from ..pipeline.evaluate import evaluate_pca

    return evaluate_pca(raw, as_joint(comp), client, **kwargs)


PER_CHANNEL = register_method(Method(
    KIND_PER_CHANNEL, run=run, summary=summary, evaluate=_evaluate, options=ColorOptions, selected_by="color",
    refuses={key: "--target-rmse / --energy choose one rank; with --color give k and --chroma-k instead"
             for key in ("target-rmse", "energy")}, needs="a colour decorrelation (color='ycocg' or 'ycbcr'; CLI: --color)",
    description="a colour decorrelation",
))
