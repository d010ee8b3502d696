"""Graphs that measure a compressed BTF in detail: per-texel and per-direction errors, every prefix's error.

``evaluate --plots`` and ``compress --target-rmse`` use them; the numbers come from
:mod:`btfdist.linalg.rank` and :mod:`btfdist.linalg.metrics`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import reduce

import dask
import numpy as np
from dask.base import tokenize

from ..linalg.metrics import ErrorTerms, error_terms
from ..linalg.rank import prefix_column_residuals, prefix_column_residuals_projected, prefix_sum_rmse
from .blocks import Block
from .compress import _block_data, _load, _shared, check_block_finite, limited


@dataclass(frozen=True)
class Diagnostics:
    """Summed measures of a reconstruction over column blocks (``a + b`` joins disjoint blocks).

    Parameters
    ----------
    terms : ErrorTerms
        The error report's sums at the full rank.
    row_sq : numpy.ndarray of shape (m,)
        Squared residual of every matrix row (view, light, channel), summed over the texels.
    prefix_sum_rmse : numpy.ndarray of shape (k + 1,)
        For every prefix k' = 0..k, ``sum_j sqrt(||r_j(k')||^2 / m)`` over the texels j (divide by n for the
        ABRDF RMSE of that prefix).
    tiles : tuple of (slice, slice, numpy.ndarray)
        Per block: its y and x range and the squared residual of each texel there, shape (by, bx).
    """

    terms: ErrorTerms
    row_sq: np.ndarray
    prefix_sum_rmse: np.ndarray
    tiles: tuple

    def __add__(self, other: "Diagnostics") -> "Diagnostics":
        return Diagnostics(self.terms + other.terms, self.row_sq + other.row_sq,
                           self.prefix_sum_rmse + other.prefix_sum_rmse, self.tiles + other.tiles)

    def texel_sq(self, ny: int, nx: int) -> np.ndarray:
        """The (ny, nx) map of squared residuals per texel (NaN where no block covered a texel).

        Parameters
        ----------
        ny, nx : int
            The texel grid.

        Returns
        -------
        numpy.ndarray of shape (ny, nx)
        """
        out = np.full((ny, nx), np.nan)
        for ys, xs, tile in self.tiles:
            out[ys, xs] = tile
        return out

    def prefix_abrdf_rmse(self) -> np.ndarray:
        """ABRDF RMSE of every prefix k' = 0..k (index k').

        Returns
        -------
        numpy.ndarray of shape (k + 1,)
        """
        return self.prefix_sum_rmse / self.terms.n_columns


def _diagnostics_task(data, V, mean, U, S, block: Block, row_shape) -> Diagnostics:
    m, _ = _load(data, block, "numpy", np.promote_types(data.dtype, np.float32))
    check_block_finite(m, block, row_shape)
    US = np.asarray(U, dtype=np.float64) * np.asarray(S, dtype=np.float64)[None, :]
    W = V.reshape(-1, V.shape[-1]).astype(np.float64).T    # (k, s): V^T; the model is mean + (U S) W
    approx = mean[:, None] + US @ W
    resid = m.astype(np.float64) - approx
    terms = error_terms(m, approx, mean)
    prefix_sq = prefix_column_residuals(resid, US, W)   # exact for any left factor, so (U S) and V^T do
    by, bx = block.y.stop - block.y.start, block.x.stop - block.x.start
    return Diagnostics(terms, np.sum(resid * resid, axis=1), prefix_sum_rmse(prefix_sq, m.shape[0]),
                       ((block.y, block.x, prefix_sq[-1].reshape(by, bx)),))


def build_diagnostics(cube, blocks: list[Block], mean, U, S, V, *, row_shape, store=None,
                      blas_threads: int | None = None):
    """Delayed summed :class:`Diagnostics` of ``mean + U diag(S) V^T`` against the cube, one
    ``diagnose-block`` task per block (arguments as :func:`btfdist.graph.compress.build_evaluate`).

    The per-prefix errors are exact for any U (they do not assume orthonormal columns); each task costs
    about twice an ``evaluate-block`` task (one more m x k product with the block).

    Parameters
    ----------
    cube : dask.array.Array of shape (m, ny, nx)
        The raw BTF as a cube.
    blocks : list of btfdist.graph.blocks.Block
        The column blocks.
    mean : array of shape (m,)
        The model's mean (float64).
    U : array of shape (m, k)
        Its left factor.
    S : array of shape (k,)
        Its singular values.
    V : dask.array.Array of shape (ny, nx, k)
        Its right factor.
    row_shape : tuple of int
        ``(n_view, n_light, n_channel)``: a block holding NaN/Inf fails naming its first one.
    store : ChunkStore or CroppedStore, optional
        The chunk reader the blocks use.

    blas_threads : int, optional
        BLAS threads of every task (:func:`btfdist.graph.compress.build_fit`).

    Returns
    -------
    dask.delayed.Delayed
        The summed :class:`Diagnostics`.
    """
    token = tokenize(cube, store, [(b.y, b.x) for b in blocks], mean, U, S, "diagnostics")
    mean_d = _shared(mean, f"diag-mean-{token}")
    u_d = _shared(U, f"diag-u-{token}")
    s_d = _shared(S, f"diag-s-{token}")
    diagnostics = limited(_diagnostics_task, blas_threads)
    parts = [
        dask.delayed(diagnostics, pure=True)(_block_data(cube, store, b), V[b.y, b.x], mean_d, u_d, s_d, b,
                                             tuple(row_shape), dask_key_name=f"diagnose-block-{token}-{b.index}")
        for b in blocks
    ]
    return dask.delayed(lambda ds: reduce(lambda a, b: a + b, ds), pure=True)(
        parts, dask_key_name=f"diagnose-total-{token}")


def _prefix_task(W, residual_sq, rotation, n_rows: int):
    """A block's share of every prefix's ABRDF RMSE from its projections (pass 2 output), no data read."""
    w = np.asarray(W, dtype=np.float64).reshape(-1, W.shape[-1]) @ rotation       # (s, k) = V S rows
    prefix_sq = prefix_column_residuals_projected(np.asarray(residual_sq, np.float64).reshape(-1), w.T)
    return prefix_sum_rmse(prefix_sq, n_rows)


def build_prefix_rmse(W, residual_sq, rotation, n_rows: int):
    """Delayed ``(k + 1,)`` array: ``sum_j sqrt(||r_j(k')||^2 / m)`` for every prefix of the final factors.

    ``W`` (ny, nx, k') and ``residual_sq`` (ny, nx) are pass 2's dask arrays (projections on the merged
    basis and each texel's squared residual); ``rotation`` maps W to the final basis scaled by S
    (:attr:`btfdist.linalg.Projection.rotation` times S). Reads W once, never the data.

    Parameters
    ----------
    W : dask.array.Array of shape (ny, nx, k')
        Pass 2's projections.
    residual_sq : dask.array.Array of shape (ny, nx)
        Each texel's squared residual at k' components.
    rotation : array of shape (k', k)
        Maps a row of W to that texel's row of V S.
    n_rows : int
        m.

    Returns
    -------
    dask.delayed.Delayed
        The (k + 1,) sums.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    W = W.rechunk({2: -1})
    residual_sq = residual_sq.rechunk(W.chunks[:2])
    parts = [dask.delayed(_prefix_task, pure=True)(w, r, rotation, n_rows)
             for w, r in zip(W.to_delayed().ravel(), residual_sq.to_delayed().ravel())]
    return dask.delayed(lambda ps: reduce(np.add, ps), pure=True)(parts)
