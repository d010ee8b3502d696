"""Per-block eigenspace by EM-PCA (Roweis 1998), the seed paper's BlockSVD about the block's own mean."""

from __future__ import annotations

import math

import numpy as np

from ._backend import namespace
from ._validation import check_finite as _check_finite
from ._validation import check_iters, check_matrix, check_oversample, check_solver, check_tol
from .eigenspace import Eigenspace
from . import defaults


def random_start(m: int, k: int, seed: int, block_index: int, xp=np):
    """The seeded random m x k start of EM-PCA for one block, float64, on the namespace's device.

    Seeded from ``SeedSequence([seed, block_index])``, so a rerun, a retry or another worker of the same
    backend starts from the same matrix. CuPy draws on the device (a host draw of m x k normals costs more
    than an EM iteration there), so NumPy and CuPy starts differ; both converge to the same subspace.

    Parameters
    ----------
    m, k : int
        Shape of the start.
    seed : int
        The run's seed.
    block_index : int
        The block's index.
    xp : module
        ``numpy`` or ``cupy``.

    Returns
    -------
    array of shape (m, k)
        Standard normal draws, float64.
    """
    sequence = np.random.SeedSequence([int(seed), int(block_index)])
    if xp is np:
        return np.random.default_rng(sequence).standard_normal((m, k))
    state = int(sequence.generate_state(1, np.uint32)[0])
    return xp.random.RandomState(state).standard_normal((m, k), dtype=xp.float64)


# Squares of magnitudes in [2**-60, 2**60] are normal float32 numbers with room for their sums; outside it a
# float32 square underflows to 0 (data near 1e-30) or overflows to inf (near 1e30).
_SAFE_MAGNITUDE = 2.0 ** 60


def square_scale(peak: float) -> float:
    """A power of two ``c`` such that ``(c x)**2`` neither underflows nor overflows for ``|x| <= peak``.

    1 where no scaling is needed (and for 0 or non-finite peaks); multiplying by a power of two is exact, so
    ``sum((c x)**2) / c**2`` is the sum of squares without the rounding a float32 square loses at the ends of
    its range.

    Parameters
    ----------
    peak : float
        The largest magnitude of the values to be squared.

    Returns
    -------
    float

    Examples
    --------
    >>> square_scale(0.5), square_scale(1e-30) == 2.0 ** 100, square_scale(1e30) == 2.0 ** -100
    (1.0, True, True)
    """
    peak = float(peak)
    if not math.isfinite(peak) or peak == 0 or 1 / _SAFE_MAGNITUDE <= peak <= _SAFE_MAGNITUDE:
        return 1.0
    return math.ldexp(1.0, -math.frexp(peak)[1])


def peak_magnitude(a) -> float:
    """``max |a|`` (0 for an empty array), from the largest and smallest value: no temporary.

    Parameters
    ----------
    a : array
        NumPy or CuPy.

    Returns
    -------
    float
    """
    if a.size == 0:
        return 0.0
    xp = namespace(a)
    return max(abs(float(xp.max(a))), abs(float(xp.min(a))))


def column_squares(a, peak: float | None = None):
    """Each column's sum of squares, float64, without float32 underflow or overflow of the squares.

    Parameters
    ----------
    a : array of shape (m, s)
        NumPy or CuPy.
    peak : float, optional
        A bound on ``|a|`` (else :func:`peak_magnitude`); it picks the power of two :func:`square_scale`.

    Returns
    -------
    array of shape (s,), float64
    """
    xp = namespace(a)
    scale = square_scale(peak_magnitude(a) if peak is None else peak)
    if scale == 1.0:
        return xp.sum(xp.square(a), axis=0, dtype=xp.float64)
    return xp.sum(xp.square(a * a.dtype.type(scale)), axis=0, dtype=xp.float64) / scale**2


def sum_of_squares(a, width: int = 4096, peak: float | None = None):
    """||a||_F^2 in float64, a slab of columns at a time so the temporary stays small.

    Squares are taken after scaling by a power of two where float32 squares would underflow (data near
    1e-30) or overflow (near 1e30) (:func:`square_scale`).

    Parameters
    ----------
    a : array of shape (m, n)
        NumPy or CuPy.
    width : int
        Columns per slab.
    peak : float, optional
        A bound on ``|a|``; default each slab's own (:func:`peak_magnitude`).

    Returns
    -------
    float or 0-d array
        The sum of squares, float64 (a 0-d array of ``a``'s namespace; 0 for no columns).

    Examples
    --------
    >>> round(float(sum_of_squares(np.full((3, 2), 1e-30, np.float32))) / 6e-60, 6)   # float32 squares: 0
    1.0
    """
    xp = namespace(a)
    total = 0
    for j in range(0, a.shape[1], width):
        slab = a[:, j:j + width]
        scale = square_scale(peak_magnitude(slab) if peak is None else peak)
        if scale == 1.0:
            total = total + xp.sum(xp.square(slab), dtype=xp.float64)
        else:
            total = total + xp.sum(xp.square(slab * slab.dtype.type(scale)), dtype=xp.float64) / scale**2
    return total


def orthonormal_basis(a):
    """Orthonormal basis (Householder QR, float64) of the columns of a tall ``a``.

    Never NaN, even for a rank-deficient or zero ``a`` (the extra columns are then arbitrary but orthonormal).

    Parameters
    ----------
    a : array of shape (m, c)
        A tall matrix, m >= c (NumPy or CuPy).

    Returns
    -------
    array of shape (m, c)
        Q of the reduced QR, float64.
    """
    xp = namespace(a)
    q, _ = xp.linalg.qr(a.astype(xp.float64, copy=False))
    return q


def left_singular(p):
    """Left singular vectors and values of a wide ``p`` (c x s, c <= s), float64.

    Through the R factor of ``p.T`` so the SVD is of a small c x c matrix and small singular values keep their
    relative accuracy (a Gram matrix p p^T would square the condition number).

    Parameters
    ----------
    p : array of shape (c, s)
        A wide matrix, c <= s (NumPy or CuPy).

    Returns
    -------
    u : array of shape (c, c)
        Left singular vectors, float64.
    s : array of shape (c,)
        Singular values, descending, float64.
    """
    xp = namespace(p)
    r = xp.linalg.qr(p.T.astype(xp.float64), mode="r")
    u, s, _ = xp.linalg.svd(r.T, full_matrices=False)
    return u, s


def subspace_sine(prev, new) -> float:
    """sin of the largest principal angle between span(prev) and span(new).

    From the residual ``new - prev (prev^T new)`` (accurate for tiny angles, unlike the cosine form); its
    2-norm from the k x k Gram matrix of the residual, so only k x k work follows the m x k products.

    Parameters
    ----------
    prev, new : arrays of shape (m, k), float64, NumPy or CuPy
        Orthonormal bases of the two subspaces.

    Returns
    -------
    float
        The sine, in [0, 1].
    """
    xp = namespace(prev, new)
    resid = new - prev @ (prev.T @ new)
    top = float(xp.linalg.eigvalsh(resid.T @ resid)[-1])
    return min(1.0, max(top, 0.0) ** 0.5)


def _texel_start(s: int, c: int, seed: int, block_index: int, xp):
    """The seeded s x c Gaussian test matrix of the randomized range finder (Halko et al. 2011, alg. 4.4)."""
    return random_start(s, c, seed, block_index, xp)


def block_eigenspace(block, k: int, iters: int = defaults.ITERS, seed: int = defaults.SEED, block_index: int = 0,
                     *, oversample: int = defaults.OVERSAMPLE, tol: float | None = defaults.TOL,
                     solver: str = defaults.SOLVER,
                     coordinates: bool = False, column_offset: int = 0, check_finite: bool = True,
                     overwrite_block: bool = False):
    """Leading eigenspace of one column block, about the block's own mean.

    Parameters
    ----------
    block : array of shape (m, s), float32 or float64, NumPy or CuPy
        Whole columns of M. Not modified unless ``overwrite_block``.
    k : int
        Number of wanted components; ``k + oversample`` are computed and returned (fewer when
        ``min(m, s) < k + oversample``).
    iters : int, default :data:`btfdist.linalg.defaults.ITERS`
        Largest number of subspace iterations (each one E step and one M step), at least 1 (0 would return the
        random start's span; see :func:`~btfdist.linalg._validation.check_iters`).
    seed, block_index : int
        Together they seed the random start (:func:`random_start`).
    oversample : int, default :data:`btfdist.linalg.defaults.OVERSAMPLE`
        Extra columns p: the trailing directions of the leading k then converge like
        ``(s_(k+p+1) / s_k)^(2 iters)`` instead of ``(s_(k+1) / s_k)^(2 iters)``.
    tol : float, optional
        Stopping rule: stop once the sine of the largest principal angle between the leading-k Ritz
        subspaces of two successive iterates is at most ``tol`` (``iters`` stays the cap). None or 0: run all
        ``iters``.
    solver : {"em", "randomized", "exact"}
        "em": EM-PCA from a random m x c start (the seed's). "randomized": the randomized range finder with
        QR-normalized power iterations (Halko et al. 2011), whose start ``A G`` (G a random s x c draw) costs
        one more product. "exact": a dense float64 SVD of the block (for small blocks; ``iters``, ``tol``
        unused).
    coordinates : bool, default False
        Also return the block's coordinates ``U^T (block - mean)`` (c x s, in the block's dtype), for V in one
        pass (:func:`~btfdist.linalg.project.coordinates_in`).
    column_offset : int
        Column of M where the block starts; used only in error messages.
    check_finite : bool, default True
        Raise ``ValueError`` naming the first NaN or Inf. A caller that has already checked (with a message
        in its own terms) may pass False to save a pass over the block.
    overwrite_block : bool, default False
        Centre ``block`` in place instead of in a copy (saves a block of memory and a pass; the caller must
        own the buffer: it holds the centred block afterwards).

    Returns
    -------
    Eigenspace or (Eigenspace, coordinates)
        ``(n=s, mean, U, S, energy, iterations)`` with ``U`` of shape (m, min(k + oversample, m, s)), all
        float64 on the block's device; ``iterations`` is ``(used,)``, the M steps this block ran (0 for an
        exact SVD).

    Notes
    -----
    EM-PCA alternates X = (C^T C)^-1 C^T A and C = A X^T (X X^T)^-1. Both steps are equivariant under
    C -> C G and X -> G' X for invertible k x k G, G': the subspaces they produce depend only on the spans of
    C and of the rows of X. We therefore keep C and the rows of X orthonormal (QR in float64 after each step),
    which makes the k x k solves identities and leaves the sequence of subspaces exactly that of EM-PCA, while
    multiplying by A only once between orthonormalizations, so directions down to eps * sigma_1 survive (a
    solve with X X^T would square the condition number). This is the same iteration as the randomized
    range finder's QR-normalized power iteration; the two differ only in their start. The last basis Q is
    rotated by the SVD of the projection P = Q^T A (Rayleigh-Ritz), as in the seed paper. The stopping rule
    needs the Ritz vectors of every iterate: they come from the R factor of X^T that the E step's QR already
    computes (a c x c SVD and an m x c x k product per iteration, no extra pass over the block), and when it
    fires, the E step just taken is the final projection. Large products run in the block's dtype;
    everything of size c x c, c x s or m x c in float64.
    """
    check_matrix(block, "block")
    if check_finite:
        _check_finite(block, f"block {block_index}", column_offset=column_offset)
    iters = check_iters(iters)
    tol = check_tol(tol)
    solver = check_solver(solver)
    oversample = check_oversample(oversample)
    xp = namespace(block)
    dtype = block.dtype
    m, s = block.shape
    c = int(k) + oversample

    mean = xp.mean(block, axis=1, dtype=xp.float64)
    if overwrite_block:
        block -= mean.astype(dtype)[:, None]
        a = block
    else:
        a = block - mean.astype(dtype)[:, None]
    energy = sum_of_squares(a)

    if min(m, s) <= c or solver == "exact":
        # The block's whole column space fits in c components, or an exact SVD is asked for.
        a64 = a.astype(xp.float64)
        if m <= s:
            u, sv = left_singular(a64)
        else:
            u, sv, _ = xp.linalg.svd(a64, full_matrices=False)
        u, sv = u[:, :c], sv[:c]
        space = Eigenspace(n=s, mean=mean, U=u, S=sv, energy=energy, iterations=(0,))
        return (space, u.T.astype(dtype) @ a) if coordinates else space

    if solver == "randomized":
        q = orthonormal_basis(a @ _texel_start(s, c, seed, block_index, xp).astype(dtype))
    else:
        q = orthonormal_basis(random_start(m, c, seed, block_index, xp))
    watch = min(int(k), c)
    previous = None
    used = 0
    while True:
        x = q.astype(dtype).T @ a                      # E step, C^T C = I:    c x s
        if used == iters:
            break
        qx, r = xp.linalg.qr(x.T.astype(xp.float64))   # rows of X orthonormal: s x c
        if tol:
            ur, _, _ = xp.linalg.svd(r.T)              # x = ur diag(.) (..): Ritz vectors of q are q ur
            ritz = q @ ur[:, :watch]
            if previous is not None and subspace_sine(previous, ritz) <= tol:
                break
            previous = ritz
        q = orthonormal_basis(a @ qx.astype(dtype))    # M step, X X^T = I:    m x c
        used += 1
    up, sp = left_singular(x)                          # x is the projection Q^T A
    space = Eigenspace(n=s, mean=mean, U=q @ up, S=sp, energy=energy, iterations=(used,))
    return (space, up.T.astype(dtype) @ x) if coordinates else space


def products(iterations: int, solver: str = defaults.SOLVER) -> int:
    """Block-sized products (each one pass over the block in memory) that one block's eigenspace cost.

    Parameters
    ----------
    iterations : int
        Iterations the block ran (:attr:`Eigenspace.iterations`).
    solver : {"em", "randomized", "exact"}
        Its solver.

    Returns
    -------
    int
        Two per iteration and the final projection, plus the randomized start's ``A G``; 0 for an exact SVD.

    Examples
    --------
    >>> products(15), products(4, "randomized"), products(0, "exact")
    (31, 10, 0)
    """
    if solver == "exact" or iterations == 0:
        return 0
    return 2 * int(iterations) + 1 + (solver == "randomized")
