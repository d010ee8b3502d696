"""LocalPCA end to end on a real LocalCluster and real Zarr stores: masks recovered, error against a full PCA of
the same storage, determinism, evaluate/decode, and bad options through the real CLI."""

import json

import numpy as np
import pytest
import xarray as xr
from sklearn.metrics import adjusted_rand_score

from _helpers import error_lines, hidden_siblings, run_cli, tree_hash
import btfdist
from btfdist.model.layout import as_matrix
from btfdist.io.stores import open_btf
from btfdist.model.directions import ring_set
from btfdist.synth.materials import write_synthetic
from btfdist.model.decode import decode
from btfdist.synth.materials import Material, Mosaic
from btfdist.linalg.localpca import equal_storage_rank

SIZE = 16
CELLS = 4
C, c, K = 3, 2, 8
# Three flat materials of distinct colour and gloss, each with its own albedo texture (so a cluster has its
# own directions of variation, not one BRDF vector), on a Mosaic of CELLS x CELLS squares.
PARTS = tuple(Material(f"part{j}", texture, dark=tuple(0.3 * np.array(colour)), bright=colour, roughness=r, f0=f)
              for j, (colour, texture, r, f) in enumerate([((0.6, 0.1, 0.1), "brick", 0.2, 0.04),
                                                           ((0.1, 0.6, 0.1), "grass", 0.5, 0.1),
                                                           ((0.1, 0.1, 0.6), "gravel", 0.3, 0.6)]))


def mask():
    """The Mosaic's material index of every texel (its rule: cell (i, j) holds part (i + 2 j) % parts)."""
    yy, xx = np.meshgrid(np.arange(SIZE), np.arange(SIZE), indexing="ij")
    cell = SIZE // CELLS
    return (yy // cell + 2 * (xx // cell)) % len(PARTS)


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, host="127.0.0.1", dashboard_address=":0",
                      processes=True) as cluster, Client(cluster) as cl:
        yield cl


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    path = tmp_path_factory.mktemp("lpca") / "raw.zarr"
    write_synthetic(path, Mosaic("three", PARTS, cells=CELLS), SIZE, ring_set([0, 30, 60], [1, 4, 6]), noise=0.01,
                    tile=(4, SIZE))
    return path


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


@pytest.mark.parametrize("options, message", [
    (["--clusters", "0", "--cluster-k", "2"], "Invalid value for '--clusters'"),
    (["--clusters", "3", "--cluster-k", "0"], "Invalid value for '--cluster-k'"),
    (["--clusters", "257", "--cluster-k", "1"], "clusters=257 is more than the 256 texels"),
    (["--clusters", "100", "--cluster-k", "2"], "cluster_k=2 is larger than a cluster can hold"),
    (["--clusters", "3", "--cluster-k", "8"], "cluster_k=8 must be less than k=8"),
    (["--clusters", "3"], "method 'localpca' needs clusters and cluster_k (CLI: --clusters C --cluster-k c)"),
])
def test_bad_options_are_one_line_errors_and_leave_nothing(raw, tmp_path, options, message):
    out = tmp_path / "out.zarr"
    before = tree_hash(raw)
    result = run_cli("compress", raw, out, "-k", str(K), "--method", "localpca", *options, "--workers", "1")
    assert result.returncode in (1, 2), result.stderr
    lines = error_lines(result.stderr)
    assert len(lines) == 1 and message in lines[0], result.stderr
    assert not out.exists() and hidden_siblings(out) == [] and tree_hash(raw) == before


def test_cli_compress_evaluate_decode(raw, tmp_path):
    out = tmp_path / "cli.zarr"
    result = run_cli("compress", raw, out, "-k", str(K), "--method", "localpca", "--clusters", str(C),
                     "--cluster-k", str(c), "--workers", "1", "--threads-per-worker", "2", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["parameters"]["method"] == "localpca"
    report = run_cli("evaluate", raw, out, "--workers", "1", "--json")
    assert report.returncode == 0, report.stderr
    evaluated = json.loads(report.stdout)
    assert evaluated["method"] == "localpca"
    assert evaluated["abrdf_rmse"] == pytest.approx(summary["error_report"]["abrdf_rmse"], rel=1e-9)
    png = tmp_path / "one.png"
    decoded = run_cli("decode", out, png, "--view", "0", "--light", "0")
    assert decoded.returncode == 0, decoded.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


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
