"""Outputs never cost data, and no run leaves temporaries behind (issue 9, "Data loss" and "Leftovers").

Everything here runs the real thing: stores on disk, the ``btfdist`` commands, real signals sent to a real
process (group), a real file-size limit. The console script runs in a subprocess where the process is the
point (signals, kills, the file-size limit); refusals and the runs around a kill run the same command in this
process (``cli``). Each refusal checks the command's exit status, its one ``error:`` line, and that nothing in
the test folder changed (every input and every earlier output hashed before and after; no new entry, hidden
or not).
"""

from __future__ import annotations

import json
import os
import re
import resource
import signal
import socket
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import psutil
import pytest
import xarray as xr
import zarr
from _helpers import (BIN_W_SCRATCH, all_hidden, cli, compressed_dataset, error_lines, hidden_siblings, raw_dataset,
                      run_cli, tree_hash)

from btfdist.io.compressed import write_compressed
from btfdist.model.layout import make_dataset
from btfdist.io.stores import open_btf, write_btf


def _raw(folder: Path, rng, name="raw.zarr") -> Path:
    return write_btf(raw_dataset(rng), folder / name, tile=(4, 6))


def _compressed(folder: Path, rng, name="c.zarr") -> Path:
    out = folder / name
    write_compressed(compressed_dataset(rng), out)
    return out


def _dfmf(folder: Path, rng, name="c.btf") -> Path:
    from btfdist.io.dfmf import export_dfmf

    return export_dfmf(compressed_dataset(rng), folder / name)


def _images(folder: Path, rng) -> Path:
    import imageio.v3 as iio

    folder.mkdir()
    for tv in (0, 15):
        for tl in (0, 30):
            iio.imwrite(folder / f"tl{tl:03d}_pl000_tv{tv:03d}_pv000.png",
                        rng.integers(0, 255, (4, 5, 3), dtype=np.uint8))
    return folder


def _snapshot(folder: Path) -> dict:
    """Hash of every entry of ``folder`` (hidden ones included): any change, addition or removal shows."""
    return {p.name: tree_hash(p) for p in folder.iterdir()}


# --------------------------------------------------------------------------------------------------------
# refusals: an output over an input, or over something btfdist did not write


def _case_compress_out_is_the_input(tmp, rng):
    raw = _raw(tmp, rng)
    return ["compress", raw, raw, "-k", "2", "--workers", "1", "--overwrite"], \
        rf"refusing to write {re.escape(str(raw))}: it is the input {re.escape(str(raw))}$"


def _case_compress_out_is_an_array_of_the_input(tmp, rng):
    raw = _raw(tmp, rng)
    return ["compress", raw, raw / "btf", "-k", "2", "--workers", "1", "--overwrite"], \
        r"raw.zarr/btf: it lies inside the input .*raw.zarr$"


def _case_compress_out_inside_the_input(tmp, rng):
    raw = _raw(tmp, rng)
    return ["compress", raw, raw / "sub.zarr", "-k", "2", "--workers", "1"], \
        r"raw.zarr/sub.zarr: it lies inside the input .*raw.zarr$"


def _case_compress_out_contains_the_input(tmp, rng):
    outer = _raw(tmp, rng, "d")  # a store btfdist wrote, which holds the input
    raw = _raw(outer, rng)
    return ["compress", raw, outer, "-k", "2", "--workers", "1", "--overwrite"], \
        r"refusing to write .*/d: it contains the input .*d/raw.zarr$"


def _case_compress_out_is_a_link_to_the_input(tmp, rng):
    raw = _raw(tmp, rng)
    (tmp / "link.zarr").symlink_to(raw)
    return ["compress", raw, tmp / "link.zarr", "-k", "2", "--workers", "1", "--overwrite"], \
        r"link.zarr: it resolves to .*raw.zarr, which is the input .*raw.zarr$"


def _case_compress_out_inside_a_link_to_the_input(tmp, rng):
    raw = _raw(tmp, rng)
    (tmp / "link.zarr").symlink_to(raw)
    return ["compress", raw, tmp / "link.zarr" / "sub.zarr", "-k", "2", "--workers", "1"], \
        r"link.zarr/sub.zarr: it lies inside the input .*raw.zarr$"


def _case_decode_out_inside_the_input(tmp, rng):
    comp = _compressed(tmp, rng)
    return ["decode", comp, comp / "x.npy"], r"c.zarr/x.npy: it lies inside the input .*c.zarr$"


def _case_export_out_inside_the_input(tmp, rng):
    comp = _compressed(tmp, rng)
    return ["export-dfmf", comp, comp / "x.btf"], r"c.zarr/x.btf: it lies inside the input .*c.zarr$"


def _case_import_dfmf_out_contains_the_input(tmp, rng):
    outer = _compressed(tmp, rng, "d.zarr")
    src = _dfmf(outer, rng)
    return ["import-dfmf", src, outer, "--overwrite"], r"d.zarr: it contains the input .*d.zarr/c.btf$"


def _case_import_images_out_inside_the_input(tmp, rng):
    src = _images(tmp / "images", rng)
    return ["import-images", src, src / "out.zarr"], r"images/out.zarr: it lies inside the input .*images$"


def _case_show_out_inside_the_input(tmp, rng):
    raw = _raw(tmp, rng)
    return ["show", raw, raw / "zarr.json"], r"raw.zarr/zarr.json: it lies inside the input .*raw.zarr$"


def _case_overwrite_a_store_with_a_foreign_file(tmp, rng):
    store = _raw(tmp, rng, "mine.zarr")
    (store / "notes.txt").write_text("precious")
    return ["synth", store, "--size", "4", "--material", "lambert", "--overwrite"], \
        r"refusing to overwrite .*mine.zarr: it holds files that are not part of its Zarr store \(notes.txt\)"


def _case_overwrite_a_foreign_file_deep_in_a_store(tmp, rng):
    store = _compressed(tmp, rng, "mine.zarr")
    (store / "U" / "c" / "README").write_text("precious")
    return ["import-dfmf", _dfmf(tmp, rng), store, "--overwrite"], \
        r"mine.zarr: it holds files that are not part of its Zarr store \(U/c/README\)"


def _case_overwrite_a_store_btfdist_did_not_write(tmp, rng):
    raw = _raw(tmp, rng)
    theirs = tmp / "theirs.zarr"
    raw_dataset(rng).to_zarr(theirs, zarr_format=3, consolidated=False)
    return ["compress", raw, theirs, "-k", "2", "--workers", "1", "--overwrite"], \
        r"refusing to overwrite .*theirs.zarr: btfdist did not write it \(its zarr.json has no 'btfdist_written'"


def _case_overwrite_a_folder_with_a_zarr_json(tmp, rng):
    folder = tmp / "photos"
    zarr.open_group(str(folder), mode="w", zarr_format=3)
    (folder / "holiday.jpg").write_bytes(b"\xff\xd8 a photo")
    return ["import-images", _images(tmp / "images", rng), folder, "--overwrite"], \
        r"refusing to overwrite .*photos: btfdist did not write it"


def _case_overwrite_a_link_to_a_store(tmp, rng):
    store = _raw(tmp, rng, "mine.zarr")
    (tmp / "link.zarr").symlink_to(store)
    return ["synth", tmp / "link.zarr", "--size", "4", "--material", "lambert", "--overwrite"], \
        r"refusing to overwrite .*link.zarr: it is a symbolic link"


def _case_export_overwrites_a_file_that_is_not_dfmf(tmp, rng):
    comp = _compressed(tmp, rng)
    (tmp / "notes.btf").write_text("my notes, not a DFMF file")
    return ["export-dfmf", comp, tmp / "notes.btf", "--overwrite"], \
        r"refusing to overwrite .*notes.btf: it is not a .btf of the expected type"


def _case_decode_overwrites_a_file_that_is_not_npy(tmp, rng):
    comp = _compressed(tmp, rng)
    (tmp / "notes.npy").write_text("my notes")
    return ["decode", comp, tmp / "notes.npy", "--overwrite"], \
        r"refusing to overwrite .*notes.npy: it is not a .npy of the expected type"


REFUSALS = {name[len("_case_"):]: fn for name, fn in sorted(globals().items()) if name.startswith("_case_")}


@pytest.mark.parametrize("case", sorted(REFUSALS))
def test_refused_output(case, tmp_path, rng):
    argv, message = REFUSALS[case](tmp_path, rng)
    before = _snapshot(tmp_path)
    result = cli(*argv)
    assert result.exit_code == 1, result.stderr
    errors = error_lines(result.stderr)
    assert len(errors) == 1 and result.stderr.strip().splitlines()[-1] == errors[0], result.stderr
    assert re.search(message, errors[0]), errors[0]
    assert "Traceback" not in result.stderr
    assert _snapshot(tmp_path) == before  # inputs, earlier outputs and foreign files untouched, nothing added


def test_a_refusal_found_while_the_cluster_starts_points_to_no_log(tmp_path, rng):
    """The input checks run while the cluster starts; what the start logs is not the refusal's cause.

    Here the start logs for sure: the dashboard is asked for on a port this test holds. The refusal's line
    carries no ``(log: ...)`` and no log file is kept (a CI run once failed on exactly that suffix).
    """
    from btfdist.runtime import runlog

    raw = _raw(tmp_path, rng)
    busy = socket.socket()
    try:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        logs_before = set(os.listdir(runlog.LOG_FOLDER))
        result = cli("compress", raw, raw, "-k", "2", "--workers", "1", "--overwrite", "--dashboard", "on",
                     env={"BTFDIST_CLUSTER__DASHBOARD_ADDRESS": f"127.0.0.1:{port}"})
    finally:
        busy.close()
    assert result.exit_code == 1, result.stderr
    errors = error_lines(result.stderr)
    assert errors == [f"error: refusing to write {raw}: it is the input {raw}"], result.stderr
    assert result.stderr.strip().splitlines()[-1] == errors[0] and "Traceback" not in result.stderr
    assert set(os.listdir(runlog.LOG_FOLDER)) == logs_before


def test_overwrite_of_a_store_btfdist_wrote(tmp_path, rng):
    """The rule that refuses the rest still replaces btfdist's own store, and leaves nothing beside it."""
    store = tmp_path / "mine.zarr"
    assert cli("synth", store, "--size", "4", "--material", "lambert").exit_code == 0
    first = tree_hash(store)
    result = cli("synth", store, "--size", "4", "--material", "lambert", "--seed", "1", "--overwrite")
    assert result.exit_code == 0, result.stderr
    assert tree_hash(store) != first and open_btf(store).attrs["btfdist_written"]
    assert sorted(os.listdir(tmp_path)) == ["mine.zarr"]


def test_overwrite_of_a_compressed_store_from_before_the_marker(tmp_path, rng):
    """Compressed stores of earlier versions carry btfdist_version (no btfdist_written): still replaceable."""
    ds = compressed_dataset(rng)
    old = tmp_path / "c.zarr"
    ds.assign_attrs(btfdist_version="0.0.9").to_zarr(old, zarr_format=3, consolidated=False)
    write_compressed(ds, old, overwrite=True)
    assert xr.open_zarr(old, consolidated=False).attrs["btfdist_written"]
    assert sorted(os.listdir(tmp_path)) == ["c.zarr"]


# --------------------------------------------------------------------------------------------------------
# the same protection for Python callers


def _api_compress(tmp, rng):
    from btfdist.api import compress

    raw = _raw(tmp, rng)
    return lambda: compress(open_btf(raw), raw / "c.zarr", k=2), r"lies inside the input .*raw.zarr"


def _api_write_btf(tmp, rng):
    raw = _raw(tmp, rng)
    return lambda: write_btf(open_btf(raw), raw, overwrite=True), r"it is the input .*raw.zarr"


def _api_rechunk(tmp, rng):
    from btfdist.io.rechunk import rechunk_to_columns

    raw = _raw(tmp, rng)
    return lambda: rechunk_to_columns(raw, raw, overwrite=True), r"it is the input .*raw.zarr"


def _api_export_dfmf(tmp, rng):
    from btfdist.io.dfmf import export_dfmf

    comp = _compressed(tmp, rng)
    return lambda: export_dfmf(xr.open_zarr(comp, consolidated=False), comp / "U" / "x.btf"), \
        r"lies inside the input .*c.zarr"


def _api_write_decoded(tmp, rng):
    from btfdist.model.decode import decode
    from btfdist.viz.decoded import write_decoded

    comp = _compressed(tmp, rng)
    return lambda: write_decoded(decode(xr.open_zarr(comp, consolidated=False)), comp / "x.npy"), \
        r"lies inside the input .*c.zarr"


def _api_import_images(tmp, rng):
    from btfdist.io.images import import_images

    src = _images(tmp / "images", rng)
    archive = tmp / "images.zip"
    with zipfile.ZipFile(archive, "w") as z:
        for p in sorted(src.iterdir()):
            z.write(p, p.name)
    return lambda: import_images(archive, archive, overwrite=True), r"it is the input .*images.zip"


def _api_import_dfmf(tmp, rng):
    from btfdist.io.dfmf import import_dfmf

    src = _dfmf(tmp, rng)
    return lambda: write_compressed(import_dfmf(src), src, overwrite=True), r"it is the input .*c.btf"


API_CASES = {name[len("_api_"):]: fn for name, fn in sorted(globals().items()) if name.startswith("_api_")}


@pytest.mark.parametrize("case", sorted(API_CASES))
def test_python_callers_are_protected(case, tmp_path, rng):
    from btfdist.errors import OutputError

    call, message = API_CASES[case](tmp_path, rng)
    before = _snapshot(tmp_path)
    with pytest.raises(OutputError, match=message):
        call()
    assert _snapshot(tmp_path) == before


# --------------------------------------------------------------------------------------------------------
# interrupted runs: SIGTERM, SIGINT, SIGKILL


@pytest.fixture(scope="module")
def long_raw(tmp_path_factory):
    """A raw store whose compress runs a second or more in pass 2: 96 blocks of one chunk each."""
    nv, nl, nc, ny, nx = 9, 9, 3, 96, 64
    data = np.random.default_rng(5).uniform(0.1, 1.0, (nv, nl, nc, ny, nx)).astype(np.float32)
    ds = make_dataset(data, np.linspace(0, 80, nv), np.zeros(nv), np.linspace(0, 80, nl), np.zeros(nl))
    return write_btf(ds, tmp_path_factory.mktemp("long") / "raw.zarr", tile=(1, nx))


def _start_compress(raw: Path, out: Path) -> subprocess.Popen:
    # Its own session: a signal to its process group reaches the CLI and its LocalCluster, nothing else.
    # Worker processes (a store this small would get in-process threads): the signals must not reach them.
    return subprocess.Popen([*BIN_W_SCRATCH, "compress", str(raw), str(out), "-k", "2", "--iters", "1", "--workers",
                             "1", "--threads-per-worker", "1", "--block-cols", "64", "--local-workers", "processes",
                             "--dashboard", "off"],   # bokeh's second of import is not what these runs test
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _wait_for_pass_2(proc: subprocess.Popen, out: Path) -> str:
    """Wait until pass 2 writes its scratch store; return the scratch folder's name."""
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        scratch = [n for n in hidden_siblings(out) if n.startswith(f".{out.name}.scratch-")]
        if scratch and (out.parent / scratch[0] / "W.zarr" / "c").exists():  # chunks of W are being written
            return scratch[0]
        if proc.poll() is not None:
            pytest.fail(f"compress ended before pass 2 began:\n{proc.communicate()[1]}")
        time.sleep(0.01)
    proc.kill()
    pytest.fail("pass 2 did not begin within 180 s")


def _children(proc):
    try:
        return psutil.Process(proc.pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _reap(children, timeout=20):
    """Wait for processes the test started (indirectly) to end; kill (by pid) and report any that do not."""
    _, alive = psutil.wait_procs(children, timeout=timeout)
    for p in alive:
        p.kill()
    return alive


@pytest.mark.parametrize("how, exit_code, line", [
    ("SIGTERM to the process", 143, "error: interrupted (SIGTERM)"),
    ("SIGINT to the process group", 130, "error: interrupted"),  # what Ctrl-C in a terminal does
])
def test_interrupt_in_pass_2_cleans_up(long_raw, tmp_path, how, exit_code, line):
    before = tree_hash(long_raw)
    out = tmp_path / "out.zarr"
    proc = _start_compress(long_raw, out)
    _wait_for_pass_2(proc, out)
    children = _children(proc)
    if how.endswith("group"):
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == exit_code, stderr
    assert stderr.strip().splitlines()[-1] == line and error_lines(stderr) == [line], stderr
    assert "Traceback" not in stderr  # neither the CLI nor its workers died mid-write
    # No output, no .out.zarr.scratch-* / .partial-*; pass 1's checkpoint stays for --resume (btfdist.runtime.checkpoint).
    assert os.listdir(tmp_path) == [".out.zarr.checkpoint"]
    assert (tmp_path / ".out.zarr.checkpoint" / "run.json").is_file()
    assert tree_hash(long_raw) == before
    assert not _reap(children), "the LocalCluster's workers outlived the command"


def test_interrupts_at_several_points_of_pass_2_print_no_traceback(long_raw, tmp_path):
    # Issue 19 item 10: distributed's AssertionError traceback before "error: interrupted". A race between the
    # signal and the pass's futures, so several runs, each interrupted at another point of pass 2 (with worker
    # processes), by Ctrl-C and by SIGTERM in turn; none may print a traceback, nor leave one in its log.
    before = tree_hash(long_raw)
    for i, delay in enumerate((0.1, 0.4, 1.0)):
        folder = tmp_path / f"run{i}"
        folder.mkdir()
        out = folder / "out.zarr"
        proc = _start_compress(long_raw, out)
        _wait_for_pass_2(proc, out)
        children = _children(proc)
        time.sleep(delay)
        sigint = i % 2 == 0
        if sigint:
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=120)
        if proc.returncode == 0:   # pass 2 ended before the signal came: nothing to check in this run
            continue
        line = "error: interrupted" if sigint else "error: interrupted (SIGTERM)"
        assert (proc.returncode, error_lines(stderr)) == (130 if sigint else 143, [line]), stderr
        assert "Traceback" not in stderr and "AssertionError" not in stderr, stderr
        for log in re.findall(r"\(log: (\S+)\)", stderr):
            assert "AssertionError" not in Path(log).read_text(), log
        assert os.listdir(folder) == [".out.zarr.checkpoint"]
        assert not _reap(children), "the LocalCluster's workers outlived the command"
    assert tree_hash(long_raw) == before


def test_the_run_after_a_sigkill_removes_its_leftovers(long_raw, tmp_path):
    out = tmp_path / "out.zarr"
    proc = _start_compress(long_raw, out)
    scratch = _wait_for_pass_2(proc, out)
    children = _children(proc)
    proc.kill()  # no cleanup can run: the scratch store stays
    proc.communicate(timeout=60)
    _reap(children)  # the workers exit when their parent goes away
    assert hidden_siblings(out) == sorted([scratch, ".out.zarr.checkpoint"])   # the checkpoint is for --resume
    writer = json.loads((tmp_path / scratch / ".btfdist-writer").read_text())
    assert writer["pid"] == proc.pid and writer["host"] == socket.gethostname()

    # The resumed run removes the dead writer's scratch, keeps (and uses) the checkpoint, and removes it once
    # the output is committed.
    result = cli("compress", long_raw, out, "-k", "2", "--iters", "1", "--workers", "1", "--resume")
    assert result.exit_code == 0, result.stderr
    warning = [ln for ln in result.stderr.splitlines() if ln.startswith("warning:")]
    assert warning == [f"warning: removed 1 leftover(s) of an earlier interrupted run (pid {proc.pid}): {scratch}"], \
        result.stderr
    assert os.listdir(tmp_path) == ["out.zarr"]


_KILL_BETWEEN_RENAMES = """
import os, signal, sys
from pathlib import Path
from btfdist.synth.materials import write_synthetic

out = Path(sys.argv[1])
real_rename = os.rename

def rename(src, dst):
    real_rename(src, dst)
    if Path(src) == out:  # the old store was just moved aside: die before the new one takes its place
        os.kill(os.getpid(), signal.SIGKILL)

os.rename = rename
write_synthetic(out, "lambert", 4, seed=1, overwrite=True)
"""


def test_a_kill_between_the_renames_of_an_overwrite_loses_nothing(tmp_path):
    out = tmp_path / "out.zarr"
    assert cli("synth", out, "--size", "4", "--material", "lambert").exit_code == 0
    before = tree_hash(out)
    killed = subprocess.run([sys.executable, "-c", _KILL_BETWEEN_RENAMES, str(out)], capture_output=True, text=True,
                            timeout=120)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert not out.exists()  # the worst moment: the output is only in .out.zarr.old-*
    assert any(n.startswith(".out.zarr.old-") for n in hidden_siblings(out))

    result = cli("synth", out, "--size", "4", "--material", "lambert")  # the next write to it, no --overwrite
    assert "restored" in result.stderr and "removed 2 leftover(s)" in result.stderr, result.stderr
    assert result.exit_code == 1 and "already exists" in error_lines(result.stderr)[0]
    assert tree_hash(out) == before  # the last good copy is back
    assert os.listdir(tmp_path) == ["out.zarr"]


# --------------------------------------------------------------------------------------------------------
# a full disk (a file-size limit makes writes fail with EFBIG)


def _file_size_limit(limit: int):
    def apply():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of a signal; the cluster's workers inherit it
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


def test_full_disk_in_pass_2(tmp_path, rng):
    shape = (9, 9, 3, 16, 64)
    raw = write_btf(raw_dataset(rng, shape), tmp_path / "raw.zarr")  # one chunk: W's chunk is 1024 x 8 floats
    before = tree_hash(raw)
    out = tmp_path / "out.zarr"
    # (--oversample 0: pass 1's checkpoint file, ~18 KB, fits the limit; W's 32 KB chunk does not)
    result = run_cli("compress", raw, out, "-k", "8", "--iters", "1", "--oversample", "0", "--workers", "1",
                     preexec_fn=_file_size_limit(24 * 1024), w_scratch=True)
    assert result.returncode == 1, result.stderr
    errors = error_lines(result.stderr)
    assert len(errors) == 1 and result.stderr.strip().splitlines()[-1] == errors[0]
    assert "File too large" in errors[0]
    # No output and no half file; the checkpoint folder of the failed run stays (for --resume once there is room).
    assert sorted(os.listdir(tmp_path)) == [".out.zarr.checkpoint", "raw.zarr"] and tree_hash(raw) == before
    assert not [p for p in (tmp_path / ".out.zarr.checkpoint").iterdir() if ".tmp-" in p.name]


def test_full_disk_while_exporting(tmp_path, rng):
    comp = _compressed(tmp_path, rng)
    write_compressed(compressed_dataset(rng, (3, 4, 3, 64, 64), k=8), comp, overwrite=True)  # 4096 x 9 per channel
    out = tmp_path / "c.btf"
    result = run_cli("export-dfmf", comp, out, preexec_fn=_file_size_limit(64 * 1024))
    assert result.returncode == 1, result.stderr
    assert error_lines(result.stderr) == [result.stderr.strip().splitlines()[-1]]
    assert "File too large" in result.stderr
    assert os.listdir(tmp_path) == ["c.zarr"]


# --------------------------------------------------------------------------------------------------------
# two writers of one output


def _writers_race(tmp_path, rng, monkeypatch):
    """Writer A moves the old store aside; writer B commits in that moment; then A tries to rename."""
    out = tmp_path / "out.zarr"
    write_btf(raw_dataset(rng), out)
    a = write_btf(raw_dataset(rng).assign_attrs(writer="A"), out, overwrite=True, compute=False)
    b = write_btf(raw_dataset(rng).assign_attrs(writer="B"), out, overwrite=True, compute=False)
    real_rename = os.rename
    state = {"b": None}

    def rename(src, dst):
        real_rename(src, dst)
        if Path(src) == out and state["b"] is None:  # A just moved the old store aside
            try:
                state["b"] = b.compute()
            except FileExistsError as err:
                state["b"] = err

    monkeypatch.setattr(os, "rename", rename)
    try:
        a.compute()
        state["a"] = "ok"
    except FileExistsError as err:
        state["a"] = err
    monkeypatch.undo()
    return out, state


def test_two_writers_racing_leave_one_intact_store(tmp_path, rng, monkeypatch):
    out, state = _writers_race(tmp_path, rng, monkeypatch)
    assert state["b"] == out  # B found no store (A had moved it aside) and renamed its own into place
    assert "another writer" in str(state["a"])  # A lost, cleanly
    assert open_btf(out).attrs["writer"] == "B"
    assert os.listdir(tmp_path) == ["out.zarr"]  # in particular no .out.zarr.old-* holding the first store


# --------------------------------------------------------------------------------------------------------
# the pieces: waiting for running tasks, the markers, the file mode


def _slow_write(path):
    time.sleep(1.5)
    Path(path).write_text("written after the failure")
    return 1


def _fail_soon():
    time.sleep(0.3)
    raise RuntimeError("block 7 failed")


def test_a_failed_pass_returns_only_once_its_tasks_stopped(tmp_path):
    """Removing a scratch store right after the error must not race a task still writing into it."""
    import dask
    from distributed import Client, LocalCluster

    from btfdist.runtime import progress

    late = tmp_path / "late.txt"
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        slow = dask.delayed(_slow_write, pure=False)(str(late))
        fail = dask.delayed(_fail_soon, pure=False)()
        with pytest.raises(RuntimeError, match="block 7 failed"):
            progress.compute(client, [slow, fail], label="pass 2", prefix="x", n_blocks=2, block_bytes=1, show=False)
        assert late.exists()  # the slow task had finished when compute raised: nothing writes any more


def _temporary(out: Path, kind: str, **writer) -> Path:
    folder = out.with_name(f".{out.name}.{kind}-{os.urandom(6).hex()}")
    (folder / out.name).mkdir(parents=True)
    (folder / out.name / "zarr.json").write_text("{}")
    if writer:
        (folder / ".btfdist-writer").write_text(json.dumps(writer))
    return folder


def test_clean_leftovers_removes_only_what_dead_writers_of_this_host_left(tmp_path):
    from btfdist.errors import LeftoverWarning
    from btfdist.io.output import clean_leftovers

    out = tmp_path / "out.zarr"
    out.mkdir()
    finished = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(finished.stdout)
    me = psutil.Process()
    host = socket.gethostname()
    dead = [_temporary(out, kind, host=host, pid=dead_pid, process_started=0.0) for kind in ("partial", "scratch")]
    reused = _temporary(out, "old", host=host, pid=os.getpid(), process_started=me.create_time() - 3600)
    kept = [
        _temporary(out, "partial", host=host, pid=os.getpid(), process_started=me.create_time()),  # running
        _temporary(out, "scratch", host="another-host", pid=dead_pid, process_started=0.0),  # cannot tell
        _temporary(out, "old"),  # no marker: not ours to judge
        _temporary(tmp_path / "other.zarr", "partial", host=host, pid=dead_pid, process_started=0.0),  # other output
    ]
    with pytest.warns(LeftoverWarning, match=r"removed 3 leftover\(s\) of an earlier interrupted run"):
        removed = clean_leftovers(out)
    assert sorted(removed) == sorted(dead + [reused])  # a reused pid is not the writer
    assert all(p.exists() for p in kept) and not any(p.exists() for p in removed)
    assert out.is_dir() and not list(out.iterdir())  # out was present: no old copy was put back over it


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_exported_file_gets_the_mode_open_gives(tmp_path, rng, umask):
    comp = _compressed(tmp_path, rng)
    out = tmp_path / "c.btf"
    previous = os.umask(umask)
    try:
        result = cli("export-dfmf", comp, out)
    finally:
        os.umask(previous)
    assert result.exit_code == 0, result.stderr
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask  # as open(path, "w") creates it, not mkstemp's 0600


def test_an_interrupted_write_leaves_nothing(tmp_path, rng):
    """KeyboardInterrupt inside a chunk write: the partial store goes, the old store stays."""
    import dask.array as da

    out = _raw(tmp_path, rng, "out.zarr")
    before = tree_hash(out)

    def interrupt(block, block_info=None):
        if block_info[None]["chunk-location"][3] == 1:
            raise KeyboardInterrupt
        return block

    ds = raw_dataset(rng)
    ds["btf"] = (ds["btf"].dims, da.from_array(ds["btf"].values, chunks=(3, 4, 3, 4, 6)).map_blocks(
        interrupt, dtype=np.float32, meta=np.empty((0,) * 5, np.float32)))
    with pytest.raises(KeyboardInterrupt):
        write_btf(ds, out, tile=(4, 6), overwrite=True)
    assert tree_hash(out) == before
    assert os.listdir(tmp_path) == ["out.zarr"] and all_hidden(tmp_path) == []
