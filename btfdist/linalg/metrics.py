"""Error measures of a factorization, all computed against the same data.

The additive :class:`ErrorTerms` lets a block-parallel pass compute them without holding the whole matrix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ._backend import namespace


@dataclass(frozen=True)
class ErrorTerms:
    """Sums over columns that every error measure needs; ``a + b`` combines two disjoint column sets.

    Parameters
    ----------
    n_columns : int
        Columns summed.
    n_rows : int
        Rows m of every column.
    sum_column_rmse : float
        ``sum_j sqrt(||M_j - M~_j||^2 / m)``.
    residual_sq : float
        ``||M - M~||_F^2``.
    data_sq : float
        ``||M||_F^2``.
    centred_sq : float
        ``||M - mean||_F^2``.
    peak : float
        ``max |M|``.
    """

    n_columns: int
    n_rows: int
    sum_column_rmse: float   # sum_j sqrt(||M_j - M~_j||^2 / m)
    residual_sq: float       # ||M - M~||_F^2
    data_sq: float           # ||M||_F^2
    centred_sq: float        # ||M - mean||_F^2
    peak: float              # max |M|

    def __add__(self, other: "ErrorTerms") -> "ErrorTerms":
        if self.n_rows != other.n_rows:
            raise ValueError("error terms of matrices with different row counts")
        return ErrorTerms(
            self.n_columns + other.n_columns, self.n_rows,
            self.sum_column_rmse + other.sum_column_rmse, self.residual_sq + other.residual_sq,
            self.data_sq + other.data_sq, self.centred_sq + other.centred_sq, max(self.peak, other.peak),
        )

    def report(self) -> dict:
        """The error report: ABRDF RMSE (the seed's eq. 7), relative Frobenius error, captured energy, PSNR.

        Every value is finite or None, so the report is valid JSON (``json.dumps(..., allow_nan=False)``) in
        attrs and on ``--json``: ``psnr_db`` is None where it would be infinite (an exact reconstruction, or
        all-zero data).

        Returns
        -------
        dict
            ``abrdf_rmse``, ``relative_frobenius_error``, ``captured_energy``, ``psnr_db``, ``n_columns`` and
            ``n_rows``.
        """
        mse = self.residual_sq / (self.n_columns * self.n_rows)
        return {
            "abrdf_rmse": self.sum_column_rmse / self.n_columns,
            "relative_frobenius_error": math.sqrt(self.residual_sq / self.data_sq) if self.data_sq else 0.0,
            "captured_energy": 1.0 - self.residual_sq / self.centred_sq if self.centred_sq else 1.0,
            "psnr_db": 10 * math.log10(self.peak**2 / mse) if mse > 0 and self.peak > 0 else None,
            "n_columns": self.n_columns,
            "n_rows": self.n_rows,
        }


def error_terms(block, approx, mean) -> ErrorTerms:
    """Error terms of one column block against its reconstruction ``approx`` (same shape), in float64.

    Parameters
    ----------
    block : array of shape (m, s)
        Columns of M.
    approx : array of shape (m, s)
        Their reconstruction.
    mean : array of shape (m,)
        The mean the centred energy is taken about.

    Returns
    -------
    ErrorTerms
    """
    xp = namespace(block, approx)
    b = block.astype(xp.float64)
    resid = xp.sum(xp.square(b - approx.astype(xp.float64)), axis=0)
    return ErrorTerms(
        n_columns=int(block.shape[1]), n_rows=int(block.shape[0]),
        sum_column_rmse=float(xp.sum(xp.sqrt(resid / block.shape[0]))),
        residual_sq=float(xp.sum(resid)),
        data_sq=float(xp.sum(xp.square(b))),
        centred_sq=float(xp.sum(xp.square(b - mean.astype(xp.float64)[:, None]))),
        peak=float(xp.max(xp.abs(b))),
    )


def reconstruct(mean, U, S, V):
    """``mean + U diag(S) V^T`` (V may be any block of rows of V).

    Parameters
    ----------
    mean : array of shape (m,)
    U : array of shape (m, k)
    S : array of shape (k,)
    V : array of shape (s, k)
        Rows of V for the columns to reconstruct.

    Returns
    -------
    array of shape (m, s)
        In the namespace and promoted dtype of the inputs.
    """
    return mean[:, None] + (U * S[None, :]) @ V.T


def abrdf_rmse_columns(M, approx, width: int = 4096) -> float:
    """:func:`abrdf_rmse` a slab of columns at a time (no full-size float64 temporaries).

    Parameters
    ----------
    M, approx : arrays of shape (m, n)
        The data and its reconstruction.
    width : int, default 4096
        Columns per slab.

    Returns
    -------
    float
    """
    xp = namespace(M, approx)
    total = 0.0
    for j in range(0, M.shape[1], width):
        d = M[:, j:j + width].astype(xp.float64) - approx[:, j:j + width].astype(xp.float64)
        total += float(xp.sum(xp.sqrt(xp.sum(xp.square(d), axis=0) / M.shape[0])))
    return total / M.shape[1]


def abrdf_rmse(M, approx) -> float:
    """ABRDF RMSE (seed paper eq. 7): mean over columns j of sqrt(||M_j - M~_j||^2 / m).

    Parameters
    ----------
    M, approx : arrays of shape (m, n)
        The data and its reconstruction.

    Returns
    -------
    float
    """
    xp = namespace(M, approx)
    resid = xp.sum(xp.square(M.astype(xp.float64) - approx.astype(xp.float64)), axis=0)
    return float(xp.mean(xp.sqrt(resid / M.shape[0])))


def relative_frobenius_error(M, approx) -> float:
    """||M - M~||_F / ||M||_F (0 for the zero matrix reconstructed exactly).

    Parameters
    ----------
    M, approx : arrays of shape (m, n)
        The data and its reconstruction.

    Returns
    -------
    float
    """
    xp = namespace(M, approx)
    den = float(xp.linalg.norm(M.astype(xp.float64)))
    num = float(xp.linalg.norm(M.astype(xp.float64) - approx.astype(xp.float64)))
    return num / den if den else num


def captured_energy(S, energy) -> float:
    """Fraction of the centred data's energy ``||M - mean||_F^2`` that the singular values ``S`` capture.

    Parameters
    ----------
    S : array of shape (k,)
        Singular values.
    energy : float
        ``||M - mean||_F^2``.

    Returns
    -------
    float
        ``sum(S**2) / energy`` (1 for zero energy).
    """
    xp = namespace(S)
    energy = float(energy)
    return float(xp.sum(xp.square(S.astype(xp.float64)))) / energy if energy else 1.0


def largest_principal_angle(U1, U2) -> float:
    """Largest principal angle (radians) between span(U1) and span(U2).

    Computed from the sine, ``||(I - Q1 Q1^T) Q2||_2``, which stays accurate for tiny angles where the
    cosine form loses everything below sqrt(eps). With different dimensions the smaller subspace is compared
    against the larger.

    Parameters
    ----------
    U1, U2 : arrays of shape (m, k1) and (m, k2)
        Bases (need not be orthonormal).

    Returns
    -------
    float
        In [0, pi / 2].
    """
    xp = namespace(U1, U2)
    if U2.shape[1] > U1.shape[1]:
        U1, U2 = U2, U1
    q1, _ = xp.linalg.qr(U1.astype(xp.float64))
    q2, _ = xp.linalg.qr(U2.astype(xp.float64))
    resid = q2 - q1 @ (q1.T @ q2)
    sine = float(xp.linalg.norm(resid, 2))
    return math.asin(min(1.0, sine))
