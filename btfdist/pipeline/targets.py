"""The rank a scene requires (``compress --target-rmse`` / ``--energy``): estimated from pass 1's spectrum,
verified from pass 2's exact errors of every prefix, and the record of the choice.

:func:`btfdist.pipeline.pca.run_pca` calls these; the numbers come from :mod:`btfdist.linalg.rank`, the
graph from :mod:`btfdist.graph.diagnostics`; the target itself is :class:`btfdist.options.Target`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..linalg.rank import estimate_rank, frobenius_prefix, pick_rank
from ..errors import TargetWarning
from ..options import Target, check_target

__all__ = ["RankChoice", "Target", "check_target", "choose_rank", "projection_rank", "rank_from_pass2",
           "truncate"]


# --------------------------------------------------------------------------------------------------------
# compress --target-rmse / --energy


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


def rank_from_pass2(client, W, residual_sq, final, terms, target, k_estimate, k_cap, *,
                    in_memory: bool = False) -> RankChoice:
    """Every prefix's exact ABRDF RMSE from pass 2's outputs (W and each texel's residual; no data read),
    then :func:`choose_rank`; warns with :class:`~btfdist.errors.TargetWarning` when it says so.

    Parameters
    ----------
    client : distributed.Client
        Where the prefix errors are computed when W is not in this process's memory.
    W : dask.array.Array of shape (ny, nx, k_project)
        Pass 2's projections.
    residual_sq : numpy.ndarray of shape (ny, nx)
        Each texel's squared residual at the projected rank.
    final : btfdist.linalg.Projection
        The finished pass 2 (S and the rotation of W into the final basis).
    terms : btfdist.linalg.ErrorTerms
        Pass 2's sums.
    target : Target or None
        What the scene requires (None: a fixed k).
    k_estimate : int or None
        Pass 1's estimate.
    k_cap : int
        The run's k.
    in_memory : bool, default False
        W's chunks are NumPy arrays in this process (pass 2 brought them here): the same graph runs here,
        synchronously, in the same order (the same sums to the bit), instead of sending W back to the
        cluster: a round trip and a task per block (96 blocks of 64 texels on one worker process: 0.08 s
        against 0.94 s).

    Returns
    -------
    RankChoice
    """
    import warnings

    import dask
    import dask.array as da

    from ..graph.diagnostics import build_prefix_rmse

    S = np.asarray(final.S, dtype=np.float64)
    scaled = np.asarray(final.rotation, dtype=np.float64) * S[None, :]   # W @ scaled = V S in the final basis
    residual = da.from_array(np.asarray(residual_sq, dtype=np.float64), chunks=W.chunks[:2])
    prefix = build_prefix_rmse(W, residual, scaled, terms.n_rows)
    prefix_sum = dask.compute(prefix, scheduler="sync")[0] if in_memory else client.compute(prefix).result()
    choice = choose_rank(terms, S, prefix_sum, target, k_estimate, k_cap)
    if choice.warning:
        warnings.warn(choice.warning, TargetWarning, stacklevel=3)
    return choice


# --------------------------------------------------------------------------------------------------------
# compress --color ycocg --chroma-k C


