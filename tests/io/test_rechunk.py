"""Rechunking acquisition-layout stores (one image per chunk) into column tiles."""

import json

import numpy as np
import pytest

from btfdist.errors import BTFFormatError
from btfdist.model.layout import make_dataset
from btfdist.io.stores import open_btf, write_btf
from btfdist.io.rechunk import _group_shape, rechunk_to_columns

SHAPE = (13, 13, 3, 9, 11)


@pytest.fixture
def data():
    return np.random.default_rng(11).random(SHAPE, dtype=np.float32)


def _acquisition_store(data, small_set, path, image_chunks=(1, 1, 3)):
    """A store as a capture rig writes it: chunks of one view and one light (all texels)."""
    ds = make_dataset(data, small_set.theta, small_set.phi, small_set.theta, small_set.phi, sampling="test-13")
    chunks = dict(zip(("view", "light", "channel"), image_chunks))
    ds.chunk(chunks).to_zarr(path, zarr_format=3, consolidated=False)
    return path


def _chunk_shape(store):
    return json.loads((store / "btf" / "zarr.json").read_text())["chunk_grid"]["configuration"]["chunk_shape"]


@pytest.mark.parametrize("image_chunks, max_mem", [
    ((1, 1, 3), "1GB"),      # one image per chunk, everything in one first-pass group
    ((1, 1, 3), 20_000),     # budget of ~5 images: many groups (see test_group_shape)
    ((1, 1, 1), 200_000),    # one channel per chunk too, a few groups
    ((2, 13, 3), 100_000),   # two views per chunk
])
def test_rechunk_acquisition_store(data, small_set, tmp_path, tree_digest, image_chunks, max_mem):
    src = _acquisition_store(data, small_set, tmp_path / "acq.zarr", image_chunks)
    before = tree_digest(src)
    with pytest.raises(BTFFormatError, match="chunks split the view axis.*rechunk_to_columns"):
        open_btf(src)
    dst = rechunk_to_columns(src, tmp_path / "cols.zarr", tile=(4, 11), max_mem=max_mem)
    out = open_btf(dst)
    assert _chunk_shape(dst) == [13, 13, 3, 4, 11]
    np.testing.assert_array_equal(out["btf"].values, data)
    assert out.attrs["sampling"] == "test-13"
    np.testing.assert_array_equal(out["light_phi"], small_set.phi)
    assert tree_digest(src) == before  # the source is only read
    assert sorted(p.name for p in tmp_path.iterdir()) == ["acq.zarr", "cols.zarr"]  # intermediate removed


def test_group_shape():
    import dask.array as da

    images = da.zeros(SHAPE, chunks=(1, 1, 3, 9, 11), dtype=np.float32)  # 1188 bytes per image
    assert _group_shape(images, 20_000 // 3) == (1, 5)   # 5 images fit: 5 lights of one view
    assert _group_shape(images, 1188 * 13 * 2) == (2, 13)  # two whole light rows
    assert _group_shape(images, 10**9) == (13, 13)
    pairs = da.zeros(SHAPE, chunks=(2, 13, 3, 9, 11), dtype=np.float32)
    assert _group_shape(pairs, 100_000 // 3) == (2, 13)
    with pytest.warns(UserWarning, match="exceeds the memory budget"):
        assert _group_shape(pairs, 1000) == (2, 13)


def test_column_store_takes_the_direct_path(data, small_set, tmp_path):
    ds = make_dataset(data, small_set.theta, small_set.phi, small_set.theta, small_set.phi)
    src = write_btf(ds, tmp_path / "a.zarr", tile=(9, 11))
    dst = rechunk_to_columns(src, tmp_path / "b.zarr", tile=(1, 11))
    assert _chunk_shape(dst) == [13, 13, 3, 1, 11]
    np.testing.assert_array_equal(open_btf(dst)["btf"].values, data)


def test_rechunk_refuses_existing_target_before_work(data, small_set, tmp_path, tree_digest):
    src = _acquisition_store(data, small_set, tmp_path / "acq.zarr")
    dst = write_btf(make_dataset(data, small_set.theta, small_set.phi, small_set.theta, small_set.phi),
                    tmp_path / "cols.zarr")
    before = tree_digest(dst)
    with pytest.raises(FileExistsError, match="already exists"):
        rechunk_to_columns(src, dst)
    assert tree_digest(dst) == before
    rechunk_to_columns(src, dst, overwrite=True, tile=(3, 3), dtype="float16")
    out = open_btf(dst)
    assert out["btf"].dtype == np.float16
    np.testing.assert_array_equal(out["btf"].values, data.astype(np.float16))


def test_rechunk_missing_source(tmp_path):
    with pytest.raises(FileNotFoundError):
        rechunk_to_columns(tmp_path / "nope.zarr", tmp_path / "out.zarr")
    assert list(tmp_path.iterdir()) == []
