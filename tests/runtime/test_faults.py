"""Faults on real processes: a `dask worker` process killed with SIGKILL in the middle of a pass-1 block or a
pass-2 projection (its nanny starts a new one, the scheduler reruns what was lost) gives the same result as
an undisturbed run."""

import os
import signal
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from dask.utils import key_split
from distributed import Client
from distributed.diagnostics.plugin import WorkerPlugin

import btfdist
from btfdist.io.stores import write_btf
from _helpers import Cluster, low_rank_btf

HERE = Path(__file__).parent


class KillOnce(WorkerPlugin):
    """SIGKILLs its worker process as a task of ``prefix`` starts executing, ``times`` times in all (one marker
    file per kill: the worker that replaces a killed one gets the plugin too, and finds the markers). A kill
    -9 from inside, at a known moment."""

    def __init__(self, prefix: str, marker: str, times: int = 1):
        self.prefix, self.markers = prefix, [marker] + [f"{marker}-{i}" for i in range(1, times)]
        self.name = f"kill-once-{prefix}"

    def setup(self, worker):
        self.worker = worker

    def transition(self, key, start, finish, **kwargs):
        if finish == "executing" and key_split(key) == self.prefix:
            for marker in self.markers:   # one kill per marker, even when two start such a task at once
                try:
                    fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
                    break
                except FileExistsError:
                    continue
            else:
                return
            os.write(fd, f"{key}\n{os.getpid()}\n".encode())
            os.close(fd)
            os.kill(os.getpid(), signal.SIGKILL)


@pytest.fixture(scope="module")
def workers(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    # The workers import this module (and the _helpers it imports) to unpickle KillOnce.
    env = {"PYTHONPATH": os.pathsep.join([str(HERE), str(HERE.parent), os.environ.get("PYTHONPATH", "")])}
    cluster = Cluster(tmp, tmp / "workers", env=env)
    rng = np.random.default_rng(11)
    _, ds = low_rank_btf(rng)
    raw = write_btf(ds, tmp / "raw.zarr", tile=(4, 20))            # 6 blocks of 80 texels
    with Client(scheduler_file=str(cluster.file), timeout="30s") as client:
        reference = btfdist.compress(raw, tmp / "reference.zarr", k=4, iters=400, block_cols=80, client=client)
        yield cluster, client, raw, reference.load(), tmp
    cluster.close()


@pytest.mark.timeout(300)
@pytest.mark.parametrize("prefixes, times", [
    (("empca-block",), 1),
    (("project",), 1),
    (("empca-block", "project"), 1),
    # both workers die in pass 2: U and the mean were on them only; they are graph keys, so they are recomputed
    (("project",), 2),
], ids=["pass-1", "pass-2", "both-passes", "every-worker-in-pass-2"])
def test_a_worker_killed_mid_pass_gives_the_same_result(workers, prefixes, times):
    cluster, client, raw, reference, tmp = workers
    name = "-".join(prefixes) + f"-{times}"
    markers = [tmp / f"killed-{name}-{p}" for p in prefixes]
    for prefix, marker in zip(prefixes, markers):
        client.register_plugin(KillOnce(prefix, str(marker), times))
    try:
        out = btfdist.compress(raw, tmp / f"out-{name}.zarr", k=4, iters=400, block_cols=80, client=client).load()
    finally:
        for prefix in prefixes:
            client.unregister_worker_plugin(f"kill-once-{prefix}")
    for marker in markers:
        assert marker.exists(), f"no worker was killed ({marker.name})"
        assert len(list(tmp.glob(marker.name + "*"))) == times
    # Every block is seeded by its index and the merge tree is fixed: a rerun of a lost task on another
    # process computes the same numbers, so the result is the undisturbed run's, bit for bit.
    for var in ("U", "S", "V", "mean"):
        np.testing.assert_array_equal(out[var].values, reference[var].values, err_msg=var)
    assert out.attrs["error_report"] == reference.attrs["error_report"]
    client.wait_for_workers(2, timeout=60)   # the nannies replaced the killed processes
