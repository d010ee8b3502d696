"""Model only what a scene requires: the orchestration behind ``evaluate --plots``, ``compress --target-rmse``
and ``--energy``.

:mod:`btfdist.api` calls these; the numbers come from :mod:`btfdist.linalg.rank`, the graphs from
:mod:`btfdist.graph.diagnostics`.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass

import numpy as np

from .linalg.rank import estimate_rank, frobenius_prefix, pick_rank

__all__ = ["RankChoice", "Target", "TargetWarning", "check_target", "choose_rank", "diagnostics_report",
           "projection_rank", "truncate"]


def diagnostics_report(total, ds, comp, S, plots, *, seconds: float, n_blocks: int, inputs=()) -> dict:
    """The evaluate report from summed :class:`~btfdist.graph.diagnostics.Diagnostics`, and its figures.

    Parameters
    ----------
    total : btfdist.graph.diagnostics.Diagnostics
        The summed measures of every block.
    ds : xarray.Dataset
        The raw BTF (cropped as the compressed one).
    comp : xarray.Dataset
        The compressed BTF (joint form).
    S : numpy.ndarray of shape (k,)
        Its singular values.
    plots : pathlib.Path
        The folder for the figures.
    seconds : float
        The evaluate pass's time.
    n_blocks : int
        Blocks of that pass.
    inputs : iterable
        Paths the figures may not overlap.

    Returns
    -------
    dict
        The usual report plus ``abrdf_rmse_prefix`` (k + 1 values, k' = 0..k) and ``plots`` (the files).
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
        energy=total.terms.centred_sq or None, title=title, inputs=inputs, texel_origin=_origin(ds))
    report["plots"] = [str(p) for p in files]
    return report


def _origin(ds) -> tuple[int, int]:
    """Raw (y, x) of the first texel: the y and x coordinates where they are integer positions, else 0."""
    out = []
    for dim in ("y", "x"):
        values = ds[dim].values if dim in ds.coords else None
        out.append(int(values[0]) if values is not None and values.dtype.kind in "iu" else 0)
    return tuple(out)


# --------------------------------------------------------------------------------------------------------
# compress --target-rmse / --energy


@dataclass(frozen=True)
class Target:
    """What a scene requires of the compression: an ABRDF RMSE at most ``value`` (``kind="abrdf_rmse"``) or
    a captured energy fraction at least ``value`` (``kind="energy"``).

    Parameters
    ----------
    kind : {"abrdf_rmse", "energy"}
        What is measured.
    value : float
        The bound.
    """

    kind: str
    value: float

    def describe(self) -> str:
        """The target in words, for messages.

        Returns
        -------
        str
        """
        return f"ABRDF RMSE <= {self.value:.6g}" if self.kind == "abrdf_rmse" else \
            f"captured energy >= {self.value:.6g}"


def check_target(target_rmse=None, energy=None) -> Target | None:
    """The target from ``compress``'s arguments (None: a fixed k), checked: a clear error for bad values.

    Parameters
    ----------
    target_rmse : float, optional
        An ABRDF RMSE to reach.
    energy : float, optional
        A captured energy fraction to reach, in (0, 1].

    Returns
    -------
    Target or None

    Examples
    --------

    >>> check_target(energy=0.999)
    Target(kind='energy', value=0.999)
    >>> check_target(target_rmse=0.0)
    Traceback (most recent call last):
    ...
    ValueError: target_rmse must be a positive finite number, got 0.0
    """
    if target_rmse is not None and energy is not None:
        raise ValueError("give target_rmse or energy, not both (CLI: --target-rmse or --energy)")
    if target_rmse is not None:
        if isinstance(target_rmse, bool) or not isinstance(target_rmse, numbers.Real) or \
                not (math.isfinite(target_rmse) and target_rmse > 0):
            raise ValueError(f"target_rmse must be a positive finite number, got {target_rmse!r}")
        return Target("abrdf_rmse", float(target_rmse))
    if energy is not None:
        if isinstance(energy, bool) or not isinstance(energy, numbers.Real) or not 0 < energy <= 1:
            raise ValueError(f"energy must be a fraction in (0, 1], e.g. 0.999; got {energy!r}")
        return Target("energy", float(energy))
    return None


def extra_components(k_estimate: int) -> int:
    """Components projected beyond the estimate, so that pass 2 can verify it and correct it upwards: 10 %
    of the estimate, at least 2.

    >>> extra_components(0), extra_components(24), extra_components(120)
    (2, 3, 12)
    """
    return max(2, math.ceil(0.1 * k_estimate))


def projection_rank(root, k_cap: int, n_rows: int, n_columns: int, target: Target) -> tuple[int, int | None]:
    """How many components pass 2 projects on, and the estimate from pass 1's spectrum.

    Parameters
    ----------
    root : Eigenspace
        Pass 1's merged eigenspace: its ``S`` (the leading ``k_cap`` values are used) and its exact centred
        ``energy``.
    k_cap : int
        The most components the run may deliver (``k``).
    n_rows, n_columns : int
        m and n.
    target : Target
        What the scene requires.

    Returns
    -------
    (k_project, k_estimate)
        ``k_estimate`` is None when not even ``k_cap`` components meet the target by the estimate;
        ``k_project = min(k_estimate + extra, k_cap)`` (at least 1).
    """
    S = np.asarray(root.S, dtype=np.float64)[:k_cap]
    kwargs = {"target_rmse": target.value} if target.kind == "abrdf_rmse" else {"energy_fraction": target.value}
    k_est = estimate_rank(S, float(root.energy), n_rows, n_columns, **kwargs)
    if k_est is None:
        return k_cap, None
    return max(1, min(k_est + extra_components(k_est), k_cap)), k_est


def _replace_terms(terms, residual_sq: float, sum_column_rmse: float):
    return dataclasses.replace(terms, residual_sq=float(residual_sq), sum_column_rmse=float(sum_column_rmse))


@dataclass(frozen=True)
class RankChoice:
    """The outcome of choosing k: the rank delivered, its error report, the record for attrs, a warning.

    Parameters
    ----------
    k : int
        The rank delivered.
    report : dict
        Its error report, with every prefix's errors.
    record : dict or None
        attrs ``rank_selection`` (None for a fixed k).
    warning : str or None
        What the user must hear (a missed target, an estimate pass 2 corrected).
    """

    k: int
    report: dict
    record: dict
    warning: str | None


def choose_rank(terms, S, prefix_sum, target: Target | None, k_estimate: int | None, k_cap: int) -> RankChoice:
    """Pick the delivered rank from pass 2's exact errors of every prefix, and the report for that rank.

    Parameters
    ----------
    terms : ErrorTerms
        Pass 2's sums at the projected rank.
    S : array of shape (k_project,)
        The final singular values (those of the projected data).
    prefix_sum : array of shape (k_project + 1,)
        ``sum_j sqrt(||r_j(k')||^2 / m)`` for k' = 0..k_project
        (:func:`btfdist.graph.diagnostics.build_prefix_rmse`).
    target : Target or None
        None: deliver every projected component (a fixed k).
    k_estimate : int or None
        Pass 1's estimate (None: the estimate found no rank up to ``k_cap``).
    k_cap : int
        The run's ``k``: the most components it may deliver.

    Returns
    -------
    RankChoice
        ``report`` is the error report of the delivered rank with ``abrdf_rmse_prefix``,
        ``relative_frobenius_prefix`` and ``captured_energy_prefix`` (k' = 0..k, so a renderer can load a
        prefix and know its error); ``warning`` says when the target is not met, or when pass 1's estimate
        was too small and by how much.
    """
    S = np.asarray(S, dtype=np.float64)
    prefix_sum = np.asarray(prefix_sum, dtype=np.float64)
    n = terms.n_columns
    frob_sq = frobenius_prefix(terms.residual_sq, S)                 # (k_project + 1,)
    abrdf = prefix_sum / n
    captured = 1.0 - frob_sq / terms.centred_sq if terms.centred_sq else np.ones_like(frob_sq)
    k_project = S.shape[0]
    warning = None
    record = None
    if target is None:
        k = k_project
    else:
        achieved = abrdf if target.kind == "abrdf_rmse" else captured
        k = pick_rank(achieved, target.value, at_least=target.kind == "energy")
        met = k is not None
        if k == 0:
            k = 1   # a compressed BTF has at least one component; the mean alone already meets the target
        if not met:
            k = k_project
        value = float(achieved[k])
        record = {"target": target.kind, "value": target.value, "k_cap": int(k_cap),
                  "k_estimate": None if k_estimate is None else int(k_estimate), "k_projected": int(k_project),
                  "k": int(k), "met": bool(met), "achieved": value}
        what = "ABRDF RMSE" if target.kind == "abrdf_rmse" else "captured energy"
        if not met:
            short = value - target.value if target.kind == "abrdf_rmse" else target.value - value
            record["missed_by"] = short
            warning = (f"target {target.describe()} not met: {k} components (the most this run computed; "
                       f"k = {k_cap}) give {what} {value:.6g}, {abs(short):.3g} short; raise k")
        elif k_estimate is not None and k > max(k_estimate, 1):
            est_value = float(achieved[k_estimate])
            record["estimate_missed_by"] = est_value - target.value if target.kind == "abrdf_rmse" else \
                target.value - est_value
            warning = (f"pass 1's estimate of k = {k_estimate} missed the target {target.describe()} "
                       f"({what} {est_value:.6g} there, verified in pass 2); delivered k = {k} ({what} {value:.6g})")
    if warning is not None:
        record["warning"] = warning
    delivered = _replace_terms(terms, frob_sq[k], prefix_sum[k])
    report = delivered.report()
    report["abrdf_rmse_prefix"] = [float(v) for v in abrdf[:k + 1]]
    report["relative_frobenius_prefix"] = [float(math.sqrt(v / terms.data_sq)) if terms.data_sq else 0.0
                                           for v in frob_sq[:k + 1]]
    report["captured_energy_prefix"] = [float(v) for v in captured[:k + 1]]
    return RankChoice(k=int(k), report=report, record=record, warning=warning)


def truncate(final, k: int):
    """The first ``k`` components of a :class:`~btfdist.linalg.Projection` (U, S and the V rotation).

    Parameters
    ----------
    final : btfdist.linalg.Projection
        The finished pass 2.
    k : int
        Components to keep.

    Returns
    -------
    btfdist.linalg.Projection
    """
    if k == final.S.shape[0]:
        return final
    return dataclasses.replace(final, U=final.U[:, :k], S=final.S[:k], rotation=final.rotation[:, :k])


class TargetWarning(UserWarning):
    """A rank chosen by target that does not meet it, or a pass 1 estimate that pass 2 had to correct."""


def rank_from_pass2(client, W, residual_sq, final, terms, target, k_estimate, k_cap) -> RankChoice:
    """Every prefix's exact ABRDF RMSE from pass 2's outputs (W and each texel's residual; no data read),
    then :func:`choose_rank`; warns with :class:`TargetWarning` when it says so."""
    import warnings

    import dask.array as da

    from .graph.diagnostics import build_prefix_rmse

    S = np.asarray(final.S, dtype=np.float64)
    scaled = np.asarray(final.rotation, dtype=np.float64) * S[None, :]   # W @ scaled = V S in the final basis
    residual = da.from_array(np.asarray(residual_sq, dtype=np.float64), chunks=W.chunks[:2])
    prefix_sum = client.compute(build_prefix_rmse(W, residual, scaled, terms.n_rows)).result()
    choice = choose_rank(terms, S, prefix_sum, target, k_estimate, k_cap)
    if choice.warning:
        warnings.warn(choice.warning, TargetWarning, stacklevel=3)
    return choice


# --------------------------------------------------------------------------------------------------------
# compress --color ycocg --chroma-k C


def default_chroma_k(k: int) -> int:
    """Components per chroma channel when only ``k`` (luma) is given: a quarter, at least 1.

    >>> default_chroma_k(120), default_chroma_k(3)
    (30, 1)
    """
    return max(1, math.ceil(k / 4))


def compress_per_channel(source, out=None, *, color: str, k: int | None = None, chroma_k: int | None = None,
                         overwrite: bool | None = None, texels=None, views=None, lights=None, client=None,
                         cluster: dict | None = None, progress: bool = False, config_file=None, **options):
    """:func:`btfdist.compress` with a colour decorrelation and per-channel ranks (:mod:`btfdist.btf.percolor`).

    The luma channel gets ``k`` components, each chroma channel ``chroma_k``; every channel is compressed
    on its own by the block method, so the data is read twice per channel (six passes in all).
    ``options`` are the other options of :func:`btfdist.compress` (iters, keep, dtype, ...).

    Returns
    -------
    xarray.Dataset
        The per-channel compressed BTF (opened from ``out`` when given). attrs ``error_report`` holds each
        channel's report in its own (decorrelated) units; :func:`btfdist.evaluate` measures the RGB error.
    """
    import xarray as xr

    from .api import _client_for, compress
    from .btf.compressed import write_compressed
    from .btf.crop import Crop
    from .btf.layout import absolute
    from .btf.output import check_output
    from .btf.reader import open_source
    from .btf.percolor import check_color, per_channel_dataset, to_color
    from .config import resolve

    names, _ = check_color(color)
    if options.get("target_rmse") is not None or options.get("energy") is not None:
        raise ValueError("--target-rmse / --energy choose one rank; with --color give k and --chroma-k instead")
    options = {key: v for key, v in options.items() if key not in ("target_rmse", "energy")}
    opts = resolve("compress", {"k": k, "overwrite": overwrite}, config_file=config_file)
    k = int(opts["k"])
    chroma_k = default_chroma_k(k) if chroma_k is None else chroma_k
    if isinstance(chroma_k, bool) or not isinstance(chroma_k, numbers.Integral) or chroma_k < 1:
        raise ValueError(f"chroma_k must be a positive integer, got {chroma_k!r}")
    ds, source_name = open_source(source)
    crop = Crop.from_options(ds["btf"].shape, texels, views, lights)
    if crop is not None:
        crop = crop.with_layout(ds)
        ds = crop.apply(ds)
    mapped = to_color(ds, color)   # checks the channels are R, G, B
    out = None if out is None else absolute(out)
    if out is not None:
        check_output(out, [source], overwrite=bool(opts["overwrite"]))
    ranks = {name: (k if i == 0 else int(chroma_k)) for i, name in enumerate(names)}
    cluster_opts = resolve("cluster", cluster, config_file=config_file)
    parts = {}
    with _client_for(client, cluster_opts) as cl:
        for i, name in enumerate(names):
            parts[name] = compress(mapped.isel(channel=[i]), None, k=ranks[name], client=cl, progress=progress,
                                   config_file=config_file, **options)
    attrs = {
        "title": "btfdist compressed BTF (per-channel ranks)",
        "btfdist_version": parts[names[0]].attrs["btfdist_version"],
        "parameters": {"color": color, "k": k, "chroma_k": int(chroma_k),
                       **{name: parts[name].attrs["parameters"] for name in names}},
        "versions": parts[names[0]].attrs["versions"],
        "timings_s": {name: parts[name].attrs["timings_s"] for name in names},
        "passes_over_data": int(sum(parts[name].attrs["passes_over_data"] for name in names)),
        "bytes_read": int(sum(parts[name].attrs["bytes_read"] for name in names)),
        "source": str(source_name),
        "error_report": {"per_channel": {name: parts[name].attrs["error_report"] for name in names},
                         "note": f"errors of each {color} channel in its own units; `btfdist evaluate` "
                                 "gives the RGB error"},
        "raw_attrs": parts[names[0]].attrs["raw_attrs"],
        "row_order": "view,light", "column_order": "y,x",
        **({} if crop is None else {"crop": crop.record()}),
    }
    result = per_channel_dataset(parts, color, attrs)
    if out is None:
        return result
    write_compressed(result, out, overwrite=bool(opts["overwrite"]), inputs=[source])
    return xr.open_zarr(out, consolidated=False)
