"""A picture of a direction set: a PNG of the hemisphere with every sampled direction."""

from btfdist.viz.directions import plot_directions


def test_plot_directions_png(tmp_path):
    import imageio.v3 as iio

    out = tmp_path / "dirs.png"
    plot_directions("ubo2014", out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = iio.imread(out)
    assert image.shape[0] > 300 and image.shape[1] > 300
    assert image[..., :3].std() > 10  # not a blank canvas
