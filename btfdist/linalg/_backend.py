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


def set_tf32(on: bool) -> None:
    """Let CuPy's float32 products use the tensor cores' TF32 mode (10-bit mantissa inputs, float32
    accumulation), or not. Process-wide; set by every GPU task, so a worker follows each run's choice."""
    from cupy._core import _routines_linalg

    # COMPUTE_TYPE_TF32 (7) / COMPUTE_TYPE_DEFAULT (1) of cupy/_core/_routines_linalg.pyx, as CUPY_TF32 sets
    # them, but per run instead of per process.
    _routines_linalg.set_compute_type(np.float32, 7 if on else 1)
