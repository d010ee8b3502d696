"""Full disks and file-size limits leave nothing, and say which file in one line (issue 19, items 2 and 11).

Real file systems: a tmpfs mounted for the test (it needs the right to mount; skipped without it), a
read-only remount of it, and ``ulimit -f`` (RLIMIT_FSIZE, so writes fail with EFBIG). Each case asserts the
exit status, the one ``error:`` line, that the inputs are intact (hashed) and that nothing is left behind.
"""

from __future__ import annotations

import asyncio
import errno
import os
import resource
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from _helpers import assert_one_error_line, compressed_dataset, run_cli, tree_hash

from btfdist.errors import LeftoverWarning
from btfdist.io.compressed import write_compressed
import btfdist.io.output as output
from btfdist.io.output import clean_leftovers, write_store


def _file_size_limit(limit: int):
    def apply():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of a signal
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


@pytest.fixture
def tmpfs(tmp_path):
    """A mount point; ``mount(size, read_only=False)`` mounts a tmpfs there (unmounted after the test)."""
    point = tmp_path / "small"
    point.mkdir()
    mounted = []

    def mount(size: str, read_only: bool = False) -> Path:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(point)], capture_output=True)
        if r.returncode:
            pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
        mounted.append(point)
        if read_only:
            subprocess.run(["mount", "-o", "remount,ro", str(point)], check=True)
        return point

    yield mount
    for p in mounted:
        subprocess.run(["umount", str(p)], check=False)


# --------------------------------------------------------------------------------------------------------
# item 2: writes still in flight after the first one failed


def test_writes_in_flight_when_one_fails_are_waited_for(tmp_path, monkeypatch):
    """The first chunk write fails (a full disk), the others are still running: the temporary is removed only
    after they ended, so none of them recreates it."""
    from zarr.storage import LocalStore

    real = LocalStore.set
    chunk_writes = []

    async def set_(self, key, value):
        if "/c/" in f"/{key}":
            chunk_writes.append(key)
            if len(chunk_writes) == 1:
                raise OSError(errno.ENOSPC, "No space left on device")
            await asyncio.sleep(0.3)
        return await real(self, key, value)

    monkeypatch.setattr(LocalStore, "set", set_)
    ds = xr.Dataset({"U": (("a", "b"), np.ones((64, 64), np.float32))})   # in memory: 64 chunks
    with pytest.raises(OSError, match=r"No space left on device \(while writing .*out\.zarr\)"):
        write_store(ds, tmp_path / "out.zarr", encoding={"U": {"chunks": (8, 8)}})
    time.sleep(1.0)   # long after any write still in flight
    assert os.listdir(tmp_path) == []


def _big_dfmf(folder: Path) -> tuple[Path, Path]:
    """A compressed store whose U (81 x 81 x 3 x 120, in memory once imported) has many chunks, as DFMF."""
    from btfdist.io.dfmf import export_dfmf

    comp = folder / "big.zarr"
    write_compressed(compressed_dataset(np.random.default_rng(0), (81, 81, 3, 16, 16), k=120), comp)
    return comp, export_dfmf(xr.open_zarr(comp, consolidated=False), folder / "big.btf")


def test_import_under_a_file_size_limit_leaves_nothing(tmp_path):
    """`ulimit -f` while the in-memory U, S, mean are written: 4 of 4 runs left .OUT.partial-<id>/OUT/U/c/...
    without a writer marker, which no later run removed."""
    comp, src = _big_dfmf(tmp_path)
    before = {p.name: tree_hash(p) for p in tmp_path.iterdir()}
    out = tmp_path / "imported.zarr"
    for _ in range(4):
        r = run_cli("import-dfmf", src, out, preexec_fn=_file_size_limit(64 * 1024))
        assert r.returncode == 1, r.stderr
        assert_one_error_line(r.stderr, rf"File too large \(while writing {out}\)$")
        time.sleep(0.5)
        assert {p.name: tree_hash(p) for p in tmp_path.iterdir()} == before   # nothing added, inputs intact


def test_a_leftover_without_a_marker_is_removed_by_the_next_write(tmp_path):
    out = tmp_path / "out.zarr"
    orphan = tmp_path / ".out.zarr.partial-0123456789ab"
    (orphan / "out.zarr" / "U" / "c" / "3" / "1").mkdir(parents=True)
    (orphan / "out.zarr" / "U" / "c" / "3" / "1" / "1").write_bytes(b"half a chunk")
    foreign = tmp_path / ".out.zarr.scratch-aaaaaaaaaaaa"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("not btfdist's")
    old_unmarked = tmp_path / ".out.zarr.old-bbbbbbbbbbbb"
    (old_unmarked / "out.zarr").mkdir(parents=True)                     # could be someone's only copy
    old = time.time() - 4 * getattr(output, "ORPHAN_AGE_S", 30)
    for p in [*tmp_path.rglob("*")]:
        os.utime(p, (old, old))
    fresh = tmp_path / ".out.zarr.partial-cccccccccccc"
    (fresh / "out.zarr" / "U").mkdir(parents=True)                      # its writer may be about to mark it
    with pytest.warns(LeftoverWarning, match=r"removed 1 leftover\(s\) of an earlier interrupted run \(pid unknown\): "
                                             r"\.out\.zarr\.partial-0123456789ab"):
        assert clean_leftovers(out) == [orphan]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([foreign.name, old_unmarked.name, fresh.name])
    # As users meet it: the next command writing OUT removes it and says so in one line.
    (orphan / "out.zarr").mkdir(parents=True)
    os.utime(orphan / "out.zarr", (old, old))
    os.utime(orphan, (old, old))
    r = run_cli("synth", out, "--size", "4", "--material", "lambert")
    assert r.returncode == 0, r.stderr
    assert "warning: removed 1 leftover(s) of an earlier interrupted run (pid unknown): " \
           ".out.zarr.partial-0123456789ab" in r.stderr
    assert not orphan.exists()


# --------------------------------------------------------------------------------------------------------
# item 11: a full disk in pass 1 names the file; a read-only output folder is found before any work


def test_a_full_disk_in_pass_1_names_the_checkpoint_file_and_leaves_nothing(tmp_path, tmpfs):
    small = tmpfs("1m")
    r = run_cli("synth", tmp_path / "raw.zarr", "--size", "8")
    assert r.returncode == 0, r.stderr
    raw = tmp_path / "raw.zarr"
    before = tree_hash(raw)
    r = run_cli("compress", raw, small / "out.zarr", "-k", "8", "--workers", "1")
    assert r.returncode == 1, r.stderr
    assert_one_error_line(r.stderr, r"No space left on device \(while writing the checkpoint file "
                                    rf"{small}/\.out\.zarr\.checkpoint/block-0\.npz\)")
    assert os.listdir(small) == [] and tree_hash(raw) == before     # the empty checkpoint went too


def test_a_read_only_output_folder_is_found_before_any_work(tmp_path, tmpfs):
    ro = tmpfs("1m", read_only=True)
    r = run_cli("synth", tmp_path / "raw.zarr", "--size", "4", "--material", "lambert")
    assert r.returncode == 0, r.stderr
    raw = tmp_path / "raw.zarr"
    before = tree_hash(raw)
    started = time.monotonic()
    r = run_cli("compress", raw, ro / "out.zarr", "-k", "4", "--workers", "1", "--no-checkpoint")
    assert r.returncode == 1, r.stderr
    assert_one_error_line(r.stderr, rf"^error: cannot write {ro}/out\.zarr: {ro} is on a read-only file system$")
    assert "pass 1" not in r.stderr and "dashboard" not in r.stderr   # before a cluster started
    assert time.monotonic() - started < 60
    assert os.listdir(ro) == [] and tree_hash(raw) == before
