"""Image-folder import: UBO2003 and UTIA layouts, folders and zips, pixel conversions, and bad inputs."""

from __future__ import annotations

import io
import re
import struct
import tempfile
import zipfile
import zlib

import imageio.v3 as iio
import numpy as np
import pytest
from _helpers import tree_hash
from _reference import tol

from btfdist.io import images
from btfdist.errors import ImageImportError
from btfdist.io.images import import_images
from btfdist.io.stores import open_btf

# Deliberately not in sorted order: the import must sort by (theta, phi).
VIEWS = [(15.0, 60.0), (0.0, 0.0), (15.0, 0.0)]
LIGHTS = [(30.0, 120.0), (0.0, 0.0), (15.0, 60.0), (15.0, 0.0)]
H, W = 6, 8


def srgb_eotf(c):
    """IEC 61966-2-1, written out again here (not imported) so that the test is independent."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def png16(pixels: np.ndarray) -> bytes:
    """A minimal 16-bit PNG encoder (filter 0 on every row), independent of the readers under test."""
    h, w = pixels.shape[:2]
    channels = 1 if pixels.ndim == 2 else pixels.shape[2]
    color_type = {1: 0, 3: 2, 4: 6}[channels]
    raw = b"".join(b"\0" + pixels[y].astype(">u2").tobytes() for y in range(h))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", w, h, 16, color_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


def angle(x):
    return f"{x:03.0f}" if float(x).is_integer() else f"{x:g}"


def name(view, light, ext=".png"):
    return f"tl{angle(light[0])}_pl{angle(light[1])}_tv{angle(view[0])}_pv{angle(view[1])}{ext}"


def view_folder(view):
    return f"tv{angle(view[0])}_pv{angle(view[1])}"


def pixels_for(kind, rng):
    if kind == "uint8":
        return rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    if kind == "uint16":
        return rng.integers(0, 65536, (H, W, 3), dtype=np.uint16)
    return (rng.random((H, W, 3)) * 20).astype(np.float32)  # HDR: values far above 1


def encode(pixels, ext):
    if ext == ".png" and pixels.dtype == np.uint16:
        return png16(pixels)
    if ext == ".tif":
        import tifffile

        buf = io.BytesIO()
        tifffile.imwrite(buf, pixels, photometric="rgb")
        return buf.getvalue()
    if ext == ".exr":
        OpenEXR = pytest.importorskip("OpenEXR")
        with tempfile.TemporaryDirectory() as folder:  # OpenEXR writes to file names only
            path = f"{folder}/image.exr"
            with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                              {"RGB": pixels}) as f:
                f.write(path)
            with open(path, "rb") as fh:
                return fh.read()
    return iio.imwrite("<bytes>", pixels, extension=ext, **({"quality": 90} if ext == ".jpg" else {}))


def make_files(rng, *, layout="ubo2003", ext=".png", kind="uint8", views=VIEWS, lights=LIGHTS, prefix=""):
    """{relative path: bytes} of a BTF and {(view, light): pixels} of what each file holds."""
    files, truth = {}, {}
    for view in views:
        for light in lights:
            pixels = pixels_for(kind, rng)
            folder = f"{view_folder(view)}/" if layout == "utia" else ""
            files[f"{prefix}{folder}{name(view, light, ext)}"] = encode(pixels, ext)
            truth[view, light] = pixels
    return files, truth


def to_folder(files, root):
    for rel, data in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
    return root


def to_zip(files, path):
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for rel, data in files.items():
            z.writestr(rel, data)
    return path


def expected_btf(truth, convert):
    """The (view, light, channel, y, x) array the import should give, views and lights sorted."""
    views, lights = sorted({view for view, _ in truth}), sorted({light for _, light in truth})
    out = np.empty((len(views), len(lights), 3, H, W), np.float32)
    for v, view in enumerate(views):
        for li, light in enumerate(lights):
            out[v, li] = np.moveaxis(convert(truth[view, light]), 2, 0)
    return out, views, lights


@pytest.fixture
def dst(tmp_path):
    return tmp_path / "out" / "btf.zarr"


# ---------------------------------------------------------------------------------------------- good inputs


def test_ubo2003_folder_of_8bit_png(rng, tmp_path, dst):
    files, truth = make_files(rng)
    src = to_folder(files, tmp_path / "src")
    assert import_images(src, dst) == dst
    ds = open_btf(dst)
    expected, views, lights = expected_btf(truth, lambda p: srgb_eotf(p / 255.0))
    np.testing.assert_allclose(ds["btf"].values, expected, rtol=tol(np.float32), atol=0)
    np.testing.assert_array_equal(ds["view_theta"].values, [v[0] for v in views])
    np.testing.assert_array_equal(ds["view_phi"].values, [v[1] for v in views])
    np.testing.assert_array_equal(ds["light_theta"].values, [d[0] for d in lights])
    np.testing.assert_array_equal(ds["light_phi"].values, [d[1] for d in lights])
    assert list(ds["channel"].values) == ["R", "G", "B"]
    assert ds.attrs["image_layout"] == "ubo2003" and ds.attrs["sampling"] == "custom"
    assert ds["btf"].dtype == np.float32
    # only the store is left: the staging array is gone
    assert [p.name for p in dst.parent.iterdir()] == ["btf.zarr"]


def test_srgb_anchor_values(tmp_path, dst):
    """A few code values against hand-computed linear values (both branches of the EOTF)."""
    codes = np.array([0, 10, 11, 128, 255], dtype=np.uint8)
    linear = np.array([0.0, 10 / 255 / 12.92, ((11 / 255 + 0.055) / 1.055) ** 2.4, 0.21586050011389926, 1.0])
    pixels = np.broadcast_to(codes[:, None, None], (5, 2, 3)).copy()
    src = tmp_path / "src"
    src.mkdir()
    iio.imwrite(src / "tl000_pl000_tv000_pv000.png", pixels)
    ds = open_btf(import_images(src, dst))
    np.testing.assert_allclose(ds["btf"].values[0, 0, 1, :, 0], linear, rtol=tol(np.float32), atol=0)


@pytest.mark.parametrize("ext", [".png", ".tif"])
def test_utia_zip_of_16bit_images(rng, tmp_path, dst, ext):
    files, truth = make_files(rng, layout="utia", kind="uint16", ext=ext, prefix="material/")
    src = to_zip(files, tmp_path / "src.zip")
    ds = open_btf(import_images(src, dst))
    expected, _, _ = expected_btf(truth, lambda p: p / 65535.0)  # linear: scaled only
    np.testing.assert_allclose(ds["btf"].values, expected, rtol=tol(np.float32), atol=0)
    assert ds.attrs["image_layout"] == "utia"


def test_jpeg_zip_matches_an_independent_decode(rng, tmp_path, dst):
    from PIL import Image

    files, _ = make_files(rng, ext=".jpg")
    src = to_zip(files, tmp_path / "src.zip")
    ds = open_btf(import_images(src, dst, layout="ubo2003"))
    # JPEG is lossy: the reference is Pillow's decode of the same bytes, then the formula.
    truth = {}
    for rel, data in files.items():
        stem = rel[:-4]
        tl, pl, tv, pv = (float(part[2:]) for part in stem.split("_"))
        truth[(tv, pv), (tl, pl)] = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    expected, _, _ = expected_btf(truth, lambda p: srgb_eotf(p / 255.0))
    np.testing.assert_allclose(ds["btf"].values, expected, rtol=tol(np.float32), atol=0)


@pytest.mark.parametrize("ext", [".exr", ".tif"])
def test_float_images_stay_hdr(rng, tmp_path, dst, ext):
    files, truth = make_files(rng, layout="utia", ext=ext, kind="float32")
    src = to_folder(files, tmp_path / "src")
    ds = open_btf(import_images(src, dst))
    expected, _, _ = expected_btf(truth, lambda p: p)
    np.testing.assert_array_equal(ds["btf"].values, expected)
    assert ds["btf"].values.max() > 1


def test_transfer_overrides(rng, tmp_path):
    files8, truth8 = make_files(rng)
    src8 = to_folder(files8, tmp_path / "src8")
    ds = open_btf(import_images(src8, tmp_path / "a.zarr", transfer="linear"))
    np.testing.assert_allclose(ds["btf"].values, expected_btf(truth8, lambda p: p / 255.0)[0],
                               rtol=tol(np.float32), atol=0)
    files16, truth16 = make_files(rng, kind="uint16")
    src16 = to_folder(files16, tmp_path / "src16")
    ds = open_btf(import_images(src16, tmp_path / "b.zarr", transfer="srgb"))
    np.testing.assert_allclose(ds["btf"].values, expected_btf(truth16, lambda p: srgb_eotf(p / 65535.0))[0],
                               rtol=tol(np.float32), atol=0)


def test_directions_sort_numerically(rng, tmp_path, dst):
    views = [(30.0, 45.0), (7.5, 0.0), (30.0, -90.0)]
    lights = [(67.5, 7.5), (0.0, 0.0)]
    files, truth = make_files(rng, views=views, lights=lights)
    ds = open_btf(import_images(to_folder(files, tmp_path / "src"), dst, dtype="float16", tile=(2, 8)))
    np.testing.assert_array_equal(ds["view_theta"].values, [7.5, 30.0, 30.0])
    np.testing.assert_array_equal(ds["view_phi"].values, [0.0, -90.0, 45.0])
    np.testing.assert_array_equal(ds["light_theta"].values, [0.0, 67.5])
    expected, _, _ = expected_btf(truth, lambda p: srgb_eotf(p / 255.0))
    assert ds["btf"].dtype == np.float16 and ds["btf"].data.chunksize == (3, 2, 3, 2, 8)
    np.testing.assert_allclose(ds["btf"].values, expected.astype(np.float16), rtol=0, atol=0)


def test_grey_and_alpha(rng, tmp_path):
    src = tmp_path / "grey"
    src.mkdir()
    grey = rng.integers(0, 256, (H, W), dtype=np.uint8)
    iio.imwrite(src / "tl000_pl000_tv000_pv000.png", grey)
    ds = open_btf(import_images(src, tmp_path / "grey.zarr"))
    assert list(ds["channel"].values) == ["Y"]
    np.testing.assert_allclose(ds["btf"].values[0, 0, 0], srgb_eotf(grey / 255.0), rtol=tol(np.float32), atol=0)

    src = tmp_path / "rgba"
    src.mkdir()
    rgba = rng.integers(0, 256, (H, W, 4), dtype=np.uint8)
    iio.imwrite(src / "tl000_pl000_tv000_pv000.png", rgba)
    ds = open_btf(import_images(src, tmp_path / "rgba.zarr"))
    np.testing.assert_allclose(ds["btf"].values[0, 0], np.moveaxis(srgb_eotf(rgba[..., :3] / 255.0), 2, 0),
                               rtol=tol(np.float32), atol=0)


def test_overwrite(rng, tmp_path, dst):
    src = to_folder(make_files(rng)[0], tmp_path / "src")
    import_images(src, dst)
    before = tree_hash(dst)
    with pytest.raises(FileExistsError, match="overwrite=True"):
        import_images(src, dst)
    assert tree_hash(dst) == before
    other = to_folder(make_files(rng)[0], tmp_path / "other")
    import_images(other, dst, overwrite=True)
    assert tree_hash(dst) != before


def test_shipped_sampling_is_recognised():
    from btfdist.model.directions import UBO2003, UBO2014

    ubo = list(zip(UBO2003.theta, UBO2003.phi))
    dome = list(zip(UBO2014.theta, UBO2014.phi % 360))  # names would carry phi in [0, 360)
    assert images._shipped_name(sorted(ubo), ubo[::-1]) == "ubo2003-81"
    assert images._shipped_name(dome, dome) == "ubo2014-151"
    assert images._shipped_name(ubo[:-1], ubo[:-1]) == "custom"


# ---------------------------------------------------------------------------------------------- bad inputs


def damage(files, rel, data):
    files = dict(files)
    if data is None:
        del files[rel]
    else:
        files[rel] = data
    return files


FIRST = name(VIEWS[0], LIGHTS[0])


def bad_cases(rng):
    files, _ = make_files(rng)
    png = files[FIRST]
    small = iio.imwrite("<bytes>", np.zeros((H, W - 1, 3), np.uint8), extension=".png")
    grey = iio.imwrite("<bytes>", np.zeros((H, W), np.uint8), extension=".png")
    jpeg_files, _ = make_files(rng, ext=".jpg")
    jpeg = jpeg_files[name(VIEWS[0], LIGHTS[0], ".jpg")]
    utia_files, _ = make_files(rng, layout="utia")
    wrong_folder = {k.replace("tv015_pv060/", "tv015_pv000/", 1) if k.startswith("tv015_pv060/tl000_pl000")
                    else k: v for k, v in utia_files.items()}
    return {
        "missing pair": (damage(files, FIRST, None), {},
                         re.escape("1 of 12 (view, light) pairs have no image") + ".*'tl030_pl120_tv015_pv060'"),
        "duplicate pair": (damage(files, FIRST.replace(".png", ".jpg"), jpeg), {}, "more than one image"),
        "mixed sizes": (damage(files, FIRST, small), {}, "differ in size or channels"),
        "mixed channels": (damage(files, FIRST, grey), {}, "differ in size or channels"),
        "unparsable name": (damage(files, "scan_0001.png", png), {},
                            re.escape("carry no directions, e.g. 'scan_0001.png'")),
        "unreadable image": (damage(files, FIRST, b"not an image at all"), {}, f"cannot read .*{FIRST}"),
        "truncated png": (damage(files, FIRST, png[: len(png) // 2]), {}, f"cannot read .*{FIRST}"),
        "truncated jpeg": (damage(jpeg_files, name(VIEWS[0], LIGHTS[0], ".jpg"), jpeg[: len(jpeg) // 2]), {},
                           "cannot read .*tl030_pl120_tv015_pv060.jpg"),
        "theta beyond horizon": (make_files(rng, lights=[(95.0, 0.0), (0.0, 0.0)])[0], {}, "theta"),
        "utia without view folders": (files, {"layout": "utia"}, "not in a tv\\{theta\\}_pv\\{phi\\} view folder"),
        "utia file in another view's folder": (wrong_folder, {}, "in the folder of another view"),
        "only non-images": ({"readme.txt": b"hello", ".hidden.png": png}, {}, "no images found"),
    }


CASES = list(bad_cases(np.random.default_rng(1)))


@pytest.mark.parametrize("container", ["folder", "zip"])
@pytest.mark.parametrize("case", CASES)
def test_bad_input(rng, tmp_path, dst, case, container):
    files, kwargs, message = bad_cases(rng)[case]
    src = to_folder(files, tmp_path / "src") if container == "folder" else to_zip(files, tmp_path / "src.zip")
    before = tree_hash(src)
    with pytest.raises(ImageImportError, match=message):
        import_images(src, dst, **kwargs)
    assert not dst.exists()
    assert not dst.parent.exists() or list(dst.parent.iterdir()) == []  # no staging leftovers
    assert tree_hash(src) == before  # the source is only read


def test_empty_folder_missing_path_and_non_zip(tmp_path, dst):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ImageImportError, match="no images found"):
        import_images(tmp_path / "empty", dst)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        import_images(tmp_path / "nowhere", dst)
    (tmp_path / "notes.txt").write_text("not a zip")
    with pytest.raises(ImageImportError, match="neither a folder nor a zip"):
        import_images(tmp_path / "notes.txt", dst)
    with pytest.raises(ValueError, match="layout must be one of"):
        import_images(tmp_path / "empty", dst, layout="bonn")
    assert not dst.exists() and not dst.parent.exists()
