"""Random-access decoding with interpolation: ``btf(uv, light, view)`` at any texture point and directions.

A query is a texture point ``uv`` in [0, 1)^2 (u along x, v along y; texel (y, x) has its centre at
``((x + 0.5) / nx, (y + 0.5) / ny)``) and a light and a view direction, unit vectors in the surface frame (z
the normal, x along the texture's x axis). Its value is

    sum over 4 texels t, 3 views a, 3 lights b of  w_t * w_a * w_b * btf[view_a, light_b, :, y_t, x_t]

with bilinear texel weights (the texture wraps: tiling; or clamps to its edge) and the barycentric weights
of :mod:`btfdist.model.mesh` for each direction: 36 terms. At texel centres and sampled directions it is the
stored value (of the factors) exactly, to rounding.

Nothing the size of the BTF is built. For a ``"pca"`` store the 4 texels' V rows are blended first and the 9
(view, light) rows of ``U S`` (with the mean as one more component) are dotted with that blend; a LocalPCA
store does the same per texel with that texel's cluster basis; a per-channel store goes through its exact
joint form; a raw BTF is read chunk by chunk. Only the chunks of V (or of the raw BTF) that hold the texels
asked for are read, once per :class:`Sampler`, which keeps them for its next queries.

Every array operation runs in the namespace of the query (NumPy, or CuPy for CuPy inputs: the factors are
then copied to the device once). On NumPy the (view, light) products are grouped by triangle pair so that
each group is one matrix product; on CuPy every query gathers its rows directly.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import xarray as xr

from ..errors import BTFFormatError, QueryError
from .compressed import KINDS, validate_compressed
from .mesh import check_directions, mesh_for, namespace_of
from .texels import ADDRESS_MODES, TexelRows, texel_weights

__all__ = ["ADDRESS_MODES", "PCASampler", "Query", "RawSampler", "Sampler", "TexelRows", "cosine_in_data",
           "decode_at", "make_query", "sampler_for", "texel_weights"]

#: Queries per piece of the work (bounds the temporaries): NumPy groups a piece's queries by triangle pair,
#: so its pieces are large; CuPy gathers per query.
PIECE = {"numpy": 1 << 20, "cupy": 1 << 18}
#: A raw BTF of at most this many bytes is kept in memory by its sampler once read.
RAW_IN_MEMORY = 1 << 30
#: Threads of a NumPy decode of at least THREADED queries (the machine's cores, at most 4).
THREADS = max(1, min(4, os.cpu_count() or 1))
THREADED = 1 << 16
#: Grouped products pay a Python step per (view triangle, light triangle) group: below this many queries per
#: group on average the plain gather is faster.
MIN_GROUP = 6


@dataclass(frozen=True)
class Query:
    """Checked, located queries: what every sampler evaluates.

    Parameters
    ----------
    shape : tuple of int
        The queries' shape (the leading dims of ``uv``).
    texels, texel_weights : array of shape (P, 4)
        :func:`texel_weights`.
    view_triangles : array of int, shape (P,)
        The triangle of each view direction in its mesh.
    views, view_weights : array of shape (P, 3)
        Sample indices and barycentric weights (:meth:`btfdist.model.mesh.DirectionMesh.weights`).
    light_triangles : array of int, shape (P,)
        The triangle of each light direction.
    lights, light_weights : array of shape (P, 3)
        As for the views.
    """

    shape: tuple
    texels: object
    texel_weights: object
    view_triangles: object
    views: object
    view_weights: object
    light_triangles: object
    lights: object
    light_weights: object

    @property
    def size(self) -> int:
        """Number of queries."""
        return int(self.texels.shape[0])

    def take(self, order) -> Query:
        """The queries in ``order`` (an index array).

        Parameters
        ----------
        order : array of int

        Returns
        -------
        Query
        """
        return Query((len(order),), *(getattr(self, f)[order] for f in (
            "texels", "texel_weights", "view_triangles", "views", "view_weights", "light_triangles", "lights",
            "light_weights")))

    def piece(self, start: int, stop: int) -> Query:
        """The queries ``start:stop`` (flat).

        Parameters
        ----------
        start, stop : int

        Returns
        -------
        Query
        """
        return Query((stop - start,), *(getattr(self, f)[start:stop] for f in (
            "texels", "texel_weights", "view_triangles", "views", "view_weights", "light_triangles", "lights",
            "light_weights")))


def make_query(sampler, uv, light_dirs, view_dirs, *, address: str = "wrap", horizon: str = "error") -> Query:
    """Check the queries (one clear error for the first bad entry) and locate them.

    Parameters
    ----------
    sampler : Sampler
        What will be sampled (its texel grid and direction meshes).
    uv : array-like of shape (..., 2)
    light_dirs, view_dirs : array-like of shape (..., 3)
        Broadcastable against ``uv``'s leading dims.
    address : {"wrap", "clamp"}
    horizon : {"error", "clamp"}

    Returns
    -------
    Query

    Raises
    ------
    QueryError
        A bad shape, a NaN coordinate, a non-unit or below-horizon direction.
    """
    xp = namespace_of(uv)
    uv = xp.asarray(uv, dtype=xp.float64)
    if uv.ndim == 0 or uv.shape[-1] != 2:
        raise QueryError(f"uv must have shape (..., 2) (u along x, v along y), got {tuple(uv.shape)}")
    light = check_directions(xp.asarray(light_dirs), "light_dirs", horizon=horizon)
    view = check_directions(xp.asarray(view_dirs), "view_dirs", horizon=horizon)
    try:
        shape = np.broadcast_shapes(tuple(uv.shape[:-1]), tuple(light.shape[:-1]), tuple(view.shape[:-1]))
    except ValueError:
        raise QueryError(f"uv {tuple(uv.shape)}, light_dirs {tuple(light.shape)} and view_dirs "
                         f"{tuple(view.shape)} do not broadcast to one shape of queries") from None
    flat_uv = xp.broadcast_to(uv, shape + (2,)).reshape(-1, 2)
    bad = ~xp.isfinite(flat_uv).all(axis=1)
    if bool(bad.any()):
        i = int(xp.argmax(bad))
        raise QueryError(f"uv[{i}] = {flat_uv[i].tolist()} is not finite (NaN or infinite); texture coordinates "
                         f"must be numbers (they wrap outside [0, 1))")
    texels, tw = texel_weights(flat_uv, sampler.ny, sampler.nx, address)

    def locate(mesh, dirs):
        flat = xp.broadcast_to(dirs, shape + (3,)).reshape(-1, 3)
        tri, w = mesh.locate(flat)
        _, _, _, triangles, source = mesh._device(xp)
        return tri, source[triangles[tri]].astype(xp.int64), w

    if xp is np and texels.shape[0] >= THREADED:   # NumPy releases the GIL in these array operations
        with ThreadPoolExecutor(2) as pool:
            views = pool.submit(locate, sampler.view_mesh, view)
            vt, vs, vw = locate(sampler.light_mesh, light)
            (vt, vs, vw), (lt, ls, lw) = views.result(), (vt, vs, vw)
    else:
        vt, vs, vw = locate(sampler.view_mesh, view)
        lt, ls, lw = locate(sampler.light_mesh, light)
    return Query(shape, texels, tw, vt, vs, vw, lt, ls, lw)


def cosine_in_data(ds: xr.Dataset) -> bool:
    """Whether the stored radiance includes the cosine of the light's incidence (a raw or compressed BTF).

    Parameters
    ----------
    ds : xarray.Dataset

    Returns
    -------
    bool
        The raw attribute (a compressed store keeps it under ``raw_attrs``); True where none is recorded.
    """
    if "cosine_in_data" in ds.attrs:
        return bool(ds.attrs["cosine_in_data"])
    raw = ds.attrs.get("raw_attrs") or {}
    return bool(raw.get("cosine_in_data", True))


# --------------------------------------------------------------------------------------------------------
# samplers


class Sampler:
    """Interpolated decoding of one BTF (a compressed store of any kind, or a raw one).

    Build one with :func:`sampler_for`; call it like :func:`decode_at` without the source. It keeps the
    chunks it read (and, on a GPU, the factors on the device) for later queries.

    Attributes
    ----------
    ny, nx : int
        Texels.
    channels : list of str
    view_mesh, light_mesh : btfdist.model.mesh.DirectionMesh
    n_light : int
    cosine_in_data : bool
    rank : int or None
        Components of the model (None for a raw BTF).
    """

    ny: int
    nx: int
    channels: list
    rank: int | None = None

    def _setup_directions(self, ds: xr.Dataset):
        self.view_mesh = mesh_for(ds["view_theta"].values, ds["view_phi"].values)
        self.light_mesh = mesh_for(ds["light_theta"].values, ds["light_phi"].values)
        self.n_view = int(ds["view_theta"].size)
        self.n_light = int(ds["light_theta"].size)
        self.cosine_in_data = cosine_in_data(ds)

    def __call__(self, uv, light_dirs, view_dirs, *, address: str = "wrap", horizon: str = "error", rank=None,
                 dtype=np.float32, strategy: str = "auto"):
        """Decode at the queries; see :func:`decode_at` for the parameters.

        Parameters
        ----------
        uv, light_dirs, view_dirs : array-like
        address, horizon : str
        rank : int, optional
        dtype : numpy dtype
        strategy : {"auto", "grouped", "gather"}

        Returns
        -------
        array of shape (..., n_channel)
        """
        query = make_query(self, uv, light_dirs, view_dirs, address=address, horizon=horizon)
        return self.evaluate(query, rank=rank, dtype=dtype, strategy=strategy)

    def evaluate(self, query: Query, *, rank=None, dtype=np.float32, strategy: str = "auto"):
        """The values at located queries.

        Parameters
        ----------
        query : Query
        rank : int, optional
            Use the first ``rank`` components (a prefix of the model); None: all.
        dtype : numpy dtype
            Of the products and the result (float32, or float64 for exact comparisons).
        strategy : {"auto", "grouped", "gather"}
            ``"grouped"`` (NumPy's default): one matrix product per (view triangle, light triangle) pair;
            ``"gather"`` (CuPy's): every query gathers its 9 rows. Both give the same values. ``"auto"`` also
            gathers on NumPy where the queries are so scattered that groups would hold fewer than
            :data:`MIN_GROUP` queries on average.

        Returns
        -------
        array of shape ``query.shape + (n_channel,)``, in the query's namespace
        """
        xp = namespace_of(query.texels)
        self._auto = strategy == "auto"
        if strategy == "auto":
            strategy = "grouped" if xp is np else "gather"
        if strategy not in ("grouped", "gather"):
            raise ValueError(f"strategy must be 'auto', 'grouped' or 'gather', got {strategy!r}")
        if rank is not None:
            if self.rank is None:
                raise ValueError("a raw BTF has no components: rank applies to compressed stores")
            rank = int(rank)
            if not 0 <= rank <= self.rank:
                raise ValueError(f"rank must be in [0, {self.rank}], got {rank}")
        out = xp.empty((query.size, len(self.channels)), dtype=dtype)
        piece = PIECE.get(xp.__name__, PIECE["cupy"])
        pieces = [(start, min(query.size, start + piece)) for start in range(0, query.size, piece)]
        workers = THREADS if xp is np and query.size >= THREADED else 1
        if workers > 1:   # NumPy: pieces side by side in threads (its array operations release the GIL)
            step = min(piece, -(-query.size // workers))
            pieces = [(start, min(query.size, start + step)) for start in range(0, query.size, step)]

        def run(bounds):
            start, stop = bounds
            out[start:stop] = self._evaluate(query.piece(start, stop), rank, np.dtype(dtype), strategy, xp)

        if workers > 1:
            with ThreadPoolExecutor(workers) as pool:
                list(pool.map(run, pieces))
        else:
            for bounds in pieces:
                run(bounds)
        return out.reshape(tuple(query.shape) + (len(self.channels),))

    def _evaluate(self, query, rank, dtype, strategy, xp):  # pragma: no cover - every sampler overrides it
        raise NotImplementedError


def _pair_weights(query: Query, xp):
    """(P, 9) products of the view and light weights, views slowest."""
    return (query.view_weights[:, :, None] * query.light_weights[:, None, :]).reshape(-1, 9)


def _pair_rows(query: Query, n_light: int):
    """(P, 9) row indices ``view * n_light + light`` of the 9 (view, light) pairs, views slowest."""
    return (query.views[:, :, None] * n_light + query.lights[:, None, :]).reshape(-1, 9)


def contract(basis, which, make_X, query: Query, n_light: int, n_light_tris: int, strategy: str, dtype, xp,
             auto: bool = False):
    """``sum_ab w_a w_b basis[which, r_ab] . X`` per entry: the (view, light) interpolation of a factor model.

    Shared by the samplers of the factor kinds. ``basis`` is (n_basis, n_view * n_light, C, K); ``make_X(order)``
    returns the entries' coefficient rows (E, K) in ``order`` (None: as given), so that the grouped products
    gather them once, already sorted; ``which`` (E,) is each entry's basis (None: basis 0) and ``query`` the
    entries' directions (E rows). Returns (E, C).
    """
    E = query.size
    C = basis.shape[2]
    if strategy == "gather":
        X = make_X(None)
        w9 = _pair_weights(query, xp).astype(dtype)
        rows = _pair_rows(query, n_light)
        acc = xp.zeros((E, C, basis.shape[3]), dtype=dtype)
        for a in range(9):
            g = basis[0][rows[:, a]] if which is None else basis[which, rows[:, a]]
            acc += w9[:, a, None, None] * g
        return xp.einsum("eck,ek->ec", acc, X)
    # grouped (NumPy): sort the entries by (basis, view triangle, light triangle); one product per group
    key = query.view_triangles.astype(np.int64) * n_light_tris + query.light_triangles
    if which is not None:
        key = which.astype(np.int64) * (int(key.max()) + 1 if E else 1) + key
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    starts = np.flatnonzero(np.r_[True, sorted_key[1:] != sorted_key[:-1]]) if E else np.zeros(0, int)
    if auto and starts.size * MIN_GROUP > E:     # scattered queries: one group each, gather instead
        return contract(basis, which, make_X, query, n_light, n_light_tris, "gather", dtype, xp)
    ends = np.r_[starts[1:], E]
    sorted_query = query.take(order)
    Xs = make_X(order)
    rows_s = _pair_rows(sorted_query, n_light)
    which_s = None if which is None else which[order]
    D = np.empty((E, 9, C), dtype=dtype)
    for s, e in zip(starts.tolist(), ends.tolist()):
        b = 0 if which_s is None else int(which_s[s])
        g = basis[b][rows_s[s]]                              # (9, C, K)
        np.matmul(Xs[s:e], g.reshape(9 * C, -1).T, out=D[s:e].reshape(e - s, 9 * C))
    out = np.empty((E, C), dtype=dtype)
    out[order] = np.einsum("ea,eac->ec", _pair_weights(sorted_query, xp).astype(dtype), D)
    return out


class PCASampler(Sampler):
    """Sampler of a ``"pca"`` compressed BTF (``btf = mean + U diag(S) V^T``); per-channel stores use it through
    their exact joint form.

    Parameters
    ----------
    ds : xarray.Dataset
        The compressed BTF (V may stay lazy: its chunks are read as queries need them).
    """

    def __init__(self, ds: xr.Dataset):
        self._ds = ds
        self._setup_directions(ds)
        U = ds["U"].transpose("view", "light", "channel", "component")
        self.channels = [str(c) for c in (ds["channel"].values.tolist() if "channel" in ds.coords
                                          else range(U.shape[2]))]
        self.rank = int(U.shape[3])
        self.ny, self.nx = int(ds["V"].sizes["y"]), int(ds["V"].sizes["x"])
        us = np.asarray(U.values, dtype=np.float64) * np.asarray(ds["S"].values, dtype=np.float64)
        mean = np.asarray(ds["mean"].transpose("view", "light", "channel").values, dtype=np.float64)
        # the mean is one more component, whose coefficient is 1 at every texel
        self._basis_host = np.concatenate([us, mean[..., None]], axis=3).reshape(
            1, self.n_view * self.n_light, len(self.channels), self.rank + 1)
        self._V = ds["V"].transpose("y", "x", "component").data
        self._state: dict = {}

    def _arrays(self, xp, dtype, rank):
        key = (xp.__name__, np.dtype(dtype).str)
        if key not in self._state:
            self._state[key] = xp.asarray(self._basis_host.astype(dtype))
        if xp.__name__ not in self._state:   # the V chunks, once per namespace, in their stored dtype
            self._state[xp.__name__] = TexelRows(self._V, xp)
        basis, rows = self._state[key], self._state[xp.__name__]
        if rank is not None and rank < self.rank:
            basis = xp.concatenate([basis[..., :rank], basis[..., -1:]], axis=3)
        return basis, rows

    def rows(self, xp=np) -> TexelRows:
        """The V rows reader for namespace ``xp`` (for counting or preloading chunks).

        Parameters
        ----------
        xp : module

        Returns
        -------
        TexelRows
        """
        return self._arrays(xp, np.float32, None)[1]

    def _evaluate(self, query, rank, dtype, strategy, xp):
        basis, V = self._arrays(xp, dtype, rank)
        k = self.rank if rank is None else rank

        def make_X(order):   # the bilinear blend of the 4 texels' V rows, and 1 for the mean
            texels = query.texels if order is None else query.texels[order]
            tw = (query.texel_weights if order is None else query.texel_weights[order]).astype(dtype)
            X = xp.empty((texels.shape[0], k + 1), dtype=dtype)
            X[:, k] = 1
            Vi = X[:, :k]
            xp.multiply(V.take(texels[:, 0])[:, :k], tw[:, 0, None], out=Vi)
            for t in range(1, 4):
                Vi += V.take(texels[:, t])[:, :k] * tw[:, t, None]
            return X

        return contract(basis, None, make_X, query, self.n_light, self.light_mesh.n_triangles + 1, strategy, dtype,
                        xp, auto=self._auto)


class RawSampler(Sampler):
    """Sampler of a raw BTF ``btf[view, light, channel, y, x]``: the reference that compressed renders are
    compared with. Reads the raw chunks holding the texels asked for, one at a time (NumPy only); a raw BTF
    of at most :data:`RAW_IN_MEMORY` bytes is read once, on first use, and kept (turntables of small stores).

    Parameters
    ----------
    ds : xarray.Dataset
        A raw BTF (:func:`btfdist.model.layout.validate_dataset`).
    """

    def __init__(self, ds: xr.Dataset):
        self._setup_directions(ds)
        self._btf = ds["btf"].transpose("view", "light", "channel", "y", "x").data
        self.channels = [str(c) for c in ds["channel"].values.tolist()]
        self.ny, self.nx = int(self._btf.shape[3]), int(self._btf.shape[4])
        chunks = getattr(self._btf, "chunks", None)
        ych = chunks[3] if chunks else (self.ny,)
        xch = chunks[4] if chunks else (self.nx,)
        self._ybounds = np.cumsum((0,) + tuple(ych))
        self._xbounds = np.cumsum((0,) + tuple(xch))

    def _evaluate(self, query, rank, dtype, strategy, xp):
        if xp is not np:
            raise QueryError("a raw BTF is sampled on the host: pass NumPy queries")
        if hasattr(self._btf, "dask") and self._btf.nbytes <= RAW_IN_MEMORY:
            self._btf = np.asarray(self._btf)      # small: read once, keep
            self._ybounds, self._xbounds = np.array([0, self.ny]), np.array([0, self.nx])
        P = query.size
        w9 = _pair_weights(query, xp)
        rows = _pair_rows(query, self.n_light)
        v9, l9 = rows // self.n_light, rows % self.n_light
        out = np.zeros((P, len(self.channels)), dtype=np.float64)
        flat = query.texels
        ty, tx = flat // self.nx, flat % self.nx
        iy = np.searchsorted(self._ybounds, ty, side="right") - 1
        ix = np.searchsorted(self._xbounds, tx, side="right") - 1
        n_x = len(self._xbounds) - 1
        chunk = iy * n_x + ix                                                 # (P, 4)
        for c in np.unique(chunk).tolist():
            cy, cx = divmod(c, n_x)
            y0, y1 = self._ybounds[cy], self._ybounds[cy + 1]
            x0, x1 = self._xbounds[cx], self._xbounds[cx + 1]
            block = np.asarray(self._btf[:, :, :, y0:y1, x0:x1], dtype=np.float64)   # one chunk of the store
            p, t = np.nonzero(chunk == c)
            vals = block[v9[p], l9[p], :, (ty[p, t] - y0)[:, None], (tx[p, t] - x0)[:, None]]   # (E, 9, C)
            contrib = np.einsum("ea,eac->ec", w9[p], vals) * query.texel_weights[p, t, None]
            np.add.at(out, p, contrib)
        return out.astype(dtype)


def sampler_for(source) -> Sampler:
    """The sampler of a compressed BTF of any registered kind, or of a raw BTF.

    Parameters
    ----------
    source : xarray.Dataset or Sampler
        A compressed BTF (its kind's :attr:`~btfdist.model.compressed.CompressedKind.sampler` builds it), a raw
        BTF (a Dataset with ``btf``), or a sampler (returned as is).

    Returns
    -------
    Sampler

    Raises
    ------
    BTFFormatError
        A Dataset that is neither, or a kind without interpolated decoding.
    """
    if isinstance(source, Sampler):
        return source
    if not isinstance(source, xr.Dataset):
        raise TypeError(f"decode needs a compressed or raw BTF Dataset, got {type(source).__name__}")
    if "btf" in source.data_vars:
        from .layout import validate_dataset

        validate_dataset(source, check_chunks=False)
        return RawSampler(source)
    kind = KINDS[validate_compressed(source)]
    if kind.sampler is None:
        raise BTFFormatError(f"btfdist has no interpolated decoding for the compressed kind {kind.name!r}")
    return kind.sampler(source)


def decode_at(source, uv, light_dirs, view_dirs, *, address: str = "wrap", horizon: str = "error", rank=None,
              dtype=np.float32, strategy: str = "auto"):
    """Decode a BTF at texture points and directions, interpolating between texels and sampled directions.

    Parameters
    ----------
    source : xarray.Dataset or Sampler
        A compressed BTF of any kind, a raw BTF, or a :class:`Sampler` of one (keeps what it read for later
        calls; build it with :func:`sampler_for`).
    uv : array-like of shape (..., 2)
        Texture coordinates, u along x and v along y; texel (y, x) has its centre at ``((x + 0.5) / nx,
        (y + 0.5) / ny)``. NumPy, or CuPy to decode on the GPU.
    light_dirs, view_dirs : array-like of shape (..., 3)
        Unit vectors in the surface frame (z the normal, x along the texture's x axis), toward the light and
        toward the viewer; broadcast against ``uv``.
    address : {"wrap", "clamp"}, default "wrap"
        Texture coordinates outside [0, 1): tiled, or clamped to the edge texels.
    horizon : {"error", "clamp"}, default "error"
        A direction below the horizon (z < 0): an error, or moved onto the horizon.
    rank : int, optional
        Decode with the first ``rank`` components only.
    dtype : numpy dtype, default float32
        Of the products and the result (float64 for exact comparisons).
    strategy : {"auto", "grouped", "gather"}
        How the (view, light) products are formed (:meth:`Sampler.evaluate`).

    Returns
    -------
    array of shape ``broadcast(uv[..., 0], light_dirs[..., 0], view_dirs[..., 0]).shape + (n_channel,)``
        Linear radiance, in the namespace of ``uv``.

    Raises
    ------
    QueryError
        A NaN coordinate, a direction that is not a unit vector or is below the horizon, shapes that do not
        broadcast (one line naming the first offending entry).
    BTFFormatError
        A Dataset that is not a BTF.

    Examples
    --------
    >>> from btfdist.model.directions import UBO2003
    >>> from btfdist.model.layout import make_dataset
    >>> btf = np.ones((81, 81, 1, 2, 2), dtype=np.float32)
    >>> ds = make_dataset(btf, UBO2003.theta, UBO2003.phi, UBO2003.theta, UBO2003.phi, ["Y"])
    >>> decode_at(ds, [0.3, 0.6], [0.0, 0.6, 0.8], [0.0, 0.0, 1.0]).tolist()
    [1.0]
    """
    return sampler_for(source)(uv, light_dirs, view_dirs, address=address, horizon=horizon, rank=rank, dtype=dtype,
                               strategy=strategy)
