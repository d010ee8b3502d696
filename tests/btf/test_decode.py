"""Decoding a selection of a compressed BTF against the full reconstruction."""

import numpy as np
import pytest
import xarray as xr

from btfdist.model.decode import decode, nearest_direction
from btfdist.viz.decoded import write_decoded


@pytest.fixture
def compressed(rng):
    nv, nl, nc, ny, nx, k = 4, 5, 3, 6, 7, 3
    U = np.linalg.qr(rng.standard_normal((nv * nl * nc, k)))[0].reshape(nv, nl, nc, k)
    V = np.linalg.qr(rng.standard_normal((ny * nx, k)))[0].reshape(ny, nx, k)
    return xr.Dataset(
        {"U": (("view", "light", "channel", "component"), U), "S": (("component",), [3.0, 2.0, 1.0]),
         "V": (("y", "x", "component"), V), "mean": (("view", "light", "channel"), rng.uniform(1, 2, (nv, nl, nc)))},
        coords={"view_theta": ("view", [0.0, 15, 30, 45]), "view_phi": ("view", [0.0, 0, 90, 180]),
                "light_theta": ("light", [0.0, 15, 30, 45, 60]), "light_phi": ("light", [0.0, 90, 0, 270, 180]),
                "channel": ["R", "G", "B"], "y": np.arange(ny), "x": np.arange(nx)})


def full(ds):
    return ds["mean"].values[..., None, None] + np.einsum("vlck,k,yxk->vlcyx", ds["U"].values, ds["S"].values,
                                                           ds["V"].values)


@pytest.mark.parametrize("sel", [dict(), dict(view=2, light=slice(1, 4)), dict(y=[0, 5], x=slice(None, 3)),
                                 dict(channel=1, view=[3, 0])])
def test_selection_equals_the_same_part_of_the_full_reconstruction(compressed, sel):
    got = decode(compressed, **sel)
    ref = full(compressed)
    index = tuple(np.atleast_1d(np.arange(n)[sel[d]]) if d in sel else np.arange(n)
                  for d, n in zip(("view", "light", "channel", "y", "x"), ref.shape))
    np.testing.assert_allclose(got.values, ref[np.ix_(*index)], rtol=1e-6)
    assert got.dims == ("view", "light", "channel", "y", "x")


@pytest.mark.parametrize("sel, match", [(dict(view=4), r"view 4 is out of range \[0, 4\)"),
                                        (dict(light=-1), r"light -1 is out of range \[0, 5\)"),
                                        (dict(y=slice(2, 99)), "y range 2:99 is out of range"),
                                        (dict(x=slice(5, 5)), "selects nothing")])
def test_out_of_range_queries(compressed, sel, match):
    with pytest.raises(IndexError, match=match):
        decode(compressed, **sel)


def test_nearest_direction(compressed):
    assert nearest_direction(compressed, "light", 58, 175) == 4
    with pytest.raises(ValueError, match="not on the upper hemisphere"):
        nearest_direction(compressed, "view", 120, 0)


def test_write_png_and_npy(compressed, tmp_path):
    d = decode(compressed, view=1, light=2)
    np.testing.assert_array_equal(np.load(write_decoded(d, tmp_path / "a.npy")), d.values)
    import imageio.v3 as iio

    from btfdist.viz.decoded import png_pixels
    from btfdist.viz.show import srgb_encode

    img = iio.imread(write_decoded(d, tmp_path / "a.png", exposure=2.0))
    # The PNG holds exactly the tone-mapped pixels: sRGB of 2 * value, 8 bits, one channel per colour.
    expected = np.round(255 * srgb_encode(2.0 * np.moveaxis(d.values[0, 0], 0, -1))).astype(np.uint8)
    assert img.dtype == np.uint8 and img.shape == (6, 7, 3)
    np.testing.assert_array_equal(img, expected)
    np.testing.assert_array_equal(png_pixels(d, 2.0), expected)
    with pytest.raises(FileExistsError):
        write_decoded(d, tmp_path / "a.png")
    with pytest.raises(ValueError, match="one view/light pair"):
        write_decoded(decode(compressed), tmp_path / "b.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npy", "a.png"]


def test_decode_refuses_what_is_not_a_compressed_btf(compressed):
    from btfdist.errors import BTFFormatError

    with pytest.raises(BTFFormatError, match=r"compressed BTF has no V; is it a `btfdist compress` output\?"):
        decode(compressed.drop_vars("V"))
    with pytest.raises(BTFFormatError, match=r"compressed S has dims \('rank',\), expected \('component',\)"):
        decode(compressed.assign(S=("rank", compressed["S"].values)))


def test_png_writing_leaves_matplotlib_backend_alone(compressed, tmp_path):
    """decode writes PNGs with imageio: a caller's matplotlib backend is not switched to Agg."""
    import subprocess
    import sys

    compressed.to_zarr(tmp_path / "c.zarr", zarr_format=3, consolidated=False)
    code = ("import sys, matplotlib, xarray as xr; matplotlib.use('svg');"
            "from btfdist.model.decode import decode; from btfdist.viz.decoded import write_decoded;"
            "ds = xr.open_zarr(sys.argv[1], consolidated=False);"
            "write_decoded(decode(ds, view=0, light=0), sys.argv[2]); print(matplotlib.get_backend())")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "c.zarr"), str(tmp_path / "a.png")],
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "svg"
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
