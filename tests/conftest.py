"""Shared fixtures: the array backend (NumPy always, CuPy on a GPU machine), a seeded generator, a small
direction set and a store digest, one real LocalCluster for the session; the Hypothesis profile; the opt-in
for tests marked ``slow``."""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

from _helpers import tree_hash
from _suite import run_slow_tests

# Every run tests the same examples, a newcomer's first `pytest -q` and CI alike: derandomized, and no
# example database (a saved failure would otherwise be replayed first on one machine only). A red run is then
# reproducible anywhere. To search for new failures: `pytest --hypothesis-profile=explore`.
settings.register_profile("ci", derandomize=True, database=None, deadline=None, print_blob=True)
settings.register_profile("explore", deadline=None, print_blob=True)
settings.load_profile("ci")


def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (the README's test command): one test process more than this machine's cores, at most 8.

    About half of a serial run waits on the subprocesses, worker processes and signals the tests start (115 % of
    2 cores busy), so a process more than cores keeps them busy: on 2 cores 3 processes ran the suite in 640 s
    against 778 s serially (466 s against 715 s without the browser tests), 4 no faster than 3. Each process
    holds its own session LocalCluster, hence the cap.
    """
    from btfdist.linalg.threads import available_cores

    return min(8, available_cores() + 1)


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False,
                     help="run the tests marked slow (the default when CI is set)")


def _gpu_available() -> bool:
    try:
        import cupy

        return cupy.cuda.runtime.getDeviceCount() > 0
    except Exception:  # no cupy, no driver, no device: all mean "no GPU here"
        return False


GPU = _gpu_available()


def pytest_collection_modifyitems(config, items):
    skip_gpu = pytest.mark.skip(reason="needs CuPy and a CUDA GPU")
    skip_slow = pytest.mark.skip(reason="slow: pass --runslow to run it (CI=true does)")
    slow = run_slow_tests(config.getoption("--runslow"))
    for item in items:
        if "gpu" in item.keywords and not GPU:
            item.add_marker(skip_gpu)
        if "slow" in item.keywords and not slow:
            item.add_marker(skip_slow)


@pytest.fixture(params=["numpy", pytest.param("cupy", marks=pytest.mark.gpu)])
def xp(request):
    """The array module under test; the CuPy twin of every test runs only on a GPU machine."""
    if request.param == "cupy":
        import cupy

        return cupy
    return np


@pytest.fixture(autouse=True)
def _run_logs_in_a_test_folder(tmp_path_factory, monkeypatch):
    """CLI runs that fail keep their log file (btfdist.runtime.runlog.RunLog): keep those out of the system's
    temporary folder, for runs in this process (LOG_FOLDER) and in subprocesses (TMPDIR)."""
    import btfdist.runtime.runlog

    logs = tmp_path_factory.getbasetemp() / "run-logs"
    logs.mkdir(exist_ok=True)
    monkeypatch.setattr(btfdist.runtime.runlog, "LOG_FOLDER", str(logs))
    monkeypatch.setenv("TMPDIR", str(logs))


@pytest.fixture
def rng():
    return np.random.default_rng(20090301)


@pytest.fixture
def tree_digest():
    """Hash a store before and after an operation to prove it was not touched."""
    return tree_hash


@pytest.fixture
def small_set():
    """13 directions on three rings, down to 75 degrees (long shadows): m = 13 * 13 * 3 = 507 rows keeps
    synthetic BTFs tiny."""
    from btfdist.model.directions import ring_set

    return ring_set([0, 40, 75], [1, 4, 8], name="test-13")


@pytest.fixture(scope="session")
def local_cluster(tmp_path_factory):
    """One real LocalCluster for the whole session: 2 worker processes of 1 thread each on 127.0.0.1, its
    scheduler in this process writing a scheduler file (for ``--scheduler-file``), no dashboard.

    For tests that only run work on a cluster. Tests that kill, pause or limit workers, count what runs in
    this process, or need real ``dask scheduler`` / ``dask worker`` processes start a cluster of their own.
    """
    from distributed import LocalCluster

    scheduler_file = tmp_path_factory.mktemp("cluster") / "scheduler.json"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
                      scheduler_kwargs={"scheduler_file": str(scheduler_file)}) as cluster:
        yield cluster


@pytest.fixture(scope="session")
def client(local_cluster):
    """A client of the session's :func:`local_cluster`. It is not the default client: a call without ``client=``
    still finds none (``client.as_current()`` makes it current where a test wants that)."""
    from distributed import Client

    with Client(local_cluster, set_as_default=False) as c:
        yield c


@pytest.fixture(scope="session")
def scheduler_file(local_cluster):
    """The session cluster's scheduler file, for commands run with ``--scheduler-file``."""
    return Path(local_cluster.scheduler.scheduler_file)
