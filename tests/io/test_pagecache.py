"""Page-cache dropping for the from-disk measurements (issue 22): ``posix_fadvise(POSIX_FADV_DONTNEED)`` on
every chunk file, checked with ``mincore`` and against util-linux's ``fincore`` where it is installed."""

import mmap
import os
import shutil
import subprocess

import numpy as np
import pytest

from btfdist.io.pagecache import drop, files_of, residency
from btfdist.io.stores import write_btf
from _helpers import raw_dataset


def _disk_backed(path) -> bool:
    """False on a memory file system (tmpfs, ramfs), whose pages cannot be dropped."""
    out = subprocess.run(["stat", "-f", "-c", "%T", str(path)], capture_output=True, text=True)
    return out.returncode == 0 and out.stdout.strip() not in ("tmpfs", "ramfs")


@pytest.fixture
def store(tmp_path, rng):
    if not _disk_backed(tmp_path):
        pytest.skip(f"{tmp_path} is on a memory file system: its pages cannot leave the cache")
    return write_btf(raw_dataset(rng, (3, 4, 3, 64, 48)), tmp_path / "raw.zarr", tile=(16, 48))


def _fincore_pages(path) -> int:
    out = subprocess.run(["fincore", "--bytes", "--noheadings", "--raw", "--output", "PAGES", str(path)],
                         capture_output=True, text=True, check=True)
    return int(out.stdout.split()[0])


def test_drop_empties_the_cache_and_a_read_fills_it(store):
    chunks = files_of(store / "btf" / "c")
    assert len(chunks) == 4                      # 64 x 48 texels in 16 x 48 tiles
    for f in files_of(store):                    # read every file: all its pages are cached
        f.read_bytes()
    before = residency(store)
    assert before.files == len(files_of(store)) and before.nbytes == sum(f.stat().st_size for f in files_of(store))
    assert before.pages == sum(-(-f.stat().st_size // mmap.PAGESIZE) for f in files_of(store))
    assert before.resident == before.pages
    after = drop(store)
    assert after.pages == before.pages and after.resident == 0 and after.fraction == 0.0
    chunks[0].read_bytes()                       # one chunk read back: exactly its pages return
    again = residency(store)
    assert again.resident == -(-chunks[0].stat().st_size // mmap.PAGESIZE)


@pytest.mark.skipif(shutil.which("fincore") is None, reason="util-linux fincore is not installed")
def test_mincore_agrees_with_fincore(store):
    chunk = files_of(store / "btf" / "c")[0]
    chunk.read_bytes()
    assert residency(chunk).resident == _fincore_pages(chunk) > 0
    drop(chunk)
    assert residency(chunk).resident == _fincore_pages(chunk) == 0


def test_dirty_pages_are_written_back_then_dropped(tmp_path):
    if not _disk_backed(tmp_path):
        pytest.skip("memory file system")
    path = tmp_path / "dirty.bin"
    data = np.random.default_rng(0).integers(0, 255, 4 * mmap.PAGESIZE + 100, dtype=np.uint8).tobytes()
    with open(path, "wb") as f:                  # written, not synced: dirty pages
        f.write(data)
    assert drop(path).resident == 0
    assert path.read_bytes() == data             # nothing lost by the drop


def test_empty_files_and_folders_count_nothing(tmp_path):
    (tmp_path / "empty").write_bytes(b"")
    (tmp_path / "sub").mkdir()
    r = residency(tmp_path)
    assert (r.files, r.pages, r.resident, r.nbytes, r.fraction) == (1, 0, 0, 0, 0.0)


def test_a_missing_store_is_an_error(tmp_path):
    assert files_of(tmp_path / "nothing") == []
    with pytest.raises(FileNotFoundError):
        os.stat(tmp_path / "nothing")
