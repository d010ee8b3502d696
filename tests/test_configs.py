"""Every file in configs/ is exercised: each one loads and validates, and a compression runs with it through
jobs/compress.py (the same code as `btfdist compress --config`) on the kind of cluster it names: a LocalCluster
(the script in a real process), a running scheduler by address or by scheduler file (the session's
LocalCluster; the script in this process), a GPU machine (marked gpu), batch-system jobs (tests/test_deploy.py
runs those through stand-in sbatch/qsub), TLS (tests/runtime/test_tls.py)."""

import json
import os
import runpy
import subprocess
import sys
from pathlib import Path

import pytest
import xarray as xr

from btfdist.runtime.jobqueue import jobqueue_options
from btfdist.errors import ConfigError
from btfdist.config import load_file
from _helpers import env_with, synth

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
JOB = ROOT / "jobs" / "compress.py"
# Which test runs each file (a new file without one fails test_every_config_file_is_exercised).
EXERCISED_BY = {
    "laptop.yaml": "test_laptop_config_runs_from_its_own_job_section",
    "scheduler-address.yaml": "test_running_scheduler_configs",
    "cluster.yaml": "test_running_scheduler_configs",
    "gpu.yaml": "test_gpu_config",
    "slurm-gpu.yaml": "test_deploy.py::test_jobqueue_config_runs_through_stand_in_batch_commands",
    "pbs-gpu.yaml": "test_deploy.py::test_jobqueue_config_runs_through_stand_in_batch_commands",
    "tls.yaml": "runtime/test_tls.py::test_compress_over_tls_with_real_processes",
}


def run_job(config, *args, cwd, env, timeout=300):
    """jobs/compress.py CONFIG ARGS in a real process."""
    return subprocess.run([sys.executable, str(JOB), str(config), *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env={**env, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}, timeout=timeout)


def run_job_here(config, *args, cwd, env, monkeypatch, capsys):
    """jobs/compress.py CONFIG ARGS run as a script in this process (runpy), in ``cwd``, with the environment
    variables ``env`` and no other BTFDIST_* one: (exit status, stdout, stderr)."""
    for name in [k for k in os.environ if k.startswith("BTFDIST_")]:
        monkeypatch.delenv(name)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "argv", [str(JOB), str(config), *map(str, args)])
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        runpy.run_path(str(JOB), run_name="__main__")
    out = capsys.readouterr()
    return stop.value.code, out.out, out.err


# Sweep definitions of `btfdist bench tradeoff` (section `tradeoff`, not option files), and their test.
SWEEPS = {
    "tradeoff.yaml": "bench/test_tradeoff.py::test_the_shipped_sweep_configs_define_every_part",
    "tradeoff-gpu.yaml": "bench/test_tradeoff.py::test_the_shipped_sweep_configs_define_every_part",
}


def test_every_config_file_is_exercised():
    assert sorted(p.name for p in CONFIGS.glob("*.yaml")) == sorted({**EXERCISED_BY, **SWEEPS})
    for test in {**EXERCISED_BY, **SWEEPS}.values():   # and the test named for each one exists
        path, _, name = test.rpartition("::")
        assert f"\ndef {name}(" in (Path(__file__).parent / (path or Path(__file__).name)).read_text(), test


@pytest.mark.parametrize("name", sorted(EXERCISED_BY))
def test_every_config_file_is_valid(name):
    options = load_file(CONFIGS / name)
    assert set(options) <= {"compress", "cluster", "job"}
    assert options["job"]["input"] and options["job"]["output"], "a job config names its input and output"
    if options["cluster"].get("jobqueue"):
        jobqueue_options(options["cluster"]["jobqueue"])


def test_jobqueue_section_is_checked(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown key cluster.jobqueue.gpus; known: system, jobs"):
        jobqueue_options({"system": "slurm", "gpus": 4})
    with pytest.raises(ConfigError, match=r"cluster.jobqueue.system must be one of slurm, pbs, got 'lsf'"):
        jobqueue_options({"system": "lsf"})
    bad = tmp_path / "bad.yaml"
    bad.write_text("cluster:\n  jobqueue: slurm\n")
    with pytest.raises(ConfigError, match=r"cluster.jobqueue must be a mapping or null, got 'slurm'"):
        load_file(bad)


def test_laptop_config_runs_from_its_own_job_section(tmp_path):
    logs = tmp_path / "tmp"
    logs.mkdir()
    synth(tmp_path / "raw.zarr")
    r = run_job(CONFIGS / "laptop.yaml", "-k", 4, cwd=tmp_path, env=env_with(logs))
    assert r.returncode == 0, r.stderr
    assert "wrote compressed.zarr: k=4" in r.stdout       # job.output of the file; -k overrides its k
    assert xr.open_zarr(tmp_path / "compressed.zarr", consolidated=False)["S"].size == 4


def test_a_config_without_paths_is_a_usage_error(tmp_path, monkeypatch, capsys):
    config = tmp_path / "c.yaml"
    config.write_text("compress:\n  k: 4\n")
    code, _, stderr = run_job_here(config, cwd=tmp_path, env={}, monkeypatch=monkeypatch, capsys=capsys)
    assert code == 2
    assert stderr.strip().splitlines() == [
        "error: missing RAW and OUT: give RAW and OUT on the command line or job.input / job.output in the "
        "--config file (see 'jobs/compress.py compress --help')"]


def test_running_scheduler_configs(tmp_path, scheduler_file, monkeypatch, capsys):
    raw = synth(tmp_path / "raw.zarr")
    address = json.loads(scheduler_file.read_text())["address"]
    # The files name a lab's scheduler; the environment points them at this one (it overrides the file).
    for name, variable, value in (("scheduler-address.yaml", "BTFDIST_CLUSTER__SCHEDULER", address),
                                  ("cluster.yaml", "BTFDIST_CLUSTER__SCHEDULER_FILE", str(scheduler_file))):
        out = tmp_path / f"{name}.zarr"
        code, stdout, stderr = run_job_here(CONFIGS / name, raw, out, "-k", 3, "--json", cwd=tmp_path,
                                            env={variable: value}, monkeypatch=monkeypatch, capsys=capsys)
        assert code == 0, (name, stderr)
        assert json.loads(stdout)["parameters"]["k"] == 3
        assert xr.open_zarr(out, consolidated=False)["S"].size == 3


@pytest.mark.gpu
def test_gpu_config(tmp_path):
    logs = tmp_path / "tmp"
    logs.mkdir()
    synth(tmp_path / "raw.zarr", size=16)
    r = run_job(CONFIGS / "gpu.yaml", "-k", 8, "--json", cwd=tmp_path, env=env_with(logs))
    assert r.returncode == 0, r.stderr
    assert '"backend": "cupy"' in r.stdout
