"""The raw BTF layout: building, validating, the chunk shape, the matrix view and its inverses, bad input."""

import numpy as np
import pytest

from btfdist.model.layout import (DIMS, MAX_CHUNK_BYTES, TARGET_CHUNK_BYTES, as_matrix, choose_tile, columns_to_image,
                                  from_matrix, make_dataset, rows_to_directions, validate_dataset)
from btfdist.errors import BTFFormatError
from btfdist.io.stores import open_btf, write_btf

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


# --------------------------------------------------------------------------------------------------------
# building


def test_make_dataset_layout(ds, data, small_set):
    assert ds["btf"].dims == DIMS
    assert ds.attrs == {"note": "kept", "sampling": "test-13", "color_space": "linear sRGB",
                        "cosine_in_data": False, "units": "relative radiance", "source": "unit test",
                        "row_order": "view,light,channel", "column_order": "y,x"}
    np.testing.assert_array_equal(ds["view_theta"], small_set.theta)
    np.testing.assert_array_equal(ds["light_phi"], small_set.phi)
    assert ds["channel"].values.tolist() == ["R", "G", "B"]
    assert ds["y"].values.tolist() == list(range(6)) and ds["x"].values.tolist() == list(range(10))
    assert ds["btf"].data is data  # no copy


# --------------------------------------------------------------------------------------------------------
# chunks and the matrix view


@pytest.mark.parametrize("shape, itemsize, expected", [
    ((81, 81, 3, 256, 256), 4, (5, 256)),       # row 20.2 MB: 5 rows make ~96 MiB
    ((81, 81, 3, 64, 64), 4, (16, 64)),         # rows of 5 MB: 20 rows make 96 MiB, so 4 chunks: of 16 rows
    ((151, 151, 3, 1024, 1024), 4, (1, 342)),   # row 280 MB > 128 MiB: 3 pieces of one row (368 make 96 MiB)
    ((151, 151, 3, 1024, 1024), 2, (1, 512)),   # float16: 736 columns make 96 MiB, so 2 pieces
    ((13, 13, 3, 6, 10), 4, (6, 10)),           # tiny: one chunk
    ((81, 81, 3, 2, 1700), 4, (1, 1700)),       # one row of 127.6 MiB: just under the limit, whole
    ((81, 81, 3, 2, 1800), 4, (1, 900)),        # one row of 135 MiB: over the limit, in two halves
])
def test_choose_tile_known(shape, itemsize, expected):
    assert choose_tile(shape, itemsize) == expected


@pytest.mark.parametrize("shape", [(81, 81, 3, 512, 512), (151, 151, 3, 800, 600), (81, 81, 3, 64, 3000),
                                   (13, 13, 3, 4000, 4000), (151, 151, 1, 300, 7), (81, 81, 3, 21, 64),
                                   (81, 81, 3, 64, 64), (81, 81, 3, 70, 64), (151, 151, 3, 3, 400)])
def test_choose_tile_sizes(shape):
    ty, tx = choose_tile(shape)
    column = int(np.prod(shape[:3])) * 4
    nbytes = column * ty * tx
    assert TARGET_CHUNK_BYTES / 2 - column * tx / 2 <= nbytes <= MAX_CHUNK_BYTES or (ty, tx) == shape[3:]
    assert tx == shape[4] or ty == 1  # a chunk is a contiguous range of matrix columns
    # As many chunks as the target size makes, as even as whole units allow: the last one is never a runt
    # (no shorter than the others by as many units as there are chunks).
    extent, length, unit = (shape[3], ty, column * tx) if tx == shape[4] else (shape[4], tx, column)
    count = -(-extent // length)
    assert count == -(-extent // max(1, min(extent, round(TARGET_CHUNK_BYTES / unit))))
    assert extent - (count - 1) * length > length - count


def test_as_matrix_c_order(store, data):
    M = as_matrix(open_btf(store))
    assert M.shape == (13 * 13 * 3, 60)
    assert M.chunks[1] == (20, 20, 20)  # one column block per store chunk: no regrouping
    np.testing.assert_array_equal(M.compute(), data.reshape(507, 60))
    # spot-check the convention: row (v, l, c), column (y, x)
    v, l, c, y, x = 4, 7, 2, 5, 3
    assert M[(v * 13 + l) * 3 + c, y * 10 + x].compute() == data[v, l, c, y, x]


def test_as_matrix_row_piece_tiles(ds, data, tmp_path):
    path = write_btf(ds, tmp_path / "pieces.zarr", tile=(1, 4))  # pieces of rows: still contiguous columns
    M = as_matrix(open_btf(path))
    assert M.chunks[1] == (4, 4, 2) * 6
    np.testing.assert_array_equal(M.compute(), data.reshape(507, 60))


def test_as_matrix_square_tiles_still_c_order(ds, data, tmp_path):
    path = write_btf(ds, tmp_path / "square.zarr", tile=(3, 5))  # not contiguous: dask regroups them
    np.testing.assert_array_equal(as_matrix(open_btf(path)).compute(), data.reshape(507, 60))


def test_as_matrix_numpy_dataset_and_dataarray(ds, data):
    np.testing.assert_array_equal(as_matrix(ds).compute(), data.reshape(507, 60))
    np.testing.assert_array_equal(as_matrix(ds["btf"]).compute(), data.reshape(507, 60))


def test_inverse_helpers(store, data):
    opened = open_btf(store)
    back = from_matrix(as_matrix(opened), opened)
    assert back.dims == DIMS
    np.testing.assert_array_equal(back.values, data)
    np.testing.assert_array_equal(back["view_theta"], opened["view_theta"])
    rng = np.random.default_rng(3)
    V = rng.random((60, 4))
    image = columns_to_image(V, opened)
    assert image.dims == ("y", "x", "component") and image.shape == (6, 10, 4)
    assert image[5, 3, 2] == V[5 * 10 + 3, 2]
    U = rng.random((507, 4))
    dirs = rows_to_directions(U, opened)
    assert dirs.dims == ("view", "light", "channel", "component")
    assert dirs[4, 7, 2, 1] == U[(4 * 13 + 7) * 3 + 2, 1]
    assert dirs["light_theta"].values.tolist() == opened["light_theta"].values.tolist()
    mean = rows_to_directions(U[:, 0], opened, name="mean")
    assert mean.dims == ("view", "light", "channel")
    with pytest.raises(ValueError, match="expected shape"):
        columns_to_image(V[:59], opened)
    with pytest.raises(ValueError, match=r"expected \(m, n\) = \(507, 60\)"):
        from_matrix(U, opened)


# --------------------------------------------------------------------------------------------------------
# bad input: one clear error each, nothing written, input unchanged


def _without_attr(ds, key):
    out = ds.copy()
    out.attrs = {k: v for k, v in ds.attrs.items() if k != key}
    return out


BAD_DATASETS = [
    # (id, how to break a good dataset, the message)
    ("renamed variable", lambda d: d.rename({"btf": "data"}), r"no data variable 'btf' \(found: data\); rename"),
    ("transposed", lambda d: d.transpose("light", "view", "channel", "y", "x"), "reorder with ds.transpose"),
    ("renamed dim", lambda d: d.rename({"channel": "band"}), "expected .*rename the axes"),
    ("missing coordinate", lambda d: d.drop_vars("view_phi"), "missing coordinate 'view_phi'"),
    ("coordinate on the wrong dim",
     lambda d: d.drop_vars("light_theta").assign_coords(light_theta=("view", d["view_theta"].values)),
     r"'light_theta' is on dims \('view',\), expected \('light',\)"),
    ("NaN angle", lambda d: d.assign_coords(light_phi=d["light_phi"].where(d["light_phi"] < 300)),
     r"light directions: phi\[12\] is nan"),
    ("radians by mistake", lambda d: d.assign_coords(view_theta=d["view_theta"] + 100), r"outside \[0, 90\]"),
    ("int dtype", lambda d: d.assign(btf=d["btf"].astype("int16")), "dtype int16.*astype"),
    ("complex dtype", lambda d: d.assign(btf=d["btf"].astype("complex64")), "dtype complex64"),
    ("missing attribute", lambda d: _without_attr(d, "sampling"), "missing attribute 'sampling'"),
    ("wrong row order", lambda d: d.assign_attrs(row_order="light,view,channel"), "row_order='light,view,channel'"),
    ("duplicate channels", lambda d: d.assign_coords(channel=["R", "R", "B"]), "must be unique"),
    ("split light chunks", lambda d: d.chunk({"light": 4}),
     r"chunks split the light axis \(4 chunks\).*rechunk_to_columns"),
]


@pytest.mark.parametrize("name, breaker, message", BAD_DATASETS, ids=[b[0] for b in BAD_DATASETS])
def test_bad_dataset(ds, tmp_path, name, breaker, message):
    bad = breaker(ds)
    with pytest.raises(BTFFormatError, match=message) as info:
        validate_dataset(bad)
    assert "\n" not in str(info.value)
    if name != "split light chunks":  # write_btf rechunks any chunking; everything else it refuses
        with pytest.raises(BTFFormatError, match=message):
            write_btf(bad, tmp_path / "out.zarr")
        assert not (tmp_path / "out.zarr").exists()
    assert _siblings(tmp_path) == []  # nothing written, not even a temporary directory


@pytest.mark.parametrize("kwargs, message", [
    (dict(view_theta=np.zeros(12), view_phi=np.zeros(12)), "12 view directions were given but the data has 13 views"),
    (dict(light_theta=np.zeros(14), light_phi=np.zeros(14)), "14 light directions .* 13 lights"),
    (dict(light_phi=np.full(13, np.nan)), r"light directions: phi\[0\] is nan"),
    (dict(channels=("R", "G")), r"2 channel names \['R', 'G'\] .* 3 channels"),
    (dict(attrs={"row_order": "x"}), "btfdist's convention is 'view,light,channel'"),
])
def test_make_dataset_bad_input(data, small_set, kwargs, message):
    args = dict(view_theta=small_set.theta, view_phi=small_set.phi, light_theta=small_set.theta,
                light_phi=small_set.phi)
    args.update(kwargs)
    with pytest.raises(BTFFormatError, match=message):
        make_dataset(data, **args)


def test_make_dataset_bad_data(small_set):
    t, p = small_set.theta, small_set.phi
    with pytest.raises(BTFFormatError, match=r"5 axes .* got shape \(13, 13, 3, 6\)"):
        make_dataset(np.zeros((13, 13, 3, 6), np.float32), t, p, t, p)
    with pytest.raises(BTFFormatError, match="dtype int32"):
        make_dataset(np.zeros((13, 13, 3, 2, 2), np.int32), t, p, t, p)
