"""Helpers shared by test modules (importable as ``_helpers``: pytest puts ``tests/`` on the path).

Test modules never import each other; what several of them need lives here.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import xarray as xr

#: The real console script of this environment (the one users run).
BIN = Path(sys.executable).with_name("btfdist")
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


def run_cli(*args, timeout: float = 240, **kwargs) -> subprocess.CompletedProcess:
    """Run the real ``btfdist`` console script in a subprocess; text output captured."""
    return subprocess.run([str(BIN), *map(str, args)], capture_output=True, text=True, timeout=timeout, **kwargs)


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


# ---- real clusters and the command line (shared by the CLI, config, deploy, TLS and fault tests)


def synth(path, size=8):
    """A small synthetic raw store written by the real ``btfdist synth`` command."""
    r = run_cli("synth", path, "--size", size)
    assert r.returncode == 0, r.stderr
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
