"""Property tests of the boundaries: readers and option parsing raise their one documented error type on
any malformed input, and never hang."""

import time

import numpy as np
import pytest
import xarray as xr
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from btfdist.errors import DFMFError
from btfdist.io.dfmf import export_dfmf, import_dfmf
from btfdist.errors import BTFFormatError
from btfdist.model.layout import make_dataset
from btfdist.io.stores import open_btf, write_btf
from btfdist.errors import ConfigError
from btfdist.config import validate

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def dfmf_bytes(tmp_path_factory):
    rng = np.random.default_rng(0)
    nv, nl, nc, ny, nx, k = 2, 3, 3, 4, 5, 2
    U = np.linalg.qr(rng.standard_normal((nv * nl * nc, k)))[0].reshape(nv, nl, nc, k)
    V = np.linalg.qr(rng.standard_normal((ny * nx, k)))[0].reshape(ny, nx, k)
    ds = xr.Dataset(
        {"U": (("view", "light", "channel", "component"), U), "S": (("component",), [2.0, 1.0]),
         "V": (("y", "x", "component"), V), "mean": (("view", "light", "channel"), rng.uniform(1, 2, (nv, nl, nc)))},
        coords={"view_theta": ("view", [0.0, 30]), "view_phi": ("view", [0.0, 90]),
                "light_theta": ("light", [0.0, 15, 45]), "light_phi": ("light", [0.0, 90, 180]),
                "channel": ["R", "G", "B"], "y": np.arange(ny), "x": np.arange(nx)},
        attrs={"cosine_in_data": False})
    path = export_dfmf(ds, tmp_path_factory.mktemp("dfmf") / "ok.dfmf")
    return path.read_bytes()


@SETTINGS
@given(data=st.data())
def test_damaged_dfmf_raises_dfmf_error_only(tmp_path, dfmf_bytes, data):
    raw = bytearray(dfmf_bytes)
    kind = data.draw(st.sampled_from(["truncate", "flip", "garbage"]), label="damage")
    if kind == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw) - 1), label="keep bytes")]
    elif kind == "flip":
        for _ in range(data.draw(st.integers(1, 8), label="flips")):
            i = data.draw(st.integers(0, len(raw) - 1), label="offset")
            raw[i] = data.draw(st.integers(0, 255), label="byte")
    else:
        raw = bytearray(data.draw(st.binary(max_size=400), label="bytes"))
    path = tmp_path / "damaged.dfmf"
    path.write_bytes(bytes(raw))
    start = time.perf_counter()
    try:
        import_dfmf(path)          # a flipped byte inside the values may still be a valid file
    except DFMFError as err:
        assert "\n" not in str(err)
    assert time.perf_counter() - start < 10
    assert path.read_bytes() == bytes(raw), "the reader must not modify its input"


@pytest.fixture(scope="module")
def good_store(tmp_path_factory):
    rng = np.random.default_rng(1)
    ds = make_dataset(rng.uniform(0, 1, (2, 2, 3, 4, 4)).astype(np.float32), [0.0, 30], [0.0, 0], [0.0, 45],
                      [0.0, 90])
    return write_btf(ds, tmp_path_factory.mktemp("store") / "ok.zarr")


@SETTINGS
@given(data=st.data())
def test_damaged_store_metadata_raises_a_format_error(tmp_path, good_store, data):
    import shutil

    store = tmp_path / "s.zarr"
    if store.exists():
        shutil.rmtree(store)
    shutil.copytree(good_store, store)
    meta = sorted(store.rglob("zarr.json"))
    target = meta[data.draw(st.integers(0, len(meta) - 1), label="which zarr.json")]
    text = target.read_bytes()
    cut = data.draw(st.integers(0, len(text)), label="cut")
    target.write_bytes(text[:cut] + data.draw(st.binary(max_size=40), label="tail"))
    start = time.perf_counter()
    try:
        ds = open_btf(store)
        ds["btf"].values  # noqa: B018 (a store that still opens must still read, or fail clearly)
    except (BTFFormatError, FileNotFoundError, OSError) as err:
        assert "\n" not in str(err).strip()
    assert time.perf_counter() - start < 20


KEYS = st.sampled_from(["k", "iters", "keep", "split-every", "seed", "block_cols", "dtype", "overwrite", "workers",
                        "memory-limit", "gpu", "timeout", "bogus", ""])
VALUES = st.one_of(st.none(), st.booleans(), st.integers(-5, 500), st.floats(allow_nan=True), st.text(max_size=8),
                   st.lists(st.integers(), max_size=2), st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


@settings(max_examples=300, deadline=None)
@given(options=st.dictionaries(st.sampled_from(["compress", "cluster", "other"]),
                               st.one_of(st.dictionaries(KEYS, VALUES, max_size=4), VALUES), max_size=3))
def test_config_validation_accepts_or_names_the_key(options):
    try:
        out = validate(options, "test.yaml")
    except ConfigError as err:
        assert str(err).startswith("test.yaml: ") and "\n" not in str(err)
        return
    for section, values in out.items():
        for key, value in values.items():
            assert "_" not in key


@settings(max_examples=300, deadline=None)
@given(text=st.text(alphabet="0123456789:-ab ", max_size=8))
def test_index_range_parsing(text):
    import click

    from btfdist.cli.data import _range

    try:
        value = _range(text)
    except click.BadParameter as err:
        assert text in str(err.message) or repr(text) in str(err.message)
        return
    assert isinstance(value, (int, slice))
