"""The compress / evaluate / demo commands, on real clusters: a LocalCluster, and a `dask scheduler` and
`dask worker` started as separate processes on 127.0.0.1."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import xarray as xr
from click.testing import CliRunner

from btfdist.io.stores import write_btf
from btfdist.cli import main
from _helpers import LOW_RANK_SHAPE, low_rank_btf, run_cli, tree_hash

DASK = Path(sys.executable).with_name("dask")


@pytest.fixture
def raw(tmp_path, rng):
    _, ds = low_rank_btf(rng)
    return write_btf(ds, tmp_path / "raw.zarr", tile=(4, 20))


@pytest.fixture
def scheduler(tmp_path):
    """A real scheduler and worker, each its own process, on 127.0.0.1."""
    sched_file = tmp_path / "scheduler.json"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    procs = [subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sched_file)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.time() + 60
        while not sched_file.exists() and time.time() < deadline:
            time.sleep(0.2)
        procs.append(subprocess.Popen([str(DASK), "worker", "--scheduler-file", str(sched_file), "--nworkers", "2",
                                       "--nthreads", "1", "--no-dashboard", "--host", "127.0.0.1"], env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(scheduler_file=str(sched_file), timeout="30s") as c:
            c.wait_for_workers(2, timeout=60)
        yield sched_file
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def test_compress_on_a_running_scheduler_and_evaluate(raw, tmp_path, scheduler):
    out = tmp_path / "c.zarr"
    r = run_cli("compress", raw, out, "-k", 5, "--scheduler-file", scheduler, "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    nv, nl, nc, ny, nx = LOW_RANK_SHAPE
    # two passes over the float32 store
    assert summary["parameters"]["k"] == 5 and summary["bytes_read"] == 2 * nv * nl * nc * ny * nx * 4
    ds = xr.open_zarr(out, consolidated=False)
    assert ds["S"].shape == (5,) and ds["V"].shape == (24, 20, 5)
    r = run_cli("evaluate", raw, out, "--scheduler-file", scheduler, "--json")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["abrdf_rmse"] == pytest.approx(summary["error_report"]["abrdf_rmse"], rel=0.01, abs=1e-7)


def test_compress_on_a_local_cluster_prints_a_summary(raw, tmp_path):
    r = run_cli("compress", raw, tmp_path / "c.zarr", "-k", 3, "--workers", 2)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"wrote {tmp_path / 'c.zarr'}: k=3")
    assert "dashboard: http" in r.stderr
    assert "pass 1 [" in r.stderr and "pass 2 [" in r.stderr


@pytest.mark.parametrize("args, message", [
    (["-k", "0"], "Invalid value for '-k'"),
    (["-k", "61"], r"k=61 is larger than min\(m, n\)"),
    (["-k", "2", "--scheduler", "tcp://127.0.0.1:9", "--timeout", "2"], "no Dask scheduler answered at tcp://127.0.0.1:9"),
    (["-k", "2", "--config", "missing.yaml"], "config file missing.yaml does not exist"),
])
def test_bad_options_are_one_line_errors(raw, tmp_path, args, message):
    before = tree_hash(raw)
    start = time.time()
    r = CliRunner().invoke(main, ["compress", str(raw), str(tmp_path / "out.zarr"), *args])
    assert r.exit_code != 0
    lines = r.stderr.strip().splitlines() if hasattr(r, "stderr") else r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    import re
    assert re.search(message, lines[0]), lines[0]
    assert not (tmp_path / "out.zarr").exists()
    assert tree_hash(raw) == before
    assert time.time() - start < 60


def test_missing_input_and_existing_output(raw, tmp_path):
    r = run_cli("compress", tmp_path / "nope.zarr", tmp_path / "o.zarr", "-k", 2)
    assert r.returncode != 0 and r.stderr.strip() == f"error: {tmp_path / 'nope.zarr'} does not exist"
    (tmp_path / "o.zarr").mkdir()
    r = run_cli("compress", raw, tmp_path / "o.zarr", "-k", 2)
    assert r.returncode != 0
    assert r.stderr.strip().splitlines()[-1] == f"error: {tmp_path / 'o.zarr'} already exists; pass overwrite=True (CLI: --overwrite) to replace it"


def test_config_file_sets_options(raw, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("btfdist:\n  compress:\n    k: 4\n    iters: 3\n  cluster:\n    workers: 1\n")
    r = run_cli("compress", raw, tmp_path / "c.zarr", "--config", cfg, "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["parameters"]["k"] == 4
    assert json.loads(r.stdout)["parameters"]["iters"] == 3
    cfg.write_text("btfdist:\n  compress:\n    kk: 4\n")
    r = run_cli("compress", raw, tmp_path / "d.zarr", "--config", cfg)
    assert r.returncode != 0 and "unknown key compress.kk" in r.stderr


def test_demo_runs_end_to_end(tmp_path):
    r = run_cli("demo", "--dir", tmp_path / "demo", "--size", 8, "-k", 4, "--workers", 1, timeout=300)
    assert r.returncode == 0, r.stderr
    for word in ("ABRDF RMSE", "compression ratio", "compressed store", "render"):
        assert word in r.stdout
    assert (tmp_path / "demo" / "compressed.zarr" / "zarr.json").is_file()
    assert (tmp_path / "demo" / "render.png").read_bytes().startswith(b"\x89PNG")
