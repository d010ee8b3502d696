"""Contact sheets: tone mapping with known values, panel choice, a real PNG from a real store."""

import imageio.v3 as iio
import numpy as np
import pytest

from btfdist.model.directions import UBO2003
from btfdist.synth.materials import write_synthetic
from btfdist.viz.show import contact_sheet, default_pairs, srgb_encode, tone_map
from btfdist.synth.materials import synthesize


def test_srgb_encode_known_values():
    np.testing.assert_allclose(srgb_encode(np.array([0.0, 0.0031308, 0.18, 1.0, 2.0, -1.0])),
                               [0.0, 0.04045, 0.46135, 1.0, 1.0, 0.0], atol=2e-5)


def test_tone_map_common_exposure():
    images = np.linspace(0, 2, 1001)
    encoded, exposure = tone_map(images)
    assert exposure == pytest.approx(0.9 / np.percentile(images, 99.5))  # the 99.5th percentile -> 0.9
    np.testing.assert_array_equal(encoded, srgb_encode(images * exposure))
    _, fixed = tone_map(images, exposure=0.5)
    assert fixed == 0.5
    assert tone_map(np.zeros(4))[1] == 1.0  # an all-black BTF does not divide by zero


def test_default_pairs_on_ubo2003():
    ds = synthesize("brick", 4, "ubo2003")
    pairs = default_pairs(ds)
    assert len(pairs) == 8
    assert pairs[0][:2] == (0, 0)  # frontal view, frontal light
    view, light, _ = pairs[7]  # the mirror configuration: view (60, 180), light (60, 0)
    assert (UBO2003.theta[view], UBO2003.phi[view]) == (60, 180)
    assert (UBO2003.theta[light], UBO2003.phi[light]) == (60, 0)


def test_contact_sheet_from_store(tmp_path, tree_digest):
    store = write_synthetic(tmp_path / "b.zarr", "brick", 24, "ubo2003")
    before = tree_digest(store)
    out = contact_sheet(store, tmp_path / "sheet.png")
    image = iio.imread(out)
    assert image.shape[0] > 600 and image.shape[1] > 900
    assert tree_digest(store) == before
    # panels differ: lighting changes what the camera sees
    assert image[..., :3].std() > 20


def test_contact_sheet_custom_pairs_and_bad_pair(small_set, tmp_path):
    ds = synthesize("gravel", 8, small_set)
    two = iio.imread(contact_sheet(ds, tmp_path / "two.png", pairs=[(0, 0), (0, 5, "side")]))
    swapped = iio.imread(contact_sheet(ds, tmp_path / "swapped.png", pairs=[(0, 5, "side"), (0, 0)]))
    default = iio.imread(contact_sheet(ds, tmp_path / "default.png"))
    # The sheet shows the pairs asked for, in that order: other pairs or another order draw another image.
    assert two.dtype == np.uint8 and two.shape == swapped.shape
    assert not np.array_equal(two, swapped) and two.shape != default.shape
    with pytest.raises(ValueError, match=r"pair \(0, 13\) is outside 13 views x 13 lights"):
        contact_sheet(ds, tmp_path / "bad.png", pairs=[(0, 13)])
    assert not (tmp_path / "bad.png").exists()


def test_contact_sheet_draws_texel_row_0_at_the_top(tmp_path):
    # Issue 19 item 17: the sheet drew y = 0 at the bottom, flipped against decode's PNGs. The texels of rows
    # y < 8 are red, the others blue; in the panel the red pixels lie above the blue ones.
    from btfdist.model.layout import make_dataset

    data = np.zeros((1, 1, 3, 16, 16), np.float32)
    data[0, 0, 0, :8] = 1.0    # R where y < 8
    data[0, 0, 2, 8:] = 1.0    # B where y >= 8
    ds = make_dataset(data, [0.0], [0.0], [0.0], [0.0])
    image = iio.imread(contact_sheet(ds, tmp_path / "sheet.png", pairs=[(0, 0)], exposure=1.0))[..., :3].astype(int)
    panel = image[: image.shape[0] // 2]      # the panel row (the direction plots are below it)
    red = np.argwhere((panel[..., 0] > 200) & (panel[..., 1] < 60) & (panel[..., 2] < 60))
    blue = np.argwhere((panel[..., 2] > 200) & (panel[..., 0] < 60) & (panel[..., 1] < 60))
    assert len(red) > 100 and len(blue) > 100
    assert red[:, 0].max() < blue[:, 0].min(), (red[:, 0].max(), blue[:, 0].min())
