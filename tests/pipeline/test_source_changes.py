"""An input that changes under a run, or between a run and its resume (issue 19, items 4 and 6).

A store rewritten while compress reads it (as ``btfdist synth --overwrite`` does: a new store renamed into
place) gave a model mixed from two data sets with exit 0; a store whose chunks were replaced by other data
with ``cp -p`` (same names, sizes and modification times) was resumed from blocks of the old data. Both fail
now with one line, leave nothing behind, and never touch the input.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from _helpers import (BIN_W_SCRATCH, assert_one_error_line, env_with, hidden_siblings, low_rank_btf, run_cli,
                      tree_hash)

from btfdist.io.stores import write_btf
from btfdist.model.layout import make_dataset
from btfdist.runtime.checkpoint import Checkpoint, checkpoint_path


def _env(tmp_path):
    logs = tmp_path.parent / f"{tmp_path.name}-logs"
    logs.mkdir(exist_ok=True)
    return env_with(logs)


def _data(seed: int):
    _, ds = low_rank_btf(np.random.default_rng(seed))
    return ds


def _write(ds, path, overwrite=False):
    return write_btf(ds, path, tile=(4, 20), overwrite=overwrite)     # 6 chunks of 80 texels


SLOW = ["-k", "4", "--iters", "5000", "--tol", "0", "--block-cols", "80", "--workers", "1",
        "--threads-per-worker", "1"]


def _start(raw, out, tmp_path, *extra):
    return subprocess.Popen([*BIN_W_SCRATCH, "compress", str(raw), str(out), *SLOW, *extra], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env(tmp_path), start_new_session=True)


def _wait_for(predicate, proc, timeout=240):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        if proc.poll() is not None:
            pytest.fail(f"compress ended early:\n{proc.communicate()[1]}")
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    pytest.fail("timed out")


@pytest.mark.timeout(600)
def test_an_input_rewritten_in_pass_1_fails_the_run(tmp_path):
    raw = _write(_data(5), tmp_path / "raw.zarr")
    out = tmp_path / "out.zarr"
    ck = Checkpoint(checkpoint_path(out))
    proc = _start(raw, out, tmp_path)
    try:
        _wait_for(lambda: any(n.startswith("block-") for n in ck.names()), proc)
        _write(_data(6), raw, overwrite=True)          # what `btfdist synth raw.zarr --overwrite` does
        after = tree_hash(raw)
        _, stderr = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 1, stderr
    assert_one_error_line(stderr, rf"error: {raw} changed while it was compressed \(its files were rewritten; found "
                                  r"after pass 1\): the passes may have read different data, so nothing was written")
    assert sorted(os.listdir(tmp_path)) == ["raw.zarr"]   # no output, no checkpoint of mixed blocks
    assert tree_hash(raw) == after


@pytest.fixture(scope="module")
def long_raw(tmp_path_factory):
    """A raw store whose compress runs a second or more in pass 2: 96 blocks of one chunk each."""
    nv, nl, nc, ny, nx = 9, 9, 3, 96, 64
    data = np.random.default_rng(5).uniform(0.1, 1.0, (nv, nl, nc, ny, nx)).astype(np.float32)
    ds = make_dataset(data, np.linspace(0, 80, nv), np.zeros(nv), np.linspace(0, 80, nl), np.zeros(nl))
    return ds


@pytest.mark.timeout(600)
def test_an_input_rewritten_in_pass_2_fails_the_run(tmp_path, long_raw):
    raw = write_btf(long_raw, tmp_path / "raw.zarr", tile=(1, 64))
    out = tmp_path / "out.zarr"
    proc = subprocess.Popen([*BIN_W_SCRATCH, "compress", str(raw), str(out), "-k", "2", "--iters", "1", "--workers",
                             "1", "--threads-per-worker", "1", "--block-cols", "64"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env(tmp_path), start_new_session=True)
    try:
        def in_pass_2():
            scratch = [n for n in hidden_siblings(out) if ".scratch-" in n]
            return bool(scratch) and (tmp_path / scratch[0] / "W.zarr" / "c").exists()

        _wait_for(in_pass_2, proc)
        other = long_raw.copy(data={"btf": long_raw["btf"].values[::-1].copy()})   # same sizes, other data
        write_btf(other, raw, tile=(1, 64), overwrite=True)
        after = tree_hash(raw)
        _, stderr = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 1, stderr
    assert_one_error_line(stderr, rf"error: {raw} changed while it was compressed \(its files were rewritten; found "
                                  r"before the output was committed\)")
    assert sorted(os.listdir(tmp_path)) == ["raw.zarr"]
    assert tree_hash(raw) == after


def _copy_p(src: Path, dst: Path) -> None:
    """``cp -p`` of every file of ``src`` over the same file of ``dst`` (modification times kept)."""
    for path in sorted(p for p in src.rglob("*") if p.is_file()):
        shutil.copy2(path, dst / path.relative_to(src))


def _interrupted_checkpoint(raw, out, tmp_path) -> Checkpoint:
    ck = Checkpoint(checkpoint_path(out))
    proc = _start(raw, out, tmp_path)
    _wait_for(lambda: len([n for n in ck.names() if n.startswith("block-")]) >= 2, proc)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    from btfdist.errors import LeftoverWarning
    from btfdist.io.output import clean_leftovers

    with pytest.warns(LeftoverWarning):
        clean_leftovers(out)          # its scratch folder (the next command would remove it, with a warning line)
    return ck


@pytest.mark.timeout(600)
def test_resume_refuses_blocks_of_other_data_copied_with_cp_p(tmp_path):
    raw = _write(_data(5), tmp_path / "raw.zarr")
    other = _write(_data(6), tmp_path / "other" / "raw.zarr")
    sizes = {p.relative_to(raw): p.stat().st_size for p in raw.rglob("*") if p.is_file()}
    assert sizes == {p.relative_to(other): p.stat().st_size for p in other.rglob("*") if p.is_file()}
    out = tmp_path / "out.zarr"
    ck = _interrupted_checkpoint(raw, out, tmp_path)
    saved = {n: tree_hash(ck.folder / f"{n}.npz") for n in ck.names()}
    mtimes = {p: p.stat().st_mtime_ns for p in raw.rglob("*") if p.is_file()}
    _copy_p(other, raw)                                   # other data, same names and sizes...
    for path, ns in mtimes.items():
        os.utime(path, ns=(ns, ns))                       # ...and the old modification times
    changed = tree_hash(raw)
    r = run_cli("compress", raw, out, *SLOW, "--resume", env=_env(tmp_path))
    assert r.returncode == 1, r.stderr
    assert_one_error_line(r.stderr, rf"the checkpoint {ck.folder} is of another run \(data '[0-9a-f]+' then, "
                                    r"'[0-9a-f]+' now\): resume with the same options")
    assert {n: tree_hash(ck.folder / f"{n}.npz") for n in ck.names()} == saved   # kept for the right data
    assert tree_hash(raw) == changed and not out.exists()
    shutil.rmtree(tmp_path / "other")
    assert sorted(os.listdir(tmp_path)) == [".out.zarr.checkpoint", "raw.zarr"]


@pytest.mark.timeout(900)
def test_resume_accepts_the_same_data_restored_from_a_copy(tmp_path):
    raw = _write(_data(5), tmp_path / "raw.zarr")
    backup = tmp_path / "backup"
    shutil.copytree(raw, backup, copy_function=shutil.copy2)
    out = tmp_path / "out.zarr"
    ck = _interrupted_checkpoint(raw, out, tmp_path)
    done = len(ck.names())
    shutil.rmtree(raw)
    shutil.copytree(backup, raw, copy_function=shutil.copy)   # restored: new files, new times, the same bytes
    r = run_cli("compress", raw, out, *SLOW, "--resume", "--json", env=_env(tmp_path), timeout=600)
    assert r.returncode == 0, r.stderr
    import json

    loaded = json.loads(r.stdout)["parameters"]["checkpoint"]
    assert loaded["resumed"] and loaded["blocks_loaded"] + loaded["merges_loaded"] >= 1 and done >= 2
    assert xr.open_zarr(out, consolidated=False)["S"].size == 4
