"""Error terms at the ends of float32's range (issue 19, item 5).

float32 data around 1e-30 had its stored error report say "exact" (RMSE 0, PSNR null) while ``evaluate``
measured 0.0486: the squares underflowed. Data around 1e30 failed with "math domain error". Here the same
matrix is compressed at several scales and the stored report is compared with a float64 reference computed
here, from the returned factors and the data, with a tolerance from the rounding analysis of the float32
residual; data too large for float32 products (3e38) is refused with one line that names the cause, and
works in float64.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from _helpers import assert_one_error_line, low_rank_btf, run_cli, tree_hash

import btfdist
from btfdist.io.stores import write_btf

K = 4


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0") as cluster, \
            Client(cluster) as c:
        yield c


def _data(scale: float):
    """The test matrix (rank 6 about its mean, spectrum 10 ... 0.1, plus noise) times ``scale``, float32."""
    rng = np.random.default_rng(7)
    _, ds = low_rank_btf(rng)
    base = ds["btf"].values.astype(np.float64)
    base = base + 1e-3 * rng.standard_normal(base.shape)
    return ds.copy(data={"btf": (base * scale).astype(np.float32)})


def _reference(ds, out) -> dict:
    """ABRDF RMSE, relative Frobenius error and captured energy of the returned factors, in float64 here."""
    M = ds["btf"].values.astype(np.float64).reshape(-1, ds.sizes["y"] * ds.sizes["x"])
    m, n = M.shape
    U = out["U"].values.astype(np.float64).reshape(m, -1)
    V = out["V"].values.astype(np.float64).reshape(n, -1)
    mean = out["mean"].values.astype(np.float64).reshape(m)
    R = M - mean[:, None] - (U * out["S"].values.astype(np.float64)) @ V.T
    C = M - mean[:, None]
    return {"abrdf_rmse": float(np.mean(np.sqrt(np.sum(R**2, axis=0) / m))),
            "relative_frobenius_error": float(np.linalg.norm(R) / np.linalg.norm(M)),
            "captured_energy": 1 - float(np.sum(R**2) / np.sum(C**2)),
            "column_norm": float(np.sqrt(np.mean(np.sum(C**2, axis=0))))}


@pytest.mark.parametrize("scale", [1.0, 1e-30, 2.0**-110, 1e30, 2.0**110])
def test_the_stored_error_report_holds_at_every_scale(client, scale):
    ds = _data(scale)
    out = btfdist.compress(ds, k=K, client=client, iters=20)
    report = out.attrs["error_report"]
    ref = _reference(ds, out)
    # The reported residual is a - U W^T in float32: per column within (k + 2) sqrt(k) eps ||a_j|| of the
    # exact one (the product's rounding, bounded by ||U|| ||W_j|| <= sqrt(k) ||a_j||, and the subtraction),
    # so the ABRDF RMSE within that over sqrt(m), on average over the columns.
    m = ds["btf"].size // (ds.sizes["y"] * ds.sizes["x"])
    eps = float(np.finfo(np.float32).eps)
    bound = (K + 2) * math.sqrt(K) * eps * ref["column_norm"] / math.sqrt(m)
    assert ref["abrdf_rmse"] > 100 * bound   # the test can tell a wrong report from rounding
    assert abs(report["abrdf_rmse"] - ref["abrdf_rmse"]) <= bound, (report, ref, bound)
    rel = ref["relative_frobenius_error"]
    assert abs(report["relative_frobenius_error"] - rel) <= bound / (ref["column_norm"] / math.sqrt(m)) * rel + \
        4 * eps * rel, (report, ref)
    assert abs(report["captured_energy"] - ref["captured_energy"]) <= 1e-5
    assert report["psnr_db"] is not None and math.isfinite(report["psnr_db"])
    # The same at every scale: a scale by a power of ten changes only the units.
    if scale != 1.0:
        unit = btfdist.compress(_data(1.0), k=K, client=client, iters=20).attrs["error_report"]
        assert report["relative_frobenius_error"] == pytest.approx(unit["relative_frobenius_error"], rel=1e-3)
        assert report["abrdf_rmse"] / scale == pytest.approx(unit["abrdf_rmse"], rel=1e-3)
        assert report["psnr_db"] == pytest.approx(unit["psnr_db"], abs=0.01)
    # evaluate (float64 throughout) agrees.
    measured = btfdist.evaluate(ds, out, client=client)
    assert abs(measured["abrdf_rmse"] - ref["abrdf_rmse"]) <= 1e-9 * ref["abrdf_rmse"]


def test_values_too_large_for_float32_products_are_one_line_and_work_in_float64(tmp_path):
    ds = _data(3e38 / 3.0)          # the largest values near 3e38 (the data's peak is about 3)
    raw = write_btf(ds, tmp_path / "raw.zarr")
    before = tree_hash(raw)
    out = tmp_path / "out.zarr"
    r = run_cli("compress", raw, out, "-k", str(K), "--workers", "1")
    assert r.returncode == 1, r.stderr
    assert_one_error_line(r.stderr, r"error: block 0 \(y 0:24, x 0:20\) holds values up to \d\.\d+e\+38: too large for "
                                    r"float32 products \(a centred column of 60 rows overflows them above .*\); scale "
                                    r"the data down, or compress with --dtype float64")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw.zarr"] and tree_hash(raw) == before
    r = run_cli("compress", raw, out, "-k", str(K), "--workers", "1", "--dtype", "float64", "--json")
    assert r.returncode == 0, r.stderr
    import json
    import xarray as xr

    report = json.loads(r.stdout)["error_report"]
    ref = _reference(ds, xr.open_zarr(out, consolidated=False))
    assert report["abrdf_rmse"] == pytest.approx(ref["abrdf_rmse"], rel=1e-9)
    assert report["relative_frobenius_error"] == pytest.approx(ref["relative_frobenius_error"], rel=1e-9)
