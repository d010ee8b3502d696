"""The value that pass 1 produces per block and the merge tree reduces."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Eigenspace:
    """A truncated eigenspace of a set of columns, taken about their own mean.

    Parameters
    ----------
    n : int
        Number of columns it summarises.
    mean : array of shape (m,), float64
        Mean of those columns.
    U : array of shape (m, c), float64
        Orthonormal basis of the leading left singular subspace of the centred columns.
    S : array of shape (c,), float64
        The matching singular values, descending.
    energy : 0-d array, float64
        Squared Frobenius norm of the centred columns (trace of their scatter matrix), exact whatever the
        truncation: ``sum(S**2) / energy`` is the fraction of the scatter the eigenspace keeps.
    iterations : tuple of int
        Iterations each block behind it ran, in block order (merges concatenate them; 0 for an exact SVD).
    """

    n: int
    mean: Any
    U: Any
    S: Any
    energy: Any
    iterations: tuple = ()

    @property
    def rank(self) -> int:
        """Number of columns of ``U``."""
        return int(self.U.shape[1])
