"""A raw store written by plain xarray (``ds.to_zarr(...)``, zarr's default chunks, which split the view and
light axes) is read directly: each task reads all the chunks of its texel tile (issue 19 item 18)."""

import warnings

import numpy as np
import pytest
import xarray as xr
import zarr

from _helpers import env_with, run_cli, tree_hash
from btfdist.errors import RechunkWarning
from btfdist.io.reader import open_source
from btfdist.model.layout import make_dataset


def _plain_store(path, shape=(20, 20, 3, 16, 16)):
    # Three components far above a 1e-4 noise floor: a rank-3 factorization that any correct solver finds to
    # float32 rounding, whatever its iterations (a flat spectrum would measure the solver's convergence).
    rng = np.random.default_rng(7)
    nv, nl = shape[:2]
    m, n = int(np.prod(shape[:3])), int(np.prod(shape[3:]))
    signal = (rng.uniform(0, 0.1, (m, 3)) * [3.0, 2.0, 1.0]) @ rng.uniform(-1, 1, (3, n))
    values = (0.5 + signal + rng.uniform(-1e-4, 1e-4, (m, n))).reshape(shape).astype(np.float32)
    ds = make_dataset(values, np.linspace(0, 60, nv), np.zeros(nv),
                      np.linspace(0, 60, nl), np.linspace(0, 90, nl))
    ds.to_zarr(path, zarr_format=3, consolidated=False)   # as a user would, zarr choosing the chunks
    assert zarr.open_array(str(path / "btf")).chunks[:2] != shape[:2]   # the view/light axes are split
    return ds


def test_compress_reads_a_plain_xarray_store_directly(tmp_path):
    ds = _plain_store(tmp_path / "plain.zarr")
    before = tree_hash(tmp_path / "plain.zarr")
    r = run_cli("compress", tmp_path / "plain.zarr", tmp_path / "out.zarr", "-k", 3, "--json",
                env=env_with(tmp_path), cwd=tmp_path, timeout=180)
    assert r.returncode == 0, r.stderr
    assert "warning" not in r.stderr and "rechunk" not in r.stderr   # read as it is, nothing said
    assert tree_hash(tmp_path / "plain.zarr") == before
    # The same factorization as the SVD of the matrix: S to float32 rounding (products of 1200 rows; the
    # noise's share of the rank-3 subspace is (1e-4 / sigma_3)^2, below that).
    M = ds["btf"].values.reshape(-1, 16 * 16).astype(np.float64)
    expected = np.linalg.svd(M - M.mean(axis=1, keepdims=True), compute_uv=False)[:3]
    S = xr.open_zarr(tmp_path / "out.zarr", consolidated=False)["S"].values
    np.testing.assert_allclose(S, expected, rtol=1e-4)


def test_chunks_too_wide_for_a_block_are_rechunked_saying_so(tmp_path, monkeypatch):
    import btfdist.model.layout as layout

    ds = _plain_store(tmp_path / "plain.zarr")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        opened, _ = open_source(tmp_path / "plain.zarr")   # within the limit: directions joined, texels kept
    chunks = opened["btf"].data.chunks
    assert [len(c) for c in chunks[:3]] == [1, 1, 1] and chunks[3:] == zarr_chunks(tmp_path)
    # A block limit below one joined tile: the texels are rechunked too, and a RechunkWarning says so.
    monkeypatch.setattr(layout, "MAX_CHUNK_BYTES", 20 * 20 * 3 * 16 * 16 * 4 - 1)
    monkeypatch.setattr(layout, "TARGET_CHUNK_BYTES", 20 * 20 * 3 * 16 * 4)   # one texel row per tile
    with pytest.warns(RechunkWarning, match=rf"{tmp_path / 'plain.zarr'}: its chunks split the direction axes "
                                            r"and span 16 x 16 texels.*rechunking on the fly to 1 x 16 texel tiles"):
        opened, _ = open_source(tmp_path / "plain.zarr")
    chunks = opened["btf"].data.chunks
    assert [len(c) for c in chunks[:3]] == [1, 1, 1] and set(chunks[3]) == {1}
    np.testing.assert_array_equal(opened["btf"].values, ds["btf"].values)


def zarr_chunks(tmp_path):
    y, x = zarr.open_array(str(tmp_path / "plain.zarr" / "btf")).chunks[3:]
    return ((y,) * (16 // y), (x,) * (16 // x))
