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


@pytest.mark.parametrize("name, missing", [("slurm-gpu.yaml", "sbatch"), ("pbs-gpu.yaml", "qsub")])
def test_a_batch_config_without_its_batch_commands_fails_at_once(tmp_path, name, missing):
    # Issue 19 item 16: it waited cluster.jobqueue.wait (1800 s), then ended in a traceback.
    from _helpers import BIN, assert_one_error_line, run_cli, tree_hash

    logs = tmp_path / "tmp"
    logs.mkdir()
    config = _trial_config(tmp_path, name, tmp_path / "jobs")
    spec = yaml.safe_load(config.read_text())
    spec["btfdist"]["cluster"]["jobqueue"]["wait"] = 1800
    config.write_text(yaml.safe_dump(spec))
    raw = synth(tmp_path / "raw.zarr")
    before = tree_hash(raw)
    path = os.pathsep.join([str(BIN.parent), "/usr/bin", "/bin"])   # no sbatch, qsub (nor the stand-ins)
    assert all(not (Path(d) / missing).exists() for d in path.split(os.pathsep))
    start = time.monotonic()
    r = run_cli("compress", raw, tmp_path / "out.zarr", "-k", 2, "--config", config, env=env_with(logs, PATH=path),
                timeout=120)
    assert r.returncode == 1, r.stderr
    assert_one_error_line(r.stderr, rf"cluster.jobqueue.system is {name.split('-')[0]}, but {missing} is not on PATH")
    assert time.monotonic() - start < 60
    assert tree_hash(raw) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([config.name, "raw.zarr", "tmp"])
    assert not (tmp_path / "jobs").exists()   # nothing submitted


def _deploy_env(tmp_path, worker_command="dask worker"):
    """deploy/start-cluster.sh's environment here: the stand-in ssh first on PATH, this Python's environment as
    the job environment, small workers, the scheduler file and the logs in ``tmp_path``."""
    activate = tmp_path / "activate"
    activate.write_text(f"export PATH={Path(sys.executable).parent}:$PATH\n")
    return env_with(tmp_path, PATH=f"{STANDIN}{os.pathsep}{os.environ['PATH']}", STANDIN_DIR=str(tmp_path),
                    BTFDIST_ENV=str(activate), SCHEDULER_FILE=str(tmp_path / "scheduler.json"),
                    WORKER_COMMAND=worker_command, MEMORY_LIMIT="1GiB", START_TIMEOUT="120")


def _pids(tmp_path):
    return [int(p.read_text()) for p in sorted(tmp_path.glob("scheduler*.pid*"))]


def _alive(pid):
    import psutil

    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _started_for(tmp_path):
    """Processes whose command line names ``tmp_path`` (the scheduler and workers started for it)."""
    import psutil

    found = []
    for p in psutil.process_iter(["cmdline", "status"]):
        if p.info["status"] != psutil.STATUS_ZOMBIE and str(tmp_path) in " ".join(p.info["cmdline"] or []):
            found.append(p.pid)
    return found


def _wait_gone(pids, seconds=30):
    deadline = time.monotonic() + seconds
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.2)
    return [p for p in pids if _alive(p)]


def test_start_cluster_returns_once_the_workers_joined_and_stop_cluster_stops_them(tmp_path):
    # Issue 19 item 15: it blocked in its final `wait` (on the scheduler it had started).
    from distributed import Client

    env = _deploy_env(tmp_path)
    start = subprocess.Popen([str(ROOT / "deploy" / "start-cluster.sh"), "node-a", "node-b"], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = start.communicate(timeout=150)
    except subprocess.TimeoutExpired:
        os.killpg(start.pid, 9)
        out, err = start.communicate()
        stop = subprocess.run([str(ROOT / "deploy" / "stop-cluster.sh"), "node-a", "node-b"], env=env)
        pytest.fail(f"start-cluster.sh did not return within 150 s:\n{out}\n{err}")
    pids = _pids(tmp_path)
    try:
        assert start.returncode == 0, err
        assert re.search(r"^scheduler: tcp://\S+ \(2 workers\)$", out, re.M), out
        assert f"SCHEDULER_FILE={tmp_path / 'scheduler.json'} {ROOT / 'deploy' / 'stop-cluster.sh'} node-a node-b" in out
        assert len(pids) == 3 and all(_alive(p) for p in pids), pids   # scheduler and a worker per node run on
        with Client(scheduler_file=str(tmp_path / "scheduler.json"), timeout="30s") as client:
            assert len(client.scheduler_info()["workers"]) == 2
            assert client.submit(sum, [1, 2]).result(timeout=30) == 3
    finally:
        stop = subprocess.run([str(ROOT / "deploy" / "stop-cluster.sh"), "node-a", "node-b"], env=env,
                              capture_output=True, text=True, timeout=60)
    assert stop.returncode == 0, stop.stderr
    assert not _wait_gone(pids), "stop-cluster.sh left processes running"
    assert not (tmp_path / "scheduler.json").exists()


@pytest.mark.parametrize("how, code, line", [("SIGINT to the group", 130, "error: interrupted;"),   # Ctrl-C
                                             ("SIGTERM", 143, "error: interrupted (SIGTERM);")])
def test_start_cluster_interrupted_stops_everything_it_started(tmp_path, how, code, line):
    # Ctrl-C killed the scheduler and left the worker running. A worker that never joins keeps it waiting.
    import signal

    env = _deploy_env(tmp_path, worker_command="bash -c 'sleep 600' never-joins")
    start = subprocess.Popen([str(ROOT / "deploy" / "start-cluster.sh"), "node-a"], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 120
    while len(_pids(tmp_path)) < 2 and time.monotonic() < deadline and start.poll() is None:
        time.sleep(0.1)
    pids = _pids(tmp_path)
    assert len(pids) == 2 and all(_alive(p) for p in pids), start.communicate(timeout=5)
    time.sleep(1)   # waiting for the worker to join
    if how.startswith("SIGINT"):
        os.killpg(start.pid, signal.SIGINT)
    else:
        start.send_signal(signal.SIGTERM)
    out, err = start.communicate(timeout=60)
    assert start.returncode == code, err
    assert err.strip().splitlines() == [f"{line} stopped the scheduler and the workers"], err
    assert not _wait_gone(pids), "processes outlived the interrupted start"
    assert not (tmp_path / "scheduler.json").exists()


def test_start_cluster_gives_up_after_its_timeout_and_stops_everything(tmp_path):
    env = {**_deploy_env(tmp_path, worker_command="bash -c 'sleep 600' never-joins"), "START_TIMEOUT": "5"}
    r = subprocess.run([str(ROOT / "deploy" / "start-cluster.sh"), "node-a"], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 1, r.stderr
    assert r.stderr.strip().splitlines() == [
        f"error: not every node's worker joined within 5 s (see {tmp_path}/scheduler-worker-*.log); stopped the "
        "scheduler and the workers"], r.stderr
    time.sleep(1)
    assert _started_for(tmp_path) == [], "processes outlived the start that gave up"
