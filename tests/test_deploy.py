"""deploy/ for real, without a batch system: job scripts generated through dask-jobqueue from the files in
configs/, checked for their GPU directives, then submitted to stand-in sbatch/qsub and scancel/qdel executables
(tests/standin/, first on PATH) that start each script as a local process and cancel it, so that the script's
own worker command joins the scheduler and a small compress finishes.

There is no GPU here: the stand-in swaps the job's `python -m btfdist.runtime.cuda_worker` (dask cuda worker, one
worker per GPU) for `python -m distributed.cli.dask_worker --nworkers <GPUs>` and drops --device-memory-limit
(tests/standin/sbatch says so); everything else in the script runs as written."""

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import xarray as xr
import yaml

from btfdist.runtime.jobqueue import jobqueue_script
from btfdist.runtime.cuda_worker import known_arguments
from _helpers import env_with, synth

ROOT = Path(__file__).resolve().parents[1]
STANDIN = Path(__file__).parent / "standin"


@pytest.mark.parametrize("name, directives", [
    ("slurm-gpu.yaml", [r"^#SBATCH --gres=gpu:4$", r"^#SBATCH --cpus-per-task=32$", r"^#SBATCH --mem=240G$",
                        r"^#SBATCH -p gpu$", r"^#SBATCH -t 04:00:00$"]),
    ("pbs-gpu.yaml", [r"^#PBS -l select=1:ncpus=32:mem=240gb:ngpus=4$", r"^#PBS -q gpu$",
                      r"^#PBS -l walltime=04:00:00$"]),
])
def test_job_scripts_ask_for_gpus_and_start_one_cuda_worker(name, directives):
    script = jobqueue_script(ROOT / "configs" / name)
    for pattern in directives:
        assert re.search(pattern, script, re.M), (pattern, script)
    assert "source ~/btfdist-env/bin/activate" in script.splitlines()     # the environment, before the worker
    worker = [line for line in script.splitlines() if "-m btfdist.runtime.cuda_worker" in line]
    assert len(worker) == 1, script                                       # one dask cuda worker per job
    # 4 workers (one per GPU) of 2 threads, 60 GiB host memory and 70 GiB device memory each; click keeps the
    # last --nthreads / --memory-limit, which are these.
    assert worker[0].startswith("python -m btfdist.runtime.cuda_worker tcp://")
    assert worker[0].endswith("--nthreads 2 --memory-limit 60.00GiB --device-memory-limit 70.00GiB")
    assert str(Path("~/btfdist-logs").expanduser()) in script           # batch systems do not expand ~


def test_cuda_worker_drops_what_dask_cuda_does_not_take():
    args, dropped = known_arguments(["tcp://s:1", "--name", "w", "--death-timeout", "60", "--nthreads", "2"],
                                    {"--name", "--nthreads"})
    assert args == ["tcp://s:1", "--name", "w", "--nthreads", "2"] and dropped == ["--death-timeout"]


def _trial_config(tmp_path, name, jobs_dir, gpus=2) -> Path:
    """configs/NAME with what this machine needs: 1 job of 2 "GPUs" and 2 cores, small memory, this
    checkout on the workers' PYTHONPATH (the environment lines), this Python, logs in the test folder."""
    config = yaml.safe_load((ROOT / "configs" / name).read_text())
    cluster = config["btfdist"]["cluster"]
    cluster.update(host="127.0.0.1", timeout=30)
    cluster["jobqueue"].update(jobs=1, **{"gpus-per-job": gpus, "cores-per-job": 2, "memory-per-worker": "1GiB",
                                          "environment": [f"export PYTHONPATH={ROOT}:${{PYTHONPATH:-}}", "echo environment ready"],
                                          "python": sys.executable, "log-directory": str(jobs_dir / "logs"),
                                          "wait": 120})
    path = tmp_path / name
    path.write_text(yaml.safe_dump(config))
    return path


def _gone(pid: int) -> bool:
    try:
        os.killpg(pid, 0)
        return False
    except ProcessLookupError:
        return True


@pytest.mark.timeout(400)
@pytest.mark.parametrize("name, directive", [("slurm-gpu.yaml", "#SBATCH --gres=gpu:2"),
                                             ("pbs-gpu.yaml", "#PBS -l select=1:ncpus=2:mem=2gb:ngpus=2")])
def test_jobqueue_config_runs_through_stand_in_batch_commands(tmp_path, name, directive):
    jobs, logs = tmp_path / "jobs", tmp_path / "tmp"
    logs.mkdir()
    config = _trial_config(tmp_path, name, jobs)
    raw = synth(tmp_path / "raw.zarr")
    env = env_with(logs, PATH=f"{STANDIN}{os.pathsep}{os.environ['PATH']}", STANDIN_DIR=str(jobs),
                   PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, str(ROOT / "jobs" / "compress.py"), str(config), str(raw),
                        str(tmp_path / "out.zarr"), "-k", "3", "--json"], capture_output=True, text=True, env=env,
                       timeout=360)
    assert r.returncode == 0, r.stderr + "".join(p.read_text() for p in jobs.glob("job-*.log"))
    assert xr.open_zarr(tmp_path / "out.zarr", consolidated=False)["S"].size == 3
    submitted = (jobs / "job-0.submitted.sh").read_text()
    assert directive in submitted.splitlines() and "-m btfdist.runtime.cuda_worker" in submitted
    log = (jobs / "job-0.log").read_text()
    assert "environment ready" in log and log.count("Registered to") == 2, log   # 2 workers ("GPUs") joined
    # The client closed the cluster: dask-jobqueue cancelled the job, and its processes ended.
    events = (jobs / "jobs.txt").read_text().splitlines()
    pid = int(events[0].split()[0])
    assert len([e for e in events if " submitted " in e]) == 1
    assert any(e.startswith(f"{pid} cancelled") for e in events), events
    deadline = time.monotonic() + 60
    while not _gone(pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _gone(pid), "the cancelled job's processes still run"


@pytest.mark.gpu
@pytest.mark.timeout(400)
def test_the_generated_gpu_job_runs_dask_cuda_worker(tmp_path):
    """On a GPU machine the stand-in runs the script as written (STANDIN_KEEP_GPU): `python -m
    btfdist.runtime.cuda_worker` starts dask cuda worker with the options dask-jobqueue wrote, and the compress runs on
    CuPy."""
    jobs, logs = tmp_path / "jobs", tmp_path / "tmp"
    logs.mkdir()
    config = _trial_config(tmp_path, "slurm-gpu.yaml", jobs, gpus=1)
    raw = synth(tmp_path / "raw.zarr", size=16)
    env = env_with(logs, PATH=f"{STANDIN}{os.pathsep}{os.environ['PATH']}", STANDIN_DIR=str(jobs),
                   STANDIN_KEEP_GPU="1", PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, str(ROOT / "jobs" / "compress.py"), str(config), str(raw),
                        str(tmp_path / "out.zarr"), "-k", "4", "--json"], capture_output=True, text=True, env=env,
                       timeout=360)
    assert r.returncode == 0, r.stderr + "".join(p.read_text() for p in jobs.glob("job-*.log"))
    assert '"backend": "cupy"' in r.stdout
    assert "-m btfdist.runtime.cuda_worker" in (jobs / "job-0.sh").read_text()      # not swapped
