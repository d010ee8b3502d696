"""Helpers shared by test modules (importable as ``_helpers``: pytest puts ``tests/`` on the path).

Test modules never import each other; what several of them need lives here.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import xarray as xr

#: The real console script of this environment (the one users run).
BIN = Path(sys.executable).with_name("btfdist")


def tree_hash(path) -> str:
    """SHA-256 over every file's path (relative to the parent of ``path``) and bytes, or of one file.

    Symbolic links count by their target text, so replacing a link by a store changes the hash.
    """
    path = Path(path)
    h = hashlib.sha256()
    if path.is_symlink():
        h.update(b"link:" + os.readlink(path).encode())
        return h.hexdigest()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file() or p.is_symlink())
    for p in files:
        h.update(str(p.relative_to(path.parent)).encode())
        h.update(b"link:" + os.readlink(p).encode() if p.is_symlink() else p.read_bytes())
    return h.hexdigest()


def hidden_siblings(path) -> list[str]:
    """Names of the hidden temporaries ``.NAME.*`` beside ``path`` (btfdist's partial, scratch, old)."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    return sorted(p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}."))


def all_hidden(folder) -> list[str]:
    """Every hidden entry under ``folder`` (recursively), as paths relative to it."""
    folder = Path(folder)
    return sorted(str(p.relative_to(folder)) for p in folder.rglob(".*"))


def run_cli(*args, timeout: float = 240, **kwargs) -> subprocess.CompletedProcess:
    """Run the real ``btfdist`` console script in a subprocess; text output captured."""
    return subprocess.run([str(BIN), *map(str, args)], capture_output=True, text=True, timeout=timeout, **kwargs)


def error_lines(stderr: str) -> list[str]:
    """The ``error: ...`` lines of a command's stderr."""
    return [line for line in stderr.splitlines() if line.startswith("error:")]


def raw_dataset(rng, shape=(3, 4, 3, 8, 6)):
    """A small raw BTF Dataset of uniform noise, directions spread over the hemisphere."""
    from btfdist.btf.layout import make_dataset

    nv, nl = shape[:2]
    data = rng.uniform(0.1, 1.0, shape).astype(np.float32)
    return make_dataset(data, np.linspace(0, 60, nv), np.zeros(nv), np.linspace(0, 75, nl), np.linspace(-90, 90, nl))


#: A small raw BTF: view, light, channel, y, x, so m = 60 rows and n = 480 texels.
LOW_RANK_SHAPE = (4, 5, 3, 24, 20)


def low_rank_btf(rng, shape=LOW_RANK_SHAPE, spectrum=np.logspace(1, -1, 6)):
    """A raw BTF whose matrix is ``mean 1^T + U diag(spectrum) V^T`` exactly (before float32 rounding).

    Returns
    -------
    M : numpy.ndarray of shape (m, n), float32
        The matrix.
    ds : xarray.Dataset
        The raw BTF of ``M``.
    """
    from _reference import matrix_with_spectrum
    from btfdist.btf.layout import make_dataset

    nv, nl, nc, ny, nx = shape
    M, *_ = matrix_with_spectrum(rng, nv * nl * nc, ny * nx, spectrum, mean=rng.uniform(1, 2, nv * nl * nc),
                                 dtype=np.float32)
    ds = make_dataset(M.reshape(shape), np.linspace(0, 60, nv), np.zeros(nv), np.linspace(0, 70, nl),
                      np.linspace(-90, 90, nl), source="test: low rank")
    return M, ds


def compressed_dataset(rng, shape=(3, 4, 3, 8, 6), k: int = 2) -> xr.Dataset:
    """A small compressed BTF (U, S, V, mean and the raw coordinates), as `btfdist compress` lays it out."""
    nv, nl, nc, ny, nx = shape
    raw = raw_dataset(rng, shape)
    U = np.linalg.qr(rng.standard_normal((nv * nl * nc, k)))[0].reshape(nv, nl, nc, k)
    V = np.linalg.qr(rng.standard_normal((ny * nx, k)))[0].reshape(ny, nx, k)
    return xr.Dataset(
        {"U": (("view", "light", "channel", "component"), U.astype(np.float32)),
         "S": (("component",), np.linspace(2.0, 1.0, k, dtype=np.float32)),
         "V": (("y", "x", "component"), V.astype(np.float32)),
         "mean": (("view", "light", "channel"), rng.uniform(0.2, 0.8, (nv, nl, nc)).astype(np.float32))},
        coords={**{name: raw[name] for name in ("view_theta", "view_phi", "light_theta", "light_phi", "channel",
                                                  "y", "x")}, "component": np.arange(k)},
        attrs={"title": "btfdist compressed BTF", "row_order": "view,light,channel", "column_order": "y,x"},
    )
