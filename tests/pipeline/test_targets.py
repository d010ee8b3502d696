"""Rank targets end to end on a real LocalCluster and real Zarr stores: compress with target_rmse / energy
delivers the smallest rank that meets it (or says by how much it missed), and bad targets fail before any
work."""

import math
import os

import numpy as np
import pytest

import btfdist
from _helpers import spectrum_store
from _reference import direct_prefix_rmse, exact_rank_errors, model_matrices, rounding_factor, tol


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    return spectrum_store(tmp_path_factory.mktemp("scene"))


@pytest.mark.parametrize("rank", [3, 6])
def test_target_rmse_delivers_the_smallest_rank_that_meets_it(client, raw, tmp_path, rank):
    M, path = raw
    exact, _ = exact_rank_errors(M)
    # Between the exact errors of rank - 1 and rank (they differ by about a factor of 2 here).
    target = math.sqrt(exact[rank] * exact[rank - 1])
    out = btfdist.compress(path, tmp_path / "c.zarr", k=10, target_rmse=target, client=client, dtype="float64",
                           block_cols=48)
    sel = out.attrs["rank_selection"]
    assert sel["met"] and sel["k"] == rank == out.sizes["component"]
    assert sel["k_estimate"] >= rank, "the spectrum's RMS bound is never below the ABRDF RMSE"
    rep = out.attrs["error_report"]
    assert rep["abrdf_rmse"] <= target
    assert len(rep["abrdf_rmse_prefix"]) == rank + 1
    # The delivered model is what the report says: reconstruct it.
    mean, U, S, V = model_matrices(out, M.shape[0])
    assert direct_prefix_rmse(M.astype(np.float64), mean, U, S, V)[-1] == pytest.approx(rep["abrdf_rmse"], rel=1e-9)
    assert np.allclose(U.T @ U, np.eye(rank), atol=tol(np.float64, rounding_factor(*M.shape)))


def test_prefix_errors_are_the_same_whether_w_stays_in_memory_or_goes_to_the_scratch_store(client, raw, tmp_path,
                                                                                           monkeypatch):
    # W at most W_IN_MEMORY_BYTES comes to this process, output or not, and the prefix errors are summed here
    # (same graph, same order); a larger one goes to the scratch store and the cluster sums them. The same
    # numbers to the bit; the attrs say which it was.
    import btfdist.pipeline.pca

    _, path = raw
    options = dict(k=6, client=client, dtype="float64", block_cols=48)
    no_output = btfdist.compress(path, None, **options)
    written = btfdist.compress(path, tmp_path / "a.zarr", **options)
    monkeypatch.setattr(btfdist.pipeline.pca, "W_IN_MEMORY_BYTES", -1)
    on_disk = btfdist.compress(path, tmp_path / "b.zarr", **options)
    assert no_output.attrs["parameters"]["n_blocks"] > 1
    assert [ds.attrs["parameters"]["projections_in"] for ds in (no_output, written, on_disk)] == \
        ["memory", "memory", "scratch store"]
    for ds in (written, on_disk):
        assert ds.attrs["error_report"]["abrdf_rmse_prefix"] == no_output.attrs["error_report"]["abrdf_rmse_prefix"]
        np.testing.assert_array_equal(ds["V"].values, no_output["V"].values)
    assert sorted(os.listdir(tmp_path)) == ["a.zarr", "b.zarr"]   # no scratch folder left by either


def test_the_rule_for_w_in_memory_is_its_bytes():
    from btfdist.pipeline.pca import W_IN_MEMORY_BYTES, w_in_memory

    texels = W_IN_MEMORY_BYTES // (120 * 4)
    assert w_in_memory(texels, 120, "float32") and not w_in_memory(texels + 1, 120, "float32")
    assert not w_in_memory(texels, 120, "float64")


def test_energy_target(client, raw, tmp_path):
    M, path = raw
    _, captured = exact_rank_errors(M)
    fraction = (captured[4] + captured[5]) / 2        # rank 4 is short of it, rank 5 meets it
    out = btfdist.compress(path, tmp_path / "c.zarr", k=10, energy=fraction, client=client, dtype="float64")
    assert out.attrs["rank_selection"]["k"] == 5 and out.attrs["rank_selection"]["met"]
    assert out.attrs["error_report"]["captured_energy"] >= fraction


def test_target_not_met_warns_and_records_by_how_much(client, raw, tmp_path):
    M, path = raw
    exact, _ = exact_rank_errors(M)
    with pytest.warns(btfdist.errors.TargetWarning, match="not met"):
        out = btfdist.compress(path, None, k=3, target_rmse=exact[6], client=client, dtype="float64")
    sel = out.attrs["rank_selection"]
    assert not sel["met"] and sel["k"] == 3 and sel["k_estimate"] is None
    assert sel["missed_by"] == pytest.approx(out.attrs["error_report"]["abrdf_rmse"] - exact[6], rel=1e-12)
    assert sel["missed_by"] > 0


def test_choose_rank_says_when_the_estimate_missed():
    from btfdist.linalg.metrics import ErrorTerms
    from btfdist.pipeline.targets import Target, choose_rank

    # One column of 4 rows, components 3, 2, 1 and a residual of 0.5^2: prefix residuals 14.25, 5.25, 1.25, 0.25.
    S = np.array([3.0, 2.0, 1.0])
    terms = ErrorTerms(n_columns=1, n_rows=4, sum_column_rmse=math.sqrt(0.25 / 4), residual_sq=0.25, data_sq=20.0,
                       centred_sq=14.25, peak=3.0)
    prefix_sum = np.sqrt(np.array([14.25, 5.25, 1.25, 0.25]) / 4)
    choice = choose_rank(terms, S, prefix_sum, Target("abrdf_rmse", 0.6), k_estimate=1, k_cap=3)
    assert choice.k == 2 and choice.record["met"]
    assert choice.record["estimate_missed_by"] == pytest.approx(math.sqrt(5.25 / 4) - 0.6)
    assert "missed the target" in choice.warning
    assert choice.report["abrdf_rmse"] == pytest.approx(math.sqrt(1.25 / 4))
    assert choice.report["captured_energy"] == pytest.approx(1 - 1.25 / 14.25)


def test_a_target_with_v_in_one_pass_from_the_environment_fails_before_any_work(raw, tmp_path, monkeypatch):
    _, path = raw
    monkeypatch.setenv("BTFDIST_COMPRESS__V", "one-pass")
    with pytest.raises(ValueError, match="verified in pass 2"):
        btfdist.compress(path, tmp_path / "c.zarr", k=3, target_rmse=0.1, client=object())
    assert not (tmp_path / "c.zarr").exists()


@pytest.mark.parametrize("kwargs, match", [
    (dict(target_rmse=-1.0), "positive"), (dict(target_rmse=float("nan")), "finite"),
    (dict(energy=1.5), r"\(0, 1\]"), (dict(energy=0.9, target_rmse=0.1), "not both"),
])
def test_bad_targets_fail_before_any_work(raw, tmp_path, kwargs, match):
    M, path = raw
    with pytest.raises(ValueError, match=match):
        btfdist.compress(path, tmp_path / "c.zarr", k=3, client=object(), **kwargs)
    assert not (tmp_path / "c.zarr").exists()
