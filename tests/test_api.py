"""compress() and evaluate() end to end on real LocalClusters and real Zarr stores."""

import os

import dask
import dask.array as da
import numpy as np
import pytest
import xarray as xr
from distributed import Client, LocalCluster

import btfdist
from _helpers import LOW_RANK_SHAPE, low_rank_btf, tree_hash
from _reference import orthonormality_error, rounding_factor, sine_angle, tol
from btfdist.model.layout import make_dataset
from btfdist.io.stores import write_btf
from btfdist.linalg import abrdf_rmse, block_pca, reconstruct

SHAPE = LOW_RANK_SHAPE   # view, light, channel, y, x: m = 60, n = 480


@pytest.fixture
def raw_store(tmp_path, rng):
    M, ds = low_rank_btf(rng)
    path = write_btf(ds, tmp_path / "raw.zarr", tile=(4, 20))
    return M, path


def test_compress_equals_in_memory_block_pca(client, raw_store, tmp_path):
    M, raw = raw_store
    before = tree_hash(raw)
    out = btfdist.compress(raw, tmp_path / "c.zarr", k=6, client=client, block_cols=160)
    assert tree_hash(raw) == before, "the input store must not change"
    m, n = M.shape
    U = out.U.values.reshape(m, 6)
    V = out.V.values.reshape(n, 6)
    S, mean = out.S.values, out["mean"].values.reshape(m)
    ref = block_pca(M, 6, block_cols=160)
    bound = tol(np.float32, rounding_factor(m, n), np.abs(M).max())
    np.testing.assert_allclose(S, ref.S, rtol=0, atol=bound)
    assert sine_angle(U, ref.U) <= bound / 0.1
    assert orthonormality_error(U) <= tol(np.float32, rounding_factor(m, 6))
    assert orthonormality_error(V) <= tol(np.float32, rounding_factor(n, 6), 10 / S.min())
    approx = reconstruct(mean.astype(np.float64), U.astype(np.float64), S.astype(np.float64), V.astype(np.float64))
    assert np.abs(M - approx).max() <= bound * 4
    attrs = out.attrs
    assert attrs["parameters"]["k"] == 6 and attrs["parameters"]["n_blocks"] == 3
    reads = 1 if attrs["parameters"]["one_read"]["kept"] else 2   # blocks kept between the passes: one read
    assert attrs["passes_over_data"] == 2 and attrs["bytes_read"] == reads * M.nbytes
    assert set(attrs["timings_s"]) >= {"pass1_fit", "pass2_project", "total"}
    assert attrs["error_report"]["abrdf_rmse"] == pytest.approx(abrdf_rmse(M, approx), rel=0.05, abs=1e-6)
    assert out.U.dims == ("view", "light", "channel", "component") and out.V.dims == ("y", "x", "component")
    # evaluate recomputes the error from the stored factors, out of core
    report = btfdist.evaluate(raw, tmp_path / "c.zarr", client=client)
    assert report["abrdf_rmse"] == pytest.approx(abrdf_rmse(M, approx), rel=1e-3, abs=1e-7)
    assert report["captured_energy"] > 1 - 1e-9
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".c.zarr")], "no temporaries left"


def test_in_memory_result_without_output_path(client, raw_store):
    M, raw = raw_store
    out = btfdist.compress(xr.open_zarr(raw, consolidated=False), k=4, client=client)
    assert out.V.shape == (24, 20, 4) and isinstance(out.V.data, np.ndarray)


def test_existing_output_is_refused_and_kept(client, raw_store, tmp_path):
    _, raw = raw_store
    target = tmp_path / "exists.zarr"
    btfdist.compress(raw, target, k=3, client=client)
    before = tree_hash(target)
    with pytest.raises(FileExistsError, match="already exists; pass overwrite=True"):
        btfdist.compress(raw, target, k=3, client=client)
    assert tree_hash(target) == before
    btfdist.compress(raw, target, k=4, client=client, overwrite=True)
    assert xr.open_zarr(target, consolidated=False).S.size == 4


@pytest.mark.parametrize("k, match", [(0, "at least 1"), (61, r"larger than min\(m, n\)")])
def test_bad_k(client, raw_store, tmp_path, k, match):
    _, raw = raw_store
    with pytest.raises(ValueError, match=match):
        btfdist.compress(raw, tmp_path / "bad.zarr", k=k, client=client)
    assert not (tmp_path / "bad.zarr").exists()


def test_failure_in_a_task_leaves_no_output(client, tmp_path, rng):
    M, ds = low_rank_btf(rng)
    data = ds["btf"].values.copy()
    data[1, 2, 0, 13, 7] = np.inf
    raw = write_btf(ds.assign(btf=(ds["btf"].dims, data)), tmp_path / "inf.zarr", tile=(4, 20))
    with pytest.raises(ValueError, match=r"\+Inf at view 1, light 2, channel 0, texel y=13, x=7"):
        btfdist.compress(raw, tmp_path / "out.zarr", k=3, client=client)
    # No output, and no checkpoint: a failure on the input takes back the one the run made (btfdist.runtime.checkpoint).
    assert sorted(p.name for p in tmp_path.iterdir()) == ["inf.zarr"]


def _peak_rss():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return None


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="peak RSS read from /proc (Linux)")
def test_out_of_core_store_four_times_a_workers_memory(tmp_path):
    limit = 400 * 2**20
    m, ny, nx = 600, 1104, 640          # 600 x 706560 float32 = 1.70 GB: 4.04 times one worker's limit
    rank = 8
    rng = np.random.default_rng(5)
    basis = np.linalg.qr(rng.standard_normal((m, rank)))[0] * np.logspace(1, 0, rank)
    mean = rng.uniform(1, 2, m)

    def tile(block_info=None):
        (y0, y1), (x0, x1) = block_info[None]["array-location"][3:]
        r = np.random.default_rng([y0, x0])
        coef = r.standard_normal((rank, (y1 - y0) * (x1 - x0)))
        cols = mean[:, None] + basis @ coef + 0.01 * r.standard_normal((m, coef.shape[1]))
        return cols.astype(np.float32).reshape(1, 1, m, y1 - y0, x1 - x0)

    data = da.map_blocks(tile, dtype=np.float32, chunks=((1,), (1,), (m,), (16,) * (ny // 16), (nx,)))
    ds = make_dataset(data, [0.0], [0.0], [0.0], [0.0], channels=[f"c{i}" for i in range(m)])
    with dask.config.set(scheduler="threads", num_workers=2):
        raw = write_btf(ds, tmp_path / "big.zarr", tile=(16, nx))   # 24.6 MB chunks
    nbytes = m * ny * nx * 4
    assert nbytes >= 4 * limit
    # No spilling and no pausing: a worker that outgrows its limit is killed, and the job fails at once.
    config = {"distributed.worker.memory.target": False, "distributed.worker.memory.spill": False,
              "distributed.worker.memory.pause": False, "distributed.worker.memory.terminate": 0.98,
              "distributed.scheduler.allowed-failures": 0}
    with dask.config.set(config), LocalCluster(n_workers=2, threads_per_worker=1, memory_limit=limit,
                                               processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as c:
        baseline = c.run(_peak_rss)
        out = btfdist.compress(raw, tmp_path / "c.zarr", k=rank, client=c)
        peaks = c.run(_peak_rss)
        restarts = [w for w in cluster.workers.values() if w.status.name != "running"]
    assert not restarts
    for addr, peak in peaks.items():
        assert peak < limit, f"worker {addr} peaked at {peak / 2**20:.0f} MiB over its {limit / 2**20:.0f} MiB limit"
    assert out.attrs["parameters"]["n_blocks"] >= 4
    assert out.attrs["error_report"]["relative_frobenius_error"] < 0.02
    print("peak RSS per worker (MiB):", {a: round(p / 2**20) for a, p in peaks.items()},
          "baseline:", {a: round(p / 2**20) for a, p in baseline.items()})


def test_default_blocks_use_every_worker_thread(client, raw_store, tmp_path):
    # 480 texels in 6 chunks of 80 on 2 one-thread workers: memory alone would allow one block.
    M, raw = raw_store
    out = btfdist.compress(raw, tmp_path / "c.zarr", k=4, client=client)
    assert out.attrs["parameters"]["n_blocks"] >= 2
    assert out.attrs["parameters"]["largest_block_cols"] <= 240
    report = btfdist.evaluate(raw, tmp_path / "c.zarr", client=client)
    assert report["n_blocks"] >= 2


def test_uneven_chunks_make_as_many_blocks_as_workers(client, tmp_path, rng):
    # 22 rows in chunks of 6, 6, 6 and 4 on 2 single-thread workers: the even split (11 rows) is no chunk
    # boundary, and filling blocks up to it left blocks of 6, 6 and 10 rows (two merge levels, 16 rows on one
    # worker); widened to 12 rows there are two blocks of 12 and 10.
    shape = (4, 5, 3, 22, 20)
    M, ds = low_rank_btf(rng, shape)
    raw = write_btf(ds, tmp_path / "raw.zarr", tile=(6, 20))
    out = btfdist.compress(raw, tmp_path / "c.zarr", k=4, client=client)
    params = out.attrs["parameters"]
    assert params["n_blocks"] == 2 and params["largest_block_cols"] == 12 * 20
    m, n = M.shape
    approx = reconstruct(out["mean"].values.reshape(m).astype(np.float64), out.U.values.reshape(m, 4).astype(np.float64),
                         out.S.values.astype(np.float64), out.V.values.reshape(n, 4).astype(np.float64))
    mean = M.mean(axis=1, dtype=np.float64)
    u, sv, vt = np.linalg.svd(M.astype(np.float64) - mean[:, None], full_matrices=False)
    np.testing.assert_allclose(out.S.values, sv[:4], rtol=0, atol=tol(np.float32, rounding_factor(m, n), np.abs(M).max()))
    # the rank-6 data keeps two components beyond k = 4 (singular values 0.25 and 0.1 below 0.63): the error
    # is the exact truncation's
    exact = abrdf_rmse(M, reconstruct(mean, u[:, :4], sv[:4], vt[:4].T))
    assert abrdf_rmse(M, approx) == pytest.approx(exact, rel=1e-3)


@pytest.mark.parametrize("host, threads, total, n, expected", [
    (16 * 2**30, 1, 1, 13924, 27275),    # one thread: memory alone (0.5 * 16 GiB / (4 copies * 19683 * 4 B))
    (16 * 2**30, 1, 2, 13924, 6962),     # two threads in the cluster: two blocks
    (16 * 2**30, 2, 8, 13924, 1740),     # eight threads
    (600 * 2**20, 1, 2, 13924, 998),     # memory is the bound
    (600 * 2**20, 2, 2, 13924, 499),     # two threads of one worker share its memory
    (None, 1, 4, 10, 64),                # never below 2k columns, even for tiny data
    (16 * 2**30, 1, 64, 10, 64),         # more threads than texels: 2k
])
def test_auto_block_columns_on_numbers(host, threads, total, n, expected):
    assert btfdist.graph.blocks.auto_block_columns(19683, 32, 4, host, threads, n_columns=n, total_threads=total) == expected


def test_evaluate_budget_is_its_bytes_per_value():
    # evaluate's task holds the float32 block and four float64 temporaries: 40 B a value, 2.5x compress's.
    cols = btfdist.graph.blocks.auto_block_columns(19683, 32, 1, 16 * 2**30, copies=btfdist.graph.blocks.EVALUATE_BYTES_PER_VALUE)
    assert cols == int(0.5 * 16 * 2**30 / (40 * 19683))


def test_a_store_opened_by_a_relative_path_reads_from_another_directory(raw_store, tmp_path, monkeypatch):
    M, raw = raw_store
    monkeypatch.chdir(raw.parent)
    ds = btfdist.open_btf(raw.name)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)            # where a `dask worker` started in another directory runs its tasks
    with dask.config.set(scheduler="threads"):
        values = ds["btf"].values
    np.testing.assert_array_equal(values.reshape(M.shape), M)
    from btfdist.io.stores import absolute

    assert absolute(os.path.relpath(raw, elsewhere)) == raw


@pytest.mark.parametrize("read_whole", [True, False])   # a small V read at once, a large one chunk by chunk
def test_written_v_is_checked_against_pass_2(client, raw_store, tmp_path, read_whole, monkeypatch):
    from btfdist.errors import WrittenDataError
    from btfdist.io import compressed
    from btfdist.io.compressed import check_written_v, v_norm_tolerance

    if not read_whole:
        monkeypatch.setattr(compressed, "V_READ_WHOLE_BYTES", -1)

    M, raw = raw_store
    out = tmp_path / "c.zarr"
    ds = btfdist.compress(raw, out, k=6, client=client, block_cols=160)
    S = ds["S"].values
    sq = (ds["V"].values.astype(np.float64) ** 2).sum(axis=(0, 1))
    bound = v_norm_tolerance(S, np.float32)
    assert np.all(np.abs(sq - 1) <= bound) and np.all(bound < 1e-3), "the bound holds and is not vacuous"
    check_written_v(out, S, np.float32)
    # A chunk of V that this process cannot read (written elsewhere, or lost) reads back as fill values.
    chunk = sorted(p for p in (out / "V" / "c").rglob("*") if p.is_file())[0]
    chunk.unlink()
    with pytest.raises(WrittenDataError, match=r"V as read back from .*c.zarr does not match pass 2: component 0 "
                                               r"has squared norm .*, expected 1"):
        check_written_v(out, S, np.float32)


# --------------------------------------------------------------------------------------------------------
# a Client already current (notebooks): errors raised inside the run reach the caller as they are


def _clients_in_this_process():
    from distributed.client import _global_clients

    return sorted(id(c) for c in _global_clients.values() if c.status == "running")


def test_an_error_inside_compress_with_a_current_client_is_raised_as_it_is(client, tmp_path, rng):
    """With a Client current and no ``client=``, a ValueError raised inside the run (NaN in the data, seen by
    a block task) reaches the caller unchanged; no second cluster is started (the bug: the lookup of the
    current client swallowed it and `generator didn't stop after throw()` came out instead)."""
    _, ds = low_rank_btf(rng)
    ds["btf"][1, 2, 0, 3, 4] = np.nan
    raw = write_btf(ds, tmp_path / "nan.zarr", tile=(4, 20))
    with client.as_current():
        before = _clients_in_this_process()
        with pytest.raises(ValueError, match=r"1 non-finite value\(s\); the first is NaN at view 1, light 2"):
            btfdist.compress(raw, tmp_path / "c.zarr", k=3, block_cols=160)
        assert _clients_in_this_process() == before, "compress started a cluster of its own"
        # the same client still serves the next call
        out = btfdist.compress(ds.where(np.isfinite(ds["btf"]), 0.5), k=3, block_cols=160)
    assert out.sizes["component"] == 3
    assert not (tmp_path / "c.zarr").exists()


def test_an_error_inside_evaluate_with_a_current_client_is_raised_as_it_is(client, tmp_path, rng):
    """evaluate the same way: raw data holding a NaN fails in its evaluate-block task with the value's place
    (before, the report came back with NaN errors and no error at all), the current client serves on."""
    _, ds = low_rank_btf(rng)
    clean = write_btf(ds, tmp_path / "raw.zarr", tile=(4, 20))
    ds["btf"][1, 2, 0, 3, 4] = np.nan
    dirty = write_btf(ds, tmp_path / "nan.zarr", tile=(4, 20))
    out = btfdist.compress(clean, tmp_path / "c.zarr", k=3, client=client, block_cols=160)
    with client.as_current():
        before = _clients_in_this_process()
        with pytest.raises(ValueError, match=r"1 non-finite value\(s\); the first is NaN at view 1, light 2, "
                                             r"channel 0, texel y=3, x=4"):
            btfdist.evaluate(dirty, out)
        assert _clients_in_this_process() == before, "evaluate started a cluster of its own"
        assert btfdist.evaluate(clean, out)["abrdf_rmse"] >= 0
