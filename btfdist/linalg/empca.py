"""Per-block eigenspace by EM-PCA (Roweis 1998), the seed paper's BlockSVD about the block's own mean."""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import numpy as np

from ._backend import namespace, to_numpy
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
    >>> square_scale(0.5), 0.5 <= square_scale(1e-30) * 1e-30 < 1, 0.5 <= square_scale(1e30) * 1e30 < 1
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
        A bound on ``|a|``; default ``a``'s own (:func:`peak_magnitude`, taken once where a scale may be
        needed: not for float32 NumPy arrays, whose squares are taken in float64).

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
    peak = _whole_peak(a, xp, peak)
    total = 0
    for j in range(0, a.shape[1], width):
        total = total + _squares(a[:, j:j + width], xp, peak, axis=None)
    return total


def _whole_peak(a, xp, peak):
    """``peak``, or where :func:`_squares` may scale and none is given, ``max |a|`` of the whole array.

    Once for the whole (usually contiguous) array, not once per slab: a slab of columns is a strided view, and
    CuPy hands only reductions over contiguous data to CUB (cupy/cupy#2562); a full reduction of a strided
    view runs its generic reduction kernel, far slower for a single output value. Two of those per
    4096-column slab (its max and min) ran in pass 1's "centre" stage, which took 11.4 of pass 1's 13.4 s on
    an H200 (the 28.4 GB store, benchmarks/results/gpu-command.md), while pass 2, given the block's peak,
    projected the same blocks in 1.0 s (2.0 s reading them again). One scale for every slab changes nothing
    that matters: with the power of two chosen for the largest value, only squares below ``2**-126`` of the
    largest square lose precision or flush to zero, far below float64 rounding of the total (a column of
    nothing but such values reads 0).
    """
    if peak is not None or (xp is np and a.dtype.itemsize <= 4):
        return peak
    return peak_magnitude(a)


def _squares(slab, xp, peak, axis):
    """Sum of squares of ``slab`` (all of it, or by column with ``axis=0``) in float64; ``peak`` bounds its
    magnitude (:func:`_whole_peak`: None only for float32 NumPy slabs, which need no scale)."""
    if xp is np and slab.dtype.itemsize <= 4:
        # einsum casts to float64 as it multiplies: exact squares of float32 values, no squared copy
        return np.einsum("ij,ij->j" if axis == 0 else "ij,ij->", slab, slab, dtype=np.float64)
    scale = square_scale(peak)
    if scale != 1.0:
        slab = slab * slab.dtype.type(scale)
    if xp is np:
        total = np.einsum("ij,ij->j" if axis == 0 else "ij,ij->", slab, slab, dtype=np.float64)
    else:
        total = xp.sum(xp.square(slab), axis=axis, dtype=xp.float64)
    return total if scale == 1.0 else total / scale**2


def column_sums_of_squares(a, peak: float | None = None, width: int = 4096):
    """Each column's squared norm in float64, a slab of columns at a time, without float32 underflow or
    overflow of the squares (data near 1e-30 or 1e30: :func:`square_scale`).

    Parameters
    ----------
    a : array of shape (m, n)
        NumPy or CuPy.
    peak : float, optional
        A bound on ``|a|`` (else ``a``'s :func:`peak_magnitude`, taken once where a scale may be needed at
        all); it picks the power of two :func:`square_scale`.
    width : int
        Columns per slab.

    Returns
    -------
    array of shape (n,)
        float64, on ``a``'s device.

    Examples
    --------
    >>> column_sums_of_squares(np.array([[3.0, 1.0], [4.0, 0.0]]))
    array([25.,  1.])
    >>> np.round(column_sums_of_squares(np.full((2, 1), 1e30, np.float32)) / 2e60, 6)   # float32 squares: inf
    array([1.])
    """
    xp = namespace(a)
    peak = _whole_peak(a, xp, peak)
    return xp.concatenate([_squares(a[:, j:j + width], xp, peak, axis=0) for j in range(0, a.shape[1], width)]
                          or [xp.zeros(0)])


#: Bytes of the float64 copy of one slab of rows in the host sweeps (:func:`centre_rows`, pass 2's
#: measurement): about what stays in a core's share of the caches. Measured on the laptop benchmark's machine
#: (one core, 19683-row blocks, the variants interleaved, medians of 7): pass 2 of 8960 columns 0.974 s with
#: slabs of this size (36 rows) against 1.559 s in 128-row slabs; of 2560 columns 0.276 s (128 rows).
SLAB_BYTES = 5 * 2**19


def slab_rows(columns: int) -> int:
    """Rows per slab of a host sweep over a block of ``columns`` columns: a float64 slab of about
    :data:`SLAB_BYTES`, 16 to 256 rows (fewer rows make the slab products inefficient).

    Parameters
    ----------
    columns : int

    Returns
    -------
    int

    Examples
    --------
    >>> slab_rows(2560), slab_rows(8960), slab_rows(10**6), slab_rows(1)
    (128, 36, 16, 256)
    """
    return max(16, min(256, SLAB_BYTES // (8 * max(int(columns), 1))))


def takes_row_sweeps(a) -> bool:
    """Whether ``a`` is a C-ordered 2-D float32 NumPy array: the host kernels that sweep slabs of rows once
    (:func:`centre_rows`, pass 2's ``_measure_float32_by_rows``) take it; other arrays take the general path.

    Parameters
    ----------
    a : array

    Returns
    -------
    bool
    """
    return isinstance(a, np.ndarray) and a.dtype == np.float32 and a.ndim == 2 and a.flags.c_contiguous


@dataclass(frozen=True)
class RowMoments:
    """What :func:`centre_rows` measured of a block while centring it.

    Parameters
    ----------
    mean : numpy.ndarray of shape (m,)
        Row means, float64.
    energy : float
        ``||block - mean 1^T||_F^2``, float64.
    peak : float
        ``max |block|`` of the values as given.
    stopped : str or None
        None when every row was centred; "non-finite" or "too large" when a slab held a NaN/Inf or a value
        above ``limit``: that slab and those after it are left as given (the rows before it are centred),
        ``mean`` and ``energy`` are then incomplete and ``peak`` is the largest magnitude from that slab on.
    """

    mean: np.ndarray
    energy: float
    peak: float
    stopped: str | None = None


def slab_sums(rows, wide):
    """Copy a float32 slab of rows into the float64 buffer ``wide`` (exactly) and return its row sums.

    With :func:`centre_slab`, the arithmetic of :func:`centre_rows`, shared by pass 2 so that a block it
    centres again from the store is bit for bit the block pass 1 centred.

    Parameters
    ----------
    rows : numpy.ndarray of shape (r, s), float32
    wide : numpy.ndarray of shape (r, s), float64

    Returns
    -------
    numpy.ndarray of shape (r,), float64
    """
    np.copyto(wide, rows)
    return wide.sum(axis=1)


def centre_slab(wide, sums, mu):
    """Centre the float64 slab ``wide`` about its row means ``sums / s``, written into ``mu``.

    Parameters
    ----------
    wide : numpy.ndarray of shape (r, s), float64
        Changed in place.
    sums : numpy.ndarray of shape (r,)
        Its row sums (:func:`slab_sums`).
    mu : numpy.ndarray of shape (r,), float64
        Receives the row means.
    """
    np.divide(sums, wide.shape[1], out=mu)
    wide -= mu[:, None]


def centre_rows(block, out=None, limit: float = math.inf) -> RowMoments:
    """Centre a C-ordered float32 host block about its row means, in one sweep of slabs of rows
    (:func:`slab_rows`).

    Each slab of whole rows is copied to a float64 buffer (exactly) while it is in cache; its row sums give the
    means and tell whether it is finite (a float64 sum of float32 values is finite exactly when they all are:
    no overflow is possible), its extreme values the peak; it is centred in float64, squared there for the
    energy, and rounded once into ``out``. The separate sweeps this replaces read the block from memory five
    times: on one core (19683 rows, interleaved, medians of 7) 0.374 s against 0.726 s for 8960 columns and
    0.090 s against 0.144 s for 2048, for the finite check, the peak, the mean, the subtraction and the energy.

    Parameters
    ----------
    block : numpy.ndarray of shape (m, s), float32, C-ordered
        Not modified unless it is ``out``.
    out : numpy.ndarray like ``block``, optional
        Where the centred values go (``block`` itself to centre in place); default a new array.
    limit : float, default inf
        Stop at the first slab holding a magnitude above it, before that slab is changed (the caller's
        bound for safe products, e.g. :func:`btfdist.graph.compress.check_block_magnitude`'s).

    Returns
    -------
    RowMoments
        The centred block is in ``out`` (where ``stopped`` is None).

    Examples
    --------
    >>> a = np.array([[1, 2, 3], [4, 4, 4]], np.float32)
    >>> moments = centre_rows(a, out=a)
    >>> moments.mean, moments.energy, moments.peak, a[0]
    (array([2., 4.]), 2.0, 4.0, array([-1.,  0.,  1.], dtype=float32))
    """
    if not takes_row_sweeps(block):
        raise TypeError("centre_rows takes a C-ordered 2-D float32 NumPy array")
    m, s = block.shape
    out = np.empty_like(block) if out is None else out
    mean = np.zeros(m)
    energy = 0.0
    peak = 0.0
    step = slab_rows(s)
    wide = np.empty((min(step, m), s))
    for i in range(0, m, step):
        rows = block[i:i + step]
        w = wide[:rows.shape[0]]
        slab_peak = max(abs(float(rows.max())), abs(float(rows.min()))) if rows.size else 0.0
        sums = slab_sums(rows, w)
        if not np.isfinite(sums).all():   # NaN propagates; max/min above may have skipped it
            return RowMoments(mean, energy, peak_magnitude(block[i:]), "non-finite")
        if slab_peak > limit:
            return RowMoments(mean, energy, peak_magnitude(block[i:]), "too large")
        peak = max(peak, slab_peak)
        centre_slab(w, sums, mean[i:i + step])
        energy += float(np.einsum("ij,ij->", w, w))
        np.copyto(out[i:i + step], w, casting="same_kind")
    return RowMoments(mean, energy, peak)


#: Largest estimated condition number for which :func:`orthonormal_basis` uses CholeskyQR2.
CHOLESKY_QR_COND = 1e4


def orthonormal_basis(a):
    """Orthonormal basis (float64) of the columns of a tall ``a``: CholeskyQR2 where ``a`` is well
    conditioned, else Householder QR.

    Never NaN, even for a rank-deficient or zero ``a`` (the extra columns are then arbitrary but orthonormal).

    Parameters
    ----------
    a : array of shape (m, c)
        A tall matrix, m >= c (NumPy or CuPy).

    Returns
    -------
    array of shape (m, c)
        Orthonormal columns spanning those of ``a``, float64.

    Notes
    -----
    CholeskyQR2 (Fukaya et al. 2014; Yamamoto et al. 2015) orthonormalizes twice through the Cholesky factor
    of the c x c Gram matrix: two matrix products over ``a`` instead of LAPACK's Householder panels, which for
    the m x (k + p) bases of EM-PCA took twice as long. Its orthogonality is at rounding level when
    ``8 cond(a)^2 (m c + c (c + 1)) eps <= 1``; the condition is estimated from the first Cholesky factor
    (the ratio of its extreme diagonal entries, a lower bound) and checked by the second sweep (whose factor
    must be near the identity); a basis above :data:`CHOLESKY_QR_COND`, failing that check, or whose Gram
    matrix is not positive definite in float64 is made by Householder QR instead, so the result is
    orthonormal to rounding either way.
    """
    xp = namespace(a)
    a = a.astype(xp.float64, copy=False)
    m, c = a.shape
    if c and m >= c:
        q = _cholesky_qr2(a, xp)
        if q is not None:
            return q
    q, _ = xp.linalg.qr(a)
    return q


def _cholesky_qr2(a, xp):
    """CholeskyQR2 of a tall float64 ``a``, or None where it would not be orthonormal to rounding."""
    m, c = a.shape
    limit = min(CHOLESKY_QR_COND, (8 * (m * c + c * (c + 1)) * float(np.finfo(np.float64).eps)) ** -0.5)
    q = a
    for sweep in range(2):
        gram = q.T @ q
        try:
            low = xp.linalg.cholesky(gram)
        except Exception:   # numpy.linalg.LinAlgError; CuPy returns NaN instead
            return None
        diag = xp.abs(xp.diagonal(low))
        top, bottom = float(diag.max()), float(diag.min())
        if not (bottom > 0 and top / bottom <= limit):   # also catches NaN from CuPy
            return None
        # The second sweep's factor is the identity to within the first sweep's loss of orthogonality: far
        # from it, the first sweep was not accurate enough for the second to repair (the estimate was low).
        if sweep and float(xp.max(xp.abs(diag - 1))) > 0.1:
            return None
        q = q @ xp.linalg.inv(low).T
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


def ritz_sine(prev_vectors, cross, vectors) -> float:
    """sin of the largest principal angle between ``span(Q0 A)`` and ``span(Q1 B)``, from small matrices only.

    With orthonormal ``Q0``, ``Q1`` (m x c) and orthonormal ``A``, ``B`` (c x w), the cosines of the principal
    angles are the singular values of ``A^T (Q0^T Q1) B`` (w x w), so the check needs one m x c x c product
    (``cross = Q0^T Q1``) instead of forming the m x w bases. The sine comes from the smallest cosine as
    ``sqrt((1 - cos)(1 + cos))``: it resolves sines down to about ``sqrt(eps)`` (1e-8 in float64), well below
    any useful stopping tolerance.

    Parameters
    ----------
    prev_vectors : numpy.ndarray of shape (c, w)
        ``A``: the earlier subspace's Ritz vectors in its basis ``Q0``.
    cross : numpy.ndarray of shape (c, c)
        ``Q0^T Q1``.
    vectors : numpy.ndarray of shape (c, w)
        ``B``: the later subspace's Ritz vectors in its basis ``Q1``.

    Returns
    -------
    float
        The sine, in [0, 1].

    Examples
    --------
    Two planes of R^3 at 30 degrees (both bases the identity's columns):

    >>> c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    >>> cross = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    >>> round(ritz_sine(np.eye(3)[:, :2], cross, np.eye(3)[:, :2]), 12)
    0.5
    """
    g = np.asarray(prev_vectors).T @ np.asarray(cross) @ np.asarray(vectors)
    cos = min(1.0, float(np.linalg.svd(g, compute_uv=False)[-1]))
    return min(1.0, math.sqrt(max((1.0 - cos) * (1.0 + cos), 0.0)))


def _texel_start(s: int, c: int, seed: int, block_index: int, xp):
    """The seeded s x c Gaussian test matrix of the randomized range finder (Halko et al. 2011, alg. 4.4)."""
    return random_start(s, c, seed, block_index, xp)


def block_eigenspace(block, k: int, iters: int = defaults.ITERS, seed: int = defaults.SEED, block_index: int = 0,
                     *, oversample: int = defaults.OVERSAMPLE, tol: float | None = defaults.TOL,
                     solver: str = defaults.SOLVER,
                     coordinates: bool = False, column_offset: int = 0, check_finite: bool = True,
                     overwrite_block: bool = False, centred: RowMoments | None = None, timer=None):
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
    centred : RowMoments, optional
        ``block`` already holds the centred columns, about ``centred.mean``, whose energy is
        ``centred.energy`` (:func:`centre_rows`); no centring is done (nor the finite check).
    timer : callable, optional
        ``timer(name)`` returns a context manager that times the steps by name ("centre", "E step", "M step",
        "QR", "Rayleigh-Ritz"), e.g. :func:`btfdist.profiling.stage`; None times nothing.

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
    computes (a c x c SVD on the host), and the angle between successive Ritz subspaces from ``Q_prev^T Q``
    (:func:`ritz_sine`: one m x c x c product per iteration, no extra pass over the block); when it fires, the
    E step just taken is the final projection. Large products run in the block's dtype;
    everything of size c x c, c x s or m x c in float64.
    """
    check_matrix(block, "block")
    if check_finite and centred is None:
        _check_finite(block, f"block {block_index}", column_offset=column_offset)
    iters = check_iters(iters)
    tol = check_tol(tol)
    solver = check_solver(solver)
    oversample = check_oversample(oversample)
    xp = namespace(block)
    dtype = block.dtype
    m, s = block.shape
    c = int(k) + oversample

    timer = _no_timer if timer is None else timer
    if centred is not None:
        if centred.stopped is not None:
            raise ValueError(f"block {block_index} was not centred: a slab was {centred.stopped}")
        mean, energy, a = centred.mean, centred.energy, block
    else:
        with timer("centre"):
            mean, energy, a = _centre(block, overwrite_block, xp, block_index)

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
        with timer("M step"):
            start = a @ _texel_start(s, c, seed, block_index, xp).astype(dtype)
    else:
        start = random_start(m, c, seed, block_index, xp)
    with timer("QR"):
        q = orthonormal_basis(start)
    watch = min(int(k), c)
    previous = None
    used = 0
    while True:
        with timer("E step"):
            x = q.astype(dtype).T @ a                  # E step, C^T C = I:    c x s
        if used == iters:
            break
        with timer("QR"):
            # Rows of X orthonormal (s x c). Only the stopping rule needs R; without it CholeskyQR2 (Householder
            # where X is ill conditioned) makes a basis of the same span, orthonormal to rounding: 4.5x faster
            # at s = 65536, c = 140 on one core; with Householder here the QR stage took 23.6 of EM-PCA's
            # 33.6 s on wide blocks (507 rows x 131072 texels, k = 120).
            if tol:
                qx, r = xp.linalg.qr(x.T.astype(xp.float64))
            else:
                qx = orthonormal_basis(x.T)
        if tol:
            # x = ur diag(.) (..): the Ritz vectors of q are q ur. The check works on c x c matrices on the host
            # (a GPU's solver is slow at that size and each result would be waited for anyway): one m x c x c
            # product per iteration (ritz_sine), no m x k basis formed.
            with timer("stopping rule"):
                ur = np.linalg.svd(to_numpy(r).T)[0][:, :watch]
                stop = previous is not None and ritz_sine(previous[1], to_numpy(previous[0].T @ q), ur) <= tol
                previous = (q, ur)
            if stop:
                break
        with timer("M step"):
            y = a @ qx.astype(dtype)                   # M step, X X^T = I:    m x c
        with timer("QR"):
            q = orthonormal_basis(y)
        used += 1
    with timer("Rayleigh-Ritz"):
        up, sp = left_singular(x)                      # x is the projection Q^T A
        u = q @ up
    space = Eigenspace(n=s, mean=mean, U=u, S=sp, energy=energy, iterations=(used,))
    return (space, up.T.astype(dtype) @ x) if coordinates else space


def _centre(block, overwrite_block, xp, block_index):
    """The block's row means (float64), the centred block (in place where allowed) and its energy."""
    if takes_row_sweeps(block):
        a = block if overwrite_block else np.empty_like(block)
        moments = centre_rows(block, out=a)
        if moments.stopped is not None:   # only without check_finite: the caller said it had checked
            raise ValueError(f"block {block_index} contains non-finite values")
        return moments.mean, moments.energy, a
    mean = xp.mean(block, axis=1, dtype=xp.float64)
    if overwrite_block:
        block -= mean.astype(block.dtype)[:, None]
        a = block
    else:
        a = block - mean.astype(block.dtype)[:, None]
    return mean, sum_of_squares(a), a


@contextlib.contextmanager
def _no_timer(name):
    yield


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
    >>> products(15, "em"), products(4, "randomized"), products(0, "exact")
    (31, 10, 0)
    """
    if solver == "exact" or iterations == 0:
        return 0
    return 2 * int(iterations) + 1 + (solver == "randomized")
