"""Import measured BTFs stored as one image per (view, light) pair into a raw BTF Zarr store.

Two layouts of the field are read, from a folder or a zip archive:

- UBO2003 (Bonn): ``tl{theta}_pl{phi}_tv{theta}_pv{phi}.jpg`` (or .png), all in one folder, e.g.
  ``tl015_pl060_tv030_pv120.jpg``: light theta 15, light phi 60, view theta 30, view phi 120 degrees.
- UTIA (Prague): one folder per view, ``tv000_pv000/tl000_pl000_tv000_pv000.png`` (or .exr); the folder
  names the same view as the files in it.

Directions come from the names (degrees); views and lights are each sorted by (theta, phi). Every
(view, light) pair must be present exactly once and every image must have the same size and channels.

Pixel values become linear radiance:

- 8-bit images (PNG, JPEG, TIFF) are sRGB-encoded: decoded with the exact sRGB EOTF,
  ``c / 12.92`` for ``c <= 0.04045`` and ``((c + 0.055) / 1.055) ** 2.4`` above, with ``c = value / 255``;
- 16-bit images (PNG, TIFF) are linear: ``value / 65535``;
- float images (OpenEXR, float TIFF) are HDR radiance already and are kept as they are.

``transfer="srgb"`` or ``"linear"`` forces one rule for all integer images. RGBA keeps RGB, grey + alpha
keeps the grey channel (named ``Y``).

The import is out of core in two passes, both dask graphs: each image is decoded once and written, as its
own row of chunks, into a temporary staging Zarr array next to ``dst`` whose chunks are the final (y, x)
tiles of a single (view, light); then :func:`~btfdist.io.stores.write_btf` gathers, per tile, the chunks
of all (view, light) pairs into the column chunks of the raw layout. Each task holds one image or one
output chunk, never the whole BTF. The staging array is uncompressed (compressing it cost more time than
decoding the images), so it needs the disk space of the raw float32 BTF until it is removed at the end.
Everything about the names, the pairs and the image sizes is checked before anything is written; an
unreadable or truncated image fails the first pass, and ``dst`` is then left as it was. On a cluster,
``src`` and the folder of ``dst`` must be visible to every worker (the staging array sits beside ``dst``).
"""

from __future__ import annotations

import functools
import io
import re
import threading
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import dask
import dask.array as da
import numpy as np

from ..model.directions import UBO2003, UBO2014, check_angles
from ..model.layout import check_tile, choose_tile, make_dataset
from .stores import write_btf
from .output import Scratch, check_output, compute_writes
from ..errors import ImageImportError

__all__ = [ "import_images", "srgb_to_linear"]

_ANGLE = r"[+-]?\d+(?:\.\d+)?"
_NAME = re.compile(rf"tl(?P<tl>{_ANGLE})_pl(?P<pl>{_ANGLE})_tv(?P<tv>{_ANGLE})_pv(?P<pv>{_ANGLE})")
_VIEW_FOLDER = re.compile(rf"tv(?P<tv>{_ANGLE})_pv(?P<pv>{_ANGLE})")
_KINDS = {".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg", ".tif": "tiff", ".tiff": "tiff", ".exr": "exr"}
_LAYOUTS = ("auto", "ubo2003", "utia")
_TRANSFERS = ("auto", "srgb", "linear")
_EXAMPLES = 3  # how many offending files an error message names


@dataclass(frozen=True)
class _Image:
    name: str  # path inside the folder or zip, with "/" separators
    view: tuple  # (theta, phi) in degrees
    light: tuple


def srgb_to_linear(c):
    """The exact sRGB EOTF (IEC 61966-2-1) of encoded values ``c`` in [0, 1], in float64.

    Parameters
    ----------
    c : array-like
        sRGB-encoded values in [0, 1], any shape.

    Returns
    -------
    numpy.ndarray
        Linear values, float64, same shape.
    """
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


# Integer images convert through look-up tables: exact, and cheaper than the power per pixel.
_SRGB_8 = srgb_to_linear(np.arange(256) / 255).astype(np.float32)


def import_images(src, dst, *, layout: str = "auto", overwrite: bool = False, transfer: str = "auto",
                  dtype: str = "float32", tile=None, sampling: str | None = None, attrs: dict | None = None):
    """Import a folder or zip of BTF images into a raw BTF Zarr store.

    Parameters
    ----------
    src : str or os.PathLike
        A folder or a ``.zip`` archive of images (see the module docstring for the layouts).
    dst : str or os.PathLike
        The Zarr store to write.
    layout : {"auto", "ubo2003", "utia"}
        ``"utia"`` requires every image in a ``tv{theta}_pv{phi}`` folder naming its view; ``"ubo2003"``
        reads the names only; ``"auto"`` is ``"utia"`` when every image sits in such a folder.
    overwrite : bool
        Replace an existing store at ``dst``.
    transfer : {"auto", "srgb", "linear"}
        How integer pixel values become linear: ``"auto"`` decodes 8-bit images as sRGB and scales 16-bit
        ones, ``"srgb"`` applies the sRGB EOTF to both, ``"linear"`` only scales. Float images are kept.
    dtype : {"float32", "float16", "float64"}
        On-disk dtype of the store.
    tile : (int, int), optional
        (y, x) extent of a chunk; default :func:`~btfdist.model.layout.choose_tile`.
    sampling : str, optional
        The ``sampling`` attribute; by default ``"ubo2003-81"`` or ``"ubo2014-151"`` when both the views
        and the lights are that shipped set, else ``"custom"``.
    attrs : dict, optional
        Further attributes for the store.

    Returns
    -------
    pathlib.Path
        ``dst``.

    Raises
    ------
    FileNotFoundError
        If ``src`` does not exist.
    OutputError
        If ``dst`` is, contains or lies inside ``src``.
    FileExistsError
        If ``dst`` exists and ``overwrite`` is false, or exists and is not a store btfdist wrote.
    ImageImportError
        For a source that is neither folder nor zip, no images, names without directions, duplicate or
        missing (view, light) pairs, images of different shapes, and unreadable or truncated images.
    """
    src, dst = Path(src), Path(dst)
    if layout not in _LAYOUTS:
        raise ValueError(f"layout must be one of {_LAYOUTS}, got {layout!r}")
    if transfer not in _TRANSFERS:
        raise ValueError(f"transfer must be one of {_TRANSFERS}, got {transfer!r}")
    if dtype not in ("float16", "float32", "float64"):
        raise ValueError(f"dtype must be 'float16', 'float32' or 'float64', got {dtype!r}")
    if tile is not None:
        tile = check_tile(tile)  # before any work: the staging array is chunked by the same tile
    if not src.exists():
        raise FileNotFoundError(f"{src} does not exist")
    check_output(dst, [src], overwrite=overwrite)
    source = _Source(src)
    try:
        return _import(source, dst, layout, overwrite, transfer, dtype, tile, sampling, attrs)
    finally:
        source.close()


def _import(source, dst, layout, overwrite, transfer, dtype, tile, sampling, attrs) -> Path:
    src = source.path
    images, layout = _parse(source, layout)
    views = sorted({im.view for im in images})
    lights = sorted({im.light for im in images})
    grid = _grid(src, images, views, lights)
    for what, dirs in (("view", views), ("light", lights)):
        try:
            check_angles([d[0] for d in dirs], [d[1] for d in dirs], f"{what} directions of the image names")
        except ValueError as err:
            raise ImageImportError(f"{src}: {err}") from None
    height, width, channels = _common_shape(source, images)

    out_dtype = np.dtype(dtype)
    shape = (len(views), len(lights), len(channels), height, width)
    tile = choose_tile(shape, out_dtype.itemsize) if tile is None else tuple(tile)
    if sampling is None:
        sampling = _shipped_name(views, lights)

    dst.parent.mkdir(parents=True, exist_ok=True)  # only now: every check above has passed
    with Scratch(dst, "staging.zarr") as staging:
        array = _stage(source, grid, staging, shape, tile, transfer)
        ds = make_dataset(
            array, [v[0] for v in views], [v[1] for v in views], [d[0] for d in lights],
            [d[1] for d in lights], channels, sampling=sampling, color_space="linear sRGB",
            cosine_in_data=False, units="relative radiance",
            source=f"imported from {len(images)} images in {src.name} ({layout} layout)",
            attrs={"image_layout": layout, "image_transfer": transfer, **(attrs or {})},
        )
        return write_btf(ds, dst, overwrite=overwrite, tile=tile, dtype=out_dtype.name)


# --------------------------------------------------------------------------------------------------------
# finding and checking the images


class _Source:
    """A folder or a zip archive, read by member name.

    Picklable, so that tasks can reopen it on any worker. A zip is opened once per thread and kept open until
    :meth:`close`:
    opening parses the whole central directory, which per image would make the import quadratic in the
    number of images.
    """

    def __init__(self, path: Path):
        self.path = path
        if path.is_dir():
            self.is_zip = False
        elif zipfile.is_zipfile(path):
            self.is_zip = True
        else:
            raise ImageImportError(f"{path} is neither a folder nor a zip archive")
        self._zips = {}  # thread id -> open ZipFile
        self._lock = threading.Lock()

    def __getstate__(self):
        return {"path": self.path, "is_zip": self.is_zip}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._zips = {}
        self._lock = threading.Lock()

    def _zip(self) -> zipfile.ZipFile:
        key = threading.get_ident()
        with self._lock:
            if key not in self._zips:
                self._zips[key] = zipfile.ZipFile(self.path)
            return self._zips[key]

    def close(self) -> None:
        with self._lock:
            for archive in self._zips.values():
                archive.close()
            self._zips.clear()

    def names(self) -> list[str]:
        if self.is_zip:
            return [info.filename for info in self._zip().infolist() if not info.is_dir()]
        return [p.relative_to(self.path).as_posix() for p in self.path.rglob("*") if p.is_file()]

    def read(self, name: str) -> bytes:
        try:
            if self.is_zip:
                return self._zip().read(name)
            return (self.path / name).read_bytes()
        except (OSError, zipfile.BadZipFile, EOFError) as err:
            raise ImageImportError(f"cannot read {self.path / name}: {err}") from None


def _parse(source: _Source, layout: str):
    """The images with their directions, and the layout they follow."""
    candidates = []
    for name in source.names():
        parts = PurePosixPath(name).parts
        # Hidden files and macOS resource forks (__MACOSX/, ._x.png) are not images of the BTF.
        if any(part.startswith(".") or part == "__MACOSX" for part in parts):
            continue
        if PurePosixPath(name).suffix.lower() in _KINDS:
            candidates.append(name)
    if not candidates:
        raise ImageImportError(f"{source.path}: no images found (looked for {', '.join(sorted(_KINDS))})")

    images, unparsable = [], []
    for name in sorted(candidates):
        match = _NAME.fullmatch(PurePosixPath(name).stem)
        if match is None:
            unparsable.append(name)
            continue
        angles = {key: float(value) for key, value in match.groupdict().items()}
        images.append(_Image(name, (angles["tv"], angles["pv"]), (angles["tl"], angles["pl"])))
    if unparsable:
        raise ImageImportError(
            f"{source.path}: {len(unparsable)} image name(s) carry no directions, e.g. {_some(unparsable)}; "
            f"expected tl{{theta}}_pl{{phi}}_tv{{theta}}_pv{{phi}} with angles in degrees, "
            f"e.g. tl015_pl060_tv030_pv120.png"
        )

    folders = {im.name: _VIEW_FOLDER.fullmatch(PurePosixPath(im.name).parent.name) for im in images}
    if layout == "auto":
        layout = "utia" if all(folders.values()) else "ubo2003"
    if layout == "utia":
        outside = [im.name for im in images if folders[im.name] is None]
        if outside:
            raise ImageImportError(
                f"{source.path}: {len(outside)} image(s) are not in a tv{{theta}}_pv{{phi}} view folder as the "
                f"UTIA layout needs, e.g. {_some(outside)}; use layout='ubo2003' for a flat folder"
            )
        wrong = [im.name for im in images
                 if (float(folders[im.name]["tv"]), float(folders[im.name]["pv"])) != im.view]
        if wrong:
            raise ImageImportError(
                f"{source.path}: {len(wrong)} image(s) sit in the folder of another view, e.g. {_some(wrong)}"
            )
    return images, layout


def _grid(src: Path, images, views, lights) -> list[list[str]]:
    """grid[vi][li] = the image of view vi and light li, after checking each pair occurs exactly once."""
    view_index = {v: i for i, v in enumerate(views)}
    light_index = {d: i for i, d in enumerate(lights)}
    grid = [[None] * len(lights) for _ in views]
    duplicates = []
    for im in images:
        vi, li = view_index[im.view], light_index[im.light]
        if grid[vi][li] is not None:
            duplicates.append(f"{grid[vi][li]} and {im.name}")
        else:
            grid[vi][li] = im.name
    if duplicates:
        raise ImageImportError(f"{src}: {len(duplicates)} (view, light) pair(s) have more than one image: "
                               f"{_some(duplicates)}")
    missing = [_pair_name(view, light) for view, row in zip(views, grid) for light, name in zip(lights, row)
               if name is None]
    if missing:
        raise ImageImportError(
            f"{src}: {len(missing)} of {len(views) * len(lights)} (view, light) pairs have no image "
            f"({len(views)} views x {len(lights)} lights found in the names), e.g. {_some(missing)}"
        )
    return grid


def _pair_name(view, light) -> str:
    def angle(a):
        return f"{a:03.0f}" if float(a).is_integer() else f"{a:g}"

    return f"tl{angle(light[0])}_pl{angle(light[1])}_tv{angle(view[0])}_pv{angle(view[1])}"


def _some(items) -> str:
    shown = ", ".join(repr(str(i)) for i in items[:_EXAMPLES])
    return shown + (", ..." if len(items) > _EXAMPLES else "")


def _common_shape(source: _Source, images):
    """(height, width, channel names) shared by every image, from the headers only."""
    shapes = {}
    for im in images:
        shapes.setdefault(_probe(source, im.name), []).append(im.name)
    if len(shapes) > 1:
        described = "; ".join(f"{len(names)} of {h}x{w} {'/'.join(c)} (e.g. {names[0]!r})"
                              for (h, w, c), names in shapes.items())
        raise ImageImportError(f"{source.path}: the images differ in size or channels: {described}")
    return next(iter(shapes))


def _probe(source: _Source, name: str):
    """(height, width, channel names) of one image from its header, without decoding the pixels."""
    data = source.read(name)
    kind = _KINDS[PurePosixPath(name).suffix.lower()]
    try:
        if kind in ("png", "jpeg"):
            from PIL import Image

            with Image.open(io.BytesIO(data)) as img:
                if img.mode == "CMYK":
                    raise ImageImportError(f"{source.path / name}: CMYK images are not supported (RGB or grey)")
                width, height = img.size
                bands = len(img.getbands())
                if img.mode in ("P", "PA"):
                    bands = 3  # palette images decode to RGB
        elif kind == "tiff":
            import tifffile

            with tifffile.TiffFile(io.BytesIO(data)) as tif:
                page = tif.pages[0]
                height, width, bands = page.imagelength, page.imagewidth, page.samplesperpixel
        else:
            exr = _openexr()
            with exr.File(io.BytesIO(data), separate_channels=True, header_only=True) as f:
                header = f.header()
                (x0, y0), (x1, y1) = header["dataWindow"]
                width, height = int(x1 - x0 + 1), int(y1 - y0 + 1)
                bands = len(_exr_channels({ch.name for ch in header["channels"]}))
    except ImageImportError:
        raise
    except Exception as err:  # every reader raises its own types for a damaged header
        raise ImageImportError(f"cannot read {source.path / name}: {type(err).__name__}: {err}") from None
    channels = ("R", "G", "B") if bands >= 3 else ("Y",)
    return int(height), int(width), channels


# --------------------------------------------------------------------------------------------------------
# decoding


def _decode(source: _Source, name: str, transfer: str) -> np.ndarray:
    """One image as linear float32 radiance, shape (channel, height, width)."""
    data = source.read(name)
    kind = _KINDS[PurePosixPath(name).suffix.lower()]
    try:
        pixels = _read_pixels(data, kind)
    except ImageImportError as err:  # a missing optional reader
        raise ImageImportError(f"{source.path / name}: {err}") from None
    except Exception as err:  # truncated or damaged pixel data: each reader has its own error types
        raise ImageImportError(f"cannot read {source.path / name}: {type(err).__name__}: {err}") from None
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    pixels = pixels[:, :, :3] if pixels.shape[2] >= 3 else pixels[:, :, :1]  # drop alpha
    if pixels.dtype == np.uint8:
        linear = _SRGB_8[pixels] if transfer in ("auto", "srgb") else pixels.astype(np.float32) / 255
    elif pixels.dtype == np.uint16:
        scaled = pixels.astype(np.float64) / 65535
        linear = (srgb_to_linear(scaled) if transfer == "srgb" else scaled).astype(np.float32)
    elif pixels.dtype.kind == "f":
        linear = pixels.astype(np.float32)
    else:
        raise ImageImportError(f"{source.path / name}: pixel type {pixels.dtype} is not supported "
                               f"(8- or 16-bit integers or floats)")
    return np.ascontiguousarray(np.moveaxis(linear, 2, 0))


def _read_pixels(data: bytes, kind: str) -> np.ndarray:
    if kind == "png":
        try:
            import imagecodecs
        except ImportError:
            imagecodecs = None
        if imagecodecs is not None:
            return imagecodecs.png_decode(data)
        # Pillow reduces 16-bit RGB PNGs to 8 bits: refuse rather than lose the precision quietly.
        if len(data) > 24 and data[24] == 16:
            raise ImageImportError("16-bit PNGs need the imagecodecs package (pip install imagecodecs)")
    if kind in ("png", "jpeg"):
        import imageio.v3 as iio

        return iio.imread(data, extension=".png" if kind == "png" else ".jpg")
    if kind == "tiff":
        import tifffile

        return tifffile.imread(io.BytesIO(data))
    exr = _openexr()
    with exr.File(io.BytesIO(data), separate_channels=True) as f:
        planes = f.channels()
        return np.stack([planes[c].pixels.astype(np.float32) for c in _exr_channels(planes)], axis=-1)


def _exr_channels(names) -> list[str]:
    """The EXR channels to import: R, G, B if present, else Y, else the first by name (never alpha first)."""
    names = set(names)
    if {"R", "G", "B"} <= names:
        return ["R", "G", "B"]
    if "Y" in names:
        return ["Y"]
    others = sorted(names - {"A"})
    if not others:
        raise ValueError(f"no colour channels (found {sorted(names)})")
    return others[:1]


def _openexr():
    try:
        import OpenEXR
    except ImportError:
        raise ImageImportError("reading .exr images needs the OpenEXR package (pip install OpenEXR)") from None
    return OpenEXR


# --------------------------------------------------------------------------------------------------------
# the two passes


def _stage(source: _Source, grid, staging: Path, shape, tile, transfer) -> da.Array:
    """Pass 1: decode every image once into a staging Zarr array chunked (1, 1, channel, *tile)."""
    import zarr

    n_view, n_light, n_channel = shape[:3]
    # No compression: the staging array lives minutes, and compressing it took longer than decoding.
    zarr.create_array(store=str(staging), shape=shape, chunks=(1, 1, n_channel) + tuple(tile),
                      dtype="float32", fill_value=np.nan, zarr_format=3, compressors=None)
    tasks = [
        dask.delayed(_stage_one, pure=False)(source, grid[vi][li], str(staging), vi, li, shape[2:], transfer,
                                              dask_key_name=f"image-import-{vi}-{li}")
        for vi in range(n_view) for li in range(n_light)
    ]
    # Tasks return their error instead of raising it: a raise would let the scheduler give up while other
    # tasks still write into the staging store we are about to delete, and the first error in (view, light)
    # order is the same on every run.
    errors = [err for err in compute_writes(*tasks) if err is not None]
    if errors:
        raise errors[0]
    return da.from_zarr(zarr.open_array(str(staging), mode="r"))


def _stage_one(source: _Source, name: str, staging: str, vi: int, li: int, shape, transfer: str):
    try:
        pixels = _decode(source, name, transfer)
    except ImageImportError as err:
        return err
    if pixels.shape != tuple(shape):  # the header promised otherwise
        return ImageImportError(f"{source.path / name} decodes to {pixels.shape[1]}x{pixels.shape[2]} with "
                                f"{pixels.shape[0]} channel(s), expected {shape[1]}x{shape[2]} with {shape[0]}")
    # Each task writes whole chunks of its own (view, light): no two tasks touch the same chunk.
    _staging_array(staging)[vi, li] = pixels
    return None


@functools.lru_cache(maxsize=4)
def _staging_array(staging: str):
    """The staging array, opened once per process (its path is unique to one import)."""
    import zarr

    return zarr.open_array(staging, mode="r+")


def _shipped_name(views, lights) -> str:
    for shipped in (UBO2003, UBO2014):
        if _same_directions(views, shipped) and _same_directions(lights, shipped):
            return shipped.name
    return "custom"


def _same_directions(dirs, shipped) -> bool:
    if len(dirs) != len(shipped):
        return False

    def key(theta, phi):  # phi modulo 360, to 1e-6 degree
        return round(float(theta), 6), round(float(phi) % 360.0, 6) % 360.0

    return sorted(key(*d) for d in dirs) == sorted(key(t, p) for t, p in zip(shipped.theta, shipped.phi))
