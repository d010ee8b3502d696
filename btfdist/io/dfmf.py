"""Bonn University's DFMF format (decorrelated full matrix factorization): export and import.

Renderers of the field read BTFs in Bonn's binary formats. A DFMF file stores, per colour channel, a
truncated factorization of that channel's matrix. The layout (all little-endian) is the one Bonn's btflib
writes and ``pysmtb.btf.read_ubo_btf_dfmf`` reads:

======  ==========================================================================================
offset  field
======  ==========================================================================================
0       signature: the 10 bytes ``!DFMF08FCR`` (the trailing R: rotations follow the texture size)
10      meta block: uint32 size (counted from the first byte of this field to the block's end),
        uint32 version, three 80-byte NUL-padded strings (measurement setup, image sensor, light
        source), float32 ppmm, 3 float32 RGB scale factors; version > 1: uint32 cosine flag;
        version > 2: uint32 length + XML bytes; version > 3: uint32 channel count, then per channel
        uint32 length + name bytes (older versions mean the channels R, G, B)
..      directions: uint32 view count; per view float32 theta, phi (radians), uint32 light count,
        then that many float32 (theta, phi) pairs
..      uint32 width, uint32 height, uint32 rotation count, then that many 3x3 float32 matrices
..      uint32 component count (the largest k of the channels), int32 colour model, 3 float32 colour
        mean, 3x3 float32 colour transform (row-major)
..      per channel: uint8 scalar size (2 = float16, 4 = float32, 8 = float64), uint32 k, uint32 rows,
        uint32 columns, then S[k], U[rows, k] and SxV[columns, k] in that scalar type, row-major
======  ==========================================================================================

A reader decodes channel ``c`` as ``U_c @ SxV_c.T`` (S is informative only: it is already folded into
SxV). Rows run over (view, light) with lights fastest, columns over texels (y, x) with x fastest.

How btfdist's joint factors map onto it
---------------------------------------
A compressed BTF stores one factorization for all channels: ``M ~ U diag(S) V^T + mean 1^T`` with
``M`` of shape (m, n), rows (view, light, channel) in C order. The rows of channel ``c`` form the sub-matrix

    M_c = U_c diag(S) V^T + mean_c 1^T = [mean_c, U_c] @ [1, V diag(S)]^T,

where ``U_c`` (r x k, r = n_view * n_light) and ``mean_c`` are the rows of ``U`` and ``mean`` that belong to
channel ``c``: already in the file's (view, light) row order. So the exporter writes, for every channel,
the rank-(k + 1) factors ``S_file = (1, S)``, ``U_file = [mean_c, U_c]`` and ``SxV_file = [1, V diag(S)]``:
that reproduces the channel exactly, up to the rounding to the file's scalar type. The mean component comes
first so that btflib's ``quality`` option, which keeps the leading components, never drops it. The columns
of ``U_file`` are not orthonormal (``U_c`` is a row subset of an orthonormal matrix); no Bonn reader needs
them to be. All channels share ``S_file`` and ``SxV_file``: that is what marks a file as joint.

On import, a joint file (all channels with the same S and SxV, the leading component being the mean) is
taken back verbatim: ``U`` is the stack of the channels' ``U_file[:, 1:]``, ``mean`` their first columns,
``S = S_file[1:]``, ``V = SxV_file[:, 1:] / S``. Those are the exported factors rounded to the file's
scalar type, so U and V are orthonormal to that precision only (``max |U^T U - I|`` about eps(scalar), ~1e-3
for float16) -- and exporting them again gives the same bytes. Every other file (Bonn's own, per-channel
factorizations with their own k each, or ``orthonormalize=True``) is reassembled in float64: with ``A`` the
m x K matrix whose rows for channel c hold the channel's U rows in that channel's column block (mixed by the
colour transform, if any) and ``B = [SxV_1, ..., SxV_C]`` (n x K), the file reconstructs ``M = A B^T (+
colour offset)``; the row mean is ``A b + offset`` with ``b`` the column mean of B, and the centred part
``A (B - 1 b^T)^T`` is re-factored through ``A = Qa Ra``, ``B - 1 b^T = Qb Rb`` and the K x K SVD
``Ra Rb^T = W diag(S) Z^T``: ``U = Qa W``, ``V = Qb Z``, orthonormal to float64 precision, with components
below the numerical rank tolerance dropped. The reconstruction then equals the file's to float64 rounding.

Value transform
---------------
Bonn files may hold logarithms: colour model 12 (btflib's ``SIMPLE_LOG``) means that the factors
reconstruct ``log(x + 1e-5)``, which readers undo with ``exp(value) - 1e-5`` per decoded value. The
logarithm is not linear, so it cannot be applied to factors: only refactoring the whole matrix could, and
that is the compressor's work, not the exporter's. btfdist therefore treats the transform as a property of
the compressed Dataset: ``attrs["value_transform"] == "log(x + 1e-5)"`` says that ``U, S, V, mean``
reconstruct the logarithm of the radiance. Export writes colour model 12 for such a Dataset and 0 (plain
RGB) otherwise; a per-channel Dataset (``compress --color``) is written as its decorrelated channels, each
with its own k, under colour model 4 (btflib's YCoCg: R = Y + Co - Cg, G = Y + Cg, B = Y - Co - Cg) or, for
another linear colour model, 3 (the colour transform holds ``to_rgb``); import sets the attribute from the colour model and keeps the factors as they are, so the
imported Dataset's reconstruction equals the file's reconstruction, before the ``exp``, in both cases.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import xarray as xr

from ..linalg._backend import svd_flip
from ..model.compressed import KIND_PCA, factors, validate_compressed
from .output import AtomicOutput
from ..errors import DFMFError

__all__ = [ "LOG_TRANSFORM", "export_dfmf", "import_dfmf"]

SIGNATURE = b"!DFMF08FCR"
_MAGIC = b"!DFMF"  # what every DFMF file starts with: an existing file is replaced only if it is one
META_VERSION = 4  # the version btflib writes; this reader knows 1 to 4
LOG_EPS = 1e-5
LOG_TRANSFORM = "log(x + 1e-5)"  # attrs["value_transform"] of a Dataset whose factors model log values
NO_TRANSFORM = "none"

# Colour models, as numbered by btflib's undecorrelate.m. The linear ones can be folded into joint factors.
RGB, YUV, PCA, YCOCG, LOG_RGB = 0, 1, 3, 4, 12
_YUV_TO_RGB = np.array([[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.5806], [1.0, 2.03211, 0.0]])
_YCOCG_TO_RGB = np.array([[1.0, 1.0, -1.0], [1.0, 0.0, 1.0], [1.0, -1.0, -1.0]])

_SCALARS = {"float16": np.dtype("<f2"), "float32": np.dtype("<f4"), "float64": np.dtype("<f8")}
_BY_SIZE = {dtype.itemsize: dtype for dtype in _SCALARS.values()}
_STRING_SIZE = 80
_DEFAULT_XML = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    '<btfdist_dfmf factorization="joint" mean_component="0" row_order="view,light" column_order="y,x"/>\n'
)


@dataclass
class _Channel:
    """One channel's factors as stored: S (k,), U (rows, k), SxV (columns, k), all in the file's dtype."""

    S: np.ndarray
    U: np.ndarray
    SxV: np.ndarray


@dataclass
class _DFMF:
    """Everything a DFMF file holds, field by field (strings as bytes without their NUL padding)."""

    view_dirs: np.ndarray  # (n_view, 2) float32 radians (theta, phi)
    light_dirs: np.ndarray  # (n_light, 2) float32 radians, the same for every view
    width: int
    height: int
    channel_names: list
    channels: list
    color_model: int = RGB
    color_mean: np.ndarray = field(default_factory=lambda: np.zeros(3, np.float32))
    color_transform: np.ndarray = field(default_factory=lambda: np.eye(3, dtype=np.float32))
    rotations: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3), np.float32))
    measurement_setup: bytes = b""
    image_sensor: bytes = b""
    light_source: bytes = b""
    ppmm: float = 1.0
    rgb_scale_factor: tuple = (1.0, 1.0, 1.0)
    cosine_flag: int = 0
    xml: bytes = b""
    version: int = META_VERSION
    offsets: dict = field(default_factory=dict)  # where the reader found fields that import may refuse


# --------------------------------------------------------------------------------------------------------
# public API


def export_dfmf(compressed: xr.Dataset, path, *, scalar: str = "float32", log_transform: bool | None = None,
                overwrite: bool = False) -> Path:
    """Write a compressed BTF as a Bonn DFMF file.

    Parameters
    ----------
    compressed : xarray.Dataset
        A compressed BTF: ``U[view, light, channel, component]``, ``S[component]``,
        ``V[y, x, component]``, ``mean[view, light, channel]`` and the coordinates ``view_theta``,
        ``view_phi``, ``light_theta``, ``light_phi`` (degrees) and ``channel``. Lazy (dask) variables are
        computed: the factors are small.
    path : str or os.PathLike
        The file to write.
    scalar : {"float32", "float16", "float64"}
        Scalar type of the stored factors. Bonn's own files use float16.
    log_transform : bool, optional
        Whether the factors reconstruct ``log(x + 1e-5)`` (colour model 12) rather than the radiance
        (colour model 0). By default it is read from ``compressed.attrs["value_transform"]``; an explicit
        value must agree with that attribute. Export never takes the logarithm itself (see the module
        docstring): compress the log data instead.
    overwrite : bool
        Replace an existing file. Without it an existing ``path`` is refused.

    Returns
    -------
    pathlib.Path
        The file written.

    Raises
    ------
    OutputError
        If ``path`` is or lies inside the store ``compressed`` was opened from.
    FileExistsError
        If ``path`` exists and ``overwrite`` is false, or it exists and is not a DFMF file (a folder, say).
    ValueError
        If the Dataset is not a compressed BTF, holds non-finite values, does not fit ``scalar``, or
        ``log_transform`` disagrees with its attributes. Nothing is written then.

    Notes
    -----
    The file is first written into a hidden sibling folder and then renamed onto ``path`` (see
    :mod:`btfdist.io.output`), so ``path`` is either absent, the old file or the complete new one. It is
    created as ``open()`` creates files: mode ``0o666`` less the umask.
    """
    path = Path(path)
    if scalar not in _SCALARS:
        raise ValueError(f"scalar must be one of {sorted(_SCALARS)}, got {scalar!r}")
    with AtomicOutput(path, [compressed], overwrite=overwrite, kind="file", magic=_MAGIC) as tmp:
        dfmf = _from_dataset(compressed, _SCALARS[scalar], log_transform)
        with open(tmp, "wb") as fh:
            _write(fh, dfmf)
            fh.flush()
            os.fsync(fh.fileno())
    return path


def import_dfmf(path, *, orthonormalize: bool = False) -> xr.Dataset:
    """Read a Bonn DFMF file as a compressed BTF Dataset.

    Parameters
    ----------
    path : str or os.PathLike
        The DFMF file.
    orthonormalize : bool
        Re-factor even a joint file (one btfdist wrote) in float64 so that U and V are orthonormal to
        float64 precision. By default a joint file's factors are kept as stored, which makes
        ``export_dfmf(import_dfmf(f))`` reproduce ``f`` byte for byte; other files are always re-factored.

    Returns
    -------
    xarray.Dataset
        ``U[view, light, channel, component]``, ``S[component]`` (descending), ``V[y, x, component]``,
        ``mean[view, light, channel]``, all float64, whose reconstruction ``U S V^T + mean`` equals the
        file's decoded values before any ``exp`` (see ``attrs["value_transform"]``). Coordinates:
        ``view_theta``, ``view_phi``, ``light_theta``, ``light_phi`` in degrees, ``channel``, ``y``, ``x``
        (texel indices) and ``component``. The file's other header fields are kept in ``dfmf_*`` attrs, so
        that an export writes them back.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    DFMFError
        If the file is not a readable DFMF file: the message names the byte offset and the cause.
    """
    path = Path(path)
    dfmf = _read(path)
    ds = _to_dataset(dfmf, path, orthonormalize=orthonormalize)
    ds.encoding["source"] = str(path)  # as xarray's readers do: writers then refuse to write over the file
    return ds


# --------------------------------------------------------------------------------------------------------
# Dataset -> file


def _from_dataset(ds: xr.Dataset, dtype: np.dtype, log_transform: bool | None) -> _DFMF:
    """Check a compressed Dataset and lay its factors out per channel, cast to ``dtype``."""
    from ..model.compressed import kind_of
    from ..model.percolor import KIND_PER_CHANNEL

    per_channel = kind_of(ds) == KIND_PER_CHANNEL
    validate_compressed(ds, kinds=(KIND_PER_CHANNEL,) if per_channel else (KIND_PCA,))
    for name in ("view_theta", "view_phi", "light_theta", "light_phi") + (() if per_channel else ("channel",)):
        if name not in ds.coords:
            raise ValueError(f"not a compressed BTF: coordinate {name!r} is missing")

    transform = ds.attrs.get("value_transform", NO_TRANSFORM)
    if transform not in (NO_TRANSFORM, LOG_TRANSFORM):
        raise ValueError(f"attrs['value_transform'] = {transform!r} is neither {NO_TRANSFORM!r} nor "
                         f"{LOG_TRANSFORM!r}")
    is_log = transform == LOG_TRANSFORM
    if log_transform is not None and bool(log_transform) != is_log:
        raise ValueError(
            f"log_transform={log_transform} but attrs['value_transform'] = {transform!r}: export only labels "
            f"the file, it does not take logarithms (compress log(x + 1e-5) data to get a log file)"
        )
    if per_channel:
        if is_log:
            raise ValueError("a DFMF file has no colour model for logarithms of decorrelated channels "
                             "(model 12 is log RGB): export a per-channel BTF of the radiance")
        channels, names, ny, nx = _per_channel_layout(ds, dtype)
        to_rgb = np.asarray(ds.attrs["to_rgb"], dtype=np.float64)
        if np.allclose(to_rgb, _YCOCG_TO_RGB, rtol=0, atol=1e-9):
            model, colour_transform = YCOCG, np.eye(3, dtype=np.float32)   # btflib's model 4, as import reads it
        else:   # any other linear model: btflib's PCA model, rgb_row = stored_row @ transform (+ mean 0)
            model, colour_transform = PCA, to_rgb.T.astype(np.float32)
    else:
        channels, names, ny, nx = _joint_layout(ds, dtype)
        model, colour_transform = (LOG_RGB if is_log else RGB), np.eye(3, dtype=np.float32)
    return _with_header(ds, channels, names, ny, nx, model, colour_transform)


def _joint_layout(ds: xr.Dataset, dtype: np.dtype):
    """(channels, names, ny, nx) of a joint RGB compressed BTF (kind "pca")."""
    U, S, V, mean = factors(ds)
    n_view, n_light, n_channel, k = U.shape
    ny, nx, _ = V.shape
    for name, value in (("U", U), ("S", S), ("V", V), ("mean", mean)):
        if not np.isfinite(value).all():
            raise ValueError(f"{name} holds non-finite values: a DFMF file cannot carry them")
    rows = n_view * n_light
    # One S and one SxV serve every channel: that is what makes the file joint (see the module docstring).
    s_file = _cast(np.concatenate([[1.0], S]), dtype, "S")
    sxv_file = _cast(np.hstack([np.ones((ny * nx, 1)), V.reshape(ny * nx, k) * S]), dtype, "V * S")
    channels = []
    names = [str(c) for c in ds["channel"].values]
    for c, name in enumerate(names):
        u_file = np.hstack([mean[:, :, c].reshape(rows, 1), U[:, :, c, :].reshape(rows, k)])
        channels.append(_Channel(s_file, _cast(u_file, dtype, f"[mean, U] of channel {name!r}"), sxv_file))
    return channels, names, ny, nx


def _per_channel_layout(ds: xr.Dataset, dtype: np.dtype):
    """(channels, names, ny, nx) of a per-channel compressed BTF: each decorrelated channel c its own
    ``S = [1, S_c]``, ``U = [mean_c, U_c]`` and ``SxV = [1, V_c S_c]`` (its own k_c), as Bonn's files hold
    them."""
    channels, names = [], [str(c) for c in ds.attrs["color_channels"]]
    for name in names:
        U, S, V, mean = (np.asarray(ds[f"{v}_{name}"].values, dtype=np.float64) for v in ("U", "S", "V", "mean"))
        for what, value in ((f"U_{name}", U), (f"S_{name}", S), (f"V_{name}", V), (f"mean_{name}", mean)):
            if not np.isfinite(value).all():
                raise ValueError(f"{what} holds non-finite values: a DFMF file cannot carry them")
        n_view, n_light, k = U.shape
        ny, nx, _ = V.shape
        rows = n_view * n_light
        channels.append(_Channel(
            _cast(np.concatenate([[1.0], S]), dtype, f"S_{name}"),
            _cast(np.hstack([mean.reshape(rows, 1), U.reshape(rows, k)]), dtype, f"[mean, U] of channel {name!r}"),
            _cast(np.hstack([np.ones((ny * nx, 1)), V.reshape(ny * nx, k) * S]), dtype, f"V * S of channel {name!r}")))
    return channels, names, ny, nx


def _with_header(ds: xr.Dataset, channels, names, ny, nx, model, colour_transform) -> _DFMF:
    """The file of ``channels`` with the header fields from ``ds``'s coordinates and attributes."""
    attrs = ds.attrs
    rgb_scale = tuple(float(v) for v in attrs.get("dfmf_rgb_scale_factor", (1.0, 1.0, 1.0)))
    if len(rgb_scale) != 3:
        raise ValueError(f"attrs['dfmf_rgb_scale_factor'] must hold 3 numbers, got {rgb_scale}")
    return _DFMF(
        view_dirs=_radians(ds["view_theta"], ds["view_phi"], "view"),
        light_dirs=_radians(ds["light_theta"], ds["light_phi"], "light"),
        width=nx,
        height=ny,
        channel_names=[_encode(name, None, "channel name") for name in names],
        channels=channels,
        color_model=model,
        color_transform=colour_transform,
        measurement_setup=_encode(attrs.get("dfmf_measurement_setup", ""), _STRING_SIZE, "measurement setup"),
        image_sensor=_encode(attrs.get("dfmf_image_sensor", ""), _STRING_SIZE, "image sensor"),
        light_source=_encode(attrs.get("dfmf_light_source", ""), _STRING_SIZE, "light source"),
        ppmm=float(attrs.get("dfmf_ppmm", 1.0)),
        rgb_scale_factor=rgb_scale,
        cosine_flag=int(bool(_cosine_in_data(attrs))),
        xml=_encode(attrs.get("dfmf_xml", _DEFAULT_XML), None, "XML"),
        rotations=(np.asarray(ds["dfmf_rotations"].values, np.float32).reshape(-1, 3, 3)
                   if "dfmf_rotations" in ds.variables else np.zeros((0, 3, 3), np.float32)),
    )


def _cosine_in_data(attrs) -> bool:
    # btfdist.compress keeps the raw store's attributes under "raw_attrs"; an imported file has it on top.
    if "cosine_in_data" in attrs:
        return bool(attrs["cosine_in_data"])
    raw = attrs.get("raw_attrs")
    return bool(raw.get("cosine_in_data", False)) if isinstance(raw, dict) else False


def _cast(values: np.ndarray, dtype: np.dtype, what: str) -> np.ndarray:
    """``values`` as ``dtype``, refusing values beyond its range (they would be stored as infinities)."""
    limit = float(np.finfo(dtype).max)
    largest = float(np.abs(values).max(initial=0.0))
    if largest > limit:
        raise ValueError(f"{what} reaches |x| = {largest:.6g}, beyond the largest {dtype.name} ({limit:.6g}); "
                         f"export with a wider scalar")
    return np.ascontiguousarray(values, dtype=dtype)


def _radians(theta: xr.DataArray, phi: xr.DataArray, what: str) -> np.ndarray:
    # Convert in float64 and round once: a float32 angle read back as degrees then converts to the same bits.
    both = np.stack([np.asarray(theta.values, np.float64), np.asarray(phi.values, np.float64)], axis=1)
    if not np.isfinite(both).all():
        raise ValueError(f"{what} directions hold non-finite angles")
    return np.deg2rad(both).astype(np.float32)


def _encode(text, size: int | None, what: str) -> bytes:
    data = str(text).encode("utf-8")
    if size is not None and len(data) > size:
        raise ValueError(f"the {what} string is {len(data)} bytes long; the DFMF header holds {size}")
    return data


def _write(fh, f: _DFMF) -> None:
    """Serialize ``f`` field by field in the layout of the module docstring."""
    meta = bytearray(struct.pack("<I", META_VERSION))
    for text in (f.measurement_setup, f.image_sensor, f.light_source):
        meta += text.ljust(_STRING_SIZE, b"\0")
    meta += struct.pack("<f3f", f.ppmm, *f.rgb_scale_factor)
    meta += struct.pack("<I", f.cosine_flag)
    meta += struct.pack("<I", len(f.xml)) + f.xml
    meta += struct.pack("<I", len(f.channel_names))
    for name in f.channel_names:
        meta += struct.pack("<I", len(name)) + name
    fh.write(SIGNATURE)
    fh.write(struct.pack("<I", 4 + len(meta)))  # the size counts its own four bytes
    fh.write(meta)

    fh.write(struct.pack("<I", len(f.view_dirs)))
    lights = struct.pack("<I", len(f.light_dirs)) + _le(f.light_dirs, "<f4")
    for view in f.view_dirs:
        fh.write(_le(view, "<f4"))
        fh.write(lights)
    fh.write(struct.pack("<III", f.width, f.height, len(f.rotations)))
    fh.write(_le(f.rotations, "<f4"))

    fh.write(struct.pack("<Ii", max((ch.S.size for ch in f.channels), default=0), f.color_model))
    fh.write(_le(f.color_mean, "<f4"))
    fh.write(_le(f.color_transform, "<f4"))
    for ch in f.channels:
        fh.write(struct.pack("<BIII", ch.S.dtype.itemsize, ch.S.size, ch.U.shape[0], ch.SxV.shape[0]))
        for array in (ch.S, ch.U, ch.SxV):
            fh.write(_le(array, array.dtype.newbyteorder("<")))


def _le(array: np.ndarray, dtype) -> memoryview:
    # A flat byte view writes without a copy (and, unlike memoryview.cast, copes with empty arrays).
    return memoryview(np.ascontiguousarray(array, dtype=dtype).reshape(-1).view(np.uint8))


# --------------------------------------------------------------------------------------------------------
# file -> Dataset


class _Reader:
    """A cursor over the file's bytes that names the offset and the field in every error."""

    def __init__(self, data: bytes, path: Path):
        self.data = memoryview(data)
        self.path = path
        self.pos = 0

    def error(self, cause: str, offset: int | None = None) -> DFMFError:
        return DFMFError(self.path, self.pos if offset is None else offset, cause)

    def take(self, nbytes: int, what: str) -> memoryview:
        remaining = len(self.data) - self.pos
        if nbytes > remaining:
            raise self.error(f"truncated file: {what} needs {nbytes} bytes, only {remaining} remain "
                             f"(file size {len(self.data)})")
        chunk = self.data[self.pos:self.pos + nbytes]
        self.pos += nbytes
        return chunk

    def unpack(self, fmt: str, what: str):
        values = struct.unpack(fmt, self.take(struct.calcsize(fmt), what))
        return values[0] if len(values) == 1 else values

    def array(self, dtype: np.dtype, count: int, what: str) -> np.ndarray:
        start = self.pos
        # A read-only view into the file's bytes, not a copy: import converts to float64 anyway.
        values = np.frombuffer(self.take(count * dtype.itemsize, what), dtype=dtype)
        if dtype.kind == "f" and not np.isfinite(values).all():
            raise self.error(f"{what} holds non-finite values", start)
        return values


def _read(path: Path) -> _DFMF:
    """Parse a DFMF file, checking every count against the bytes that follow it."""
    r = _Reader(path.read_bytes(), path)
    signature = bytes(r.take(len(SIGNATURE), "the signature"))
    if signature != SIGNATURE:
        raise r.error(f"signature {signature!r} is not {SIGNATURE!r}: not a Bonn DFMF file", 0)

    meta_start = r.pos
    size = r.unpack("<I", "the meta block size")
    version_at = r.pos
    version = r.unpack("<I", "the meta block version")
    if not 1 <= version <= META_VERSION:
        raise r.error(f"unsupported meta block version {version} (this reader knows 1 to {META_VERSION})",
                      version_at)
    strings = [bytes(r.take(_STRING_SIZE, name)).rstrip(b"\0")
               for name in ("the measurement setup string", "the image sensor string", "the light source string")]
    ppmm, *rgb_scale = r.unpack("<f3f", "ppmm and RGB scale factors")
    cosine = r.unpack("<I", "the cosine flag") if version > 1 else 0
    xml = bytes(r.take(r.unpack("<I", "the XML length"), "the XML string")) if version > 2 else b""
    names = [b"R", b"G", b"B"]
    if version > 3:
        count_at = r.pos
        count = r.unpack("<I", "the channel count")
        if count == 0:
            raise r.error("the channel count is 0", count_at)
        names = [bytes(r.take(r.unpack("<I", f"the length of channel name {c}"), f"channel name {c}"))
                 for c in range(count)]
    if meta_start + size != r.pos:
        raise r.error(f"the meta block size field says {size} bytes, but the version-{version} meta block "
                      f"it starts is {r.pos - meta_start} bytes long", meta_start)

    count_at = r.pos
    n_view = r.unpack("<I", "the view count")
    if n_view == 0:
        raise r.error("the view count is 0", count_at)
    views = np.empty((n_view, 2), np.float32)
    lights = None
    for v in range(n_view):
        views[v] = r.array(np.dtype("<f4"), 2, f"the direction of view {v}")
        lights_at = r.pos
        n_light = r.unpack("<I", f"the light count of view {v}")
        these = r.array(np.dtype("<f4"), 2 * n_light, f"the light directions of view {v}").reshape(n_light, 2)
        if lights is None:
            if n_light == 0:
                raise r.error("view 0 has no lights", lights_at)
            lights = these
        elif these.tobytes() != lights.tobytes():
            raise r.error(f"view {v} has other light directions than view 0: only samplings with the same "
                          f"lights for every view can be imported", lights_at)

    width, height = r.unpack("<II", "the texture width and height")
    n_rotations = r.unpack("<I", "the rotation count")
    rotations = r.array(np.dtype("<f4"), 9 * n_rotations, "the rotations").reshape(n_rotations, 3, 3)
    n_components_at = r.pos
    n_components, color_model = r.unpack("<Ii", "the component count and colour model")
    color_mean = r.array(np.dtype("<f4"), 3, "the colour mean")
    color_transform = r.array(np.dtype("<f4"), 9, "the colour transform").reshape(3, 3)

    rows, columns = n_view * len(lights), width * height
    channels = []
    for c in range(len(names)):
        what = f"channel {c} ({names[c].decode('utf-8', 'replace')})"
        size_at = r.pos
        scalar_size = r.unpack("<B", f"the scalar size of {what}")
        if scalar_size not in _BY_SIZE:
            raise r.error(f"{what}: unsupported scalar size {scalar_size} (expected 2, 4 or 8 bytes)", size_at)
        dtype = _BY_SIZE[scalar_size]
        k, n_rows, n_columns = r.unpack("<III", f"the sizes of {what}")
        if k > n_components:
            raise r.error(f"{what} has {k} components, more than the {n_components} of the header",
                          size_at + 1)
        if n_rows != rows:
            raise r.error(f"{what} has {n_rows} rows, expected views x lights = {n_view} x {len(lights)} = "
                          f"{rows}", size_at + 5)
        if n_columns != columns:
            raise r.error(f"{what} has {n_columns} columns, expected width x height = {width} x {height} = "
                          f"{columns}", size_at + 9)
        S = r.array(dtype, k, f"S of {what}")
        U = r.array(dtype, n_rows * k, f"U of {what}").reshape(n_rows, k)
        SxV = r.array(dtype, n_columns * k, f"SxV of {what}").reshape(n_columns, k)
        channels.append(_Channel(S, U, SxV))
    if channels and max(ch.S.size for ch in channels) != n_components:
        raise r.error(f"the header's component count {n_components} is not the largest channel k "
                      f"{max(ch.S.size for ch in channels)}", n_components_at)
    if r.pos != len(r.data):
        raise r.error(f"{len(r.data) - r.pos} unexpected bytes after the last channel")

    return _DFMF(
        view_dirs=views, light_dirs=lights, width=width, height=height, channel_names=names,
        channels=channels, color_model=color_model, color_mean=color_mean, color_transform=color_transform,
        rotations=rotations, measurement_setup=strings[0], image_sensor=strings[1], light_source=strings[2],
        ppmm=ppmm, rgb_scale_factor=tuple(rgb_scale), cosine_flag=cosine, xml=xml, version=version,
        offsets={"color_model": n_components_at + 4},
    )


def _to_dataset(f: _DFMF, path: Path, *, orthonormalize: bool) -> xr.Dataset:
    """Assemble the compressed Dataset (see the module docstring for the two paths)."""
    n_view, n_light = len(f.view_dirs), len(f.light_dirs)
    mix, offset, names = _colour_mixing(f, path)
    n_channel = len(names)

    joint = None if orthonormalize else _joint_factors(f)
    if joint is not None:
        U, S, V, mean = joint
        factorization = "joint"
    else:
        U, S, V, mean = _refactor(f, mix, offset)
        factorization = "refactored"
    k = S.size

    def text(data: bytes) -> str:
        try:
            return data.decode("utf-8")
        except UnicodeDecodeError:
            return data.decode("latin-1")

    attrs = {
        "sampling": "custom",
        "color_space": "linear sRGB",
        "cosine_in_data": bool(f.cosine_flag),
        "units": "relative radiance",
        "source": f"imported from the Bonn DFMF file {path.name}",
        "row_order": "view,light,channel",
        "column_order": "y,x",
        "value_transform": LOG_TRANSFORM if f.color_model == LOG_RGB else NO_TRANSFORM,
        "dfmf_factorization": factorization,
        "dfmf_scalar": sorted({ch.S.dtype.name for ch in f.channels}),
        "dfmf_color_model": int(f.color_model),
        "dfmf_version": int(f.version),
        "dfmf_measurement_setup": text(f.measurement_setup),
        "dfmf_image_sensor": text(f.image_sensor),
        "dfmf_light_source": text(f.light_source),
        "dfmf_ppmm": float(f.ppmm),
        "dfmf_rgb_scale_factor": [float(v) for v in f.rgb_scale_factor],
        "dfmf_xml": text(f.xml),
    }
    degrees = np.rad2deg(f.view_dirs.astype(np.float64)), np.rad2deg(f.light_dirs.astype(np.float64))
    ds = xr.Dataset(
        {
            "U": (("view", "light", "channel", "component"), U.reshape(n_view, n_light, n_channel, k)),
            "S": (("component",), S),
            "V": (("y", "x", "component"), V.reshape(f.height, f.width, k)),
            "mean": (("view", "light", "channel"), mean.reshape(n_view, n_light, n_channel)),
        },
        coords={
            "view_theta": ("view", degrees[0][:, 0]),
            "view_phi": ("view", degrees[0][:, 1]),
            "light_theta": ("light", degrees[1][:, 0]),
            "light_phi": ("light", degrees[1][:, 1]),
            # object dtype, as layout.make_dataset: Zarr v3 stores it as its variable-length string type.
            "channel": ("channel", np.array(names, dtype=object)),
            "y": ("y", np.arange(f.height)),
            "x": ("x", np.arange(f.width)),
            "component": ("component", np.arange(k)),
        },
        attrs=attrs,
    )
    if len(f.rotations):
        ds["dfmf_rotations"] = (("rotation", "rotation_row", "rotation_column"), f.rotations.copy())
    return ds


def _colour_mixing(f: _DFMF, path: Path):
    """(T, offset, names): output channel c is ``sum_j T[c, j] * stored_j + offset[c]``, as btflib decodes."""
    n = len(f.channel_names)
    names = [name.decode("utf-8", "replace") for name in f.channel_names]
    if f.color_model in (RGB, LOG_RGB):  # btflib ignores the stored mean and transform for these
        return np.eye(n), np.zeros(n), names
    if n != 3:
        raise _model_error(path, f, f"colour model {f.color_model} needs 3 channels, the file has {n}")
    if f.color_model == YUV:
        return _YUV_TO_RGB, np.zeros(3), ["R", "G", "B"]
    if f.color_model == YCOCG:
        return _YCOCG_TO_RGB, np.zeros(3), ["R", "G", "B"]
    if f.color_model == PCA:  # btflib: rgb_row = stored_row @ transform + mean
        return f.color_transform.astype(np.float64).T, f.color_mean.astype(np.float64), ["R", "G", "B"]
    raise _model_error(path, f, f"colour model {f.color_model} is not supported (only the linear models "
                                f"0 RGB, 1 YUV, 3 PCA, 4 YCoCg and 12 log RGB can be imported)")


def _model_error(path: Path, f: _DFMF, cause: str) -> DFMFError:
    return DFMFError(path, f.offsets.get("color_model", 0), cause)


def _joint_factors(f: _DFMF):
    """The factors of a file in btfdist's joint layout, verbatim, or None if it is not one."""
    first = f.channels[0]
    if f.color_model not in (RGB, LOG_RGB) or first.S.size < 1:
        return None
    for ch in f.channels:
        if not (np.array_equal(ch.S, first.S) and np.array_equal(ch.SxV, first.SxV)):
            return None
    S = first.S.astype(np.float64)
    if S[0] != 1 or not np.all(first.SxV[:, 0] == 1):
        return None
    S = S[1:]
    if np.any(S <= 0) or np.any(np.diff(S) > 0):  # not the contract's positive, descending S
        return None
    # (view * light, channel, component): the channel's rows interleave into (view, light, channel) order.
    stacked = np.stack([ch.U.astype(np.float64) for ch in f.channels], axis=1)
    mean = stacked[:, :, 0].reshape(-1)
    U = stacked[:, :, 1:].reshape(-1, S.size)
    V = first.SxV[:, 1:].astype(np.float64) / S
    return U, S, V, mean


def _refactor(f: _DFMF, mix: np.ndarray, offset: np.ndarray):
    """Joint, orthonormal float64 factors (U, S, V, mean) whose reconstruction is the file's."""
    rows = f.channels[0].U.shape[0]
    n_out, n_in = mix.shape
    widths = [ch.S.size for ch in f.channels]
    edges = np.concatenate([[0], np.cumsum(widths)])
    # A: rows (view * light, output channel), one column block per stored channel, mixed by the colour model.
    A = np.zeros((rows, n_out, edges[-1]))
    for j, ch in enumerate(f.channels):
        U_j = ch.U.astype(np.float64)
        for c in range(n_out):
            if mix[c, j] != 0:
                A[:, c, edges[j]:edges[j + 1]] = mix[c, j] * U_j
    A = A.reshape(rows * n_out, edges[-1])
    B = np.hstack([ch.SxV.astype(np.float64) for ch in f.channels])

    b = B.mean(axis=0)
    mean = A @ b + np.tile(offset, rows)
    if B.shape[1] == 0:
        return np.zeros((A.shape[0], 0)), np.zeros(0), np.zeros((B.shape[0], 0)), mean
    qa, ra = np.linalg.qr(A)
    qb, rb = np.linalg.qr(B - b)
    w, s, zt = np.linalg.svd(ra @ rb.T)
    # Numerical rank of the centred reconstruction, as numpy.linalg.matrix_rank defines it.
    tol = s.max(initial=0.0) * max(A.shape[0], B.shape[0]) * np.finfo(np.float64).eps
    keep = int(np.count_nonzero(s > tol))
    U = qa @ w[:, :keep]
    V = qb @ zt[:keep].T
    # Deterministic signs: the largest-magnitude entry of each U column is positive.
    U, Vt = svd_flip(U, V.T)
    return U, s[:keep], Vt.T, mean
