"""The command's start-up: the local cluster's shape (in-process threads or worker processes) by the data
size and the cores, recorded in attrs; the cluster started while the input is checked, a bad input still a
one-line error; `btfdist --help` loads no data-model library.

Real clusters and the real command in a subprocess, as users run it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

import btfdist
from btfdist.config import COLOR_MODEL_NAMES, OPTIONS
from btfdist.runtime.client import close_client, make_client
from btfdist.runtime.shape import LOCAL_WORKERS, THREAD_BYTES_PER_CORE, local_shape

GIB = 2**30


@pytest.mark.parametrize("data, cores, memory, mode, workers, processes", [
    (0.3 * GIB, 2, 16 * GIB, "auto", None, False),     # the laptop's small store: threads
    (1.3 * GIB, 2, 16 * GIB, "auto", None, False),     # 1.3 GB on 2 cores: at most 1 GiB a core
    (2.5 * GIB, 2, 16 * GIB, "auto", None, True),      # more than 1 GiB a core
    (2.5 * GIB, 4, 16 * GIB, "auto", None, False),     # ... but not on 4 cores
    (1.0 * GIB, 2, 3 * GIB, "auto", None, True),       # more than a quarter of the memory the workers may use
    (0.3 * GIB, 2, 16 * GIB, "auto", 2, True),         # 2 workers asked for: processes
    (0.3 * GIB, 2, 16 * GIB, "auto", 1, False),        # 1 worker: threads still
    (None, 2, 16 * GIB, "auto", None, True),           # size unknown: as dask does
    (0.3 * GIB, 2, None, "auto", None, False),         # memory unknown: the per-core rule alone
    (50 * GIB, 2, 16 * GIB, "threads", None, False),   # forced
    (0.1 * GIB, 2, 16 * GIB, "processes", None, True),
])
def test_rule(data, cores, memory, mode, workers, processes):
    shape = local_shape(data_bytes=None if data is None else int(data), cores=cores, memory=memory, mode=mode,
                        workers=workers)
    assert shape.processes is processes
    assert shape.reason
    if not processes:
        assert shape.workers == 1 and shape.threads_per_worker == cores
    record = shape.record()
    assert record["kind"] == ("local processes" if processes else "local threads")


def test_rule_edges_and_refusals():
    # exactly 1 GiB a core is threads, one byte more is processes
    assert not local_shape(data_bytes=2 * THREAD_BYTES_PER_CORE, cores=2, memory=None).processes
    assert local_shape(data_bytes=2 * THREAD_BYTES_PER_CORE + 1, cores=2, memory=None).processes
    with pytest.raises(ValueError, match="one in-process worker"):
        local_shape(data_bytes=1, cores=2, memory=None, mode="threads", workers=2)
    with pytest.raises(ValueError, match="local-workers must be one of"):
        local_shape(data_bytes=1, cores=2, memory=None, mode="fibers")
    # processes with a worker count share the cores among them, as before
    assert local_shape(data_bytes=None, cores=4, memory=None, workers=2).threads_per_worker == 2


def test_one_table_for_the_option_and_the_colour_names():
    assert OPTIONS["cluster"]["local-workers"].choices == LOCAL_WORKERS
    from btfdist.model.percolor import COLOR_MODELS

    assert COLOR_MODEL_NAMES == tuple(COLOR_MODELS)


def test_make_client_threads_for_small_data_processes_when_asked():
    client = make_client(data_bytes=10**6, dashboard=False)
    try:
        assert client.btfdist_cluster["kind"] == "local threads"
        pids = set(client.run(os.getpid).values())
        assert pids == {os.getpid()}
    finally:
        close_client(client)
    client = make_client(data_bytes=10**6, local_workers="processes", workers=1, dashboard=False)
    try:
        assert client.btfdist_cluster["kind"] == "local processes"
        assert os.getpid() not in set(client.run(os.getpid).values())
    finally:
        close_client(client)


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    from btfdist.synth.materials import write_synthetic

    path = tmp_path_factory.mktemp("shape") / "raw.zarr"
    write_synthetic(str(path), "brick", 16, "ubo2003", 0, noise=0.01, tile=(8, 8))
    return str(path)


def test_api_without_a_client_records_the_shape_and_why(raw):
    from distributed import get_client

    with pytest.raises(ValueError):
        get_client()   # no current client: compress starts its own
    ds = btfdist.compress(raw, k=4)
    cluster = ds.attrs["parameters"]["cluster"]
    assert cluster["kind"] == "local threads" and cluster["in_process"] is True
    assert "per core" in cluster["reason"]
    assert ds.attrs["parameters"]["n_blocks"] >= 1


def _cli(*args, timeout=300):
    env = dict(os.environ, BTFDIST_CLUSTER__PROGRESS="false")
    return subprocess.run([sys.executable, "-m", "btfdist", *args], capture_output=True, text=True, env=env,
                          timeout=timeout)


def test_command_takes_threads_for_a_small_store_and_processes_when_asked(raw, tmp_path):
    done = _cli("compress", raw, str(tmp_path / "a.zarr"), "-k", "4", "--json")
    assert done.returncode == 0, done.stderr
    cluster = json.loads(done.stdout)["parameters"]["cluster"]
    assert cluster["kind"] == "local threads" and cluster["in_process"] is True
    done = _cli("compress", raw, str(tmp_path / "b.zarr"), "-k", "4", "--json", "--local-workers", "processes",
                "--workers", "1")
    assert done.returncode == 0, done.stderr
    cluster = json.loads(done.stdout)["parameters"]["cluster"]
    assert cluster["kind"] == "local processes" and cluster["in_process"] is False
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize("args, message", [
    (["-k", "100000"], "k="),                        # the matrix cannot take it: found while the cluster starts
    (["-k", "4", "--texels", "0:99,0:4"], "texel"),  # a crop outside the data
])
def test_bad_input_found_while_the_cluster_starts_is_one_line_and_nothing_written(raw, tmp_path, args, message):
    out = tmp_path / "out.zarr"
    for extra in ([], ["--local-workers", "processes", "--workers", "1"]):
        t = time.perf_counter()
        done = _cli("compress", raw, str(out), *args, *extra)
        assert done.returncode == 1, done.stderr
        lines = [line for line in done.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], done.stderr
        assert not out.exists() and not any(p.name.startswith(".out.zarr") for p in tmp_path.iterdir())
        assert time.perf_counter() - t < 120


def test_missing_store_is_one_line_before_any_cluster(tmp_path):
    done = _cli("compress", str(tmp_path / "nope.zarr"), str(tmp_path / "out.zarr"), "-k", "4")
    assert done.returncode == 1
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "dashboard" not in done.stderr


def test_help_loads_no_data_model_libraries():
    code = ("import sys, btfdist.cli; print(' '.join(sorted(m for m in ('xarray', 'dask.array', 'distributed', "
            "'zarr', 'sklearn', 'matplotlib', 'pandas', 'scipy') if m in sys.modules)))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == ""


@pytest.fixture(scope="module")
def long_raw(tmp_path_factory):
    """A store whose pass 2 lasts a second or more: 384 blocks of one chunk each (pass 2's tasks are
    cheap, so their count sets its length: 96 blocks lasted 0.25 s once pass 2 ran each projection once)."""
    import numpy as np

    from btfdist.io.stores import write_btf
    from btfdist.model.layout import make_dataset

    nv, nl, nc, ny, nx = 9, 9, 3, 384, 16
    data = np.random.default_rng(5).uniform(0.1, 1.0, (nv, nl, nc, ny, nx)).astype(np.float32)
    ds = make_dataset(data, np.linspace(0, 80, nv), np.zeros(nv), np.linspace(0, 80, nl), np.zeros(nl))
    return write_btf(ds, tmp_path_factory.mktemp("long") / "raw.zarr", tile=(1, nx))


@pytest.mark.parametrize("how, exit_code, line", [
    ("SIGTERM", 143, "error: interrupted (SIGTERM)"),
    ("SIGINT to the group", 130, "error: interrupted"),
])
def test_interrupt_on_in_process_threads_is_one_line_and_leaves_only_the_checkpoint(long_raw, tmp_path, how,
                                                                                    exit_code, line):
    """The in-process shape (what a small store gets) stops on Ctrl-C or SIGTERM as worker processes do:
    the running tasks finish, the scratch store is removed, one line, no traceback."""
    import signal

    from _helpers import BIN

    out = tmp_path / "out.zarr"
    proc = subprocess.Popen([str(BIN), "compress", str(long_raw), str(out), "-k", "2", "--iters", "1",
                             "--block-cols", "16", "--local-workers", "threads"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    # The signal goes as pass 2 reports its first block done (its progress lines come one a line on a pipe):
    # 383 blocks are left, so a loaded machine cannot finish the run before the signal lands.
    import threading

    seen, begun = [], threading.Event()

    def read():
        for text in proc.stderr:
            seen.append(text)
            if text.startswith("pass 2 [1/"):
                begun.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    if not begun.wait(240):
        proc.kill()
        pytest.fail("pass 2 did not begin:\n" + "".join(seen))
    if how.endswith("group"):
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=180)
    reader.join(timeout=30)
    stderr = "".join(seen)
    assert proc.returncode == exit_code, stderr
    lines = [ln for ln in stderr.splitlines() if ln.startswith("error:")]
    assert lines == [line] and stderr.strip().splitlines()[-1] == line, stderr
    assert "Traceback" not in stderr
    assert os.listdir(tmp_path) == [".out.zarr.checkpoint"]
