"""Speed against accuracy: sweep the block method's knobs, measure every setting, plot the Pareto front.

``btfdist bench tradeoff`` (and ``jobs/tradeoff.py``) run :func:`run_sweep` from a YAML config
(``configs/tradeoff.yaml``). Every setting runs on every case: small synthetic BTFs (clean and noisy, two
materials) and matrices with known spectra (flat, power law, with a gap). For each it records the time, the
block-sized products and the passes over the data, the ABRDF RMSE (seed paper eq. 7) and its increase over
the exact float64 truncated SVD of the same matrix, and the largest principal angle between the computed and
the exact rank-k subspaces. Peers in the same run: scikit-learn ``randomized_svd`` and dask
``svd_compressed``, both with QR-normalized power iterations. The outputs are JSON, a markdown table and a
Pareto plot (time against mean excess error, the default marked), from which the presets (btfdist.options.PRESETS, docs/knobs.md) come.
"""

from __future__ import annotations

import itertools
import json
import math
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..linalg import abrdf_rmse_columns, block_pca, defaults, largest_principal_angle
from ..linalg._backend import to_numpy

__all__ = ["default_config_path", "device_name", "load_config", "rerender", "run_sweep"]


DEFAULT_SETTING = dict(iters=defaults.ITERS, tol=defaults.TOL, oversample=defaults.OVERSAMPLE, solver=defaults.SOLVER)
TIME_BAND = ERROR_BAND = 1.05   # "on the Pareto front or within 5 % of it"


@dataclass
class _Case:
    """One matrix of the sweep and its exact float64 reference."""

    name: str
    kind: str              # "btf" or "spectrum"
    M: Any                 # (m, n) float32 (host)
    k: int
    exact_rmse: float      # ABRDF RMSE of the exact rank-k truncated SVD
    exact_U: Any           # (m, k) float64


def _exact_reference(M, k: int):
    """ABRDF RMSE and U of the exact float64 rank-k truncated SVD of the columns of ``M`` about their mean."""
    A = np.asarray(M, dtype=np.float64)
    mean = A.mean(axis=1)
    u, s, vt = np.linalg.svd(A - mean[:, None], full_matrices=False)
    approx = mean[:, None] + (u[:, :k] * s[:k]) @ vt[:k]
    return abrdf_rmse_columns(A, approx), u[:, :k]


def _spectrum_of(kind: str, rank: int, k: int) -> np.ndarray:
    """The known spectra of the sweep: "flat" (decays by 2 over the rank: gap s_k/s_(k+1) near 1), "power-law"
    (s_i = 1/i) and "gap" (a factor 10 between s_k and s_(k+1)).

    >>> _spectrum_of("gap", 6, 2).round(3).tolist()
    [10.0, 5.0, 1.0, 0.7, 0.4, 0.1]
    """
    i = np.arange(1, rank + 1, dtype=np.float64)
    if kind == "flat":
        return 1.0 - 0.5 * (i - 1) / max(rank - 1, 1)
    if kind == "power-law":
        return 1.0 / i
    if kind == "gap":
        return np.concatenate([np.linspace(10, 5, k), np.linspace(1, 0.1, rank - k)])
    raise ValueError(f"unknown spectrum {kind!r}; choose flat, power-law or gap")


def _spectrum_matrix(kind: str, m: int, n: int, rank: int, k: int, seed: int = 0, noise: float = 0.0) -> np.ndarray:
    """``mean 1^T + U diag(s) V^T (+ noise)`` in float32, with orthonormal U, V (V centred) and s from
    :func:`spectrum_of`."""
    rng = np.random.default_rng(seed)
    s = _spectrum_of(kind, rank, k)
    u, _ = np.linalg.qr(rng.standard_normal((m, rank)))
    g = rng.standard_normal((n, rank))
    v, _ = np.linalg.qr(g - g.mean(axis=0))
    M = rng.uniform(0.5, 2.0, m)[:, None] + (u * s) @ v.T
    if noise:
        M = M + noise * s[0] / math.sqrt(n) * rng.standard_normal((m, n))
    return M.astype(np.float32)


def _btf_matrix(material: str, size: int, sampling, noise: float, seed: int = 0) -> np.ndarray:
    """A small synthetic BTF as its float32 matrix M (rows view, light, channel; columns texels)."""
    from ..model.directions import ring_set
    from ..model.layout import as_matrix
    from ..synth.materials import synthesize

    if isinstance(sampling, dict):
        dirs = ring_set(sampling["thetas"], sampling["counts"], name="tradeoff")
        sampling = (dirs, dirs)
    ds = synthesize(material, size, sampling, seed, noise=noise)
    return np.asarray(as_matrix(ds).compute(scheduler="threads"), dtype=np.float32)


def _make_cases(config: dict) -> list[_Case]:
    """The sweep's matrices from the ``btf`` and ``spectra`` sections of a config."""
    cases = []
    b = config.get("btf") or {}
    for material, noise in itertools.product(b.get("materials", []), b.get("noise", [])):
        M = _btf_matrix(material, b["size"], b.get("sampling", "ubo2003"), noise, b.get("seed", 0))
        rmse, U = _exact_reference(M, b["k"])
        cases.append(_Case(f"btf {material} {b['size']}^2 noise {noise:g}", "btf", M, b["k"], rmse, U))
    s = config.get("spectra") or {}
    for kind in s.get("kinds", []):
        M = _spectrum_matrix(kind, s["m"], s["n"], s["rank"], s["k"], s.get("seed", 0), s.get("noise", 0.0))
        rmse, U = _exact_reference(M, s["k"])
        cases.append(_Case(f"spectrum {kind} {s['m']}x{s['n']}", "spectrum", M, s["k"], rmse, U))
    return cases


def _settings(config: dict) -> list[dict]:
    """The block method's settings: the grids of the ``sweep`` section, then each variant on the default."""
    sweep = config.get("sweep") or {}
    out: list[dict] = []
    for grid in sweep.get("grids", []):
        keys = list(grid)
        for values in itertools.product(*(grid[key] for key in keys)):
            out.append({**DEFAULT_SETTING, **dict(zip(keys, values))})
    for variant in sweep.get("variants", []):
        out.append({**DEFAULT_SETTING, **variant})
    out.append(dict(DEFAULT_SETTING))
    unique: dict[str, dict] = {}
    for option in out:
        unique.setdefault(_label(option), option)
    return list(unique.values())


def _label(option: dict) -> str:
    """A setting's name in the table and the plot, e.g. ``em i15 p10 tol1e-04``."""
    parts = [option.get("solver", defaults.SOLVER)]
    if option.get("solver") != "exact":
        parts.append(f"i{option['iters']}")
    parts.append(f"p{option['oversample']}")
    if option.get("solver") != "exact":
        parts.append("tol-" if not option.get("tol") else f"tol{option['tol']:.0e}")
    for key in ("v", "keep", "split_every", "merge", "dtype", "n_blocks", "tf32"):
        if key in option and option[key] not in (None, False):
            parts.append(f"{key}={option[key]}")
    return " ".join(parts)


def _sync(xp) -> None:
    if xp.__name__ == "cupy":
        xp.cuda.Device().synchronize()


def _measure(case: _Case, approx_rmse: float, U) -> dict:
    excess = 100.0 * (approx_rmse / case.exact_rmse - 1.0) if case.exact_rmse > 0 else 0.0
    return dict(abrdf_rmse=approx_rmse, exact_rmse=case.exact_rmse, excess_percent=excess,
                largest_angle=largest_principal_angle(to_numpy(U).astype(np.float64), case.exact_U))


def _best_of(repeats: int, func):
    """(value of the last call, least seconds over ``repeats`` calls): the machine's noise only adds time."""
    best = math.inf
    for _ in range(max(int(repeats), 1)):
        start = time.perf_counter()
        value = func()
        best = min(best, time.perf_counter() - start)
    return value, best


def _run_block(case: _Case, option: dict, *, n_blocks: int, xp=np, repeats: int = 1) -> dict:
    """One setting of block_pca on one case: time (least of ``repeats``), products, passes, iterations and
    the errors."""
    kwargs = {key: value for key, value in option.items()}
    kwargs.setdefault("n_blocks", n_blocks)
    M = xp.asarray(case.M)

    def call():
        _sync(xp)
        out = block_pca(M, case.k, **kwargs)
        _sync(xp)
        return out

    result, seconds = _best_of(repeats, call)
    m, n = case.M.shape
    if result.options["solver"] == "exact":      # Householder QR and SVD of each block, then the projection
        gflop = (4 * m * n * min(m, -(-n // result.options["n_blocks"])) + 2 * m * n * case.k) / 1e9
    else:
        gflop = 2 * m * n * (case.k + result.options["oversample"]) * result.products / 1e9
    approx = result.mean[:, None].astype(xp.float64) + (result.U.astype(xp.float64) * result.S.astype(xp.float64)) \
        @ result.V.astype(xp.float64).T
    rmse = abrdf_rmse_columns(M, approx)
    return dict(case=case.name, method="btfdist block_pca", setting=_label(option), options=result.options,
                seconds=seconds, gflop=gflop, products=result.products, passes=result.passes,
                mean_iterations=float(np.mean(result.iterations)), **_measure(case, rmse, result.U))


def _run_sklearn(case: _Case, n_iter: int, oversample: int, repeats: int = 1) -> dict:
    """scikit-learn ``randomized_svd`` of the centred matrix, QR-normalized power iterations (host)."""
    from sklearn.utils.extmath import randomized_svd

    M = case.M
    mean = M.mean(axis=1, dtype=np.float64)

    def call():
        A = M - M.mean(axis=1, dtype=np.float64).astype(M.dtype)[:, None]
        return randomized_svd(A, case.k, n_oversamples=oversample, n_iter=n_iter, power_iteration_normalizer="QR",
                              random_state=0)

    (u, s, vt), seconds = _best_of(repeats, call)
    approx = mean[:, None] + (u.astype(np.float64) * s) @ vt.astype(np.float64)
    return dict(case=case.name, method="sklearn randomized_svd", setting=f"sklearn q{n_iter} p{oversample}",
                options=dict(n_iter=n_iter, n_oversamples=oversample, power_iteration_normalizer="QR"),
                seconds=seconds, gflop=_peer_gflop(case, n_iter, oversample), products=2 * n_iter + 2,
                passes=2 * n_iter + 2, mean_iterations=float(n_iter), **_measure(case, abrdf_rmse_columns(M, approx), u))


def _peer_gflop(case: _Case, n_iter: int, oversample: int) -> float:
    m, n = case.M.shape
    return 2 * m * n * (case.k + oversample) * (2 * n_iter + 2) / 1e9


def _run_dask(case: _Case, n_iter: int, oversample: int, n_blocks: int, repeats: int = 1) -> dict:
    """dask ``svd_compressed`` of the centred matrix (column chunks as the blocks), ``iterator="QR"``."""
    import dask
    import dask.array as da

    M = case.M
    mean = M.mean(axis=1, dtype=np.float64)

    def call():
        A = da.from_array(M - M.mean(axis=1, dtype=np.float64).astype(M.dtype)[:, None],
                          chunks=(M.shape[0], -(-M.shape[1] // n_blocks)))
        u, s, v = da.linalg.svd_compressed(A, case.k, n_oversamples=oversample, n_power_iter=n_iter,
                                           iterator="QR", seed=0)
        return dask.compute(u, s, v, scheduler="threads")

    (u, s, v), seconds = _best_of(repeats, call)
    approx = mean[:, None] + (u.astype(np.float64) * s) @ v.astype(np.float64)
    return dict(case=case.name, method="dask svd_compressed", setting=f"dask q{n_iter} p{oversample}",
                options=dict(n_power_iter=n_iter, n_oversamples=oversample, iterator="QR"),
                seconds=seconds, gflop=_peer_gflop(case, n_iter, oversample), products=2 * n_iter + 2,
                passes=2 * n_iter + 2, mean_iterations=float(n_iter), **_measure(case, abrdf_rmse_columns(M, approx), u))


def _summarize(rows: list[dict]) -> list[dict]:
    """One line per setting over all cases: total seconds, mean and largest excess, mean products.

    Settings with another block count than the sweep's (``n_blocks=`` variants) are shown but kept off the
    fronts: the block width is set by the workers' memory, not traded for accuracy."""
    by: dict[str, list[dict]] = {}
    for row in rows:
        by.setdefault(row["setting"], []).append(row)
    out = []
    for name, group in by.items():
        out.append(dict(setting=name, method=group[0]["method"], n_cases=len(group),
                        seconds=sum(r["seconds"] for r in group), gflop=sum(r["gflop"] for r in group),
                        mean_excess_percent=float(np.mean([r["excess_percent"] for r in group])),
                        max_excess_percent=float(np.max([r["excess_percent"] for r in group])),
                        max_angle=float(np.max([r["largest_angle"] for r in group])),
                        products=float(np.mean([r["products"] for r in group])),
                        passes=float(np.mean([r["passes"] for r in group])),
                        mean_iterations=float(np.mean([r["mean_iterations"] for r in group])),
                        comparable="n_blocks=" not in name))
    comparable = [r for r in out if r["comparable"]]
    _mark_front(comparable, cost="gflop", suffix="_gflop")
    _mark_front(comparable)
    for r in out:
        if not r["comparable"]:
            r.update(pareto=None, within_5_percent=None, pareto_gflop=None, within_5_percent_gflop=None)
    return out


def _mark_front(summary: list[dict], floor: float = 1e-6, *, cost: str = "seconds", suffix: str = "") -> list[dict]:
    """Mark each setting ``pareto`` (no other is at least as fast and as accurate, and better in one) and
    ``within_5_percent`` (no other is both 5 % faster and 5 % more accurate). Errors below ``floor`` percent
    count as equal (rounding). ``cost`` names the cost (``seconds``, or ``gflop`` of the products' model) and
    ``suffix`` is appended to the two keys.

    >>> rows = _mark_front([dict(seconds=1, mean_excess_percent=1.0), dict(seconds=2, mean_excess_percent=0.1),
    ...                    dict(seconds=2.02, mean_excess_percent=0.5)])
    >>> [(r["pareto"], r["within_5_percent"]) for r in rows]
    [(True, True), (True, True), (False, True)]
    """
    def err(r):
        return max(r["mean_excess_percent"], floor)

    for r in summary:
        r["pareto" + suffix] = not any((o[cost] <= r[cost] and err(o) <= err(r)) and (o[cost] < r[cost] or err(o) < err(r))
                                       for o in summary if o is not r)
        r["within_5_percent" + suffix] = not any(o[cost] * TIME_BAND <= r[cost] and err(o) * ERROR_BAND <= err(r)
                                                 for o in summary if o is not r)
    return summary


def _plot(summary: list[dict], default: str, path, title: str) -> None:
    """Mean excess error over the exact truncated SVD against time (left) and against the products' GFLOP
    (right, the cost model that holds at scale), one point per setting; each front drawn, the default starred."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5))
    styles = {"btfdist block_pca": "o", "sklearn randomized_svd": "s", "dask svd_compressed": "^"}
    colours = {"em": "tab:blue", "randomized": "tab:green", "exact": "tab:purple"}
    d = next(r for r in summary if r["setting"] == default)
    for ax, cost, suffix, xlabel in ((axes[0], "seconds", "", "time over all cases (s)"),
                                     (axes[1], "gflop", "_gflop", "GFLOP of the large products over all cases")):
        for r in summary:
            solver = r["setting"].split()[0]
            colour = colours.get(solver, "tab:red" if "sklearn" in r["method"] else "tab:orange")
            ax.scatter(r[cost], max(r["mean_excess_percent"], 1e-4), marker=styles.get(r["method"], "o"),
                       s=22, color=colour, alpha=0.7)
        front = sorted((r for r in summary if r["pareto" + suffix]), key=lambda r: r[cost])
        for r in summary:
            if not r["comparable"]:
                ax.annotate(r["setting"].split()[-1], (r[cost], max(r["mean_excess_percent"], 1e-4)), fontsize=7)
        ax.step([r[cost] for r in front], [max(r["mean_excess_percent"], 1e-4) for r in front], "k-", lw=1,
                where="post", label="Pareto front")
        ax.scatter(d[cost], max(d["mean_excess_percent"], 1e-4), marker="*", s=260, color="gold",
                   edgecolor="k", zorder=5, label=f"default ({default})")
        for name, colour, marker in (("block_pca em", "tab:blue", "o"), ("block_pca randomized", "tab:green", "o"),
                                     ("block_pca exact", "tab:purple", "o"),
                                     ("sklearn randomized_svd (QR)", "tab:red", "s"),
                                     ("dask svd_compressed (QR)", "tab:orange", "^")):
            ax.scatter([], [], color=colour, marker=marker, label=name)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel(xlabel)
        ax.set_ylabel("mean ABRDF RMSE above the exact truncated SVD (%)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _markdown(result: dict) -> str:
    """The sweep as a markdown table (one line per setting over all cases, then the per-case rows of the
    default and the peers)."""
    lines = [f"# Trade-off sweep: {result['device']}", "",
             f"Command: `{result['command']}`. Cases: " + "; ".join(
                 f"{c['name']} (m={c['m']}, n={c['n']}, k={c['k']})" for c in result["cases"]) + ".",
             f"Blocks: {result['n_blocks']}. Time: seconds summed over the cases (each the least of "
             f"{result['config'].get('repeats', 1)} runs; BLAS threads: {result['config'].get('blas_threads') or 'all'}). Excess: ABRDF RMSE above the "
             "exact float64 truncated SVD, mean and largest over the cases. Angle: largest principal angle "
             "to the exact rank-k subspace (radians, largest over the cases). Products: block-sized products "
             "per block (each a sweep over a block in memory); passes: reads of the data (out of core, every "
             "product of a peer is one).", "",
             f"Default `{result['default']}`: in time, on the Pareto front: {result['default_row']['pareto']}, "
             f"within 5 % of it: {result['default_row']['within_5_percent']}; in GFLOP of the products (the cost "
             f"at scale, free of this machine's load), on the front: {result['default_row']['pareto_gflop']}, "
             f"within 5 %: {result['default_row']['within_5_percent_gflop']}. Fronts among the settings with "
             f"{result['n_blocks']} blocks and the peers; rows with other block counts show what blocking costs "
             "(the block width follows the workers' memory).", "",
             "| setting | method | time s | GFLOP | mean excess % | max excess % | max angle | products | passes | "
             "iterations | front (time) | front (GFLOP) |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def mark(r, suffix):
        if r["pareto" + suffix] is None:
            return "(other blocks)"
        return "front" if r["pareto" + suffix] else ("5 %" if r["within_5_percent" + suffix] else "")

    for r in sorted(result["summary"], key=lambda r: r["gflop"]):
        star = " **(default)**" if r["setting"] == result["default"] else ""
        lines.append(f"| {r['setting']}{star} | {r['method']} | {r['seconds']:.3f} | {r['gflop']:.2f} | "
                     f"{r['mean_excess_percent']:.4g} | {r['max_excess_percent']:.4g} | {r['max_angle']:.2e} | "
                     f"{r['products']:.1f} | {r['passes']:.0f} | {r['mean_iterations']:.1f} | {mark(r, '')} | "
                     f"{mark(r, '_gflop')} |")
    lines += ["", "Per case, the default and the peers:", "",
              "| case | setting | time s | ABRDF RMSE | exact | excess % | angle | iterations |",
              "|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        if r["setting"] == result["default"] or r["method"] != "btfdist block_pca":
            lines.append(f"| {r['case']} | {r['setting']} | {r['seconds']:.3f} | {r['abrdf_rmse']:.5g} | "
                         f"{r['exact_rmse']:.5g} | {r['excess_percent']:.4g} | {r['largest_angle']:.2e} | "
                         f"{r['mean_iterations']:.1f} |")
    return "\n".join(lines) + "\n"


def device_name(backend: str) -> str:
    """The machine in words.

    Parameters
    ----------
    backend : {"numpy", "cupy"}
        Where the sweep runs.

    Returns
    -------
    str
        The GPU's name on CuPy, else the CPU and its core count.
    """
    if backend == "cupy":
        import cupy

        props = cupy.cuda.runtime.getDeviceProperties(cupy.cuda.Device().id)
        return props["name"].decode() if isinstance(props["name"], bytes) else str(props["name"])
    import os

    return f"CPU {platform.processor() or platform.machine()}, {os.cpu_count()} cores"


def default_config_path() -> Path:
    """The sweep definition that ships with the source tree.

    Returns
    -------
    pathlib.Path
        ``configs/tradeoff.yaml`` of the source tree.

    Raises
    ------
    FileNotFoundError
        An installed package has no source tree: pass ``--config``.
    """
    tree = Path(__file__).resolve().parents[2] / "configs" / "tradeoff.yaml"
    if not tree.is_file():
        raise FileNotFoundError(f"no sweep config at {tree}; pass --config FILE (see configs/tradeoff.yaml)")
    return tree


def load_config(path) -> dict:
    """Read a sweep definition.

    Parameters
    ----------
    path : str or path-like
        A YAML file like ``configs/tradeoff.yaml``.

    Returns
    -------
    dict
        Its ``tradeoff`` section (or the whole file when it has none).
    """
    data = yaml.safe_load(Path(path).read_text()) or {}
    return data.get("tradeoff", data)


def run_sweep(config: dict, out_prefix, *, backend: str = "numpy", command: str = "", log=print) -> dict:
    """Run the sweep of ``config`` and write ``<out_prefix>.json``, ``.md`` and ``.png``.

    Parameters
    ----------
    config : dict
        Sections ``btf``, ``spectra``, ``sweep`` (``grids``, ``variants``, ``peers``) and ``n_blocks``, as
        in ``configs/tradeoff.yaml``.
    out_prefix : path
        Where the three files go (``benchmarks/results/tradeoff-cpu`` gives ``tradeoff-cpu.json`` ...).
    backend : {"numpy", "cupy"}
        Where block_pca runs (the peers always run on the host: scikit-learn has no GPU path; dask's runs
        on NumPy chunks).
    command : str
        The command line that ran it, recorded in the outputs.
    log : callable
        Called with one line per case as the sweep goes.

    Returns
    -------
    dict
        What the JSON holds: cases, rows (per case and setting), summary (per setting), the default's line.
    """
    if backend not in ("numpy", "cupy"):
        raise ValueError(f"backend must be numpy or cupy, got {backend!r}")
    threads = config.get("blas_threads")
    if threads:
        # On a shared machine a multi-threaded BLAS waits on busy cores (50 times slower here under load);
        # one thread per process measures the method, not the contention. Peers get the same limit.
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=int(threads)):
            return _sweep(config, out_prefix, backend, command, log)
    return _sweep(config, out_prefix, backend, command, log)


def _sweep(config, out_prefix, backend, command, log) -> dict:
    xp = np
    if backend == "cupy":
        import cupy as xp
    out_prefix = Path(out_prefix)
    out_prefix.parent.mkdir(parents=True, exist_ok=True)
    n_blocks = int(config.get("n_blocks", 4))
    repeats = int(config.get("repeats", 1))
    cases = _make_cases(config)
    options = _settings(config)
    if backend == "cupy":
        options += [{**o, "tf32": True} for o in options if o.get("dtype", "float32") != "float64"
                    and config.get("tf32", True)]
    peers = (config.get("sweep") or {}).get("peers", {})
    rows = []
    for case in cases:
        log(f"{case.name}: m={case.M.shape[0]} n={case.M.shape[1]} k={case.k}, exact ABRDF RMSE {case.exact_rmse:.5g}")
        _run_block(case, DEFAULT_SETTING, n_blocks=n_blocks, xp=xp)   # warm-up (imports, kernel caches)
        for option in options:
            rows.append(_run_block(case, option, n_blocks=n_blocks, xp=xp, repeats=repeats))
        for q in peers.get("n_iter", []):
            for p in peers.get("oversample", [10]):
                rows.append(_run_sklearn(case, q, p, repeats))
                rows.append(_run_dask(case, q, p, n_blocks, repeats))
    summary = _summarize(rows)
    default = _label(DEFAULT_SETTING)
    default_row = next(r for r in summary if r["setting"] == default)
    result = dict(device=device_name(backend), backend=backend, command=command, n_blocks=n_blocks,
                  default=default, default_row=default_row,
                  cases=[dict(name=c.name, kind=c.kind, m=int(c.M.shape[0]), n=int(c.M.shape[1]), k=c.k,
                              exact_rmse=c.exact_rmse) for c in cases],
                  rows=rows, summary=summary, config=config)
    out_prefix.with_suffix(".json").write_text(json.dumps(result, indent=1, allow_nan=False, default=_plain))
    out_prefix.with_suffix(".md").write_text(_markdown(result))
    _plot(summary, default, out_prefix.with_suffix(".png"),
         f"btfdist trade-off sweep on {result['device']}: {len(cases)} cases, {n_blocks} blocks")
    return result


def rerender(json_path, out_prefix=None) -> dict:
    """Recompute the summary, the table and the plot of a sweep's JSON from its measured rows (no rerun).

    Parameters
    ----------
    json_path : str or path-like
        A ``run_sweep`` JSON.
    out_prefix : str or path-like, optional
        Where to write (default: beside the JSON).

    Returns
    -------
    dict
        The updated result.
    """
    json_path = Path(json_path)
    result = json.loads(json_path.read_text())
    prefix = Path(out_prefix) if out_prefix else json_path.with_suffix("")
    result["summary"] = _summarize(result["rows"])
    result["default_row"] = next(r for r in result["summary"] if r["setting"] == result["default"])
    prefix.with_suffix(".json").write_text(json.dumps(result, indent=1, allow_nan=False, default=_plain))
    prefix.with_suffix(".md").write_text(_markdown(result))
    _plot(result["summary"], result["default"], prefix.with_suffix(".png"),
          f"btfdist trade-off sweep on {result['device']}: {len(result['cases'])} cases, {result['n_blocks']} blocks")
    return result


def _plain(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    raise TypeError(f"not JSON: {type(value).__name__}")


