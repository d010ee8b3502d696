"""Model only what a scene requires, end to end on a real LocalCluster and real Zarr stores: evaluate's
figures and every prefix's error, compress --target-rmse / --energy, crops and subsets."""

import json
import math
import struct

import numpy as np
import pytest
import xarray as xr
from distributed import Client, LocalCluster

import btfdist
from _reference import matrix_with_spectrum, rounding_factor, tol
from btfdist.model.layout import make_dataset
from btfdist.io.stores import write_btf

SHAPE = (4, 5, 3, 16, 12)   # view, light, channel, y, x: m = 60, n = 192
SPECTRUM = 2.0 ** -np.arange(12) * 10   # gaps of 2: every rank's error is well separated from the next


@pytest.fixture(scope="module")
def client():
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=True, dashboard_address=":0") as cluster, \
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
    with pytest.raises(btfdist.errors.OutputError, match="inside the input"):
        btfdist.evaluate(path, tmp_path / "c.zarr", client=client, plots=path / "plots")
    assert not (path / "plots").exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError):
        btfdist.evaluate(path, tmp_path / "c.zarr", client=client, plots=tmp_path / "file")


def exact_rank_errors(M):
    """ABRDF RMSE and captured energy of the exact truncated SVD, for every rank 0..min(m, n)."""
    from _reference import dense_pca

    mean, U, S, V = dense_pca(M.astype(np.float64))
    return direct_prefix_rmse(M.astype(np.float64), mean, U, S, V), np.concatenate([[0], np.cumsum(S**2)]) / np.sum(S**2)


def test_compress_report_holds_every_prefix(client, raw, tmp_path):
    M, path = raw
    out = btfdist.compress(path, tmp_path / "c.zarr", k=7, client=client, dtype="float64", block_cols=48)
    rep = out.attrs["error_report"]
    mean, U, S, V = model_matrices(out, M.shape[0])
    expected = direct_prefix_rmse(M.astype(np.float64), mean, U, S, V)
    got = np.array(rep["abrdf_rmse_prefix"])
    assert got.shape == (8,) and got[-1] == pytest.approx(rep["abrdf_rmse"], rel=1e-12)
    assert np.allclose(got, expected, rtol=0, atol=tol(np.float64, rounding_factor(*M.shape) * 10) * SPECTRUM[0])
    assert np.all(np.diff(got) <= 0)
    assert "rank_selection" not in out.attrs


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


# --------------------------------------------------------------------------------------------------------
# crops and direction subsets

CROP_SHAPE = (4, 5, 3, 16, 12)
TILE = (4, 4)


@pytest.fixture(scope="module")
def tiled_raw(tmp_path_factory):
    """Rank-12 data in 4 x 4 texel chunks (4 x 3 = 12 chunks)."""
    rng = np.random.default_rng(12)
    M, ds = known_spectrum_btf(rng, CROP_SHAPE)
    path = write_btf(ds, tmp_path_factory.mktemp("crop") / "raw.zarr", tile=TILE)
    return M.reshape(CROP_SHAPE), path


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
    chunk_bytes = int(np.prod(CROP_SHAPE[:3])) * TILE[0] * TILE[1] * 8   # float64 store, uncompressed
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


# --------------------------------------------------------------------------------------------------------
# the real CLI


def test_cli_target_crop_and_plots(tiled_raw, tmp_path):
    from _helpers import error_lines, run_cli

    _, path = tiled_raw
    out = tmp_path / "c.zarr"
    r = run_cli("compress", path, out, "-k", 10, "--target-rmse", 1e-3, "--texels", "0:8,4:12", "--views", "1:4",
                "--workers", 1, "--threads-per-worker", 2, "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    sel = summary["rank_selection"]
    assert sel["met"] and summary["error_report"]["abrdf_rmse"] <= 1e-3
    assert len(summary["error_report"]["abrdf_rmse_prefix"]) == sel["k"] + 1
    r = run_cli("evaluate", path, out, "--plots", tmp_path / "plots", "--workers", 1, "--json")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["abrdf_rmse_prefix"][-1] == pytest.approx(summary["error_report"]["abrdf_rmse"], rel=1e-5)
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == sorted(
        ["spectrum.png", "error_vs_rank.png", "texel_error.png", "direction_error.png"])
    # A target the cap cannot meet: exit 0 with one warning line that says by how much.
    r = run_cli("compress", path, tmp_path / "d.zarr", "-k", 2, "--target-rmse", 1e-9, "--workers", 1)
    assert r.returncode == 0, r.stderr
    warnings = [line for line in r.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "not met" in warnings[0] and "short" in warnings[0]
    # Per-channel ranks: the summary names them, evaluate reads the per-channel store.
    r = run_cli("compress", path, tmp_path / "pc.zarr", "-k", 3, "--color", "ycocg", "--chroma-k", 1, "--workers", 1,
                "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["channel_ranks"] == {"Y": 3, "Co": 1, "Cg": 1}
    r = run_cli("evaluate", path, tmp_path / "pc.zarr", "--workers", 1, "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["n_components"] == 5
    # Bad crops and targets: one error line, exit non-zero, nothing written.
    for args in (["--texels", "0:99,0:4"], ["--views", "2,1"], ["--target-rmse", 0.1, "--energy", 0.9],
                 ["--energy", 1.5], ["--chroma-k", 2], ["--color", "ycocg", "--energy", 0.9]):
        r = run_cli("compress", path, tmp_path / "e.zarr", "-k", 2, *args)
        assert r.returncode != 0 and len(error_lines(r.stderr)) == 1, (args, r.stderr)
        assert "Traceback" not in r.stderr
    assert not (tmp_path / "e.zarr").exists()


# --------------------------------------------------------------------------------------------------------
# per-channel ranks after a colour decorrelation


def per_channel_lowrank_btf(rng, shape, ranks, color="ycocg"):
    """An RGB BTF whose decorrelated channels have exactly the given ranks (about their means)."""
    from btfdist.model.percolor import COLOR_MODELS

    nv, nl, _, ny, nx = shape
    names, forward = COLOR_MODELS[color]
    channels = []
    for r in ranks:
        M, *_ = matrix_with_spectrum(rng, nv * nl, ny * nx, np.logspace(0, -1, r), mean=rng.uniform(0.5, 1, nv * nl))
        channels.append(M.reshape(nv, nl, ny, nx))
    decorrelated = np.stack(channels, axis=2)
    rgb = np.einsum("rc,vlcyx->vlryx", np.linalg.inv(forward), decorrelated)
    ds = make_dataset(rgb, np.linspace(0, 60, nv), np.zeros(nv), np.linspace(0, 70, nl), np.linspace(-90, 90, nl))
    return rgb, ds


def test_as_joint_equals_the_per_channel_model(rng):
    from btfdist.model.decode import decode
    from btfdist.model.percolor import COLOR_MODELS, as_joint

    names, forward = COLOR_MODELS["ycbcr"]
    nv, nl, ny, nx, ks = 3, 4, 5, 6, (4, 2, 1)
    comp = xr.Dataset(attrs={"compressed_kind": "per-channel", "color_model": "ycbcr", "color_channels": list(names),
                             "to_rgb": np.linalg.inv(forward).tolist()})
    channels = []
    for name, kc in zip(names, ks):
        U, S, V, mean = (rng.standard_normal((nv, nl, kc)), rng.uniform(1, 2, kc), rng.standard_normal((ny, nx, kc)),
                         rng.standard_normal((nv, nl)))
        comp[f"U_{name}"] = (("view", "light", f"component_{name}"), U)
        comp[f"S_{name}"] = ((f"component_{name}",), S)
        comp[f"V_{name}"] = (("y", "x", f"component_{name}"), V)
        comp[f"mean_{name}"] = (("view", "light"), mean)
        channels.append(mean[..., None, None] + np.einsum("vlk,k,yxk->vlyx", U, S, V))
    expected = np.einsum("rc,cvlyx->vlryx", np.linalg.inv(forward), np.stack(channels))
    joint = as_joint(comp)
    got = joint["mean"].values[..., None, None] + np.einsum("vlck,k,yxk->vlcyx", joint.U.values, joint.S.values,
                                                           joint.V.values)
    assert np.max(np.abs(got - expected)) <= tol(np.float64, 64) * np.max(np.abs(expected))
    assert np.max(np.abs(decode(comp).values - expected)) <= tol(np.float32, 8) * np.max(np.abs(expected))


def test_per_channel_ranks_beat_rgb_at_equal_storage(client, tmp_path):
    from _reference import dense_pca
    from btfdist.model.percolor import storage_values

    rng = np.random.default_rng(13)
    shape, ranks = (4, 5, 3, 12, 12), (5, 2, 2)
    rgb, ds = per_channel_lowrank_btf(rng, shape, ranks)
    path = write_btf(ds, tmp_path / "raw.zarr", tile=(12, 12))
    out = btfdist.compress(path, tmp_path / "pc.zarr", k=5, color="ycocg", chroma_k=2, client=client,
                           dtype="float64")
    assert out.attrs["channel_ranks"] == {"Y": 5, "Co": 2, "Cg": 2}
    report = btfdist.evaluate(path, tmp_path / "pc.zarr", client=client)
    scale = float(np.max(np.abs(rgb)))
    # Each channel has exactly its rank: the per-channel model reproduces the data to float64 rounding.
    assert report["abrdf_rmse"] <= tol(np.float64, rounding_factor(60, 144) * 10) * scale
    # The same storage spent on one joint RGB factorization: the exact truncated SVD at that rank is the best
    # any joint model can do, and it is far from exact (the joint rank is 9, the storage buys fewer).
    m, n = 60, 144
    k_rgb = (storage_values(out) - m) // (m + n + 1)
    assert k_rgb < sum(ranks)
    M = rgb.reshape(m, n)
    mean, U, S, V = dense_pca(M)
    best_rgb = direct_prefix_rmse(M, mean, U[:, :k_rgb], S[:k_rgb], V[:, :k_rgb])[-1]
    assert best_rgb > 1e3 * report["abrdf_rmse"]


@pytest.mark.parametrize("kwargs, match", [
    (dict(chroma_k=2), "needs a colour decorrelation"),
    (dict(color="lab"), "color must be one of"),
    (dict(color="ycocg", chroma_k=0), "chroma_k must be at least 1"),
    (dict(color="ycocg", target_rmse=0.1), "choose one rank"),
])
def test_bad_colour_options(raw, tmp_path, kwargs, match):
    _, path = raw
    with pytest.raises(ValueError, match=match):
        btfdist.compress(path, tmp_path / "c.zarr", k=2, client=object(), **kwargs)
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
