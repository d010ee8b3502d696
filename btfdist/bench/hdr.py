"""Linear against logarithmic factorization of HDR data (Bonn's tools store ``log(x + 1e-5)``): the
experiment behind ``jobs/bench_hdr_log.py``."""

from __future__ import annotations
import time
import numpy as np
from ..linalg import (abrdf_rmse_columns, block_pca)


LOG_OFFSET = 1e-5   # Bonn's tools store log(x + 1e-5)


def hdr_matrix(m: int, n: int, decades: float = 12.0, rank: int = 3, noise: float = 0.01, seed: int = 0):
    """A positive HDR matrix spanning about ``decades`` orders of magnitude around 1 (1e-6 .. 1e6 by default).

    Parameters
    ----------
    m, n : int
        Shape.
    decades : float
        Orders of magnitude the values span.
    rank : int
        Products of log-uniform row and column factors summed (weights 1, 1/2, 1/4, ...).
    noise : float
        Relative standard deviation of multiplicative Gaussian noise.
    seed : int
        Seeds the factors and the noise.

    Returns
    -------
    numpy.ndarray of shape (m, n), float32
        Non-negative values.
    """
    rng = np.random.default_rng(seed)
    half = decades / 4
    M = sum(np.outer(10 ** rng.uniform(-half, half, m), 10 ** rng.uniform(-half, half, n)) * 0.5 ** i
            for i in range(rank))
    return (M * (1 + noise * rng.standard_normal((m, n)))).clip(min=0).astype(np.float32)


def hdr_log_effect(M, ks, *, n_blocks: int = 4) -> list[dict]:
    """The error of compressing HDR data as it is (linear) or as ``log(x + 1e-5)`` (decoded by ``exp - 1e-5``),
    measured in linear radiance.

    Parameters
    ----------
    M : numpy.ndarray of shape (m, n), float32
        Non-negative HDR data.
    ks : sequence of int
        Ranks to compress at.
    n_blocks : int
        Column blocks of :func:`~btfdist.linalg.block_pca` (default knobs otherwise).

    Returns
    -------
    list of dict
        Per k and mapping: ABRDF RMSE, the median and 99th-percentile relative error per value (against
        ``max(x, 1e-5)``: what a renderer's tone mapping sees), seconds, and whether every value is finite.
    """
    rows = []
    L = np.log(M.astype(np.float64) + LOG_OFFSET).astype(np.float32)
    scale = np.maximum(M.astype(np.float64), LOG_OFFSET)
    for k in ks:
        for mapping, data in (("linear", M), ("log(x + 1e-5)", L)):
            start = time.perf_counter()
            r = block_pca(data, k, n_blocks=n_blocks)
            seconds = time.perf_counter() - start
            approx = r.mean[:, None].astype(np.float64) + (r.U.astype(np.float64) * r.S) @ r.V.astype(np.float64).T
            if mapping != "linear":
                approx = np.exp(approx) - LOG_OFFSET
            rel = np.abs(approx - M) / scale
            rows.append(dict(k=int(k), mapping=mapping, seconds=seconds, abrdf_rmse=abrdf_rmse_columns(M, approx),
                             median_relative_error=float(np.median(rel)), p99_relative_error=float(np.quantile(rel, 0.99)),
                             finite=bool(np.isfinite(approx).all())))
    return rows
