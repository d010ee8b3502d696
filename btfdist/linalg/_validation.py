"""Checks that every kernel runs on its inputs before doing any arithmetic."""

from __future__ import annotations

import numbers

import numpy as np

from ._backend import namespace
from .defaults import SOLVERS


def check_matrix(array, what: str = "M") -> None:
    """Raise if ``array`` is not a 2-D float32/float64 matrix.

    Raises
    ------
    ValueError
        If ``array`` is not 2-D or is empty.
    TypeError
        If its dtype is not float32 or float64.
    """
    if getattr(array, "ndim", None) != 2:
        raise ValueError(f"{what} must be a 2-D matrix, got shape {getattr(array, 'shape', None)}")
    if 0 in array.shape:
        raise ValueError(f"{what} is empty (shape {array.shape})")
    dtype = np.dtype(array.dtype)
    if dtype not in (np.float32, np.float64):
        raise TypeError(
            f"{what} has dtype {dtype}; btfdist needs real float32 or float64 data "
            "(convert with .astype(numpy.float32))"
        )


def first_non_finite(array):
    """Where a 2-D ``array`` (NumPy or CuPy) is not finite: ``(count, row, column, kind)`` of its first
    NaN/Inf in C order (``kind`` is "NaN", "+Inf" or "-Inf"), or None if every entry is finite. The scan
    runs in the array's namespace (on the device for CuPy); only the answer comes to the host."""
    xp = namespace(array)
    finite = xp.isfinite(array)
    if bool(finite.all()):
        return None
    count = int(array.size - int(xp.count_nonzero(finite)))
    first = int(xp.argmin(finite.ravel()))  # index of the first False
    row, col = np.unravel_index(first, array.shape)
    value = float(array[row, col])
    kind = "NaN" if np.isnan(value) else ("+Inf" if value > 0 else "-Inf")
    return count, int(row), int(col), kind


def check_finite(array, what: str = "M", column_offset: int = 0) -> None:
    """Raise ``ValueError`` naming the first non-finite entry of a 2-D ``array``.

    ``column_offset`` is added to the reported column so that a block's error names the column of the whole
    matrix.
    """
    found = first_non_finite(array)
    if found is None:
        return
    count, row, col, kind = found
    raise ValueError(
        f"{what} contains {count} non-finite value(s); the first is {kind} at row {row}, "
        f"column {col + column_offset}"
    )


def check_rank(k, m: int, n: int, name: str = "k") -> int:
    """Return ``k`` as an int after checking 1 <= k <= min(m, n)."""
    if isinstance(k, bool) or not isinstance(k, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {k!r}")
    k = int(k)
    if k < 1:
        raise ValueError(f"{name} must be at least 1, got {k}")
    if k > min(m, n):
        raise ValueError(f"{name}={k} is larger than min(m, n) = min({m}, {n}) = {min(m, n)}")
    return k


ITERS_REASON = ("with 0 EM iterations each block's basis is the span of its random start, not of the data "
                "(382 % above the exact truncated SVD's ABRDF RMSE in benchmarks/results/iters-numpy.md)")


def check_iters(iters) -> int:
    """Return ``iters`` as an int after checking it is an integer >= 1.

    Zero iterations are refused rather than warned about: EM-PCA's first step is what brings the data into
    the basis, so ``iters=0`` returns the span of the seeded random start, a basis no caller wants.

    Raises
    ------
    TypeError
        If ``iters`` is not an integer (a bool is not one).
    ValueError
        If ``iters < 1``; the message says why 0 is refused.
    """
    if isinstance(iters, bool) or not isinstance(iters, numbers.Integral):
        raise TypeError(f"iters must be an integer, got {iters!r}")
    if iters < 1:
        raise ValueError(f"iters must be at least 1, got {int(iters)}: {ITERS_REASON}")
    return int(iters)


def check_solver(solver) -> str:
    """Return ``solver`` after checking it is one of :data:`SOLVERS`."""
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    return solver


def check_tol(tol) -> float | None:
    """Return ``tol`` as a float in [0, 1) or None (no stopping rule: run every iteration)."""
    if tol is None:
        return None
    if isinstance(tol, bool) or not isinstance(tol, (int, float, numbers.Real)):
        raise TypeError(f"tol must be a number or None, got {tol!r}")
    tol = float(tol)
    if not 0.0 <= tol < 1.0:
        raise ValueError(f"tol must be in [0, 1) (the sine of a principal angle), got {tol!r}")
    return tol


def check_oversample(oversample) -> int:
    """Return ``oversample`` as an int >= 0."""
    if isinstance(oversample, bool) or not isinstance(oversample, numbers.Integral):
        raise TypeError(f"oversample must be an integer, got {oversample!r}")
    if oversample < 0:
        raise ValueError(f"oversample must be at least 0, got {int(oversample)}")
    return int(oversample)
