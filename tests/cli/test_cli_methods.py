"""The methods and their options through the command line (in this process, on the session's LocalCluster):
rank targets, crops, evaluate's plots, per-channel ranks, and LocalPCA (compress, evaluate, decode; bad
options as one-line errors that leave nothing)."""

import json

import pytest

from _helpers import cli, error_lines, hidden_siblings, mosaic_store, tiled_spectrum_store, tree_hash

C, c, K = 3, 2, 8   # LocalPCA: clusters, components per cluster, the rank of equal storage


@pytest.fixture(scope="module")
def tiled_raw(tmp_path_factory):
    """Rank-12 data in 4 x 4 texel chunks (4 x 3 = 12 chunks)."""
    return tiled_spectrum_store(tmp_path_factory.mktemp("crop"))


def test_cli_target_crop_and_plots(tiled_raw, tmp_path, scheduler_file):
    _, path = tiled_raw
    on = ("--scheduler-file", scheduler_file)
    out = tmp_path / "c.zarr"
    r = cli("compress", path, out, "-k", 10, "--target-rmse", 1e-3, "--texels", "0:8,4:12", "--views", "1:4", *on,
            "--json")
    assert r.exit_code == 0, r.stderr
    summary = json.loads(r.stdout)
    sel = summary["rank_selection"]
    assert sel["met"] and summary["error_report"]["abrdf_rmse"] <= 1e-3
    assert len(summary["error_report"]["abrdf_rmse_prefix"]) == sel["k"] + 1
    r = cli("evaluate", path, out, "--plots", tmp_path / "plots", *on, "--json")
    assert r.exit_code == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["abrdf_rmse_prefix"][-1] == pytest.approx(summary["error_report"]["abrdf_rmse"], rel=1e-5)
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == sorted(
        ["spectrum.png", "error_vs_rank.png", "texel_error.png", "direction_error.png"])
    # A target the cap cannot meet: exit 0 with one warning line that says by how much.
    r = cli("compress", path, tmp_path / "d.zarr", "-k", 2, "--target-rmse", 1e-9, *on)
    assert r.exit_code == 0, r.stderr
    warnings = [line for line in r.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "not met" in warnings[0] and "short" in warnings[0]
    # Per-channel ranks: the summary names them, evaluate reads the per-channel store.
    r = cli("compress", path, tmp_path / "pc.zarr", "-k", 3, "--color", "ycocg", "--chroma-k", 1, *on, "--json")
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["channel_ranks"] == {"Y": 3, "Co": 1, "Cg": 1}
    r = cli("evaluate", path, tmp_path / "pc.zarr", *on, "--json")
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["n_components"] == 5
    # Bad crops and targets: one error line, exit non-zero, nothing written.
    for args in (["--texels", "0:99,0:4"], ["--views", "2,1"], ["--target-rmse", 0.1, "--energy", 0.9],
                 ["--energy", 1.5], ["--chroma-k", 2], ["--color", "ycocg", "--energy", 0.9]):
        r = cli("compress", path, tmp_path / "e.zarr", "-k", 2, *args)
        assert r.exit_code != 0 and len(error_lines(r.stderr)) == 1, (args, r.stderr)
        assert "Traceback" not in r.stderr
    assert not (tmp_path / "e.zarr").exists()


# --------------------------------------------------------------------------------------------------------
# LocalPCA


@pytest.fixture(scope="module")
def mosaic(tmp_path_factory):
    return mosaic_store(tmp_path_factory.mktemp("lpca"))


@pytest.mark.parametrize("options, message", [
    (["--clusters", "0", "--cluster-k", "2"], "Invalid value for '--clusters'"),
    (["--clusters", "3", "--cluster-k", "0"], "Invalid value for '--cluster-k'"),
    (["--clusters", "257", "--cluster-k", "1"], "clusters=257 is more than the 256 texels"),
    (["--clusters", "100", "--cluster-k", "2"], "cluster_k=2 is larger than a cluster can hold"),
    (["--clusters", "3", "--cluster-k", "8"], "cluster_k=8 must be less than k=8"),
    (["--clusters", "3"], "method 'localpca' needs clusters and cluster_k (CLI: --clusters C --cluster-k c)"),
])
def test_bad_options_are_one_line_errors_and_leave_nothing(mosaic, tmp_path, options, message):
    out = tmp_path / "out.zarr"
    before = tree_hash(mosaic)
    result = cli("compress", mosaic, out, "-k", str(K), "--method", "localpca", *options, "--workers", "1")
    assert result.exit_code in (1, 2), result.stderr
    lines = error_lines(result.stderr)
    assert len(lines) == 1 and message in lines[0], result.stderr
    assert not out.exists() and hidden_siblings(out) == [] and tree_hash(mosaic) == before


def test_cli_compress_evaluate_decode(mosaic, tmp_path, scheduler_file):
    out = tmp_path / "cli.zarr"
    result = cli("compress", mosaic, out, "-k", str(K), "--method", "localpca", "--clusters", str(C),
                 "--cluster-k", str(c), "--scheduler-file", scheduler_file, "--json")
    assert result.exit_code == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["parameters"]["method"] == "localpca"
    report = cli("evaluate", mosaic, out, "--scheduler-file", scheduler_file, "--json")
    assert report.exit_code == 0, report.stderr
    evaluated = json.loads(report.stdout)
    assert evaluated["method"] == "localpca"
    assert evaluated["abrdf_rmse"] == pytest.approx(summary["error_report"]["abrdf_rmse"], rel=1e-9)
    png = tmp_path / "one.png"
    decoded = cli("decode", out, png, "--view", "0", "--light", "0")
    assert decoded.exit_code == 0, decoded.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
