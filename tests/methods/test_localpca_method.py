"""LocalPCA end to end on a real LocalCluster and real Zarr stores: masks recovered, error against a full PCA of
the same storage, determinism, evaluate/decode, a cluster too small after clustering."""

import numpy as np
import pytest
import xarray as xr
from sklearn.metrics import adjusted_rand_score

from _helpers import MOSAIC_CELLS, MOSAIC_PARTS, MOSAIC_SIZE, hidden_siblings, mosaic_store
import btfdist
from btfdist.model.layout import as_matrix
from btfdist.io.stores import open_btf
from btfdist.model.decode import decode
from btfdist.linalg.localpca import equal_storage_rank

SIZE, CELLS = MOSAIC_SIZE, MOSAIC_CELLS
C, c, K = 3, 2, 8


def mask():
    """The Mosaic's material index of every texel (its rule: cell (i, j) holds part (i + 2 j) % parts)."""
    yy, xx = np.meshgrid(np.arange(SIZE), np.arange(SIZE), indexing="ij")
    cell = SIZE // CELLS
    return (yy // cell + 2 * (xx // cell)) % MOSAIC_PARTS


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    return mosaic_store(tmp_path_factory.mktemp("lpca"))


@pytest.fixture(scope="module")
def compressed(raw, client):
    out = raw.parent / "lpca.zarr"
    btfdist.compress(raw, out, k=K, method="localpca", clusters=C, cluster_k=c, block_cols=4 * SIZE, client=client)
    return out


def _abrdf_rmse_per_texel(M, approx):
    return np.sqrt(((M.astype(np.float64) - approx) ** 2).mean(axis=0))


def test_clusters_recover_the_masks_and_beat_a_full_pca_of_equal_storage(raw, compressed, client):
    ds = xr.open_zarr(compressed, consolidated=False)
    labels = ds["cluster"].values
    assert adjusted_rand_score(mask().ravel(), labels.ravel()) == 1.0
    assert ds.attrs["method"] == "localpca" and ds.attrs["passes_over_data"] == 4
    p = ds.attrs["parameters"]
    assert (p["clusters"], p["cluster_k"], p["k"], p["n_blocks"]) == (C, c, K, 4)
    np.testing.assert_array_equal(ds["cluster_size"].values, np.bincount(labels.ravel(), minlength=C))

    M = as_matrix(open_btf(raw)).compute()
    m, n = M.shape
    approx = decode(ds).values.reshape(m, n)
    err_local = _abrdf_rmse_per_texel(M, approx)
    # The stored report is the error of what was stored, to the float32 rounding of the weights.
    report = ds.attrs["error_report"]
    assert report["abrdf_rmse"] == pytest.approx(err_local.mean(), rel=1e-5)
    assert btfdist.evaluate(raw, compressed, client=client)["abrdf_rmse"] == pytest.approx(report["abrdf_rmse"],
                                                                                            rel=1e-9)

    k_equal = equal_storage_rank(m, n, C, c)
    assert k_equal == ds.attrs["equal_storage_k"]
    full = btfdist.compress(raw, None, k=k_equal, client=client, block_cols=4 * SIZE)
    full_approx = (full["mean"].values.reshape(m, 1)
                   + (full["U"].values.reshape(m, -1) * full["S"].values) @ full["V"].values.reshape(n, -1).T)
    err_full = _abrdf_rmse_per_texel(M, full_approx)
    for j in range(C):
        sel = labels.ravel() == j
        assert err_local[sel].mean() <= err_full[sel].mean(), f"cluster {j}"


def test_localpca_is_deterministic_for_a_seed(raw, compressed, client):
    again = btfdist.compress(raw, None, k=K, method="localpca", clusters=C, cluster_k=c, block_cols=4 * SIZE,
                             client=client)
    first = xr.open_zarr(compressed, consolidated=False)
    np.testing.assert_array_equal(again["cluster"].values, first["cluster"].values)
    np.testing.assert_array_equal(again["weights"].values, first["weights"].values)
    np.testing.assert_array_equal(again["cluster_U"].values, first["cluster_U"].values)


def test_decode_a_view_light_pair_matches_the_model(compressed):
    ds = xr.open_zarr(compressed, consolidated=False)
    one = decode(ds, view=3, light=5, y=slice(2, 9))
    labels = ds["cluster"].values[2:9]
    W = ds["weights"].values[2:9].astype(np.float64)
    U = ds["cluster_U"].values[:, 3, 5].astype(np.float64)          # (C, channel, c)
    mu = ds["cluster_mean"].values[:, 3, 5].astype(np.float64)      # (C, channel)
    expected = mu[labels] + np.einsum("yxck,yxk->yxc", U[labels], W)
    np.testing.assert_allclose(one.values[0, 0], np.moveaxis(expected, -1, 0), rtol=1e-6, atol=1e-7)


def test_a_cluster_too_small_after_clustering_writes_nothing(tmp_path, client, rng):
    # One texel far brighter than the rest ends alone in its cluster: c components about its mean are not
    # determined, so the run stops before writing.
    from _helpers import raw_dataset

    ds = raw_dataset(rng, (3, 4, 3, 8, 6))
    ds["btf"][..., 0, 0] *= 100.0
    out = tmp_path / "out.zarr"
    with pytest.raises(ValueError, match="cluster_k=2 is larger than cluster .* it has 1 texel"):
        btfdist.compress(ds, out, k=6, method="localpca", clusters=3, cluster_k=2, client=client)
    assert not out.exists() and hidden_siblings(out) == []


@pytest.mark.gpu
def test_localpca_on_cupy_blocks_matches_numpy(raw, compressed, client):
    pytest.importorskip("cupy")
    from _reference import rounding_factor, tol

    gpu = btfdist.compress(raw, None, k=K, method="localpca", clusters=C, cluster_k=c, block_cols=4 * SIZE,
                           client=client, backend="cupy")
    cpu = xr.open_zarr(compressed, consolidated=False)
    assert gpu.attrs["parameters"]["backend"] == "cupy"
    np.testing.assert_array_equal(gpu["cluster"].values, cpu["cluster"].values)
    # Both runs round their float32 products; the error report moves by rounding relative to the data, which
    # the residual (ABRDF RMSE) magnifies by peak / rmse.
    e_gpu, e_cpu = gpu.attrs["error_report"], cpu.attrs["error_report"]
    m, n = e_cpu["n_rows"], e_cpu["n_columns"]
    peak = float(np.abs(as_matrix(open_btf(raw)).compute()).max())
    assert e_gpu["abrdf_rmse"] == pytest.approx(e_cpu["abrdf_rmse"],
                                                rel=tol(np.float32, rounding_factor(m, n), peak / e_cpu["abrdf_rmse"]))
