"""Real processes for tests: a `dask scheduler` and `dask worker` cluster started as users start one, the CLI
run as a subprocess, and the checks of its one-line errors (shared by the test modules, which never import
each other)."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).with_name("btfdist")
DASK = Path(sys.executable).with_name("dask")


def run_cli(*args, cwd=None, env=None, timeout=180, **kwargs):
    return subprocess.run([str(BIN), *map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=cwd,
                          env=env, **kwargs)


def synth(path, size=8):
    r = run_cli("synth", path, "--size", size)
    assert r.returncode == 0, r.stderr
    return Path(path)


def error_lines(stderr: str) -> list[str]:
    """Lines a user would read as an error report (anything but progress bars and the dashboard link)."""
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    return [line for line in lines if not line.startswith(("pass 1 [", "pass 2 [", "evaluate [", "dashboard: "))]


def assert_one_error_line(stderr: str, pattern: str) -> str:
    lines = error_lines(stderr)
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
