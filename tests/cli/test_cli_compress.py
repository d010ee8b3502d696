"""The compress / evaluate / demo commands on real clusters: a LocalCluster the command starts (the console
script in a real process) and a running scheduler reached by its scheduler file; bad options as one-line
errors."""

import json
import re
import time

import pytest
import xarray as xr

from btfdist.io.stores import write_btf
from _helpers import LOW_RANK_SHAPE, cli, low_rank_btf, run_cli, tree_hash


@pytest.fixture
def raw(tmp_path, rng):
    _, ds = low_rank_btf(rng)
    return write_btf(ds, tmp_path / "raw.zarr", tile=(4, 20))


def test_compress_on_a_running_scheduler_and_evaluate(raw, tmp_path, scheduler_file):
    # The session's LocalCluster, by its scheduler file (tests/cli/test_cli_cluster.py runs the same against
    # `dask scheduler` and `dask worker` processes in another directory).
    out = tmp_path / "c.zarr"
    r = cli("compress", raw, out, "-k", 5, "--scheduler-file", scheduler_file, "--json")
    assert r.exit_code == 0, r.stderr
    summary = json.loads(r.stdout)
    nv, nl, nc, ny, nx = LOW_RANK_SHAPE
    # two passes over the float32 store, one read of it when the blocks stay in the workers' memory
    reads = 1 if summary["parameters"]["one_read"]["kept"] else 2
    assert summary["parameters"]["k"] == 5 and summary["bytes_read"] == reads * nv * nl * nc * ny * nx * 4
    ds = xr.open_zarr(out, consolidated=False)
    assert ds["S"].shape == (5,) and ds["V"].shape == (24, 20, 5)
    r = cli("evaluate", raw, out, "--scheduler-file", scheduler_file, "--json")
    assert r.exit_code == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["abrdf_rmse"] == pytest.approx(summary["error_report"]["abrdf_rmse"], rel=0.01, abs=1e-7)


def test_compress_on_a_local_cluster_prints_a_summary(raw, tmp_path):
    """The console script in a real process, starting its own LocalCluster."""
    r = run_cli("compress", raw, tmp_path / "c.zarr", "-k", 3, "--workers", 2, "--dashboard", "on")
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
    r = cli("compress", raw, tmp_path / "out.zarr", *args)
    assert r.exit_code != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert re.search(message, lines[0]), lines[0]
    assert not (tmp_path / "out.zarr").exists()
    assert tree_hash(raw) == before
    assert time.time() - start < 60


def test_missing_input_and_existing_output(raw, tmp_path):
    r = cli("compress", tmp_path / "nope.zarr", tmp_path / "o.zarr", "-k", 2)
    assert r.exit_code != 0 and r.stderr.strip() == f"error: {tmp_path / 'nope.zarr'} does not exist"
    (tmp_path / "o.zarr").mkdir()
    r = cli("compress", raw, tmp_path / "o.zarr", "-k", 2)
    assert r.exit_code != 0
    assert r.stderr.strip().splitlines()[-1] == f"error: {tmp_path / 'o.zarr'} already exists; pass overwrite=True (CLI: --overwrite) to replace it"


def test_config_file_sets_options(raw, tmp_path, scheduler_file):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"btfdist:\n  compress:\n    k: 4\n    iters: 3\n  cluster:\n    scheduler-file: {scheduler_file}\n")
    r = cli("compress", raw, tmp_path / "c.zarr", "--config", cfg, "--json")
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["parameters"]["k"] == 4
    assert json.loads(r.stdout)["parameters"]["iters"] == 3
    cfg.write_text("btfdist:\n  compress:\n    kk: 4\n")
    r = cli("compress", raw, tmp_path / "d.zarr", "--config", cfg)
    assert r.exit_code != 0 and "unknown key compress.kk" in r.stderr


def test_demo_runs_end_to_end(tmp_path):
    """The demo command in a real process."""
    r = run_cli("demo", "--dir", tmp_path / "demo", "--size", 8, "-k", 4, "--workers", 1, timeout=300)
    assert r.returncode == 0, r.stderr
    for word in ("ABRDF RMSE", "compression ratio", "compressed store", "render"):
        assert word in r.stdout
    assert (tmp_path / "demo" / "compressed.zarr" / "zarr.json").is_file()
    assert (tmp_path / "demo" / "render.png").read_bytes().startswith(b"\x89PNG")
