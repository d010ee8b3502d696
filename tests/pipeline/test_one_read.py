"""One read when the data fits (issue 22): blocks kept in the workers' memory between pass 1 and pass 2.

The kept path is the GPU's code path with NumPy blocks: a ``read-block`` task per block whose result stays in
worker memory, the pass-1 task and the pass-2 task both taking it. Pass 1 centres a kept float32 block in
place (no centred copy), as it centres a block it read itself, and pass 2 measures those centred values, which
is what it makes of a block it reads again; so the compressed BTF is bit-identical to the two-read run's at the
same blocks.
"""

import tracemalloc

import dask
import numpy as np
import pytest
import zarr
from dask.sizeof import sizeof
from distributed import Client, LocalCluster

import btfdist
from _helpers import low_rank_btf
from btfdist import profiling
from btfdist.graph.blocks import KEEP_DEVICE_COPIES, KEEP_HOST_COPIES, Block, keep_block_columns, plan_keep
from btfdist.graph.compress import KeptBlock, _eigenspace, _project
from btfdist.io.stores import write_btf

FIELDS = ("U", "S", "V", "mean")


def _compress(client, raw, out, **options):
    client.run(profiling.enable)
    client.run(profiling.snapshot, reset=True)
    try:
        ds = btfdist.compress(raw, out, k=6, client=client, overwrite=True, **options).load()
        stages = client.run(profiling.snapshot, reset=True)
    finally:
        client.run(profiling.enable, False)
    reads = sum(s.get("read block", {}).get("count", 0) for s in stages.values())
    return ds, reads


@pytest.fixture(scope="module")
def raw_store(tmp_path_factory):
    _, ds = low_rank_btf(np.random.default_rng(22))
    return write_btf(ds, tmp_path_factory.mktemp("one-read") / "raw.zarr", tile=(4, 20))


@pytest.mark.parametrize("workers, reader, dtype", [
    (1, "auto", "float32"),    # one worker holds every block; chunk files read by the task itself
    (2, "auto", "float32"),    # blocks spread over two workers: each project task runs where its block is
    (2, "zarr", "float32"),    # zarr-python reads through dask's cube slices (the read task concatenates them)
    (1, "auto", "float64"),    # float64 blocks are kept as plain arrays, centred into a copy
])
def test_one_read_is_bit_identical_to_two_reads(tmp_path, raw_store, workers, reader, dtype):
    with LocalCluster(n_workers=workers, threads_per_worker=1, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        two, reads_two = _compress(client, raw_store, tmp_path / "two.zarr", block_cols=160, keep_blocks="never",
                                   reader=reader, dtype=dtype)
        one, reads_one = _compress(client, raw_store, tmp_path / "one.zarr", block_cols=160, reader=reader,
                                   dtype=dtype)
    n_blocks = one.attrs["parameters"]["n_blocks"]
    assert n_blocks == 3
    assert (reads_two, reads_one) == (2 * n_blocks, n_blocks)        # every block read once, not twice
    record = one.attrs["parameters"]["one_read"]
    assert record["kept"] and record["where"] == "host" and record["mode"] == "auto"
    assert record["reason"].startswith("kept in worker memory")
    assert not two.attrs["parameters"]["one_read"]["kept"]
    assert one.attrs["bytes_read"] * 2 == two.attrs["bytes_read"]
    for name in FIELDS:
        np.testing.assert_array_equal(one[name].values, two[name].values, err_msg=name)
    assert one.attrs["error_report"] == two.attrs["error_report"]


def test_read_twice_when_the_rule_says_the_blocks_do_not_fit(tmp_path, raw_store):
    # A spill threshold of a millionth of the memory limit: nothing fits, not even narrower blocks.
    with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None) as cluster, \
            Client(cluster) as client, dask.config.set({"distributed.worker.memory.target": 1e-6}):
        ds, reads = _compress(client, raw_store, tmp_path / "c.zarr", block_cols=160)
        forced, forced_reads = _compress(client, raw_store, tmp_path / "f.zarr", block_cols=160, keep_blocks="always")
    record = ds.attrs["parameters"]["one_read"]
    assert not record["kept"] and record["reason"].startswith("read twice: ") and " > " in record["reason"]
    assert reads == 2 * ds.attrs["parameters"]["n_blocks"]
    assert forced.attrs["parameters"]["one_read"]["kept"] and "beyond" in forced.attrs["parameters"]["one_read"]["reason"]
    assert forced_reads == forced.attrs["parameters"]["n_blocks"]
    for name in FIELDS:
        np.testing.assert_array_equal(ds[name].values, forced[name].values, err_msg=name)
    # The rule's verdict is in the written store's attrs too.
    assert zarr.open_group(str(tmp_path / "c.zarr"), mode="r").attrs["parameters"]["one_read"] == record


def test_kept_blocks_are_freed_after_the_run(tmp_path, raw_store):
    with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        ds, _ = _compress(client, raw_store, tmp_path / "c.zarr", block_cols=160)
        assert ds.attrs["parameters"]["one_read"]["kept"]
        held = client.run(lambda dask_worker: [k for k in dask_worker.data if str(k).startswith("read-block")])
    assert held == {addr: [] for addr in held}


def test_v_in_one_pass_keeps_nothing(tmp_path, raw_store):
    with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        ds, reads = _compress(client, raw_store, tmp_path / "c.zarr", block_cols=160, v="one-pass")
    record = ds.attrs["parameters"]["one_read"]
    assert not record["kept"] and record["reason"].startswith("read once: V in one pass")
    assert reads == ds.attrs["parameters"]["n_blocks"]


def _block_pass_1(data, block):
    return _eigenspace(data, block, (10, 10, 3), 4, 3, 0, "numpy", np.dtype(np.float32), False, 20, None,
                       "randomized", False)


def test_a_kept_block_is_centred_in_place_once_and_projected_as_read_again():
    rng = np.random.default_rng(5)
    m, s = 2000, 4000   # 32 MB: the task's slab buffers (2.5 MiB) and c-column factors are far less
    raw = (rng.uniform(0.5, 1.5, m)[:, None] + rng.standard_normal((m, 8)) @ rng.standard_normal((8, s))
           ).astype(np.float32)
    block = Block(0, slice(0, 40), slice(0, 100))
    read = _block_pass_1(raw.copy(), block)            # a block the task read itself (owned)
    kept = KeptBlock(raw.copy())
    assert sizeof(kept) == raw.nbytes                  # what the worker's memory accounting sees
    tracemalloc.start()
    try:
        first = _block_pass_1(kept, block)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # In place: the task's memory stays far below the block's (a centred copy would be all of it).
    assert peak < raw.nbytes / 4, peak
    assert kept.moments is not None and kept.moments.stopped is None
    assert sizeof(kept) == raw.nbytes + 8 * m          # and its row means
    np.testing.assert_array_equal(kept.moments.mean, read.mean)
    assert not np.array_equal(kept.matrix, raw)        # centred
    centred = kept.matrix.copy()
    again = _block_pass_1(kept, block)                 # a task run twice does not centre twice
    np.testing.assert_array_equal(kept.matrix, centred)
    for space in (first, again):
        for name in ("mean", "U", "S", "energy"):
            np.testing.assert_array_equal(getattr(space, name), getattr(read, name), err_msg=name)
    # Pass 2 of the kept block (centred values) is pass 2 of the block read again from the store.
    mean = read.mean * (1 + 1e-4)
    U = np.linalg.qr(rng.standard_normal((m, 4)))[0]
    from_kept = _project(kept, block, mean, U, "numpy", np.dtype(np.float32), False, True)
    from_store = _project(raw.copy(), block, mean, U, "numpy", np.dtype(np.float32), False, True)
    W_k, R_k, terms_k, resid_k = from_kept
    W_s, R_s, terms_s, resid_s = from_store
    for a, b in ((W_k, W_s), (R_k, R_s), (resid_k, resid_s)):
        np.testing.assert_array_equal(a, b)
    assert terms_k == terms_s


def test_a_kept_block_that_stopped_pass_1_is_refused_by_pass_2():
    raw = np.ones((50, 400), np.float32)
    raw[30, 7] = np.nan
    block = Block(0, slice(0, 4), slice(0, 100))
    kept = KeptBlock(raw)
    with pytest.raises(ValueError, match="NaN"):
        _block_pass_1(kept, block)
    assert kept.moments.stopped == "non-finite"
    with pytest.raises(ValueError, match="centred moments"):
        _project(kept, block, np.ones(50), np.eye(50, 2), "numpy", np.dtype(np.float32), False, True)


GB = 10**9


@pytest.mark.parametrize("sizes, workers, threads, memory, device, fraction, keep", [
    ([5 * GB] * 2, 1, 2, 80 * GB, True, 0.7, True),      # 10 kept + 2 threads x 2 copies x 5 = 30 <= 56
    ([10 * GB] * 4, 1, 2, 80 * GB, True, 0.7, False),    # 40 + 40 = 80 > 56
    ([10 * GB] * 4, 4, 1, 80 * GB, True, 0.7, True),     # one block a worker: 10 + 20 = 30 <= 56
    ([10 * GB] * 3, 2, 1, 40 * GB, True, 0.7, False),    # ceil(3 / 2) = 2 blocks on the fullest: 20 + 20 > 28
    ([1 * GB] * 6, 1, 1, 20 * GB, False, 0.6, True),     # host, 3 copies: 6 + 3 = 9 <= 12
    ([1 * GB] * 6, 1, 1, 10 * GB, False, 0.6, False),    # 9 > 6
    ([1 * GB] * 6, 1, 1, None, False, 0.6, False),       # no memory limit: the rule cannot tell
])
def test_keep_rule_table(sizes, workers, threads, memory, device, fraction, keep):
    plan = plan_keep(sizes, workers=workers, threads=threads, memory=memory, device=device, fraction=fraction)
    per_worker = -(-len(sizes) // workers)
    copies = KEEP_DEVICE_COPIES if device else KEEP_HOST_COPIES
    assert plan.kept_bytes == per_worker * max(sizes)
    assert plan.working_bytes == threads * copies * max(sizes)
    assert plan.keep == keep == (bool(memory) and plan.kept_bytes + plan.working_bytes <= fraction * memory)
    assert plan.record()["kept"] == plan.keep


def test_keep_rule_modes():
    sizes = [10 * GB] * 8
    assert not plan_keep(sizes, workers=1, threads=1, memory=1e15, device=True, mode="never").keep
    forced = plan_keep(sizes, workers=1, threads=1, memory=GB, device=True, mode="always")
    assert forced.keep and "beyond" in forced.reason
    with pytest.raises(ValueError, match="keep_blocks must be one of auto, always, never"):
        plan_keep(sizes, workers=1, threads=1, memory=GB, device=True, mode="sometimes")


@pytest.mark.parametrize("workers, threads, device", [(1, 1, True), (1, 2, True), (2, 2, True), (3, 1, False)])
def test_narrower_blocks_fit_the_rule(workers, threads, device):
    m, itemsize, n = 27075, 4, 262144
    total, memory = n * m * itemsize, 64e9
    cols = keep_block_columns(total, m * itemsize, workers=workers, threads=threads, memory=memory, device=device)
    assert cols > 0
    n_blocks = -(-n // cols)
    sizes = [cols * m * itemsize] * (n_blocks - 1) + [(n - cols * (n_blocks - 1)) * m * itemsize]
    assert plan_keep(sizes, workers=workers, threads=threads, memory=memory, device=device).keep
    wider = int(cols * 1.5)
    n_wide = -(-n // wider)
    assert not plan_keep([wider * m * itemsize] * n_wide, workers=workers, threads=threads, memory=memory,
                         device=device).keep


def test_no_room_for_the_data_means_no_width():
    assert keep_block_columns(100 * GB, 10**5, workers=1, threads=1, memory=80 * GB, device=True) == 0


@pytest.mark.gpu
def test_one_read_on_a_gpu_is_bit_identical(tmp_path, raw_store):
    dask_cuda = pytest.importorskip("dask_cuda")

    with dask_cuda.LocalCUDACluster(dashboard_address=None, threads_per_worker=2) as cluster, \
            Client(cluster) as client:
        two, reads_two = _compress(client, raw_store, tmp_path / "two.zarr", block_cols=160, keep_blocks="never")
        one, reads_one = _compress(client, raw_store, tmp_path / "one.zarr", block_cols=160)
    assert one.attrs["parameters"]["backend"] == "cupy"
    assert one.attrs["parameters"]["one_read"]["where"] == "device" and one.attrs["parameters"]["one_read"]["kept"]
    assert reads_two == 2 * reads_one
    for name in FIELDS:
        np.testing.assert_array_equal(one[name].values, two[name].values, err_msg=name)


def test_keep_blocks_on_the_command_line(tmp_path, raw_store):
    import json

    from _helpers import error_lines, run_cli

    bad = run_cli("compress", raw_store, tmp_path / "bad.zarr", "-k", 3, "--keep-blocks", "sometimes")
    assert bad.returncode == 2 and "'sometimes' is not one of 'auto', 'always', 'never'" in bad.stderr
    assert not (tmp_path / "bad.zarr").exists()
    r = run_cli("compress", raw_store, tmp_path / "c.zarr", "-k", 3, "--block-cols", 160, "--workers", 1,
                "--keep-blocks", "never", "--json")
    assert r.returncode == 0, r.stderr
    assert not error_lines(r.stderr)
    summary = json.loads(r.stdout)
    assert summary["parameters"]["one_read"] == {**summary["parameters"]["one_read"], "kept": False, "mode": "never"}
    assert summary["parameters"]["keep_blocks"] == "never"
