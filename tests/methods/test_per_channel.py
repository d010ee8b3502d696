"""The per-channel method end to end on a real LocalCluster and real Zarr stores: ranks per decorrelated
channel beat one RGB factorization of equal storage; bad colour options fail before any work."""

import numpy as np
import pytest

import btfdist
from _helpers import spectrum_store
from _reference import direct_prefix_rmse, matrix_with_spectrum, rounding_factor, tol
from btfdist.io.stores import write_btf
from btfdist.model.layout import make_dataset


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    return spectrum_store(tmp_path_factory.mktemp("scene"))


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
