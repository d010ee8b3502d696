"""Raw BTF stores: Zarr round trips, float16 on disk, lazy and delayed writes, atomic overwrites, opening
(missing paths, foreign stores, read-only access)."""

import json
import os

import dask.array as da
import numpy as np
import pytest
import xarray as xr

import btfdist
from btfdist.model.layout import DIMS, as_matrix, make_dataset
from btfdist.io.stores import open_btf, write_btf
from btfdist.errors import BTFFormatError

SHAPE = (13, 13, 3, 6, 10)  # small_set views x lights, RGB, 6 x 10 texels


@pytest.fixture
def data():
    return np.random.default_rng(7).random(SHAPE, dtype=np.float32)


@pytest.fixture
def ds(data, small_set):
    return make_dataset(data, small_set.theta, small_set.phi, small_set.theta, small_set.phi,
                        sampling="test-13", source="unit test", attrs={"note": "kept"})


@pytest.fixture
def store(ds, tmp_path):
    return write_btf(ds, tmp_path / "raw.zarr", tile=(2, 10))


def _siblings(tmp_path):
    return sorted(p.name for p in tmp_path.iterdir())


def _chunk_shape(store, var="btf"):
    return tuple(json.loads((store / var / "zarr.json").read_text())["chunk_grid"]["configuration"]["chunk_shape"])


# --------------------------------------------------------------------------------------------------------
# round trips and writes


def test_round_trip(store, ds, data):
    opened = open_btf(store)
    assert isinstance(opened["btf"].data, da.Array)  # lazy
    assert opened["btf"].dtype == np.float32
    np.testing.assert_array_equal(opened["btf"].values, data)
    # the store's attributes, plus the marker that lets a later overwrite=True replace it
    assert opened.attrs == {**ds.attrs, "btfdist_written": btfdist.__version__}
    xr.testing.assert_identical(opened.drop_vars("btf").compute(), ds.drop_vars("btf").assign_attrs(opened.attrs))
    assert opened.attrs["cosine_in_data"] is False
    # dask chunks are exactly the store's chunks
    assert _chunk_shape(store) == (13, 13, 3, 2, 10)
    assert opened["btf"].data.chunks == ((13,), (13,), (3,), (2, 2, 2), (10,))


def test_float16_on_disk(ds, data, tmp_path):
    path = write_btf(ds, tmp_path / "half.zarr", dtype="float16")
    meta = json.loads((path / "btf" / "zarr.json").read_text())
    assert meta["data_type"] == "float16"
    opened = open_btf(path)
    assert opened["btf"].dtype == np.float16
    np.testing.assert_array_equal(opened["btf"].values, data.astype(np.float16))
    assert as_matrix(opened).dtype == np.float32  # the linear algebra needs at least float32


def test_write_from_dask_keeps_chunks_lazy(ds, data, tmp_path):
    calls = []

    def block(x):
        if x.size:  # dask calls it once on an empty array to learn the output type
            calls.append(x.shape)
        return x

    lazy = ds.copy()
    lazy["btf"] = (DIMS, da.from_array(data, chunks=(13, 13, 3, 3, 10)).map_blocks(block, dtype=np.float32))
    path = write_btf(lazy, tmp_path / "lazy.zarr", tile=(3, 10))
    assert sorted(calls) == [(13, 13, 3, 3, 10)] * 2  # one call per chunk, never the whole array
    np.testing.assert_array_equal(open_btf(path)["btf"].values, data)


def test_overwrite_replaces_atomically(store, ds, tmp_path, tree_digest):
    before = tree_digest(store)
    with pytest.raises(FileExistsError, match="already exists; pass overwrite=True"):
        write_btf(ds, store)
    assert tree_digest(store) == before
    new = ds.copy()
    new["btf"] = ds["btf"] * 2
    write_btf(new, store, overwrite=True)
    np.testing.assert_array_equal(open_btf(store)["btf"].values, ds["btf"].values * 2)
    assert _siblings(tmp_path) == ["raw.zarr"]  # no temporary or old copy left behind


def test_overwrite_refuses_what_is_not_a_store(ds, tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    (folder / "keep.txt").write_text("precious")
    with pytest.raises(FileExistsError, match="not a Zarr store"):
        write_btf(ds, folder, overwrite=True)
    assert (folder / "keep.txt").read_text() == "precious"


def test_failed_write_leaves_nothing(ds, store, tmp_path, tree_digest):
    def explode(x, block_info=None):
        if block_info[None]["chunk-location"][3] == 1:
            raise RuntimeError("disk on fire")
        return x

    broken = ds.copy()
    broken["btf"] = (DIMS, da.from_array(ds["btf"].values, chunks=(13, 13, 3, 2, 10)).map_blocks(
        explode, dtype=np.float32))
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_btf(broken, tmp_path / "new.zarr", tile=(2, 10))
    assert _siblings(tmp_path) == ["raw.zarr"]
    before = tree_digest(store)
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_btf(broken, store, tile=(2, 10), overwrite=True)
    assert tree_digest(store) == before  # the old store survives a failed overwrite
    assert _siblings(tmp_path) == ["raw.zarr"]


def test_delayed_write(ds, tmp_path):
    target = tmp_path / "later.zarr"
    delayed = write_btf(ds, target, compute=False)
    assert not target.exists()
    assert delayed.compute() == target
    np.testing.assert_array_equal(open_btf(target)["btf"].values, ds["btf"].values)
    assert _siblings(tmp_path) == ["later.zarr"]


# --------------------------------------------------------------------------------------------------------
# opening: missing paths, foreign stores, read only


def test_open_missing_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.zarr does not exist"):
        open_btf(tmp_path / "nope.zarr")


def test_open_not_a_store(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "file.zarr").write_text("hello")
    for path in (tmp_path / "empty", tmp_path / "file.zarr"):
        with pytest.raises(BTFFormatError, match="is not a Zarr store"):
            open_btf(path)


def test_open_wrong_layout_names_path_and_leaves_store(ds, tmp_path, tree_digest):
    path = tmp_path / "other.zarr"
    ds.rename({"btf": "radiance"}).to_zarr(path, zarr_format=3, consolidated=False)
    before = tree_digest(path)
    with pytest.raises(BTFFormatError, match=r"other.zarr: no data variable 'btf' \(found: radiance\)"):
        open_btf(path)
    assert tree_digest(path) == before


def test_open_does_not_modify(store, tree_digest):
    before = tree_digest(store)
    stat = os.stat(store)
    opened = open_btf(store)
    opened["btf"].values  # read everything
    as_matrix(opened).sum().compute()
    assert tree_digest(store) == before
    assert os.stat(store).st_mtime_ns == stat.st_mtime_ns


def test_top_level_open_btf(store, data):
    import btfdist

    assert btfdist.open_btf is open_btf
    np.testing.assert_array_equal(btfdist.open_btf(store)["btf"].values, data)
