"""Writing decoded images: exact tone-mapped PNG pixels, NumPy arrays, refusals, and the caller's matplotlib
backend left alone."""

import numpy as np
import pytest

from _helpers import decodable_dataset
from btfdist.model.decode import decode
from btfdist.viz.decoded import write_decoded


@pytest.fixture
def compressed(rng):
    return decodable_dataset(rng)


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
