"""The chunk-file reader against zarr-python: bit-identical blocks for every layout it accepts, the same
one-line errors for damaged chunks, "chunk missing" for absent ones (whatever the fill value), and a clean
refusal (None) for layouts it does not read."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr

from _helpers import cli
from btfdist.io.chunks import ChunkStore, zstd_content_size, zstd_frame_problem
from btfdist.model.layout import make_dataset
from btfdist.io.stores import write_btf
from btfdist.synth.lowrank import write_lowrank
from btfdist.errors import StoreReadError
from btfdist.io.checked import checked_variable
from btfdist.graph import plan_blocks

# (view, light, channel, y, x): edges on both texel axes for the tiles below
SHAPE = (3, 4, 3, 11, 9)


def _store(tmp, rng, *, tile, dtype="float32", compressor="none", name="raw.zarr"):
    nv, nl, nc, ny, nx = SHAPE
    data = rng.uniform(0.1, 1.0, SHAPE).astype(np.float32)
    ds = make_dataset(data, np.linspace(0, 60, nv), np.zeros(nv), np.linspace(0, 75, nl), np.linspace(-90, 90, nl))
    return write_btf(ds, tmp / name, tile=tile, dtype=dtype, compressor=compressor)


def _zarr_matrix(path):
    a = zarr.open_array(str(Path(path) / "btf"), mode="r")[...]
    return a.reshape(-1, a.shape[3], a.shape[4])


LAYOUTS = [
    # tile (y, x), dtype, compressor
    ((2, 9), "float32", "none"),    # whole rows, last band short (11 = 5 * 2 + 1)
    ((3, 4), "float32", "zstd"),    # pieces of rows, edges on y and x
    ((1, 9), "float16", "none"),    # float16 on disk, one row per chunk
    ((4, 5), "float16", "zstd"),
    ((11, 9), "float32", "zstd"),   # one chunk
]


@pytest.mark.parametrize("tile,dtype,compressor", LAYOUTS)
@pytest.mark.parametrize("max_columns", [18, 40, 99])
def test_blocks_are_bit_identical_to_zarr(tmp_path, rng, tile, dtype, compressor, max_columns):
    path = _store(tmp_path, rng, tile=tile, dtype=dtype, compressor=compressor)
    store = ChunkStore.open(path)
    assert store is not None and store.codec == compressor and store.dtype == np.dtype(dtype)
    ref = _zarr_matrix(path)
    for block in plan_blocks(*[(tile[i],) * (SHAPE[3 + i] // tile[i]) + ((SHAPE[3 + i] % tile[i],)
                                                                        if SHAPE[3 + i] % tile[i] else ())
                               for i in range(2)], max_columns):
        got = store.read_block(block.y, block.x, threads=3)
        want = ref[:, block.y, block.x].reshape(ref.shape[0], -1)
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)


def test_lowrank_store_reads_back_through_zarr(tmp_path):
    path = write_lowrank(tmp_path / "lr.zarr", size=(10, 7), directions=4, rank=5, tile=(3, 7), noise=0.01,
                         compressor="zstd", backend="numpy")
    store = ChunkStore.open(path)
    ref = _zarr_matrix(path).reshape(store.n_rows, -1)
    np.testing.assert_array_equal(store.read_block(slice(0, 10), slice(0, 7)), ref)
    # The noiseless part has rank 5 about the mean: singular value 6 is at the noise level.
    s = np.linalg.svd(ref - ref.mean(axis=1, keepdims=True), compute_uv=False)
    assert s[4] > 10 * s[5]


def test_unsupported_layouts_fall_back(tmp_path, rng):
    path = _store(tmp_path, rng, tile=(2, 9))
    meta_file = path / "btf" / "zarr.json"
    meta = json.loads(meta_file.read_text())
    for codecs in ([{"name": "bytes", "configuration": {"endian": "big"}}],
                   [{"name": "transpose", "configuration": {"order": [4, 3, 2, 1, 0]}}, meta["codecs"][0]],
                   meta["codecs"] + [{"name": "gzip", "configuration": {"level": 1}}],
                   [{"name": "sharding_indexed", "configuration": {}}]):
        meta_file.write_text(json.dumps({**meta, "codecs": codecs}))
        assert ChunkStore.open(path) is None, codecs
    assert ChunkStore.open(tmp_path / "nothing.zarr") is None


@pytest.mark.parametrize("compressor", ["none", "zstd"])
def test_missing_chunk_is_an_error_for_both_readers(tmp_path, rng, compressor):
    path = _store(tmp_path, rng, tile=(3, 4), compressor=compressor)
    (path / "btf" / "c" / "0" / "0" / "0" / "1" / "2").unlink()
    store = ChunkStore.open(path)
    with pytest.raises(StoreReadError, match=r"chunk btf/c/0/0/0/1/2 .*chunk missing"):
        store.read_block(slice(3, 6), slice(0, 9))
    store.read_block(slice(0, 3), slice(0, 9))   # other blocks still read
    with pytest.raises(StoreReadError, match=r"chunk missing: btf/c/0/0/0/1/2"):
        checked_variable(path).compute()


def test_missing_chunk_with_fill_value_zero(tmp_path, rng, scheduler_file):
    """A store we did not write: zarr's default fill value 0 would turn a lost chunk into zeros."""
    data = rng.uniform(0.1, 1.0, SHAPE).astype(np.float32)
    ds = make_dataset(data, np.linspace(0, 60, 3), np.zeros(3), np.linspace(0, 75, 4), np.linspace(-90, 90, 4))
    path = tmp_path / "foreign.zarr"
    ds.to_zarr(path, zarr_format=3, consolidated=False,
               encoding={"btf": {"chunks": (3, 4, 3, 4, 9), "fill_value": 0.0}})
    shutil.rmtree(path / "btf" / "c" / "0" / "0" / "0" / "1")
    assert np.all(zarr.open_array(str(path / "btf"))[..., 4:8, :] == 0)   # what zarr alone would hand us
    with pytest.raises(StoreReadError, match="chunk missing"):
        ChunkStore.open(path).read_block(slice(4, 8), slice(0, 9))
    with pytest.raises(StoreReadError, match="chunk missing"):
        checked_variable(path).compute()
    out = tmp_path / "out.zarr"
    for reader in ("auto", "zarr"):
        r = cli("compress", path, out, "-k", "2", "--scheduler-file", scheduler_file, "--reader", reader)
        assert r.exit_code == 1 and "chunk missing" in r.stderr, r.output
        assert not out.exists()


@pytest.mark.parametrize("compressor,damage", [
    ("none", lambda b: b[:-4]),                       # short file
    ("none", lambda b: b + b"extra"),                 # long file
    ("zstd", lambda b: b[: len(b) // 2]),             # truncated frame
    ("zstd", lambda b: b"\0" * len(b)),               # not a frame
    ("zstd", lambda b: b[:12] + bytes(x ^ 0xFF for x in b[12:40]) + b[40:]),   # corrupted payload
])
def test_damaged_chunk_is_one_store_read_error(tmp_path, rng, compressor, damage):
    path = _store(tmp_path, rng, tile=(3, 4), compressor=compressor)
    chunk = path / "btf" / "c" / "0" / "0" / "0" / "2" / "1"
    chunk.write_bytes(damage(chunk.read_bytes()))
    with pytest.raises(StoreReadError, match=r"chunk btf/c/0/0/0/2/1 .*the store is damaged"):
        ChunkStore.open(path).read_block(slice(6, 9), slice(0, 9))


def test_zstd_content_size():
    import numcodecs

    for n in (0, 1, 255, 256, 65791, 70000, 5_000_000):
        assert zstd_content_size(numcodecs.Zstd(level=0).encode(bytes(n))) == n
    assert zstd_content_size(b"not a frame") is None


@pytest.mark.parametrize("kind", ["zeros", "noise", "mixed"])   # RLE, raw and compressed blocks
def test_zstd_frame_walk(rng, kind):
    import numcodecs

    n = 700_000
    data = {"zeros": np.zeros(n, np.uint8), "noise": rng.integers(0, 256, n, dtype=np.uint8),
            "mixed": np.repeat(rng.integers(0, 4, n // 64, dtype=np.uint8), 64)}[kind]
    for checksum in (False, True):
        frame = numcodecs.Zstd(level=0, checksum=checksum).encode(data.tobytes())
        assert zstd_frame_problem(frame) is None
        assert "truncated" in zstd_frame_problem(frame[:-1]) or "frame is" in zstd_frame_problem(frame[:-1])
        assert zstd_frame_problem(frame + b"\0") is not None
        assert zstd_frame_problem(b"\0" * len(frame)) == "not a zstd frame"


def test_compress_reads_chunks_and_agrees_with_zarr_reader(tmp_path, rng, scheduler_file):
    path = _store(tmp_path, rng, tile=(2, 9), compressor="zstd")
    results = {}
    for reader in ("auto", "zarr"):
        out = tmp_path / f"{reader}.zarr"
        r = cli("compress", path, out, "-k", "3", "--block-cols", "36", "--scheduler-file", scheduler_file,
                "--reader", reader, "--json")
        assert r.exit_code == 0, r.output
        summary = json.loads(r.stdout)
        assert summary["parameters"]["reader"] == ("chunks" if reader == "auto" else "zarr")
        results[reader] = zarr.open_group(str(out), mode="r")
    # The same bytes reach the same kernels in the same order: the factors agree to the last bit.
    for name in ("U", "S", "V", "mean"):
        np.testing.assert_array_equal(results["auto"][name][...], results["zarr"][name][...])


@pytest.mark.gpu
@pytest.mark.parametrize("tile,dtype,compressor", LAYOUTS)
def test_device_blocks_are_bit_identical_to_zarr(tmp_path, rng, tile, dtype, compressor, monkeypatch):
    import btfdist.io.chunks as chunks

    monkeypatch.setattr(chunks, "GPU_BATCH_BYTES", 3 * ChunkStore.open(
        _store(tmp_path, rng, tile=tile, dtype=dtype, compressor=compressor, name="probe.zarr")).chunk_nbytes)
    path = _store(tmp_path, rng, tile=tile, dtype=dtype, compressor=compressor)
    store = ChunkStore.open(path)
    ref = _zarr_matrix(path)
    ny, nx = SHAPE[3:]
    got = store.read_block(slice(0, ny), slice(0, nx), device=True)   # several batches of 3 chunks
    assert type(got).__module__.startswith("cupy")
    np.testing.assert_array_equal(got.get(), ref.reshape(ref.shape[0], -1))


@pytest.mark.gpu
@pytest.mark.parametrize("damage", [lambda b: b[: len(b) // 2], lambda b: b"\0" * len(b)])
def test_device_damaged_zstd_chunk(tmp_path, rng, damage):
    path = _store(tmp_path, rng, tile=(3, 4), compressor="zstd")
    chunk = path / "btf" / "c" / "0" / "0" / "0" / "2" / "1"
    chunk.write_bytes(damage(chunk.read_bytes()))
    with pytest.raises(StoreReadError, match="the store is damaged"):
        ChunkStore.open(path).read_block(slice(6, 9), slice(0, 9), device=True)


@pytest.mark.gpu
def test_a_thread_that_decoded_zstd_on_the_gpu_ends_cleanly(tmp_path):
    """Each reader thread holds its own stream and nvCOMP codec; when the thread ends both are released, and
    the codec must go first (nvCOMP 6.0 crashed the process with SIGSEGV when its stream went before it)."""
    import subprocess
    import sys

    code = ("import pathlib, sys, threading, cupy\n"
            "from btfdist.runtime.gpu import _tiny_store\n"
            "from btfdist.io.chunks import ChunkStore\n"
            "store = ChunkStore.open(_tiny_store(pathlib.Path(sys.argv[1]), 'float32', 'zstd'))\n"
            "out = []\n"
            "t = threading.Thread(target=lambda: out.append(float(store.read_block(slice(0, 8), slice(0, 4), "
            "device=True).sum())))\n"
            "t.start(); t.join(); print(len(out))\n")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "1", (r.returncode, r.stdout, r.stderr[-2000:])
