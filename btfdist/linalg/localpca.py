"""LocalPCA (Mueller, Meseth and Klein 2003): texels clustered by which cluster's local PCA reconstructs them
best, a few components per cluster. Arrays in, arrays out (NumPy or CuPy); no dask, no I/O.

Points are the rows of a matrix ``X`` (n x d): the texels' coordinates ``V S`` in the basis of a full
factorization (d = k), or the columns of M themselves (d = m) for the direct computation. The method:

1. Seeding (k-means++, Arthur and Vassilvitskii 2007) on a seeded uniform sample of the texels
   (:func:`seed_sample`, at most :data:`SEED_SAMPLE` of them), drawn from ``SeedSequence([seed, 1])``.
2. k-means: assign each point to the nearest centre, recompute the centres; until no assignment changes or
   ``iters`` rounds. This is step 3 with no components.
3. Mueller's iteration: each cluster's local PCA is its mean and its leading ``c`` principal directions;
   assign each point to the cluster whose local PCA reconstructs it with the smallest squared error, refit
   every cluster's PCA on its new members, until no assignment changes or ``iters`` rounds.

Each round is a sum over point blocks: :func:`cluster_step` gives a block's labels and one
:class:`~btfdist.linalg.Eigenspace` per cluster of its members (exact: a float64 SVD of d x s), and
:func:`merge_cluster_spaces` combines blocks with the eigenspace merge of :mod:`btfdist.linalg.merge`
(carrying count and mean exactly), so a tree of blocks gives the same clusters as one block, to rounding.
A cluster that becomes empty is moved to the point that its block's model reconstructs worst
(:func:`relocate_empty`), as k-means implementations do.

Why the coordinates suffice: with the full basis U (m x k) and w = U^T (M_j - mean), a cluster basis B
inside span(U) reconstructs M_j with error ``||(I - U U^T)(M_j - mean)||^2 + ||w - mu - B B^T (w - mu)||^2``;
the first term is the same for every cluster, so assignments in the k coordinates equal those in the m rows
(exactly so when U spans the data). The final per-cluster bases are then fitted on M itself.

References
----------
G. Mueller, J. Meseth, R. Klein: Compression and real-time rendering of measured BTFs using local PCA.
Vision, Modeling and Visualization 2003. R. Ruiters, M. Rump, R. Klein: Parallelized matrix factorization
for fast BTF compression. EGPGV 2009 (Table 1, lower part). D. Arthur, S. Vassilvitskii: k-means++, SODA 2007.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._backend import namespace, to_numpy
from .eigenspace import Eigenspace
from .merge import merge, tree_reduce
from . import defaults

__all__ = ["LocalModel", "LocalPCAFit", "StepResult", "check_cluster_sizes", "check_options", "cluster_step",
           "equal_storage_rank", "iterate", "kmeans_plus_plus", "local_pca", "project_and_measure_clusters",
           "project_clusters", "reconstruct_clusters", "stored_floats"]

#: Texels the k-means++ seeding looks at (a seeded uniform sample when there are more).
SEED_SAMPLE = 8192
#: Default cap on the rounds of each phase (k-means, then local PCA).
DEFAULT_ITERS = defaults.CLUSTER_ITERS


@dataclass(frozen=True)
class LocalModel:
    """Per-cluster mean and basis of the points' space.

    Parameters
    ----------
    means : array of shape (C, d), float64
    bases : array of shape (C, d, c), float64
        Orthonormal columns; a cluster with fewer than ``c`` directions has zero columns for the rest (they
        reconstruct nothing). ``c = 0`` is k-means.
    """

    means: Any
    bases: Any

    @property
    def n_clusters(self) -> int:
        return int(self.means.shape[0])


@dataclass(frozen=True)
class StepResult:
    """One block's part of a round: labels, how many changed, per-cluster eigenspaces, relocation candidates.

    Parameters
    ----------
    labels : array (s,), int64
    changed : int
        Labels different from the previous round's (all of them in the first round).
    spaces : list of Eigenspace or None, length C
        Eigenspace of the block's members of each cluster (None where it has none), float64.
    candidates : list of (float, array (d,))
        The block's worst-reconstructed points (residual, coordinates), at most C of them, worst first.
    """

    labels: Any
    changed: int
    spaces: list
    candidates: list


@dataclass(frozen=True)
class LocalPCAFit:
    """The result of :func:`local_pca`.

    Parameters
    ----------
    labels : array (n,), int64
    model : LocalModel
        Means and ``c``-column bases fitted on the final labels.
    counts : numpy.ndarray (C,)
        Points per cluster.
    kmeans_rounds, local_rounds : int
        Rounds of each phase (each a pass over the points).
    converged : bool
        Whether the last phase ended with no change of assignment (not at the cap).
    """

    labels: Any
    model: LocalModel
    counts: np.ndarray
    kmeans_rounds: int
    local_rounds: int
    converged: bool


def _positive(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if value < 1:
        raise ValueError(f"{name} must be at least 1, got {int(value)}")
    return int(value)


def check_options(n_clusters, n_components, n_points: int, dim: int, *, coordinates: int | None = None) -> tuple[int, int]:
    """Check the cluster count ``C`` and the components per cluster ``c`` against the data; return them.

    Parameters
    ----------
    n_clusters, n_components : int
        ``C >= 1`` and ``c >= 1``.
    n_points : int
        Texels ``n``: ``C <= n``, and every cluster must be able to hold ``c`` components about its mean, so
        ``C (c + 1) <= n`` (the average cluster has at least ``c + 1`` texels).
    dim : int
        Rows ``m``: ``c <= m``.
    coordinates : int, optional
        Components ``k`` of the full factorization the clustering runs in: ``c < k``, since ``c >= k``
        components reconstruct every point's coordinates exactly and the assignment would carry no
        information.

    Returns
    -------
    C, c : int

    Raises
    ------
    TypeError, ValueError
        One line naming the option, its value and the bound.
    """
    C = _positive(n_clusters, "clusters")
    c = _positive(n_components, "cluster_k")
    if C > n_points:
        raise ValueError(f"clusters={C} is more than the {n_points} texels")
    if c > dim:
        raise ValueError(f"cluster_k={c} is larger than the {dim} rows of the matrix")
    if coordinates is not None and c >= coordinates:
        raise ValueError(f"cluster_k={c} must be less than k={coordinates}: the clustering runs in the k "
                         f"coordinates of the full factorization, which {c} components reconstruct exactly")
    if C * (c + 1) > n_points:
        raise ValueError(f"cluster_k={c} is larger than a cluster can hold: {C} clusters of {n_points} texels "
                         f"average {n_points / C:.3g} texels, and {c} components about a cluster's mean need "
                         f"at least {c + 1}")
    return C, c


def check_cluster_sizes(counts, n_components: int) -> None:
    """Raise ValueError if a final cluster has fewer than ``c + 1`` texels (``c`` components about its mean
    are then not determined by its members).

    Parameters
    ----------
    counts : array of shape (C,)
        Texels per cluster.
    n_components : int
        Components c per cluster.

    Raises
    ------
    ValueError
        Naming the first cluster that is too small and its size.
    """
    counts = np.asarray(counts)
    small = np.flatnonzero(counts < n_components + 1)
    if small.size:
        j = int(small[0])
        raise ValueError(f"cluster_k={n_components} is larger than cluster {j} can hold: it has {int(counts[j])} "
                         f"texel(s) after clustering ({small.size} cluster(s) below {n_components + 1}); use "
                         f"fewer --clusters or a smaller --cluster-k")


def seed_sample(n: int, seed: int, size: int = SEED_SAMPLE) -> np.ndarray:
    """Sorted indices of the texels the seeding looks at: all of them, or a seeded uniform sample of ``size``.

    >>> seed_sample(5, 0).tolist()
    [0, 1, 2, 3, 4]
    >>> len(seed_sample(100_000, 0)), bool((seed_sample(100_000, 0) == seed_sample(100_000, 0)).all())
    (8192, True)
    """
    if n <= size:
        return np.arange(n)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0]))
    return np.sort(rng.choice(n, size=size, replace=False))


def kmeans_plus_plus(X, n_clusters: int, seed: int = defaults.SEED):
    """k-means++ centres: the first a uniform draw, each next one drawn with probability proportional to the
    squared distance to the nearest centre so far (all draws from ``SeedSequence([seed, 1])``).

    Parameters
    ----------
    X : array of shape (s, d)
        Points (rows), NumPy or CuPy.
    n_clusters : int
        Centres to draw, at most ``s``.
    seed : int, default 0
        Seeds the draws.

    Returns
    -------
    array of shape (C, d), float64, on X's device
        When fewer than C points are distinct, the centres after the last distinct one repeat it (those
        clusters start empty and are relocated).
    """
    xp = namespace(X)
    X = X.astype(xp.float64, copy=False)
    s = X.shape[0]
    if not 1 <= n_clusters <= s:
        raise ValueError(f"cannot draw {n_clusters} centres from {s} points")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1]))
    chosen = [int(rng.integers(s))]
    d2 = xp.sum(xp.square(X - X[chosen[0]]), axis=1)
    for _ in range(1, n_clusters):
        weights = to_numpy(d2)
        total = float(weights.sum())
        if total > 0:
            j = int(np.searchsorted(np.cumsum(weights), rng.random() * total, side="right"))
            j = min(j, s - 1)
        else:  # every point coincides with a centre already
            j = chosen[-1]
        chosen.append(j)
        d2 = xp.minimum(d2, xp.sum(xp.square(X - X[j]), axis=1))
    return X[xp.asarray(chosen)]


def kmeans_model(centres) -> LocalModel:
    """A model with no components: the reconstruction error is the squared distance to the centre."""
    xp = namespace(centres)
    return LocalModel(means=centres.astype(xp.float64), bases=xp.zeros(centres.shape + (0,), dtype=xp.float64))


def residuals(X, model: LocalModel):
    """Squared reconstruction error of every point by every cluster's local PCA, shape (s, C), float64.

    ``||(x - mu) - B B^T (x - mu)||^2``, formed as the residual itself (not as ``||x - mu||^2 - ||B^T (x -
    mu)||^2``, which cancels catastrophically for well-reconstructed points).
    """
    xp = namespace(X, model.means)
    X = X.astype(xp.float64, copy=False)
    out = xp.empty((X.shape[0], model.n_clusters), dtype=xp.float64)
    for j in range(model.n_clusters):
        d = X - model.means[j][None, :]
        b = model.bases[j]
        if b.shape[1]:
            d = d - (d @ b) @ b.T
        out[:, j] = xp.sum(xp.square(d), axis=1)
    return out


def assign(X, model: LocalModel):
    """Labels (the cluster of smallest residual; the lowest index on a tie) and that residual per point."""
    xp = namespace(X, model.means)
    r = residuals(X, model)
    labels = xp.argmin(r, axis=1)
    return labels.astype(xp.int64), r[xp.arange(r.shape[0]), labels]


def members_eigenspace(X, index) -> Eigenspace | None:
    """Exact eigenspace (float64 SVD) of the points ``X[index]`` as columns, about their mean; None if empty."""
    xp = namespace(X)
    if int(index.shape[0]) == 0:
        return None
    a = X[index].astype(xp.float64).T                        # d x s_j
    mean = xp.mean(a, axis=1)
    a = a - mean[:, None]
    if a.shape[0] > a.shape[1]:   # tall (the direct method, d = m rows): SVD of the small R factor only
        q, r = xp.linalg.qr(a)
        ur, s, _ = xp.linalg.svd(r)
        u = q @ ur
    else:
        u, s, _ = xp.linalg.svd(a, full_matrices=False)
    return Eigenspace(n=int(a.shape[1]), mean=mean, U=u, S=s, energy=xp.sum(xp.square(a)))


def cluster_step(X, model: LocalModel, previous=None) -> StepResult:
    """One block's part of a round: assign its points, count changes, eigenspaces of each cluster's members.

    Parameters
    ----------
    X : array of shape (s, d)
        The block's points.
    model : LocalModel
        The model of the previous round (same device as X).
    previous : array of shape (s,), optional
        The block's labels of the previous round.

    Returns
    -------
    StepResult
    """
    xp = namespace(X, model.means)
    labels, best = assign(X, model)
    changed = int(labels.shape[0]) if previous is None else int(xp.count_nonzero(labels != xp.asarray(previous)))
    order = xp.argsort(labels, kind="stable")
    counts = to_numpy(xp.bincount(labels, minlength=model.n_clusters))
    starts = np.concatenate([[0], np.cumsum(counts)])
    spaces = [members_eigenspace(X, order[starts[j]:starts[j + 1]]) for j in range(model.n_clusters)]
    worst = to_numpy(xp.argsort(-best, kind="stable")[:model.n_clusters])
    candidates = [(float(best[i]), X[int(i)].astype(xp.float64)) for i in worst]
    return StepResult(labels=labels, changed=changed, spaces=spaces, candidates=candidates)


def merge_cluster_spaces(groups):
    """Combine per-cluster eigenspace lists of several blocks (a node of the reduction tree), cluster by
    cluster, with the exact mean-carrying merge; None (no members) is the identity."""
    out = list(groups[0])
    for spaces in groups[1:]:
        for j, space in enumerate(spaces):
            if space is None:
                continue
            out[j] = space if out[j] is None else merge(out[j], space)
    return out


def merge_candidates(groups, limit: int) -> list:
    """The ``limit`` worst-reconstructed points among several blocks' candidates, worst first (stable)."""
    pooled = [c for group in groups for c in group]
    pooled.sort(key=lambda item: -item[0])
    return pooled[:limit]


def fit_model(spaces, n_components: int, previous: LocalModel) -> LocalModel:
    """Means and leading ``c`` directions of each cluster's eigenspace; a cluster without members keeps its
    previous mean (see :func:`relocate_empty`) and gets a zero basis."""
    xp = namespace(previous.means)
    C, d = previous.means.shape
    means = xp.array(previous.means, dtype=xp.float64, copy=True)
    bases = xp.zeros((C, d, n_components), dtype=xp.float64)
    for j, space in enumerate(spaces):
        if space is None:
            continue
        means[j] = xp.asarray(space.mean)
        u = xp.asarray(space.U)[:, :n_components]
        s = xp.asarray(space.S)[:n_components]
        keep = s > 0   # directions with no spread among the members reconstruct nothing
        bases[j, :, :u.shape[1]] = u * keep[None, :]
    return LocalModel(means=means, bases=bases)


def relocate_empty(model: LocalModel, spaces, candidates) -> LocalModel:
    """Move each cluster without members to one of the worst-reconstructed points (worst first), with no
    components, so the next round gives it at least that point. Candidates with zero residual are not used
    (such a point is reconstructed exactly already)."""
    empty = [j for j, space in enumerate(spaces) if space is None]
    usable = [c for c in candidates if c[0] > 0]
    if not empty or not usable:
        return model
    xp = namespace(model.means)
    means = xp.array(model.means, copy=True)
    bases = xp.array(model.bases, copy=True)
    for j, (_, point) in zip(empty, usable):
        means[j] = xp.asarray(point)
        bases[j] = 0.0
    return LocalModel(means=means, bases=bases)


def _blocks(n: int, n_blocks: int):
    edges = [round(i * n / n_blocks) for i in range(n_blocks + 1)]
    return list(zip(edges[:-1], edges[1:]))


def local_pca(X, n_clusters: int, n_components: int, *, iters: int = defaults.CLUSTER_ITERS,
              seed: int = defaults.SEED, n_blocks: int = 1, split_every: int = defaults.SPLIT_EVERY) -> LocalPCAFit:
    """LocalPCA of the rows of ``X`` in memory: k-means++ seeding, k-means, then Mueller's iteration.

    The same rounds as the distributed version (:mod:`btfdist.graph.localpca`): each round is
    :func:`cluster_step` per block of ``n_blocks`` row blocks and a ``split_every``-ary tree of
    :func:`merge_cluster_spaces`.

    Parameters
    ----------
    X : array of shape (n, d), float32 or float64, NumPy or CuPy
        Points as rows (texel coordinates ``V S``, or ``M.T`` for the direct method).
    n_clusters : int
        Clusters C, ``1 <= C <= n``.
    n_components : int
        Components c per cluster (see :func:`check_options`).
    iters : int, default 20
        Cap on the rounds of each phase.
    seed : int, default 0
        Seeds the sample and the k-means++ draws.
    n_blocks, split_every : int
        Row blocks of a round and children per node of its reduction tree.

    Returns
    -------
    LocalPCAFit
    """
    xp = namespace(X)
    n, d = X.shape
    C, c = check_options(n_clusters, n_components, n, d)
    iters = _positive(iters, "cluster_iters")
    bounds = _blocks(n, n_blocks)
    sample = xp.asarray(seed_sample(n, seed))
    model = kmeans_model(kmeans_plus_plus(X[sample], C, seed))

    def round_(model, labels):
        steps = [cluster_step(X[a:b], model, None if labels is None else labels[a:b]) for a, b in bounds]
        spaces = tree_reduce([s.spaces for s in steps], merge_cluster_spaces, split_every)
        cands = tree_reduce([s.candidates for s in steps], lambda g: merge_candidates(g, C), split_every)
        return xp.concatenate([s.labels for s in steps]), sum(s.changed for s in steps), spaces, cands

    labels, final, counts, rounds, converged = iterate(round_, model, c, iters)
    return LocalPCAFit(labels=labels, model=final, counts=counts, kmeans_rounds=rounds[0], local_rounds=rounds[1],
                       converged=converged)


def iterate(round_, model: LocalModel, n_components: int, iters: int):
    """The two phases (k-means, then Mueller's local PCA), each until no assignment changes or ``iters``
    rounds; the rounds themselves come from ``round_``, in memory or on a cluster.

    Parameters
    ----------
    round_ : callable ``(model, labels) -> (labels, changed, spaces, candidates)``
        One pass over the points: ``labels`` is whatever the caller uses to hold the assignment (None before
        the first round), ``changed`` the count of changed assignments, ``spaces`` the reduced per-cluster
        eigenspaces of the new assignment, ``candidates`` the worst-reconstructed points.
    model : LocalModel
        The seeds (no components).
    n_components : int
        Components c of phase 2.
    iters : int
        Cap on the rounds of each phase.

    Returns
    -------
    labels, model, counts (numpy, (C,)), rounds (k-means, local), converged
        ``model`` has ``c`` components fitted on ``labels``; ``converged`` is whether phase 2 stopped because no
        assignment changed.
    """
    labels = None
    rounds = [0, 0]
    converged = False
    spaces = None
    for phase, width in enumerate((0, n_components)):
        converged = False
        for _ in range(iters):
            labels, changed, spaces, cands = round_(model, labels)
            rounds[phase] += 1
            model = relocate_empty(fit_model(spaces, width, model), spaces, cands)
            if changed == 0 and all(s is not None for s in spaces):
                converged = True
                break
        if phase == 0:
            model = fit_model(spaces, n_components, model)   # the k-means clusters' local PCA starts phase 2
    final = fit_model(spaces, n_components, model)
    counts = np.array([0 if s is None else int(s.n) for s in spaces])
    return labels, final, counts, tuple(rounds), converged


# --------------------------------------------------------------------------------------------------------
# per-cluster factors on the full rows (the final stage, on M itself)


def members(labels, n_clusters: int) -> list:
    """Indices of each cluster's points in a block (a list of C index arrays on the labels' device)."""
    xp = namespace(labels)
    order = xp.argsort(labels, kind="stable")
    counts = to_numpy(xp.bincount(labels, minlength=n_clusters))
    starts = np.concatenate([[0], np.cumsum(counts)])
    return [order[starts[j]:starts[j + 1]] for j in range(n_clusters)]


def block_cluster_eigenspaces(block, labels, n_clusters: int, n_components: int, iters: int = defaults.ITERS,
                              seed: int = defaults.SEED,
                              block_index: int = 0, solver: str = defaults.SOLVER) -> list:
    """Eigenspace of each cluster's columns of one block, about their own mean (None where the block
    has none of a cluster's texels).

    Parameters
    ----------
    block : array of shape (m, s)
        Whole columns of M.
    labels : array of shape (s,), int
        The cluster of each column.
    n_clusters : int
    n_components : int
        Components each block hands to the merges (``keep``; more than the final ``c`` makes the merged
        subspace converge faster, as for the full factorization).
    iters, seed : int
        As :func:`~btfdist.linalg.block_eigenspace`.
    block_index : int
        The block's index; cluster ``j`` of block ``i`` is seeded with block index ``i * C + j``.
    solver : {"em", "randomized", "exact"}
        As :func:`~btfdist.linalg.block_eigenspace`.

    Returns
    -------
    list of Eigenspace or None
        One per cluster, on the block's device.
    """
    from .empca import block_eigenspace

    xp = namespace(block)
    labels = xp.asarray(labels)
    out = []
    for j, index in enumerate(members(labels, n_clusters)):
        if int(index.shape[0]) == 0:
            out.append(None)
            continue
        out.append(block_eigenspace(block[:, index], n_components, iters, seed, block_index * n_clusters + j,
                                    solver=solver, check_finite=False, overwrite_block=True))
    return out


def cluster_bases(spaces, n_components: int, seed: int = defaults.SEED):
    """Stack merged per-cluster eigenspaces into ``(means (C, m), bases (C, m, c), S (C, c))``, float64.

    Each basis is the leading ``c`` columns of the merged U (completed with orthonormal columns by
    :func:`~btfdist.linalg.leading_basis` where a cluster has fewer directions). A cluster without members
    must not reach here (see :func:`check_cluster_sizes`).
    """
    from .block_pca import leading_basis

    if any(space is None for space in spaces):
        raise ValueError(f"cluster {[s is None for s in spaces].index(True)} has no texels")
    xp = namespace(spaces[0].U)
    means = xp.stack([xp.asarray(s.mean) for s in spaces])
    bases = xp.stack([leading_basis(s, n_components, seed) for s in spaces])
    S = xp.stack([xp.concatenate([s.S[:n_components], xp.zeros(max(0, n_components - s.S.shape[0]))])
                  for s in spaces])
    return means, bases, S


def project_clusters(block, labels, means, bases):
    """Per-texel weights ``w_j = B_l^T (M_j - mu_l)`` in the basis of each texel's cluster ``l``.

    Parameters
    ----------
    block : array of shape (m, s)
    labels : array of shape (s,), int
    means : array of shape (C, m)
    bases : array of shape (C, m, c)

    Returns
    -------
    W : array of shape (s, c), in the block's dtype
        The weights.
    """
    xp = namespace(block, means)
    labels = xp.asarray(labels)
    W = xp.zeros((block.shape[1], bases.shape[2]), dtype=block.dtype)
    for j, index in enumerate(members(labels, means.shape[0])):
        if int(index.shape[0]):
            a = block[:, index] - means[j].astype(block.dtype)[:, None]
            W[index] = a.T @ bases[j].astype(block.dtype)
    return W


#: Columns per slab of :func:`project_and_measure_clusters`: its float64 temporaries stay slab-sized.
SLAB = 1024


def project_and_measure_clusters(block, labels, means, bases, global_mean, stored_dtype=None):
    """:func:`project_clusters`, plus the error terms of the reconstruction that is stored, with temporaries of
    one slab of :data:`SLAB` columns (not of the block: a pass-4 task must fit where a pass-1 task did).

    Parameters
    ----------
    block : array of shape (m, s)
        Whole columns of M.
    labels : array of shape (s,), int
        The cluster of each column.
    means : array of shape (C, m)
        Cluster means.
    bases : array of shape (C, m, c)
        Cluster bases.
    global_mean : array of shape (m,)
        The mean the centred energy of the report is taken about.
    stored_dtype : numpy dtype, optional
        The dtype means, bases and weights are stored in: the error is that of the values rounded to it,
        reconstructed in float64 (as :func:`btfdist.evaluate` forms it). None: the block's dtype.

    Returns
    -------
    W : array of shape (s, c), in the block's dtype
        The weights.
    terms : ErrorTerms
        Of the stored reconstruction against the block.
    """
    from .metrics import error_terms

    xp = namespace(block, means)
    dtype = block.dtype
    stored = dtype if stored_dtype is None else np.dtype(stored_dtype)
    labels = xp.asarray(labels)
    W = xp.zeros((block.shape[1], bases.shape[2]), dtype=dtype)
    terms = None
    for j, index in enumerate(members(labels, means.shape[0])):
        if not int(index.shape[0]):
            continue
        mu, b = means[j].astype(dtype), bases[j].astype(dtype)
        mu64, b64 = (means[j].astype(stored).astype(xp.float64), bases[j].astype(stored).astype(xp.float64))
        for start in range(0, int(index.shape[0]), SLAB):
            cols = index[start:start + SLAB]
            a = block[:, cols]
            w = (a - mu[:, None]).T @ b
            W[cols] = w
            approx = mu64[:, None] + b64 @ w.astype(stored).astype(xp.float64).T
            part = error_terms(a, approx, global_mean)
            terms = part if terms is None else terms + part
    return W, terms


def reconstruct_clusters(labels, means, bases, W):
    """``mu_l + B_l w_j`` for every texel j of cluster l.

    Parameters
    ----------
    labels : array of shape (s,), int
    means : array of shape (C, m)
    bases : array of shape (C, m, c)
    W : array of shape (s, c)
        The texels' weights.

    Returns
    -------
    array of shape (m, s), in W's dtype
    """
    xp = namespace(W, means)
    labels = xp.asarray(labels)
    out = xp.empty((means.shape[1], W.shape[0]), dtype=W.dtype)
    for j, index in enumerate(members(labels, means.shape[0])):
        if int(index.shape[0]):
            out[:, index] = means[j].astype(W.dtype)[:, None] + bases[j].astype(W.dtype) @ W[index].T
    return out


def stored_floats(m: int, n: int, n_clusters: int, n_components: int) -> int:
    """Values a LocalPCA model stores: C means and C bases of m rows, c weights and one label per texel.

    Parameters
    ----------
    m, n : int
        Rows and texels of the matrix.
    n_clusters, n_components : int
        C and c.

    Returns
    -------
    int

    Examples
    --------
    >>> stored_floats(100, 1000, 4, 2)
    4200
    """
    return n_clusters * m * (n_components + 1) + n * (n_components + 1)


def equal_storage_rank(m: int, n: int, n_clusters: int, n_components: int) -> int:
    """Components k' of a full PCA (mean, U, S, V: ``m + k' (m + n + 1)`` values) storing at most as many
    values as LocalPCA with C clusters of c components (:func:`stored_floats`); at least 1.

    Parameters
    ----------
    m, n : int
        Rows and texels of the matrix.
    n_clusters, n_components : int
        C and c.

    Returns
    -------
    int

    Examples
    --------
    >>> equal_storage_rank(100, 1000, 4, 2)
    3
    """
    return max(1, (stored_floats(m, n, n_clusters, n_components) - m) // (m + n + 1))
