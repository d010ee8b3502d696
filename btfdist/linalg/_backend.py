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
    accumulation), or not. Process-wide; set by every GPU task, so a worker follows each run's choice.

    Parameters
    ----------
    on : bool
        TF32 on or off.
    """
    from cupy._core import _routines_linalg

    # COMPUTE_TYPE_TF32 (7) / COMPUTE_TYPE_DEFAULT (1) of cupy/_core/_routines_linalg.pyx, as CUPY_TF32 sets
    # them, but per run instead of per process.
    _routines_linalg.set_compute_type(np.float32, 7 if on else 1)


def svd_flip(u, v=None):
    """scikit-learn's sign rule for singular vectors, in the namespace of ``u``: each column of ``u`` gets
    the sign that makes its largest-magnitude entry positive; the same rows of ``v`` (``vt``) flip with it.

    The rule is scikit-learn's :func:`sklearn.utils.extmath.svd_flip` (``u``-based; a test holds them equal),
    written out here: importing scikit-learn to call it took 1.5-2 s of a laptop's ``btfdist compress``. The
    decision is made on a host copy of ``u`` (for CuPy: an m x k transfer, once per fit) and the k signs are
    applied in ``u``'s namespace. A column of zeros keeps its sign (scikit-learn would zero the matching row of
    ``v``).

    Parameters
    ----------
    u : array of shape (m, k), NumPy or CuPy
        Left singular vectors (not modified).
    v : array of shape (k, n), optional
        The matching right singular vectors as rows (``vt`` of an SVD), same namespace as ``u`` (not
        modified).

    Returns
    -------
    u, v : arrays
        ``u`` and ``v`` with the signs applied (``v`` is None if not given).

    References
    ----------
    .. [1] R. Bro, E. Acar and T. G. Kolda, "Resolving the sign ambiguity in the singular value
       decomposition", J. Chemometrics 22 (2008): the problem; scikit-learn's rule is the simple
       largest-entry one.

    Examples
    --------
    >>> u = np.array([[0.6, -0.8], [-0.8, -0.6]])
    >>> svd_flip(u)[0]          # both columns' largest entries (-0.8) become positive
    array([[-0.6,  0.8],
           [ 0.8,  0.6]])
    """
    xp = namespace(u, v)
    host = np.asarray(to_numpy(u), dtype=np.float64)
    largest = np.argmax(np.abs(host), axis=0)   # the first of equal magnitudes, as scikit-learn
    signs = np.sign(host[largest, np.arange(host.shape[1])])
    signs[signs == 0] = 1.0
    signs = xp.asarray(signs, dtype=u.dtype)
    u = u * signs[None, :]
    if v is not None:
        v = v * signs[:, None]
    return u, v
