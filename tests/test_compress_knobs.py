"""The numerical knobs through api.compress and `btfdist compress` on a real LocalCluster and real Zarr stores."""

import json
import math

import numpy as np
import pytest

import btfdist
from _helpers import cli, error_lines, low_rank_btf
from _reference import orthonormality_error, rounding_factor, sine_angle, tol
from btfdist.io.stores import write_btf
from btfdist.linalg import block_pca


@pytest.fixture(scope="module")
def raw_store(tmp_path_factory):
    rng = np.random.default_rng(7)
    M, ds = low_rank_btf(rng, spectrum=np.logspace(1, -2, 30))   # rank 30 > k + p: the tail matters
    path = write_btf(ds, tmp_path_factory.mktemp("knobs") / "raw.zarr", tile=(4, 20))
    return M, path


KNOBS = [
    dict(solver="randomized"),
    dict(solver="exact"),
    dict(oversample=0, tol=0.0, iters=4),
    dict(oversample=20, tol=1e-3, iters=30),
    dict(merge="sequential", keep=12),
    dict(split_every=3),
    dict(dtype="float64", iters=3, tol=0.0),
]


@pytest.mark.parametrize("knobs", KNOBS, ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()))
def test_compress_equals_block_pca_with_the_same_knobs(client, raw_store, tmp_path, knobs):
    M, raw = raw_store
    out = btfdist.compress(raw, tmp_path / "c.zarr", k=6, client=client, block_cols=160, **knobs)
    ref = block_pca(M, 6, block_cols=160, **knobs)     # tol=0, like None, runs every iteration
    m, n = M.shape
    dtype = np.dtype(knobs.get("dtype", "float32"))
    bound = tol(dtype, rounding_factor(m, n), np.abs(M).max())
    np.testing.assert_allclose(out.S.values, ref.S, rtol=0, atol=bound)
    U = out.U.values.reshape(m, 6)
    assert sine_angle(U, ref.U) <= bound / (ref.S[4] - ref.S[5]) * 10
    assert orthonormality_error(U) <= tol(dtype, rounding_factor(m, 6))
    p = out.attrs["parameters"]
    for key, value in knobs.items():
        assert p[key] == value, key
    assert tuple(p["block_iterations"]) == ref.iterations
    assert p["products"] == pytest.approx(ref.products)
    assert p["keep"] == ref.options["keep"]


def test_one_pass_reads_the_data_once_and_its_estimate_matches_evaluate(client, tmp_path, rng):
    # Rank 8 <= k + p: every block lies in its own subspace, so the one-pass V is exact and the estimated
    # error agrees with the measured one up to Pythagoras' cancellation, sqrt(eps) * the largest column.
    M, ds = low_rank_btf(rng, spectrum=np.logspace(1, -1, 8))
    raw = write_btf(ds, tmp_path / "raw.zarr", tile=(4, 20))
    out = btfdist.compress(raw, tmp_path / "one.zarr", k=5, client=client, block_cols=160, v="one-pass")
    two = btfdist.compress(raw, tmp_path / "two.zarr", k=5, client=client, block_cols=160)
    assert out.attrs["passes_over_data"] == 1 and out.attrs["bytes_read"] == M.nbytes
    assert "estimated in one pass" in out.attrs["error_report"]["computed_in"]
    assert out.attrs["parameters"]["v"] == "one-pass"
    m, n = M.shape
    bound = tol(np.float32, rounding_factor(m, n), np.abs(M).max())
    np.testing.assert_allclose(out.S.values, two.S.values, rtol=0, atol=bound)
    measured = btfdist.evaluate(raw, tmp_path / "one.zarr", client=client)
    column = np.sqrt((M.astype(np.float64) ** 2).sum(axis=0).max() / m)
    slack = math.sqrt(tol(np.float32, rounding_factor(m, n))) * column
    assert abs(out.attrs["error_report"]["abrdf_rmse"] - measured["abrdf_rmse"]) <= slack
    assert measured["abrdf_rmse"] <= two.attrs["error_report"]["abrdf_rmse"] + bound


@pytest.mark.parametrize("args, message", [
    (["--solver", "lanczos"], "'lanczos' is not one of 'em', 'randomized', 'exact'"),
    (["--v", "two-pass"], "'two-pass' is not one of 'projection', 'one-pass'"),
    (["--merge", "zigzag"], "'zigzag' is not one of 'tree', 'sequential'"),
    (["--oversample", "-1"], "-1 is not in the range x>=0"),
    (["--tol", "1.5"], "compress.tol must be below 1"),
    (["--tol", "-0.1"], "compress.tol must be at least 0"),
])
def test_bad_knobs_on_the_command_line_are_one_line_errors(raw_store, tmp_path, args, message):
    _, raw = raw_store
    result = cli("compress", raw, tmp_path / "c.zarr", "-k", 4, *args)
    assert result.exit_code != 0
    lines = error_lines(result.stderr)
    assert len(lines) == 1 and message in lines[0], result.stderr
    assert not (tmp_path / "c.zarr").exists()


def test_cli_compress_records_the_knobs(raw_store, tmp_path, scheduler_file):
    _, raw = raw_store
    result = cli("compress", raw, tmp_path / "c.zarr", "-k", 4, "--oversample", 3, "--tol", "1e-3",
                 "--solver", "randomized", "--merge", "sequential", "--block-cols", 160,
                 "--scheduler-file", scheduler_file, "--json")
    assert result.exit_code == 0, result.stderr
    p = json.loads(result.stdout)["parameters"]
    assert (p["oversample"], p["tol"], p["solver"], p["merge"], p["v"]) == (3, 1e-3, "randomized", "sequential",
                                                                           "projection")
    assert len(p["block_iterations"]) == p["n_blocks"] == 3 and max(p["block_iterations"]) <= p["iters"]


def test_presets_fill_what_is_not_given_and_explicit_options_win(client, raw_store):
    from btfdist.options import PRESETS

    _, raw = raw_store
    fast = btfdist.compress(raw, k=4, client=client, block_cols=160, preset="fast", oversample=3)
    p = fast.attrs["parameters"]
    assert p["preset"] == "fast" and p["oversample"] == 3
    assert all(p[key] == value for key, value in PRESETS["fast"].items() if key != "oversample")
    with pytest.raises(ValueError, match="preset must be one of fast, balanced, exact, got 'quick'"):
        btfdist.compress(raw, k=4, client=client, preset="quick")


@pytest.mark.parametrize("preset", ["fast", "balanced", "exact"])
def test_a_preset_wins_over_the_configured_knobs(raw_store, monkeypatch, preset):
    """Every knob of a preset is applied even where the config or the environment sets another value (a
    preset value of None would read as "not given" and let the configured one through)."""
    from btfdist.api import check_compress_inputs
    from btfdist.options import PRESETS

    _, raw = raw_store
    for key, value in dict(TOL="0.05", ITERS="2", OVERSAMPLE="1", SOLVER="exact").items():
        monkeypatch.setenv(f"BTFDIST_COMPRESS__{key}", value)
    options = check_compress_inputs(raw, None, k=4, preset=preset).options
    assert {key: getattr(options, key) for key in PRESETS[preset]} == PRESETS[preset]


def test_cli_preset_choices_and_config_defaults_match_the_code():
    from btfdist.cli.compress import compress
    from btfdist.config import resolve
    from btfdist.linalg import DEFAULT_ITERS, DEFAULT_OVERSAMPLE, DEFAULT_TOL
    from btfdist.options import PRESETS

    choices = next(o for o in compress.params if o.name == "preset").type.choices
    assert list(choices) == list(PRESETS)
    opts = resolve("compress")
    assert (opts["iters"], opts["tol"], opts["oversample"], opts["solver"], opts["v"], opts["merge"]) == (
        DEFAULT_ITERS, DEFAULT_TOL, DEFAULT_OVERSAMPLE, "randomized", "projection", "tree")


def test_examples_in_the_knobs_docstrings_hold():
    import doctest
    import importlib

    for module in map(importlib.import_module, ("btfdist.linalg.block_pca", "btfdist.bench.tradeoff")):
        result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
        assert result.attempted > 0 and result.failed == 0, module.__name__
