"""The array namespace of an input: NumPy or CuPy, resolved once per call.

Kernels call :func:`namespace` on their inputs and then use only that module, so the same code runs on host
and device arrays without a host round trip.
"""

from __future__ import annotations

import numpy as np


def namespace(*arrays):
    """Return the array module (``numpy`` or ``cupy``) that owns ``arrays``.

    Raises
    ------
    TypeError
        If the arrays mix NumPy and CuPy.
    """
    modules = {_module_of(a) for a in arrays if a is not None}
    if len(modules) > 1:
        raise TypeError("inputs mix NumPy and CuPy arrays; move them to one device first")
    return modules.pop() if modules else np


def _module_of(array):
    if type(array).__module__.startswith("cupy"):
        import cupy

        return cupy
    return np


def is_cupy(array) -> bool:
    """True if ``array`` is a CuPy array."""
    return type(array).__module__.startswith("cupy")


def to_numpy(array) -> np.ndarray:
    """Copy a NumPy or CuPy array to host memory (a no-op for NumPy)."""
    if is_cupy(array):
        return array.get()
    return np.asarray(array)


def eps(dtype) -> float:
    """Machine epsilon of a floating dtype."""
    return float(np.finfo(np.dtype(dtype)).eps)
