"""Crops and direction subsets end to end on real LocalClusters and real Zarr stores: only the chunks a crop
needs are read, the cropped model reproduces the crop (evaluate and decode follow it), and bad crops fail
before any work."""

import numpy as np
import pytest
from distributed import Client, LocalCluster

import btfdist
from _helpers import CROP_TILE, KNOWN_SHAPE, tiled_spectrum_store
from _reference import rounding_factor, tol


@pytest.fixture(scope="module")
def tiled_raw(tmp_path_factory):
    """Rank-12 data in 4 x 4 texel chunks (4 x 3 = 12 chunks)."""
    return tiled_spectrum_store(tmp_path_factory.mktemp("crop"))


@pytest.fixture(scope="module")
def thread_client():
    """An in-process LocalCluster, so that a test can count the chunk files its tasks read."""
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0") as cluster, \
            Client(cluster) as c:
        yield c


def counting_reads(monkeypatch):
    from btfdist.io.chunks import ChunkStore

    reads = []
    original = ChunkStore._read_file

    def counted(self, ref, into=None):
        data = original(self, ref, into)
        reads.append((ref.path, int(data.nbytes)))
        return data

    monkeypatch.setattr(ChunkStore, "_read_file", counted)
    return reads


@pytest.mark.parametrize("texels, views, lights, chunks", [
    ("3:9,4:12", None, None, 3 * 2),        # rows 3:9 touch chunk rows 0-2, columns 4:12 chunk columns 1-2
    ("4:8,0:4", None, None, 1),            # exactly one chunk
    (None, "1:3", "0,2,4", 12),            # a direction subset reads every chunk (they hold all directions)
    ("0:5,5:6", "0", None, 2 * 1),         # one texel column, 5 rows: 2 chunks
])
def test_crop_reads_only_the_chunks_it_needs(thread_client, tiled_raw, tmp_path, monkeypatch, texels, views,
                                             lights, chunks):
    raw5, path = tiled_raw
    reads = counting_reads(monkeypatch)
    out = btfdist.compress(path, tmp_path / "c.zarr", k=1, client=thread_client, dtype="float64", texels=texels,
                           views=views, lights=lights, block_cols=8)
    chunk_bytes = int(np.prod(KNOWN_SHAPE[:3])) * CROP_TILE[0] * CROP_TILE[1] * 8   # float64 store, uncompressed
    assert len({p for p, _ in reads}) == chunks
    passes = 1 if out.attrs["parameters"]["one_read"]["kept"] else 2   # kept blocks: one read in all
    assert sum(n for _, n in reads) == passes * chunks * chunk_bytes, "each chunk read once per reading pass"
    assert out.attrs["bytes_read"] == passes * chunks * chunk_bytes
    assert out.attrs["crop"]["raw_bytes"] == raw5.nbytes


def test_cropped_model_reproduces_the_crop_and_evaluate_and_decode_follow_it(client, tiled_raw, tmp_path):
    from btfdist.model.decode import decode

    raw5, path = tiled_raw
    views, lights = [0, 2, 3], [1, 4]
    out = btfdist.compress(path, tmp_path / "c.zarr", k=12, client=client, dtype="float64", texels="3:9,4:12",
                           views="0,2:4", lights=lights)
    assert out.attrs["crop"]["texels"] == [3, 9, 4, 12]
    assert out.attrs["crop"]["views"] == views and out.attrs["crop"]["lights"] == lights
    assert out.sizes == {"view": 3, "light": 2, "channel": 3, "y": 6, "x": 8, "component": 12}
    assert out["y"].values.tolist() == list(range(3, 9)) and out["x"].values.tolist() == list(range(4, 12))
    expected = raw5[np.ix_(views, lights)][..., 3:9, 4:12]
    # k = 12 = the data's rank: the crop is reproduced to rounding (wrong rows or texels would not be).
    decoded = decode(out)
    scale = float(np.max(np.abs(expected)))
    assert np.max(np.abs(decoded.values - expected)) <= tol(np.float32, 4) * scale   # decode returns float32
    assert decoded["y"].values.tolist() == list(range(3, 9))
    report = btfdist.evaluate(path, tmp_path / "c.zarr", client=client)
    assert report["n_columns"] == 48 and report["n_rows"] == 18
    assert report["abrdf_rmse"] == pytest.approx(out.attrs["error_report"]["abrdf_rmse"], rel=1e-6, abs=1e-14)
    # The zarr-python reader (dask slices the crop) gives the same model.
    again = btfdist.compress(path, None, k=12, client=client, dtype="float64", texels="3:9,4:12",
                             views="0,2:4", lights=lights, reader="zarr")
    assert np.allclose(again.S.values, out.S.values, rtol=tol(np.float64, rounding_factor(18, 48)))


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(texels="3:9"), ValueError, "Y0:Y1,X0:X1"),
    (dict(texels="3:99,0:4"), IndexError, "texel rows 3:99"),
    (dict(texels="5:5,0:4"), IndexError, "non-empty"),
    (dict(views="0:2,1"), ValueError, "increasing"),
    (dict(lights="7"), IndexError, "lights: index 7"),
    (dict(views="a"), ValueError, "not an index"),
])
def test_bad_crops_fail_before_any_work(tiled_raw, tmp_path, kwargs, error, match):
    _, path = tiled_raw
    with pytest.raises(error, match=match):
        btfdist.compress(path, tmp_path / "c.zarr", k=1, client=object(), **kwargs)
    assert not (tmp_path / "c.zarr").exists()


@pytest.mark.gpu
def test_target_crop_and_subset_on_gpu_workers_match_numpy(tiled_raw, tmp_path):
    """CuPy blocks through the CroppedStore (pinned reads, rows taken on the device) and every prefix's
    error: the same model as NumPy workers, to float32 rounding."""
    pytest.importorskip("cupy")
    raw5, path = tiled_raw
    kwargs = dict(k=10, target_rmse=None, texels="3:13,2:11", views="0,2:4", lights="1:5", dtype="float32")
    results = {}
    for backend in ("numpy", "cupy"):
        with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=":0") as cluster, \
                Client(cluster) as c:
            results[backend] = btfdist.compress(path, tmp_path / f"{backend}.zarr", client=c, backend=backend,
                                                block_cols=16, **kwargs)
    cpu, gpu = results["numpy"], results["cupy"]
    assert gpu.attrs["parameters"]["backend"] == "cupy"
    assert gpu.attrs["bytes_read"] == cpu.attrs["bytes_read"]
    scale = float(np.max(np.abs(raw5)))
    bound = tol(np.float32, rounding_factor(36, 90), scale)
    np.testing.assert_allclose(gpu.S.values, cpu.S.values, rtol=0, atol=bound * 10)
    np.testing.assert_allclose(gpu.attrs["error_report"]["abrdf_rmse_prefix"],
                               cpu.attrs["error_report"]["abrdf_rmse_prefix"], rtol=0, atol=bound)
