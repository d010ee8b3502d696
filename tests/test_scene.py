"""Model only what a scene requires, end to end on a real LocalCluster and real Zarr stores: evaluate's
figures and every prefix's error, compress --target-rmse / --energy, crops and subsets."""

import json
import struct

import numpy as np
import pytest
import xarray as xr
from distributed import Client, LocalCluster

import btfdist
from _reference import matrix_with_spectrum, rounding_factor, tol
from btfdist.btf.layout import make_dataset, write_btf

SHAPE = (4, 5, 3, 16, 12)   # view, light, channel, y, x: m = 60, n = 192
SPECTRUM = 2.0 ** -np.arange(12) * 10   # gaps of 2: every rank's error is well separated from the next


@pytest.fixture(scope="module")
def client():
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as c:
        yield c


def known_spectrum_btf(rng, shape=SHAPE, spectrum=SPECTRUM, dtype=np.float64):
    nv, nl, nc, ny, nx = shape
    M, mean, U, S, V = matrix_with_spectrum(rng, nv * nl * nc, ny * nx, spectrum, mean=rng.uniform(1, 2, nv * nl * nc),
                                            dtype=dtype)
    ds = make_dataset(M.reshape(shape), np.linspace(0, 60, nv), np.zeros(nv), np.linspace(0, 70, nl),
                      np.linspace(-90, 90, nl), source="test: known spectrum")
    return M, ds


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    rng = np.random.default_rng(11)
    M, ds = known_spectrum_btf(rng)
    path = write_btf(ds, tmp_path_factory.mktemp("scene") / "raw.zarr", tile=(4, 12))
    return M, path


def model_matrices(ds, m):
    U = ds.U.values.reshape(m, -1).astype(np.float64)
    S = ds.S.values.astype(np.float64)
    V = ds.V.values.reshape(-1, S.size).astype(np.float64)
    mean = ds["mean"].values.reshape(m).astype(np.float64)
    return mean, U, S, V


def direct_prefix_rmse(M, mean, U, S, V):
    """ABRDF RMSE of every prefix, reconstructing each prefix in float64."""
    out = []
    for p in range(S.size + 1):
        approx = mean[:, None] + (U[:, :p] * S[:p]) @ V[:, :p].T
        out.append(np.mean(np.sqrt(np.sum(np.square(M - approx), axis=0) / M.shape[0])))
    return np.array(out)


def png_size(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_evaluate_plots_and_prefix_errors(client, raw, tmp_path):
    M, path = raw
    out = btfdist.compress(path, tmp_path / "c.zarr", k=5, client=client, dtype="float64", block_cols=48)
    plots = tmp_path / "plots"
    report = btfdist.evaluate(path, tmp_path / "c.zarr", client=client, plots=plots, block_cols=48)
    assert json.dumps(report, allow_nan=False)
    mean, U, S, V = model_matrices(out, M.shape[0])
    expected = direct_prefix_rmse(M.astype(np.float64), mean, U, S, V)
    got = np.array(report["abrdf_rmse_prefix"])
    assert got.shape == (6,)
    # float64 data and products: the prefix errors agree to rounding of the largest column's energy.
    assert np.allclose(got, expected, rtol=0, atol=tol(np.float64, rounding_factor(*M.shape) * 10) * SPECTRUM[0])
    assert got[-1] == pytest.approx(report["abrdf_rmse"], rel=1e-12)
    for name in ("spectrum.png", "error_vs_rank.png", "texel_error.png", "direction_error.png"):
        width, height = png_size(plots / name)
        assert width >= 400 and height >= 300
    assert sorted(p.name for p in plots.iterdir()) == sorted(
        ["spectrum.png", "error_vs_rank.png", "texel_error.png", "direction_error.png"])


def test_evaluate_plots_refuses_an_input_before_work(client, raw, tmp_path):
    M, path = raw
    btfdist.compress(path, tmp_path / "c.zarr", k=2, client=client)
    with pytest.raises(btfdist.btf.output.OutputError, match="inside the input"):
        btfdist.evaluate(path, tmp_path / "c.zarr", client=client, plots=path / "plots")
    assert not (path / "plots").exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError):
        btfdist.evaluate(path, tmp_path / "c.zarr", client=client, plots=tmp_path / "file")
