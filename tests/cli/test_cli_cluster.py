"""The command line on real clusters, as users run them: `dask scheduler` and `dask worker` processes started
on 127.0.0.1 in another working directory than the client, a LocalCluster started by the CLI, real stores
written by `btfdist synth`, and failures that must end in one `error:` line (the record in a log file).

The console script runs in a real process where the process is the point (workers in another directory, a
memory limit, a file-size limit, TLS, a lost scheduler, where the workers' records go); option checks and
results run the same command in this process (``cli``), on the session's LocalCluster where they need one."""

import json
import re
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from _helpers import BIN, Cluster, assert_one_error_line, cli, env_with, run_cli, synth
from _reference import orthonormality_error, rounding_factor, tol
from btfdist.model.layout import make_dataset
from btfdist.io.stores import write_btf

LINUX_PROC = pytest.mark.skipif(not Path("/proc/self/cwd").exists(), reason="needs /proc/self/cwd (Linux)")


def _strict_json(text):
    """json.loads that refuses NaN and Infinity (which are not JSON)."""
    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def logged_file(line: str) -> Path:
    match = re.search(r"\(log: (.+\.log)\)$", line)
    assert match, f"the error line names no log file: {line}"
    return Path(match.group(1))


@pytest.fixture
def dirs(tmp_path):
    client, workers, logs = tmp_path / "client", tmp_path / "workers", tmp_path / "tmp"
    for d in (client, workers, logs):
        d.mkdir()
    return client, workers, logs


@pytest.fixture
def cluster(tmp_path, dirs):
    c = Cluster(tmp_path, dirs[1])
    yield c
    c.close()


# ---- wrong results with exit 0 ------------------------------------------------------------------------

def test_relative_paths_with_workers_in_another_directory(cluster, dirs):
    client, workers, logs = dirs
    synth(client / "raw.zarr")
    r = run_cli("compress", "raw.zarr", "out.zarr", "-k", 4, "--scheduler-file", cluster.file, "--json",
                cwd=client, env=env_with(logs))
    assert r.returncode == 0, r.stderr
    summary = _strict_json(r.stdout)
    ds = xr.open_zarr(client / "out.zarr", consolidated=False)
    S = ds["S"].values.astype(np.float64)
    V = ds["V"].values.reshape(-1, 4).astype(np.float64)
    # The V that was written: orthonormal columns (float32 products of 64 x 4, conditioned by S[0] / S[-1]).
    assert orthonormality_error(V) <= tol(np.float32, rounding_factor(64, 4), S[0] / S[-1])
    assert not [p for p in workers.iterdir() if "zarr" in p.name], "nothing may land in the workers' directory"
    # The stored error report is the error of the stored numbers: evaluate recomputes it from them.
    r = run_cli("evaluate", "raw.zarr", "out.zarr", "--scheduler-file", cluster.file, "--json", cwd=client,
                env=env_with(logs))
    assert r.returncode == 0, r.stderr
    report = _strict_json(r.stdout)
    assert report["abrdf_rmse"] == pytest.approx(summary["error_report"]["abrdf_rmse"], rel=1e-3)
    assert report["relative_frobenius_error"] == pytest.approx(
        summary["error_report"]["relative_frobenius_error"], rel=1e-3)


@LINUX_PROC
def test_output_the_workers_write_where_this_process_cannot_read_is_not_committed(cluster, dirs):
    # /proc/self/cwd/out.zarr is one absolute path that every process resolves to its own working directory:
    # the workers write V into theirs, as workers with node-local disks would.
    client, workers, logs = dirs
    raw = synth(client / "raw.zarr")
    r = run_cli("compress", raw, "/proc/self/cwd/out.zarr", "-k", 4, "--scheduler-file", cluster.file,
                cwd=client, env=env_with(logs))
    assert r.returncode == 1, r.stdout + r.stderr
    line = assert_one_error_line(r.stderr, r"V as read back from .* does not match pass 2: component 0 has "
                                           r"squared norm .*expected 1.*nothing was committed")
    assert "file system that every worker" in line
    assert not (client / "out.zarr").exists()


@pytest.mark.parametrize("how", ["flag", "file", "environment"])
def test_zero_iterations_are_refused(tmp_path, dirs, how):
    client, _, logs = dirs
    raw = synth(client / "raw.zarr")
    args, env = ["compress", raw, client / "out.zarr", "-k", 2], {}
    if how == "flag":
        args += ["--iters", 0]
    elif how == "file":
        (tmp_path / "c.yaml").write_text("compress:\n  iters: 0\n")
        args += ["--config", tmp_path / "c.yaml"]
    else:
        env["BTFDIST_COMPRESS__ITERS"] = "0"
    r = cli(*args, env=env)
    assert r.exit_code != 0
    line = assert_one_error_line(r.stderr, r"iters")
    assert re.search(r"x>=1|at least 1", line), line
    if how != "flag":
        assert "random start" in line, "the message says why 0 is refused"
    assert "dashboard:" not in r.stderr, "refused before any cluster starts"
    assert not (client / "out.zarr").exists()


# ---- hangs and crashes ---------------------------------------------------------------------------------

def test_a_memory_limit_below_one_block_fails_at_once(dirs):
    client, _, logs = dirs
    raw = synth(client / "raw.zarr")
    start = time.monotonic()
    r = run_cli("compress", raw, client / "out.zarr", "-k", 2, "--workers", 1, "--memory-limit", "20MiB",
                env=env_with(logs), timeout=120)
    assert r.returncode == 1
    line = assert_one_error_line(r.stderr, r"a block of 64 texels x 19683 rows .* needs about [\d.]+ MiB .* "
                                           r"needs a memory limit of at least [\d.]+ MiB .* but has 20.00 MiB")
    if "(log: " in line:  # the nanny's restarts of a worker over its limit, if it logged any
        assert logged_file(line).is_file()
    assert time.monotonic() - start < 60
    assert not (client / "out.zarr").exists()


@pytest.mark.parametrize("variable, value, message", [
    ("BTFDIST_CLUSTER__WORKERS", "0", r"cluster.workers must be at least 1, got 0"),
    ("BTFDIST_COMPRESS__SEED", "-1", r"compress.seed must be at least 0, got -1 \(seeds of NumPy"),
    ("BTFDIST_COMPRESS__BLOCK_COLS", "0", r"compress.block_cols must be at least 1, got 0"),
    ("BTFDIST_CLUSTER__TIMEOUT", "-1", r"cluster.timeout must be greater than 0, got -1.0"),
    ("BTFDIST_COMPRESS__OVERWRITE", "perhaps", r"must be a boolean \(true/false, yes/no, 1/0\), got 'perhaps'"),
    ("BTFDIST_CLUSTER__MEMORY_LIMIT", "lots", r"cluster.memory_limit must be a size like 4GiB"),
])
def test_environment_options_are_checked_when_read(dirs, variable, value, message):
    client, _, logs = dirs
    raw = synth(client / "raw.zarr")
    r = cli("compress", raw, client / "out.zarr", "-k", 2, env={variable: value})
    assert r.exit_code == 1
    assert_one_error_line(r.stderr, rf"environment variable {variable}.*{message}")
    assert "dashboard:" not in r.stderr, "checked before any cluster starts"


def test_boolean_environment_values(dirs, scheduler_file):
    client, _, logs = dirs
    raw = synth(client / "raw.zarr")
    out = client / "out.zarr"
    on = ("--scheduler-file", scheduler_file)
    assert cli("compress", raw, out, "-k", 2, *on).exit_code == 0
    r = cli("compress", raw, out, "-k", 3, *on, env={"BTFDIST_COMPRESS__OVERWRITE": "no"})
    assert r.exit_code == 1
    assert_one_error_line(r.stderr, r"already exists; pass overwrite=True")
    for k, value in ((3, "1"), (4, "yes")):
        r = cli("compress", raw, out, "-k", k, *on, env={"BTFDIST_COMPRESS__OVERWRITE": value})
        assert r.exit_code == 0, r.stderr
        assert xr.open_zarr(out, consolidated=False)["S"].size == k


@pytest.fixture
def tls_certificate(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command to make a certificate")
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out",
                    str(cert), "-days", "1", "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1"],
                   check=True, capture_output=True)
    return cert, key


def test_a_tls_scheduler_without_a_security_config_is_one_line(tmp_path, dirs, tls_certificate):
    client, workers, logs = dirs
    cert, key = tls_certificate
    tls = Cluster(tmp_path, workers, worker=False,
                  scheduler_args=["--protocol", "tls", "--tls-ca-file", str(cert), "--tls-cert", str(cert),
                                  "--tls-key", str(key)])
    try:
        raw = synth(client / "raw.zarr")
        r = run_cli("compress", raw, client / "out.zarr", "-k", 2, "--scheduler-file", tls.file,
                    env=env_with(logs))
        assert r.returncode == 1
        assert_one_error_line(r.stderr, r"the scheduler at tls://127.0.0.1:\d+ speaks TLS, but no TLS security "
                                        r"configuration was found: set distributed.comm.tls.ca-file")
        # With the Dask TLS settings the same call connects.
        tls_env = env_with(logs, DASK_DISTRIBUTED__COMM__TLS__CA_FILE=str(cert),
                           DASK_DISTRIBUTED__COMM__TLS__CLIENT__CERT=str(cert),
                           DASK_DISTRIBUTED__COMM__TLS__CLIENT__KEY=str(key))
        probe = ("from btfdist.runtime.client import make_client\n"
                 f"c = make_client(scheduler_file={str(tls.file)!r})\n"
                 "print(c.scheduler.address)\nc.close()\n")
        p = subprocess.run([sys.executable, "-c", probe], env=tls_env, capture_output=True, text=True, timeout=120)
        assert p.returncode == 0 and p.stdout.startswith("tls://127.0.0.1:"), p.stderr
    finally:
        tls.close()


# ---- one line per failure, the record in a log file ----------------------------------------------------

def _damaged(client):
    raw = synth(client / "raw.zarr")
    chunk = sorted(p for p in (raw / "btf" / "c").rglob("*") if p.is_file())[0]
    chunk.write_bytes(chunk.read_bytes()[:20])
    return raw


def test_a_damaged_chunk_is_one_line_and_the_worker_record_goes_to_the_log(dirs):
    client, _, logs = dirs
    raw = _damaged(client)
    r = run_cli("compress", raw, client / "out.zarr", "-k", 2, "--workers", 1, env=env_with(logs))
    assert r.returncode == 1
    line = assert_one_error_line(r.stderr, r"raw.zarr: .*cannot read.*the store is damaged")
    log = logged_file(line)
    assert log.parent == logs and "Compute Failed" in log.read_text() and "StoreReadError" in log.read_text()
    # --verbose keeps the cluster's records on stderr and writes no log file.
    r = run_cli("compress", raw, client / "out.zarr", "-k", 2, "--workers", 1, "--verbose", env=env_with(logs))
    assert r.returncode == 1 and "Compute Failed" in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("error: ") and "(log: " not in r.stderr
    assert sorted(logs.glob("btfdist-*.log")) == [log]


def test_a_full_disk_is_one_line_and_the_worker_record_goes_to_the_log(dirs):
    # A file-size limit makes every write beyond 32 KiB fail (EFBIG) in the CLI and the workers it starts, as
    # a full disk would (ENOSPC): V's chunk (4096 texels x 4 components) is 64 KiB, the metadata is small.
    client, _, logs = dirs
    rng = np.random.default_rng(3)
    data = rng.uniform(0.1, 1.0, (2, 2, 3, 64, 64)).astype(np.float32)
    raw = write_btf(make_dataset(data, [0, 30], [0, 0], [0, 45], [0, 90]), client / "raw.zarr", tile=(64, 64))

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (32 * 2**10, 32 * 2**10))

    r = run_cli("compress", raw, client / "out.zarr", "-k", 4, "--workers", 1, env=env_with(logs),
                preexec_fn=limit)
    assert r.returncode == 1
    line = assert_one_error_line(r.stderr, rf"\[Errno 27\] File too large \(while writing {client / 'out.zarr'}\)")
    assert "Compute Failed" in logged_file(line).read_text()
    assert not (client / "out.zarr").exists()


def test_a_lost_scheduler_is_one_line(cluster, dirs):
    client, _, logs = dirs
    raw = synth(client / "raw.zarr", size=16)
    err = client / "stderr.txt"
    with open(err, "w") as stderr:
        p = subprocess.Popen([str(BIN), "compress", str(raw), str(client / "out.zarr"), "-k", "8", "--iters", "600",
                              "--scheduler-file", str(cluster.file), "--timeout", "3"], stdout=subprocess.DEVNULL,
                             stderr=stderr, env=env_with(logs), text=True)
        try:
            deadline = time.time() + 120
            while "pass 1 [" not in err.read_text() and time.time() < deadline and p.poll() is None:
                time.sleep(0.2)
            assert p.poll() is None, err.read_text()
            cluster.kill_scheduler()
            killed = time.monotonic()
            assert p.wait(timeout=120) == 1
            # The client tries to reconnect for --timeout (3 s), then ends: seconds, not the minutes a pass lasts.
            print(f"ended {time.monotonic() - killed:.1f} s after the scheduler was killed")
            assert time.monotonic() - killed < 3 + 20
        finally:
            if p.poll() is None:
                p.kill()
    line = assert_one_error_line(err.read_text(), r"pass 1: lost the connection to the scheduler at "
                                                  r"tcp://127.0.0.1:\d+ \(it stopped answering: the scheduler was lost")
    if "(log: " in line:  # the client's reconnection attempts, when it logged them before giving up
        assert "distributed" in logged_file(line).read_text()
    assert not (client / "out.zarr").exists()


# ---- what a successful run prints ----------------------------------------------------------------------

def test_summary_line_and_json_are_exact(dirs):
    """The console script in a real process: its summary line, and no log file left by a run that succeeded."""
    client, _, logs = dirs
    raw = synth(client / "raw.zarr")
    r = run_cli("compress", raw, client / "out.zarr", "-k", 4, "--workers", 1, env=env_with(logs))
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"wrote {client / 'out.zarr'}: k=4, 1 block of 64 texels, numpy;"), r.stdout
    assert not list(logs.glob("btfdist-*.log")), "a run that succeeded leaves no log file"


def test_an_exact_reconstruction_reports_null_psnr_in_valid_json(dirs, scheduler_file):
    # Every texel the same: the centred data is exactly zero, so the residual is 0 and the PSNR infinite.
    client, _, logs = dirs
    on = ("--scheduler-file", scheduler_file)
    data = np.broadcast_to(np.linspace(0.5, 1.5, 2 * 3 * 3)[:, None, None].reshape(2, 3, 3, 1, 1),
                           (2, 3, 3, 8, 8)).astype(np.float32)
    raw = write_btf(make_dataset(data, [0, 30], [0, 0], [0, 20, 40], [0, 0, 0]), client / "raw.zarr", tile=(8, 8))
    out = client / "out.zarr"
    r = cli("compress", raw, out, "-k", 1, *on, "--json")
    assert r.exit_code == 0, r.stderr
    assert _strict_json(r.stdout)["error_report"]["psnr_db"] is None
    assert _strict_json((out / "zarr.json").read_text())["attributes"]["error_report"]["psnr_db"] is None
    r = cli("evaluate", raw, out, *on, "--json")
    assert r.exit_code == 0, r.stderr
    assert _strict_json(r.stdout)["psnr_db"] is None
    r = cli("evaluate", raw, out, *on)
    assert r.exit_code == 0, r.stderr
    assert re.search(r"^psnr_db +infinite \(exact\)$", r.stdout, re.M), r.stdout
