"""Checkpoints and --resume on real processes: a compress whose client (the CLI, SIGKILLed) or scheduler (a
`dask scheduler` process, SIGKILLed) dies in pass 1 is resumed, and the tasks that ran are counted: no block
that was saved is computed again, and the result is the undisturbed run's, bit for bit."""

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from dask.utils import key_split
from distributed import Client, get_task_stream

import btfdist
from btfdist.io.stores import write_btf
from btfdist.runtime.checkpoint import Checkpoint, check_before_start, checkpoint_path, source_fingerprint
from btfdist.errors import CheckpointError
from btfdist.linalg.eigenspace import Eigenspace
from _helpers import BIN, Cluster, assert_one_error_line, env_with, low_rank_btf

N_BLOCKS = 6
ITERS = 3000   # each block takes long enough (~0.5 s) to kill the run between two of them (tol 0: no early stop)
TOL = 0


def test_rules_for_a_checkpoint_left_beside_the_output(tmp_path):
    out = tmp_path / "out.zarr"
    assert check_before_start(out, checkpoint=False, resume=False, overwrite=False) is None
    ck = check_before_start(out, checkpoint=True, resume=False, overwrite=False)
    assert ck.folder == tmp_path / ".out.zarr.checkpoint" and not ck.exists()
    ck.start({"k": 4, "seed": 0})
    ck.save("block-0", Eigenspace(5, np.arange(3.0), np.eye(3)[:, :2], np.array([2.0, 1.0]), 6.0))
    with pytest.raises(CheckpointError, match=r"out.zarr has a checkpoint of an interrupted run \(.*\.out\.zarr\."
                                              r"checkpoint, 1 eigenspaces saved\): continue it with --resume"):
        check_before_start(out, checkpoint=True, resume=False, overwrite=False)
    assert check_before_start(out, checkpoint=True, resume=True, overwrite=False).names() == ["block-0"]
    with pytest.raises(CheckpointError, match=r"is of another run \(k 4 then, 8 now\)"):
        ck.check({"k": 8, "seed": 0})
    loaded = ck.load("block-0")
    assert loaded.n == 5 and np.array_equal(loaded.U, np.eye(3)[:, :2]) and loaded.energy == 6.0
    # A task killed mid-write leaves a temporary name, which is never read back.
    (ck.folder / "block-1.tmp-0123.npz").write_bytes(b"half")
    assert ck.names() == ["block-0"]
    # Blocks of other data are refused: the store's files are part of the identity.
    store = tmp_path / "raw.zarr"
    store.mkdir()
    (store / "c0").write_bytes(b"1234")
    before = source_fingerprint(store)
    assert source_fingerprint(store) == before
    os.utime(store / "c0", ns=(1, 1))
    assert source_fingerprint(store) != before
    with pytest.warns(UserWarning, match="discarded the checkpoint of an earlier interrupted run"):
        check_before_start(out, checkpoint=True, resume=False, overwrite=True)
    assert not ck.folder.exists()


def _ran(stream) -> dict:
    counts = {}
    for task in stream:
        counts[key_split(task["key"])] = counts.get(key_split(task["key"]), 0) + 1
    return counts


def _start_cli(raw, out, scheduler_file, logs, stderr):
    return subprocess.Popen([str(BIN), "compress", str(raw), str(out), "-k", "4", "--iters", str(ITERS), "--tol", str(TOL),
                             "--block-cols", "80", "--scheduler-file", str(scheduler_file), "--timeout", "3"],
                            stdout=subprocess.DEVNULL, stderr=stderr, env=env_with(logs), start_new_session=True)


def _wait_for_blocks(ck: Checkpoint, at_least: int, proc, timeout=180):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if len([n for n in ck.names() if n.startswith("block-")]) >= at_least:
            return
        time.sleep(0.05)
    raise AssertionError(f"no {at_least} blocks saved in time (exit {proc.poll()})")


def _executing(dask_worker):
    return len(dask_worker.state.executing)


def _quiet(client, timeout=60):
    """Wait until no worker executes a task: a task that ran when its client died still finishes (the
    scheduler has forgotten it, the worker has not) and saves its block."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not any(client.run(_executing).values()) and not any(client.processing().values()):
            return
        time.sleep(0.1)
    raise AssertionError("the workers did not become idle")


@pytest.fixture
def setup(tmp_path):
    logs = tmp_path / "tmp"
    logs.mkdir()
    _, ds = low_rank_btf(np.random.default_rng(5))
    raw = write_btf(ds, tmp_path / "raw.zarr", tile=(4, 20))     # 6 blocks of 80 texels
    return tmp_path, logs, raw


@pytest.mark.timeout(400)
def test_a_run_whose_client_died_resumes_without_recomputing_saved_blocks(setup):
    tmp_path, logs, raw = setup
    # The workers import this module (and the _helpers it imports) to run _executing.
    here = Path(__file__).parent
    cluster = Cluster(tmp_path, tmp_path / "workers",
                      env={"PYTHONPATH": os.pathsep.join([str(here), str(here.parent), os.environ.get("PYTHONPATH", "")])})
    try:
        with Client(scheduler_file=str(cluster.file), timeout="30s") as client:
            reference = btfdist.compress(raw, tmp_path / "reference.zarr", k=4, iters=ITERS, tol=TOL, block_cols=80,
                                         client=client, checkpoint=False).load()
            out = tmp_path / "out.zarr"
            ck = Checkpoint(checkpoint_path(out))
            with open(tmp_path / "stderr.txt", "w") as stderr:
                proc = _start_cli(raw, out, cluster.file, logs, stderr)
                _wait_for_blocks(ck, 2, proc)
                os.killpg(proc.pid, signal.SIGKILL)          # the client dies in pass 1
                proc.wait(timeout=30)
            _quiet(client)
            saved = set(ck.names())
            done = {int(n.split("-")[1]) for n in saved if n.startswith("block-")}
            assert len(done) >= 2, saved   # (all of them, on a machine busy enough to finish the rest meanwhile)
            assert not out.exists() and json.loads((ck.folder / "run.json").read_text())["block_cols"] == 80
            # Without --resume the checkpoint stops a new run; with it, only the missing blocks are computed.
            with pytest.raises(CheckpointError, match="continue it with --resume"):
                btfdist.compress(raw, out, k=4, iters=ITERS, tol=TOL, client=client)
            with get_task_stream(client) as stream:
                result = btfdist.compress(raw, out, k=4, iters=ITERS, tol=TOL, client=client, resume=True).load()
            ran = _ran(stream.data)
            computed = {int(t["key"].rsplit("-", 1)[1]) for t in stream.data if key_split(t["key"]) == "empca-block"}
            assert computed == set(range(N_BLOCKS)) - done, (computed, done, ran)
            assert ran["empca-block"] == N_BLOCKS - len(done)          # each missing block once, none twice
            loaded = result.attrs["parameters"]["checkpoint"]
            assert loaded["resumed"] and loaded["blocks_loaded"] + loaded["merges_loaded"] >= 1
            for var in ("U", "S", "V", "mean"):
                np.testing.assert_array_equal(result[var].values, reference[var].values, err_msg=var)
            assert not ck.folder.exists(), "the checkpoint goes once the output is committed"
    finally:
        cluster.close()


@pytest.mark.timeout(400)
def test_a_run_whose_scheduler_died_resumes_on_a_new_cluster(setup):
    tmp_path, logs, raw = setup
    out = tmp_path / "out.zarr"
    ck = Checkpoint(checkpoint_path(out))
    for name in ("first", "second"):
        (tmp_path / name).mkdir()
    first = Cluster(tmp_path / "first", tmp_path / "workers")
    try:
        with open(tmp_path / "stderr.txt", "w") as stderr:
            proc = _start_cli(raw, out, first.file, logs, stderr)
            _wait_for_blocks(ck, 2, proc)
            first.kill_scheduler()                           # the scheduler dies in pass 1
            assert proc.wait(timeout=60) == 1
    finally:
        first.close()                                        # its workers end too
    assert_one_error_line((tmp_path / "stderr.txt").read_text(),
                          r"pass 1: lost the connection to the scheduler .*the scheduler was lost")
    done = {int(n.split("-")[1]) for n in ck.names() if n.startswith("block-")}
    assert len(done) >= 2 and not out.exists()
    second = Cluster(tmp_path / "second", tmp_path / "workers")
    try:
        r = subprocess.run([str(BIN), "compress", str(raw), str(out), "-k", "4", "--iters", str(ITERS), "--tol", str(TOL), "--resume",
                            "--scheduler-file", str(second.file), "--json"], capture_output=True, text=True,
                           env=env_with(logs), timeout=300)
        assert r.returncode == 0, r.stderr
        # Progress counts the block tasks that ran: the missing ones only.
        todo = N_BLOCKS - len(done)
        blocks = [line.split("]")[0] for line in r.stderr.splitlines() if "empca-block]" in line]
        assert blocks == [f"pass 1 [{i}/{todo} empca-block" for i in range(todo + 1)], r.stderr
        summary = json.loads(r.stdout)
        assert summary["parameters"]["checkpoint"]["resumed"] is True
        assert summary["parameters"]["n_blocks"] == N_BLOCKS and summary["parameters"]["block_cols"] == 80
        assert xr.open_zarr(out, consolidated=False)["S"].size == 4
        assert not ck.folder.exists()
    finally:
        second.close()


def test_a_checkpoint_keeps_each_blocks_iterations(tmp_path):
    """Saved and loaded eigenspaces keep the iterations their blocks ran (the attrs and the products count
    come from them after a resume), on the host and on a GPU backend."""

    from btfdist.linalg import Eigenspace

    ck = Checkpoint(tmp_path / ".out.zarr.checkpoint")
    ck.start({"k": 1})
    rng = np.random.default_rng(0)
    space = Eigenspace(5, rng.standard_normal(4), np.linalg.qr(rng.standard_normal((4, 2)))[0],
                       np.array([2.0, 1.0]), 9.0, (7, 3, 7))
    ck.save("node-0-2", space)
    assert ck.load_on("node-0-2").iterations == (7, 3, 7)


@pytest.mark.gpu
def test_a_checkpoint_loaded_on_a_gpu_keeps_the_iterations(tmp_path):
    pytest.importorskip("cupy")

    from btfdist.linalg import Eigenspace

    ck = Checkpoint(tmp_path / ".out.zarr.checkpoint")
    ck.start({"k": 1})
    ck.save("block-0", Eigenspace(3, np.zeros(4), np.eye(4)[:, :2], np.array([2.0, 1.0]), 5.0, (4,)))
    assert ck.load_on("block-0", "cupy").iterations == (4,)


@pytest.mark.parametrize("options, message", [
    (dict(checkpoint=False), "resume needs an output and checkpoints on"),
    (dict(out=None), "resume needs an output and checkpoints on"),
    (dict(v="one-pass"), "resume needs V by projection"),
    (dict(color="ycocg"), "resume is not an option of a colour decorrelation"),
])
def test_resume_without_checkpoints_is_refused_not_ignored(setup, options, message):
    """--resume where no checkpoint can be used is an error before any work, not a silent full run."""
    tmp_path, _, raw = setup
    out = options.pop("out", tmp_path / "out.zarr")
    with pytest.raises(ValueError, match=message):
        btfdist.compress(raw, out, k=4, resume=True, **options)
    assert out is None or not out.exists()
