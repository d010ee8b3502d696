"""`btfdist bench tradeoff` end to end on a tiny sweep, and the shipped sweep definitions."""

import json
import math

import numpy as np
import pytest
import yaml

from _helpers import run_cli
from _reference import rounding_factor, tol


TINY = {"tradeoff": {
    "n_blocks": 2, "repeats": 1,
    "btf": {"materials": ["lambert"], "noise": [0.0], "size": 8, "sampling": {"thetas": [0, 45], "counts": [1, 4]},
            "k": 4},
    "spectra": {"kinds": ["gap"], "m": 60, "n": 200, "rank": 20, "k": 4},
    "sweep": {"grids": [{"solver": ["em"], "iters": [1, 15], "oversample": [0, 10], "tol": [None]}],
              "variants": [{"v": "one-pass"}, {"solver": "exact"}],
              "peers": {"n_iter": [1], "oversample": [4]}},
}}


def test_bench_tradeoff_writes_table_json_and_plot(tmp_path):
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(TINY))
    prefix = tmp_path / "res" / "tradeoff-test"
    result = run_cli("bench", "tradeoff", "--config", config, "--out", prefix)
    assert result.returncode == 0, result.stderr
    data = json.loads(prefix.with_suffix(".json").read_text())
    assert {c["kind"] for c in data["cases"]} == {"btf", "spectrum"}
    methods = {r["method"] for r in data["rows"]}
    assert methods == {"btfdist block_pca", "sklearn randomized_svd", "dask svd_compressed"}
    for r in data["rows"]:
        assert math.isfinite(r["abrdf_rmse"]) and r["seconds"] > 0 and 0 <= r["largest_angle"] <= math.pi / 2
        # no rank-k approximation beats the SVD in Frobenius norm; in ABRDF RMSE (a mean of column norms)
        # only slightly, so excesses below -1 % would mean a wrong exact reference
        assert r["excess_percent"] > -1.0
    gap = next(r for r in data["rows"] if r["case"].startswith("spectrum gap") and r["setting"] == "em i15 p10 tol-")
    # A gap of 4 at k converges within 15 iterations to the float32 rounding of the data: by Wedin the angle is
    # then at most ||E|| / gap, with ||E|| <= eps ||M||_F (times the products' growth), ||M||_F <= 2 sqrt(m n) + 20.
    assert gap["largest_angle"] <= tol(np.float32, rounding_factor(60, 200), 2 * math.sqrt(60 * 200) + 20) / 4
    assert data["default_row"]["setting"] == data["default"]
    assert "| setting |" in prefix.with_suffix(".md").read_text()
    assert prefix.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    again = run_cli("bench", "tradeoff", "--config", config, "--out", prefix)
    assert again.returncode != 0 and "exists; pass --overwrite" in again.stderr


@pytest.mark.parametrize("name", ["tradeoff.yaml", "tradeoff-gpu.yaml"])
def test_the_shipped_sweep_configs_define_every_part(name):
    from btfdist.bench.tradeoff import _settings as settings, default_config_path, load_config

    config = load_config(default_config_path().with_name(name))
    assert {"btf", "spectra", "sweep", "n_blocks"} <= set(config)
    options = settings(config)
    assert any(o.get("v") == "one-pass" for o in options) and any(o.get("solver") == "randomized" for o in options)
    assert config["sweep"]["peers"]["n_iter"]
