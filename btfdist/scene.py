"""Model only what a scene requires: the orchestration behind ``evaluate --plots``, ``compress --target-rmse``
and ``--energy``.

:mod:`btfdist.api` calls these; the numbers come from :mod:`btfdist.linalg.rank`, the graphs from
:mod:`btfdist.graph.diagnostics`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["diagnostics_report"]


def diagnostics_report(total, ds, comp, S, plots, *, seconds: float, n_blocks: int, inputs=()) -> dict:
    """The evaluate report from summed :class:`~btfdist.graph.diagnostics.Diagnostics`, and its figures.

    Adds to the usual report ``abrdf_rmse_prefix`` (k + 1 values, k' = 0..k) and ``plots`` (the files).
    """
    from .btf.plots import write_evaluation_plots

    report = total.terms.report()
    report["seconds"] = seconds
    report["n_components"] = int(S.shape[0])
    report["n_blocks"] = n_blocks
    prefix = total.prefix_abrdf_rmse()
    report["abrdf_rmse_prefix"] = [float(v) for v in prefix]
    n_view, n_light, n_channel, ny, nx = ds["btf"].shape
    m = n_view * n_light * n_channel
    texel_rmse = np.sqrt(total.texel_sq(ny, nx) / m)
    direction_rmse = np.sqrt(total.row_sq.reshape(n_view, n_light, n_channel).sum(axis=2) / (n_channel * ny * nx))
    name = getattr(comp, "encoding", {}).get("source") or ""
    title = f"{name}  k = {S.shape[0]}, ABRDF RMSE {report['abrdf_rmse']:.4g}".strip()
    files = write_evaluation_plots(
        plots, S=S, prefix_rmse=prefix, texel_rmse=texel_rmse, direction_rmse=direction_rmse,
        view_theta=ds["view_theta"].values if "view_theta" in ds.coords else None,
        light_theta=ds["light_theta"].values if "light_theta" in ds.coords else None,
        energy=total.terms.centred_sq or None, title=title, inputs=inputs)
    report["plots"] = [str(p) for p in files]
    return report
