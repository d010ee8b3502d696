"""Watching a run: btfdist.runtime.progress on its own (a fake clock, a text stream, a terminal bar) and on a real
LocalCluster, and the dashboard's status page and task stream fetched over HTTP while a compress runs."""

import io
import re
import threading
import time
import urllib.request

import dask
import numpy as np
import pytest
from distributed import Client, LocalCluster

import btfdist
from btfdist.runtime import progress
from btfdist.io.stores import write_btf
from btfdist.runtime.client import dashboard_link
from _helpers import low_rank_btf


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_lines_without_a_terminal_give_rate_and_time_left():
    clock, out = Clock(), io.StringIO()
    p = progress.PassProgress("pass 1", "empca-block", 4, 2e9, {"merge-one": 2, "merge-two": 1}, stream=out,
                              clock=clock)
    assert not p.live and p.eta() is None
    clock.now += 2.0
    p.block_done()                      # 1 block of 2 GB in 2 s: 1 GB/s, 3 blocks left at 2 s each
    assert p.eta() == pytest.approx(6.0)
    p.node_done("merge-one")            # half of level one: no line yet
    clock.now += 2.0
    p.block_done()
    p.node_done("merge-one")
    p.node_done("merge-two")
    assert out.getvalue().splitlines() == [
        "pass 1 [0/4 empca-block] started",
        "pass 1 [1/4 empca-block] 1.00 GB/s | 2.00 s | 6.00 s left",
        "pass 1 [2/4 empca-block] 1.00 GB/s | 4.00 s | 4.00 s left",
        "pass 1 [merge-one 2/2] level done | 4.00 s",
        "pass 1 [merge-two 1/1] level done | 4.00 s",
    ]


def test_the_last_block_line_says_done_not_zero_left():
    # Issue 19 item 17: a finished pass ended with "0.00 us left".
    clock, out = Clock(), io.StringIO()
    p = progress.PassProgress("pass 2", "project", 2, 1e9, {}, stream=out, clock=clock)
    for _ in range(2):
        clock.now += 1.0
        p.block_done()
    assert out.getvalue().splitlines()[1:] == ["pass 2 [1/2 project] 1.00 GB/s | 1.00 s | 1.00 s left",
                                               "pass 2 [2/2 project] 1.00 GB/s | 2.00 s | all done"]


@pytest.mark.parametrize("columns", [80, 120, 200])
def test_a_terminal_gets_a_bar_with_rate_and_time_left(columns, monkeypatch):
    # 80 columns is a terminal's default size: a bar of fixed width once pushed "left" off its line there.
    monkeypatch.setenv("COLUMNS", str(columns))
    out = io.StringIO()
    p = progress.PassProgress("pass 1", "empca-block", 120, 1e9, stream=out, live=True)
    for _ in range(120):
        p.block_done()
    p.close()
    text = out.getvalue()
    assert "\r" in text, "the bar redraws in place"
    last = text.split("\r")[-1].rstrip("\n")
    assert re.fullmatch(r"pass 1 \[#+\] 120/120 empca-block \| \d+\.\d\d GB/s \| 00:00, 00:00 left", last), repr(last)
    assert len(last) <= min(columns, 100)


def _sleep_then(value, seconds):
    time.sleep(seconds)
    return value


def test_compute_counts_blocks_and_levels_and_releases_them(capsys):
    blocks = [dask.delayed(_sleep_then, pure=True)(i, 0.05, dask_key_name=f"empca-block-t0-{i}") for i in range(3)]
    one = dask.delayed(sum, pure=True)(blocks[:2], dask_key_name="merge-one-t0-0")
    two = dask.delayed(sum, pure=True)([one, blocks[2]], dask_key_name="merge-two-t0-1")
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        (value,), seconds = progress.compute(client, [two], label="pass 1", prefix="empca-block", n_blocks=3,
                                             block_bytes=1e6)
        assert value == 3 and seconds > 0
        # Nothing stays on the cluster once the pass returned: the tracked futures were released.
        deadline = time.monotonic() + 10
        while client.who_has() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not client.who_has()
    lines = capsys.readouterr().err.splitlines()
    # Blocks are numbered in the order they finish; merge-one may finish before block 2 (two threads).
    assert sorted(re.sub(r"\] .*", "]", line) for line in lines) == [
        "pass 1 [0/3 empca-block]", "pass 1 [1/3 empca-block]", "pass 1 [2/3 empca-block]", "pass 1 [3/3 empca-block]",
        "pass 1 [merge-one 1/1]", "pass 1 [merge-two 1/1]"]
    assert lines[-1].startswith("pass 1 [merge-two 1/1] level done")


def _task_stream_names(link: str) -> set:
    from bokeh.client import pull_session
    from bokeh.models import ColumnDataSource

    with pull_session(url=link.replace("/status", "/individual-task-stream")) as session:
        names = set()
        for model in session.document.models:
            if isinstance(model, ColumnDataSource) and "name" in model.data:
                names.update(model.data["name"])
        return names


@pytest.mark.timeout(300)
def test_with_progress_every_task_of_a_compress_runs_once(client, tmp_path, rng, capsys):
    """The futures the bars watch come from the graph the passes compute: a graph that fused V's chunk tasks
    with the project tasks ran every projection twice (once for the bar, once for V)."""
    from dask.utils import key_split
    from distributed import get_task_stream

    _, ds = low_rank_btf(rng)
    raw = write_btf(ds, tmp_path / "raw.zarr", tile=(4, 20))
    btfdist.compress(raw, tmp_path / "warm.zarr", k=4, block_cols=160, client=client)
    for shown in (False, True):
        with client.as_current(), get_task_stream(client) as stream:
            out = btfdist.compress(raw, tmp_path / f"out-{shown}.zarr", k=4, block_cols=160, client=client,
                                   progress=shown)
        counts = {}
        for task in stream.data:
            counts[key_split(task["key"])] = counts.get(key_split(task["key"]), 0) + 1
        n_blocks = out.attrs["parameters"]["n_blocks"]
        # a fused task ("concatenate-from-value-project-w-...") would run a projection inside it again
        assert counts.get("empca-block") == n_blocks, (shown, counts)
        assert sum(c for name, c in counts.items() if "project" in name.split("-")) == n_blocks, (shown, counts)
    assert "pass 2 [" in capsys.readouterr().err


def test_dashboard_status_and_task_stream_show_the_prefixes_during_a_run(tmp_path, rng, capsys):
    _, ds = low_rank_btf(rng)
    raw = write_btf(ds, tmp_path / "raw.zarr", tile=(4, 20))     # 6 chunks of 80 texels
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=True,
                      dashboard_address="127.0.0.1:0") as cluster, Client(cluster) as client:
        link = dashboard_link(client)
        assert link and link.startswith("http://127.0.0.1:")
        failure = []

        def run():
            try:
                # Many iterations, every one run (tol=0): pass 1 lasts long enough to be watched.
                btfdist.compress(raw, tmp_path / "out.zarr", k=4, iters=3000, tol=0, block_cols=80, client=client,
                                 progress=True)
            except BaseException as exc:   # reported by the assertion below
                failure.append(exc)

        worker = threading.Thread(target=run)
        worker.start()
        try:
            with urllib.request.urlopen(link, timeout=60) as page:
                assert page.status == 200 and "needs bokeh" not in page.read().decode().lower()
            seen, deadline = set(), time.monotonic() + 200
            while not {"empca-block", "merge-one"} <= seen and time.monotonic() < deadline and worker.is_alive():
                seen |= _task_stream_names(link)
                time.sleep(0.3)
            assert {"empca-block", "merge-one"} <= seen, seen
            assert worker.is_alive(), "the prefixes were seen while the run went on"
        finally:
            worker.join(timeout=240)
        assert not failure, failure
        names = _task_stream_names(link)
        assert {"empca-block", "merge-one", "merge-two", "merge-three", "project", "rotate-v"} <= names, names
    err = capsys.readouterr().err
    for pattern in (r"pass 1 \[6/6 empca-block\] \d+\.\d\d GB/s", r"pass 1 \[merge-three 1/1\] level done",
                    r"pass 2 \[6/6 project\]", r"pass 2 \[r-merge-one 3/3\] level done"):
        assert re.search(pattern, err), err
