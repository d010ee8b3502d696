"""The checkpoint folder is an output like every other (issue 19, items 1, 3 and 9).

Run as users run it: the ``btfdist`` command (in a subprocess where the process is the point: signals, a second
writer, worker memory; else through click's CliRunner on the same error path), real stores on disk. Each
case asserts the exit status, the one ``error:`` line, that every input is intact (hashed) and that nothing
is left behind (the folder's entries, hidden ones included, listed before and after).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from _helpers import BIN, assert_one_error_line, cli, env_with, low_rank_btf, run_cli, tree_hash

from btfdist.errors import CheckpointError
from btfdist.io.stores import write_btf
from btfdist.linalg.eigenspace import Eigenspace
from btfdist.runtime.checkpoint import Checkpoint, checkpoint_path

def _snapshot(folder: Path) -> dict:
    return {p.name: tree_hash(p) for p in folder.iterdir()}


def _env(tmp_path):
    logs = tmp_path.parent / f"{tmp_path.name}-logs"
    logs.mkdir(exist_ok=True)
    return env_with(logs)


def _raw(folder: Path, name="raw.zarr", tile=(4, 20)) -> Path:
    _, ds = low_rank_btf(np.random.default_rng(5))
    return write_btf(ds, folder / name, tile=tile)        # 24 x 20 texels: 6 chunks of 80


# --------------------------------------------------------------------------------------------------------
# item 1: an input, a link or a foreign folder where the checkpoint would go


def test_an_input_named_like_the_checkpoint_is_refused_and_kept(tmp_path):
    """`btfdist synth .out.zarr.checkpoint`, then compress it to out.zarr: the input was deleted whole (exit 0)."""
    raw = _raw(tmp_path, ".out.zarr.checkpoint")
    before = _snapshot(tmp_path)
    r = cli("compress", raw, tmp_path / "out.zarr", "-k", "4", "--workers", "1")
    assert r.exit_code == 1, r.stderr
    assert_one_error_line(r.stderr, r"refusing to use .*/\.out\.zarr\.checkpoint as the checkpoint of .*out\.zarr: "
                                    r"it is the input .*\.out\.zarr\.checkpoint$")
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("flags", [(), ("--overwrite",), ("--resume",)])
def test_a_link_at_the_checkpoint_is_refused_and_its_target_untouched(tmp_path, flags):
    """A planted link made compress write run.json and block-*.npz into its target (here: the input)."""
    raw = _raw(tmp_path)
    (tmp_path / ".out.zarr.checkpoint").symlink_to(raw)
    before = _snapshot(tmp_path)
    r = cli("compress", raw, tmp_path / "out.zarr", "-k", "4", "--workers", "1", *flags)
    assert r.exit_code == 1, r.stderr
    assert_one_error_line(r.stderr, r"refusing to use .*\.out\.zarr\.checkpoint as the checkpoint of .*: it is a "
                                    r"symbolic link \(to .*raw\.zarr\); btfdist keeps checkpoints only in a folder it "
                                    r"made: remove the link$")
    assert _snapshot(tmp_path) == before           # the link, its target (the input), nothing added


def test_a_folder_btfdist_did_not_make_is_not_discarded_by_overwrite(tmp_path):
    raw = _raw(tmp_path)
    folder = tmp_path / ".out.zarr.checkpoint"
    folder.mkdir()
    (folder / "run.json").write_text("{}")
    (folder / "notes.txt").write_text("mine")
    before = _snapshot(tmp_path)
    r = cli("compress", raw, tmp_path / "out.zarr", "-k", "4", "--workers", "1", "--overwrite")
    assert r.exit_code == 1, r.stderr
    assert_one_error_line(r.stderr, r"\.out\.zarr\.checkpoint as the checkpoint of .*: it holds files btfdist does "
                                    r"not write there \(notes\.txt\); move them out first$")
    assert _snapshot(tmp_path) == before


def test_remove_deletes_only_the_files_btfdist_wrote(tmp_path):
    ck = Checkpoint(tmp_path / ".out.zarr.checkpoint")
    ck.start({"k": 1})
    ck.save("block-0", Eigenspace(3, np.zeros(4), np.eye(4)[:, :2], np.array([2.0, 1.0]), 5.0, (4,)))
    (ck.folder / "later.txt").write_text("someone else's")      # arrived after the check
    with pytest.warns(UserWarning, match="kept .*holds files btfdist did not write"):
        ck.remove()
    assert sorted(os.listdir(ck.folder)) == ["later.txt"]


def test_a_worker_does_not_follow_a_link_planted_after_the_check(tmp_path):
    ck = Checkpoint(tmp_path / ".out.zarr.checkpoint")
    ck.start({"k": 1})
    victim = tmp_path / "victim"
    victim.mkdir()
    os.rename(ck.folder, tmp_path / "moved")
    ck.folder.symlink_to(victim)
    with pytest.raises(CheckpointError, match="replaced by a symbolic link"):
        ck.save("block-0", Eigenspace(3, np.zeros(4), np.eye(4)[:, :2], np.array([2.0, 1.0]), 5.0, (4,)))
    assert list(victim.iterdir()) == []


# --------------------------------------------------------------------------------------------------------
# item 3: a refused run leaves no checkpoint; a live writer is not an interrupted one


def test_a_run_refused_for_its_memory_limit_leaves_no_checkpoint(tmp_path):
    raw = _raw(tmp_path, tile=(24, 20))     # one chunk: one block of 480 texels x 60 rows
    before = tree_hash(raw)
    out = tmp_path / "out.zarr"
    # The limit lets the worker start (~125 MiB) but not hold a block beside it at 80 %.
    r = run_cli("compress", raw, out, "-k", "4", "--workers", "1", "--threads-per-worker", "200",
                "--memory-limit", "170MiB", env=_env(tmp_path))
    assert r.returncode == 1, r.stderr
    assert_one_error_line(r.stderr, r"needs a memory limit of at least .* but has 170\.00 MiB: raise --memory-limit")
    assert sorted(os.listdir(tmp_path)) == ["raw.zarr"] and tree_hash(raw) == before
    again = run_cli("compress", raw, out, "-k", "4", "--workers", "1", env=_env(tmp_path))   # not blocked
    assert again.returncode == 0, again.stderr
    assert sorted(os.listdir(tmp_path)) == ["out.zarr", "raw.zarr"]


# About 3.5 s per block of 80 texels here (1.2 s per 4000 iterations, one core): long enough for three
# refusals while the first run holds its second block, short enough that its interrupt does not wait long.
SLOW = ["-k", "4", "--iters", "12000", "--tol", "0"]


def _slow_compress(raw, out, tmp_path, *extra):
    return subprocess.Popen([str(BIN), "compress", str(raw), str(out), *SLOW,
                             "--block-cols", "80", "--workers", "1", "--threads-per-worker", "1", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(tmp_path),
                            start_new_session=True)


def _wait_for(predicate, proc, timeout=180):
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
def test_a_second_writer_is_refused_while_the_first_runs(tmp_path):
    raw = _raw(tmp_path)
    out = tmp_path / "out.zarr"
    ck = Checkpoint(checkpoint_path(out))
    first = _slow_compress(raw, out, tmp_path)
    try:
        _wait_for(lambda: any(n.startswith("block-") for n in ck.names()), first)
        saved = set(ck.names())
        for flags in [(), ("--overwrite",), ("--resume",)]:
            # In this process (CliRunner): a refusal is quick, and the first run must still be running after
            # all three (a subprocess each took long enough on a loaded machine for it to finish first).
            assert first.poll() is None, "the first run ended before the refusals were tried"
            r = cli("compress", raw, out, *SLOW, "--block-cols", "80", "--workers", "1", *flags)
            assert r.exit_code == 1, r.stderr
            line = assert_one_error_line(r.stderr, rf"{out} is being written by a running btfdist \(pid {first.pid} "
                                                   rf"on .*\), which uses the checkpoint .*\.out\.zarr\.checkpoint: "
                                                   # records that reach this process's loggers meanwhile
                                                   # make the line name the run's log (in CI: asyncio's
                                                   # "Future exception was never retrieved", a timeout of
                                                   # another client in the test process)
                                                   r"wait for it to end, or stop it first( \(log: .*\))?$")
            assert "interrupted" not in line
            assert saved <= set(ck.names()), "the live run's checkpoint lost files"
        os.killpg(first.pid, signal.SIGINT)
        _, stderr = first.communicate(timeout=300)   # its running block finishes first
        assert first.returncode == 130, stderr
        assert stderr.strip().splitlines()[-1] == "error: interrupted"
    finally:
        if first.poll() is None:
            os.killpg(first.pid, signal.SIGKILL)
            first.communicate()
    # Interrupted now: its marker is gone and the next run is told to resume it.
    assert not (ck.folder / ".btfdist-writer").exists() and saved <= set(ck.names())
    r = run_cli("compress", raw, out, *SLOW, "--workers", "1", env=_env(tmp_path))
    assert r.returncode == 1, r.stderr
    assert_one_error_line(r.stderr, r"has a checkpoint of an interrupted run .*: continue it with --resume")
    assert sorted(os.listdir(tmp_path)) == [".out.zarr.checkpoint", "raw.zarr"]


# --------------------------------------------------------------------------------------------------------
# item 9: damaged checkpoint files


@pytest.mark.timeout(600)
def test_damaged_checkpoint_files_are_named_and_only_they_recomputed(tmp_path):
    raw = _raw(tmp_path)
    before = tree_hash(raw)
    reference = tmp_path / "reference.zarr"
    args = ["-k", "4", "--iters", "300", "--tol", "0", "--block-cols", "80", "--workers", "1"]
    r = run_cli("compress", raw, reference, *args, "--no-checkpoint", env=_env(tmp_path))
    assert r.returncode == 0, r.stderr
    out = tmp_path / "out.zarr"
    ck = Checkpoint(checkpoint_path(out))
    proc = subprocess.Popen([str(BIN), "compress", str(raw), str(out), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env(tmp_path), start_new_session=True)
    # Pass 1 done (the root of the merge tree saved): kill it all, as a power cut would.
    _wait_for(lambda: "node-0-5" in ck.names(), proc)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    for node in [n for n in ck.names() if n.startswith("node-")]:
        (ck.folder / f"{node}.npz").unlink()       # so that the resume loads the blocks themselves
    assert ck.names() == [f"block-{i}" for i in range(6)]
    block = ck.folder / "block-2.npz"
    block.write_bytes(block.read_bytes()[:-100])   # truncated
    (ck.folder / "run.json").write_bytes(b"\x00\xff not json")
    r = run_cli("compress", raw, out, *args, "--resume", "--json", env=_env(tmp_path), timeout=400)
    assert r.returncode == 0, r.stderr
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert any(f"{ck.folder / 'run.json'} is damaged" in w and "restored from the run record" in w
               for w in warnings), r.stderr
    assert any(f"the checkpoint file {block} is damaged" in w and "it is recomputed" in w for w in warnings), r.stderr
    assert "Traceback" not in r.stderr
    loaded = json.loads(r.stdout)["parameters"]["checkpoint"]
    assert loaded == {"resumed": True, "blocks_loaded": 5, "merges_loaded": 0}
    result, expected = xr.open_zarr(out, consolidated=False), xr.open_zarr(reference, consolidated=False)
    for var in ("U", "S", "V", "mean"):
        np.testing.assert_array_equal(result[var].values, expected[var].values, err_msg=var)
    assert sorted(os.listdir(tmp_path)) == ["out.zarr", "raw.zarr", "reference.zarr"]
    assert tree_hash(raw) == before
