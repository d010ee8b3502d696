"""Helpers shared by test modules (importable as ``_helpers``: pytest puts ``tests/`` on the path).

Test modules never import each other; what several of them need lives here.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import xarray as xr

#: The real console script of this environment (the one users run).
BIN = Path(sys.executable).with_name("btfdist")
#: The same command with pass 2's projections always in the scratch store beside the output
#: (tests/_btfdist_w_scratch.py).
BIN_W_SCRATCH = [sys.executable, str(Path(__file__).with_name("_btfdist_w_scratch.py"))]
#: The ``dask`` command of this environment (``dask scheduler``, ``dask worker``).
DASK = Path(sys.executable).with_name("dask")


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


def run_cli(*args, timeout: float = 240, w_scratch: bool = False, **kwargs) -> subprocess.CompletedProcess:
    """Run the real ``btfdist`` console script in a subprocess; text output captured.

    For tests where the process is the point: signals, kills, the console entry point itself, workers in
    another working directory, TLS, a lost scheduler, resource limits. Everything else runs :func:`cli`.
    ``w_scratch`` runs :data:`BIN_W_SCRATCH` instead.
    """
    command = BIN_W_SCRATCH if w_scratch else [str(BIN)]
    return subprocess.run([*command, *map(str, args)], capture_output=True, text=True, timeout=timeout, **kwargs)


def cli(*args, env=None):
    """Run ``btfdist ARGS`` in this process through click's CliRunner, on the real error path.

    The group's standalone ``main`` runs as the console script runs it (it reports an error as one line and
    calls ``sys.exit``); CliRunner catches the exit. ``env`` sets environment variables for the run; no
    BTFDIST_* variable from outside the test applies (as :func:`env_with` does for a subprocess). Any other
    exception is a bug the console script would print as a traceback: it fails here.

    Returns
    -------
    click.testing.Result
        ``exit_code``, and ``stdout`` and ``stderr`` apart.
    """
    import traceback

    from click.testing import CliRunner

    from btfdist.cli import main

    env = {**{k: None for k in os.environ if k.startswith("BTFDIST_")}, **(env or {})}
    result = CliRunner().invoke(main, [str(a) for a in args], env=env)
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise AssertionError("btfdist " + " ".join(map(str, args)) + " raised:\n"
                             + "".join(traceback.format_exception(*result.exc_info)) + result.stderr)
    return result


def error_lines(stderr: str) -> list[str]:
    """The ``error: ...`` lines of a command's stderr."""
    return [line for line in stderr.splitlines() if line.startswith("error:")]


def raw_dataset(rng, shape=(3, 4, 3, 8, 6)):
    """A small raw BTF Dataset of uniform noise, directions spread over the hemisphere."""
    from btfdist.model.layout import make_dataset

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
    from btfdist.model.layout import make_dataset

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


def decodable_dataset(rng) -> xr.Dataset:
    """A small compressed BTF in float64 whose directions are spread over the hemisphere (4 views, 5 lights,
    RGB, 6 x 7 texels, k = 3), for decoding and its writers."""
    nv, nl, nc, ny, nx, k = 4, 5, 3, 6, 7, 3
    U = np.linalg.qr(rng.standard_normal((nv * nl * nc, k)))[0].reshape(nv, nl, nc, k)
    V = np.linalg.qr(rng.standard_normal((ny * nx, k)))[0].reshape(ny, nx, k)
    return xr.Dataset(
        {"U": (("view", "light", "channel", "component"), U), "S": (("component",), [3.0, 2.0, 1.0]),
         "V": (("y", "x", "component"), V), "mean": (("view", "light", "channel"), rng.uniform(1, 2, (nv, nl, nc)))},
        coords={"view_theta": ("view", [0.0, 15, 30, 45]), "view_phi": ("view", [0.0, 0, 90, 180]),
                "light_theta": ("light", [0.0, 15, 30, 45, 60]), "light_phi": ("light", [0.0, 90, 0, 270, 180]),
                "channel": ["R", "G", "B"], "y": np.arange(ny), "x": np.arange(nx)})


#: A raw BTF of known spectrum: view, light, channel, y, x, so m = 60 rows and n = 192 texels.
KNOWN_SHAPE = (4, 5, 3, 16, 12)
#: Gaps of 2: every rank's error is well separated from the next.
KNOWN_SPECTRUM = 2.0 ** -np.arange(12) * 10
#: The texel chunks of :func:`tiled_spectrum_store` (4 x 3 = 12 chunks).
CROP_TILE = (4, 4)


def known_spectrum_btf(rng, shape=KNOWN_SHAPE, spectrum=KNOWN_SPECTRUM, dtype=np.float64):
    """A raw BTF whose centred matrix has exactly the singular values ``spectrum``.

    Returns
    -------
    M : numpy.ndarray of shape (m, n)
        The matrix.
    ds : xarray.Dataset
        The raw BTF of ``M``.
    """
    from _reference import matrix_with_spectrum
    from btfdist.model.layout import make_dataset

    nv, nl, nc, ny, nx = shape
    M, mean, U, S, V = matrix_with_spectrum(rng, nv * nl * nc, ny * nx, spectrum, mean=rng.uniform(1, 2, nv * nl * nc),
                                            dtype=dtype)
    ds = make_dataset(M.reshape(shape), np.linspace(0, 60, nv), np.zeros(nv), np.linspace(0, 70, nl),
                      np.linspace(-90, 90, nl), source="test: known spectrum")
    return M, ds


def spectrum_store(folder):
    """The known-spectrum BTF (seed 11) written to ``folder/raw.zarr`` in 4 x 12 texel chunks: (M, path)."""
    from btfdist.io.stores import write_btf

    M, ds = known_spectrum_btf(np.random.default_rng(11))
    return M, write_btf(ds, Path(folder) / "raw.zarr", tile=(4, 12))


def tiled_spectrum_store(folder):
    """Rank-12 data (seed 12) in 4 x 4 texel chunks (4 x 3 = 12 chunks) at ``folder/raw.zarr``: the data as a
    5-d array, and the path."""
    from btfdist.io.stores import write_btf

    M, ds = known_spectrum_btf(np.random.default_rng(12))
    return M.reshape(KNOWN_SHAPE), write_btf(ds, Path(folder) / "raw.zarr", tile=CROP_TILE)


def png_size(path) -> tuple[int, int]:
    """Width and height of a PNG file (which must be one)."""
    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


#: The LocalPCA test material: a Mosaic of MOSAIC_CELLS x MOSAIC_CELLS squares of MOSAIC_PARTS materials on
#: MOSAIC_SIZE x MOSAIC_SIZE texels (cell (i, j) holds part (i + 2 j) % MOSAIC_PARTS).
MOSAIC_SIZE, MOSAIC_CELLS, MOSAIC_PARTS = 16, 4, 3


def mosaic_store(folder) -> Path:
    """Three flat materials of distinct colour and gloss, each with its own albedo texture (so a cluster has
    its own directions of variation, not one BRDF vector), on a Mosaic, written to ``folder/raw.zarr``
    (13 directions on three rings, noise 0.01, chunks of 4 texel rows)."""
    from btfdist.model.directions import ring_set
    from btfdist.synth.materials import Material, Mosaic, write_synthetic

    parts = tuple(Material(f"part{j}", texture, dark=tuple(0.3 * np.array(colour)), bright=colour, roughness=r, f0=f)
                  for j, (colour, texture, r, f) in enumerate([((0.6, 0.1, 0.1), "brick", 0.2, 0.04),
                                                               ((0.1, 0.6, 0.1), "grass", 0.5, 0.1),
                                                               ((0.1, 0.1, 0.6), "gravel", 0.3, 0.6)]))
    assert len(parts) == MOSAIC_PARTS
    path = Path(folder) / "raw.zarr"
    write_synthetic(path, Mosaic("three", parts, cells=MOSAIC_CELLS), MOSAIC_SIZE, ring_set([0, 30, 60], [1, 4, 6]),
                    noise=0.01, tile=(4, MOSAIC_SIZE))
    return path


# ---- real clusters and the command line (shared by the CLI, config, deploy, TLS and fault tests)


def synth(path, size=8):
    """A small synthetic raw store written by the ``btfdist synth`` command (in this process)."""
    r = cli("synth", path, "--size", size)
    assert r.exit_code == 0, r.stderr
    return Path(path)


def report_lines(stderr: str) -> list[str]:
    """Lines a user would read as an error report (anything but progress bars and the dashboard link)."""
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    return [line for line in lines if not line.startswith(("pass 1 [", "pass 2 [", "evaluate [", "dashboard: "))]


def assert_one_error_line(stderr: str, pattern: str) -> str:
    """The one line a failed command printed (it must start with ``error:`` and match ``pattern``); no
    traceback or logging noise."""
    lines = report_lines(stderr)
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    assert re.search(pattern, lines[0]), lines[0]
    for word in ("Traceback", "Compute Failed", "WARNING", "ERROR"):
        assert word not in stderr, stderr
    return lines[0]


class Cluster:
    """A `dask scheduler` and a `dask worker` (2 processes x 1 thread), each its own process group, started in
    ``workdir``."""

    def __init__(self, tmp_path, workdir, env=None, scheduler_args=(), worker=True, worker_args=(), security=None):
        self.file = tmp_path / "scheduler.json"
        self.env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False", **(env or {})}
        self.procs = []
        workdir.mkdir(exist_ok=True)
        self.log = open(tmp_path / "cluster.log", "w")
        self.scheduler = self._start([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", "0",
                                      "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(self.file),
                                      *scheduler_args], workdir)
        deadline = time.time() + 60
        while not self.file.exists() and time.time() < deadline:
            time.sleep(0.2)
        assert self.file.exists(), (tmp_path / "cluster.log").read_text()
        if worker:
            self._start([str(DASK), "worker", "--scheduler-file", str(self.file), "--nworkers", "2", "--nthreads",
                         "1", "--no-dashboard", "--host", "127.0.0.1", *worker_args], workdir)
            from distributed import Client

            with Client(scheduler_file=str(self.file), timeout="30s", security=security) as c:
                c.wait_for_workers(2, timeout=60)

    def _start(self, argv, cwd):
        p = subprocess.Popen(argv, cwd=cwd, env=self.env, stdout=self.log, stderr=self.log, start_new_session=True)
        self.procs.append(p)
        return p

    def address(self) -> str:
        """The scheduler's address, from its scheduler file."""
        return json.loads(self.file.read_text())["address"]

    def kill_scheduler(self):
        os.killpg(self.scheduler.pid, signal.SIGKILL)
        self.scheduler.wait(timeout=30)

    def close(self):
        for p in reversed(self.procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=30)
        self.log.close()


def env_with(logs, **extra):
    """The CLI's environment: log files under ``logs``, no BTFDIST_* from outside the test."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("BTFDIST_")}
    return {**env, "TMPDIR": str(logs), **extra}
