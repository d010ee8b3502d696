"""Benchmark stores fast: a low-rank-plus-noise BTF made chunk by chunk (on the GPU where there is one) and
written straight to its chunk files by many threads.

Rendering (:mod:`btfdist.synth.materials`) takes ~12 s per GB on 16 cores, too slow for stores of tens of GB. Here
``M = mean 1^T + A diag(s) B + noise`` with A (m x r) orthonormal, ``s_i = s_1 i^-decay``, B (r x n) and the
noise drawn per chunk from (seed, chunk), so any chunk can be made alone, in any order, by any thread. The
spectrum of the noiseless centred part is close to ``s`` (B's rows are nearly orthonormal for n >> r).
Directions are a spiral over the hemisphere (``sampling = "spiral-N"``), so any direction count works
(95 x 95 is the seed paper's size).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import dask.array as da
import numpy as np

from ..io.stores import _compressors
from ..model.layout import check_tile, make_dataset
from ..io.output import write_store

__all__ = ["spiral_directions", "write_lowrank"]

MEAN_LEVEL = 0.5


def spiral_directions(count: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` directions spread evenly over the hemisphere (a Fibonacci spiral), (theta, phi) in degrees.

    Parameters
    ----------
    count : int
        Number of directions, at least 1.

    Returns
    -------
    theta : numpy.ndarray
        Elevation, degrees in [0, 90), shape (count,); equal-area spacing in cos(theta).
    phi : numpy.ndarray
        Azimuth, degrees in [-180, 180), shape (count,).

    Raises
    ------
    ValueError
        If ``count`` < 1.

    Examples
    --------
    >>> theta, phi = spiral_directions(95)
    >>> theta.shape, bool(theta.min() >= 0 and theta.max() < 90)
    ((95,), True)
    """
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    i = np.arange(count) + 0.5
    z = 1.0 - i / count                               # cos(theta), uniform in (0, 1]: equal areas
    theta = np.degrees(np.arccos(z))
    phi = (np.degrees(i * np.pi * (3.0 - np.sqrt(5.0))) + 180.0) % 360.0 - 180.0
    return theta, phi


def _factors(m: int, rank: int, seed: int, xp):
    """The shared row factors: the mean (m,) and A diag(s) (m x rank), float64."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
    a, _ = np.linalg.qr(rng.standard_normal((m, rank)))
    return xp.asarray(MEAN_LEVEL + 0.1 * rng.random(m)), xp.asarray(a)


def _chunk(coords, shape, tile, mean, a_s, noise, seed, dtype, xp, n):
    """One chunk (m, ty, tx) of M, in ``dtype`` on the backend's device; edge chunks padded with zeros."""
    m, rank = a_s.shape
    ty, tx = tile
    ny, nx = shape[3:]
    cy, cx = coords
    vy, vx = min(ty, ny - cy * ty), min(tx, nx - cx * tx)
    if xp is np:
        rng = np.random.default_rng(np.random.SeedSequence([seed, cy, cx]))
        normal = lambda size: rng.standard_normal(size, dtype=np.float32)  # noqa: E731
    else:
        state = int(np.random.SeedSequence([seed, cy, cx]).generate_state(1, np.uint32)[0])
        rs = xp.random.RandomState(state)
        normal = lambda size: rs.standard_normal(size, dtype=xp.float32)  # noqa: E731
    b = normal((rank, vy * vx)) / np.float32(np.sqrt(n))
    block = a_s.astype(xp.float32) @ b + mean.astype(xp.float32)[:, None]
    if noise:
        block += np.float32(noise) * normal((m, vy * vx))
    out = xp.zeros((m, ty, tx), dtype=dtype)
    out[:, :vy, :vx] = block.reshape(m, vy, vx)
    return out


def write_lowrank(path, *, size=512, directions: int = 95, channels=("R", "G", "B"), rank: int = 200,
                  decay: float = 0.5, noise: float = 0.01, seed: int = 0, tile=None, dtype="float32",
                  compressor: str | None = None, backend: str = "auto", threads: int | None = None,
                  overwrite: bool = False) -> Path:
    """Write a low-rank-plus-noise raw BTF to a Zarr store, chunk files in parallel, atomically.

    Parameters
    ----------
    path : str or path-like
        Target store.
    size : int or (int, int)
        Texels along y and x.
    directions : int
        Views and lights each (m = directions^2 x channels); spiral directions.
    channels : sequence of str
    rank : int
        Rank of the noiseless centred part.
    decay : float
        ``s_i = 100 i^-decay``.
    noise : float
        Standard deviation of the added Gaussian noise (absolute; the mean level is 0.5).
    seed : int
    tile : (int, int), optional
        Chunk (y, x) extent; default :func:`~btfdist.model.layout.choose_tile`.
    dtype : {"float32", "float16"}
    compressor : {None, "none", "zstd"}
        As in :func:`~btfdist.io.stores.write_btf`.
    backend : {"auto", "numpy", "cupy"}
        Where chunks are made ("auto": CuPy when a GPU is there). The two draw different random numbers.
    threads : int, optional
        Concurrent chunk writers; default one per core, at most 16.
    overwrite : bool
        Replace an existing store that btfdist wrote (see :mod:`btfdist.io.output`).

    Returns
    -------
    pathlib.Path
    """
    from ..io.chunks import ChunkStore, default_read_threads
    from ..model.layout import choose_tile

    ny, nx = (size, size) if np.isscalar(size) else tuple(size)
    if min(ny, nx, directions, rank) < 1:
        raise ValueError("size, directions and rank must be positive")
    if not (np.isfinite(noise) and noise >= 0):
        raise ValueError(f"noise must be a finite number >= 0, got {noise!r}")
    out_dtype = np.dtype(dtype)
    if out_dtype not in (np.float16, np.float32):
        raise ValueError(f"dtype must be float16 or float32, got {dtype}")
    xp = _backend(backend)
    theta, phi = spiral_directions(directions)
    shape = (directions, directions, len(channels), ny, nx)
    m, n = directions * directions * len(channels), ny * nx
    tile = choose_tile(shape, out_dtype.itemsize) if tile is None else check_tile(tile, ny, nx)
    chunks = tuple((c,) for c in shape[:3]) + tuple(tuple(min(t, s - a) for a in range(0, s, t))
                                                   for t, s in zip(tile, (ny, nx)))
    lazy = da.zeros(shape, chunks=chunks, dtype=out_dtype)   # metadata only: chunks are written below
    source = (f"btfdist write_lowrank: rank={rank} decay={decay:g} noise={noise:g} seed={seed} "
              f"backend={xp.__name__}")
    ds = make_dataset(lazy, theta, phi, theta, phi, channels, sampling=f"spiral-{directions}",
                      color_space="linear sRGB", units="relative radiance", source=source,
                      attrs={"lowrank_rank": int(rank), "lowrank_decay": float(decay), "lowrank_noise": float(noise),
                             "lowrank_seed": int(seed)})
    def fill(tmp):
        """Write every chunk file of the (metadata-only) store at ``tmp``, many at once."""
        store = ChunkStore.open(tmp)
        mean, a = _factors(m, rank, seed, xp)
        a_s = a * (100.0 * xp.arange(1, rank + 1, dtype=xp.float64) ** -float(decay))[None, :]
        codec = None
        if store.codec == "zstd":
            import numcodecs

            codec = numcodecs.Zstd(level=0)

        def write(coords):
            chunk = _chunk(coords, shape, tile, mean, a_s, noise, seed, out_dtype, xp, n)
            host = chunk if xp is np else chunk.get()
            payload = memoryview(np.ascontiguousarray(host)).cast("B") if codec is None else codec.encode(host)
            target = store.chunk_path((0, 0, 0, *coords))
            os.makedirs(os.path.dirname(target), exist_ok=True)
            with open(target, "wb") as f:
                f.write(payload)

        grid = [(cy, cx) for cy in range(len(chunks[3])) for cx in range(len(chunks[4]))]
        with ThreadPoolExecutor(threads or default_read_threads()) as pool:  # exits once no thread writes
            list(pool.map(write, grid))

    encoding = {"btf": {"chunks": (*shape[:3], *tile), "compressors": _compressors(compressor)}}
    return write_store(ds, Path(path), overwrite=overwrite, encoding=encoding, before_commit=fill,
                       metadata_only=True)


def _backend(name: str):
    if name not in ("auto", "numpy", "cupy"):
        raise ValueError(f"backend must be 'auto', 'numpy' or 'cupy', got {name!r}")
    if name == "numpy":
        return np
    try:
        import cupy

        if cupy.cuda.runtime.getDeviceCount() > 0:
            return cupy
    except Exception:  # no cupy or no device
        if name == "cupy":
            raise
    if name == "cupy":
        raise RuntimeError("backend='cupy' needs CuPy and a CUDA GPU")
    return np
