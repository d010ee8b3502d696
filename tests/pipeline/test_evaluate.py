"""Evaluation end to end on a real LocalCluster and real Zarr stores: evaluate's figures and every prefix's
error, and the error report compress stores (every prefix, against float64 reconstructions)."""

import json

import numpy as np
import pytest

import btfdist
from _helpers import KNOWN_SPECTRUM, png_size, spectrum_store
from _reference import direct_prefix_rmse, model_matrices, rounding_factor, tol


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    return spectrum_store(tmp_path_factory.mktemp("scene"))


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
    assert np.allclose(got, expected, rtol=0, atol=tol(np.float64, rounding_factor(*M.shape) * 10) * KNOWN_SPECTRUM[0])
    assert got[-1] == pytest.approx(report["abrdf_rmse"], rel=1e-12)
    for name in ("spectrum.png", "error_vs_rank.png", "texel_error.png", "direction_error.png"):
        width, height = png_size(plots / name)
        assert width >= 400 and height >= 300
    assert sorted(p.name for p in plots.iterdir()) == sorted(
        ["spectrum.png", "error_vs_rank.png", "texel_error.png", "direction_error.png"])


def test_evaluate_plots_refuses_an_input_before_work(client, raw, tmp_path):
    M, path = raw
    btfdist.compress(path, tmp_path / "c.zarr", k=2, client=client)
    with pytest.raises(btfdist.errors.OutputError, match="inside the input"):
        btfdist.evaluate(path, tmp_path / "c.zarr", client=client, plots=path / "plots")
    assert not (path / "plots").exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError):
        btfdist.evaluate(path, tmp_path / "c.zarr", client=client, plots=tmp_path / "file")


def test_compress_report_holds_every_prefix(client, raw, tmp_path):
    M, path = raw
    out = btfdist.compress(path, tmp_path / "c.zarr", k=7, client=client, dtype="float64", block_cols=48)
    rep = out.attrs["error_report"]
    mean, U, S, V = model_matrices(out, M.shape[0])
    expected = direct_prefix_rmse(M.astype(np.float64), mean, U, S, V)
    got = np.array(rep["abrdf_rmse_prefix"])
    assert got.shape == (8,) and got[-1] == pytest.approx(rep["abrdf_rmse"], rel=1e-12)
    assert np.allclose(got, expected, rtol=0, atol=tol(np.float64, rounding_factor(*M.shape) * 10) * KNOWN_SPECTRUM[0])
    assert np.all(np.diff(got) <= 0)
    assert "rank_selection" not in out.attrs
