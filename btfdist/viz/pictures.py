"""Files of renderings: tone-mapped PNG, HDR EXR, a comparison figure with the raw rendering and its
difference, and turntables (GIF, MP4), each written atomically (:class:`btfdist.io.output.AtomicOutput`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io.output import AtomicOutput, check_output
from .show import tone_map

__all__ = ["MAGIC", "comparison_figure", "difference_stats", "pixels", "write_exr", "write_png", "write_turntable"]

#: First bytes of each kind of file written here: an existing file is replaced only if it is one.
MAGIC = {".png": b"\x89PNG\r\n\x1a\n", ".exr": b"\x76\x2f\x31\x01", ".gif": b"GIF8", ".mp4": None}


def check_picture_output(path, suffixes, inputs=(), *, overwrite: bool = True) -> Path:
    """Check an output file's suffix and place before any work.

    Parameters
    ----------
    path : str or path-like
    suffixes : iterable of str
        The suffixes allowed (".png", ...).
    inputs : iterable
        Stores read (the output may not lie inside one).
    overwrite : bool
        Replace an existing file of the same type.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ValueError
        A suffix not among ``suffixes``.
    OutputError, FileExistsError
        As :func:`btfdist.io.output.check_output`.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in suffixes:
        raise ValueError(f"{path.name}: the output must end in {' or '.join(sorted(suffixes))}")
    return check_output(path, inputs, overwrite=overwrite, kind="file", magic=MAGIC.get(suffix))


def pixels(rgb: np.ndarray, exposure: float) -> np.ndarray:
    """8-bit sRGB pixels of linear RGB: ``round(255 * srgb(clip(exposure * rgb, 0, 1)))``.

    Parameters
    ----------
    rgb : numpy.ndarray of shape (..., 3)
        Linear radiance.
    exposure : float
        The linear scale.

    Returns
    -------
    numpy.ndarray of uint8

    Examples
    --------
    >>> pixels(np.array([[0.0, 0.5, 2.0]]), 1.0).tolist()
    [[0, 188, 255]]
    """
    encoded, _ = tone_map(np.asarray(rgb, dtype=np.float64), float(exposure))
    return np.round(255.0 * encoded).astype(np.uint8)


def default_exposure(rgb: np.ndarray) -> float:
    """The exposure :func:`btfdist.viz.show.tone_map` picks for an image (99.5th percentile at 0.9).

    Parameters
    ----------
    rgb : numpy.ndarray

    Returns
    -------
    float
    """
    return tone_map(np.asarray(rgb, dtype=np.float64))[1]


def write_png(path, image: np.ndarray, inputs=(), *, overwrite: bool = True) -> Path:
    """Write 8-bit pixels as a PNG, atomically.

    Parameters
    ----------
    path : str or path-like
    image : numpy.ndarray of uint8, shape (h, w, 3)
    inputs : iterable
    overwrite : bool

    Returns
    -------
    pathlib.Path
    """
    import imageio.v3 as iio

    with AtomicOutput(path, inputs, overwrite=overwrite, kind="file", magic=MAGIC[".png"]) as tmp:
        iio.imwrite(tmp, image, extension=".png")
    return Path(path)


def write_exr(path, layers: dict, inputs=(), *, overwrite: bool = True) -> Path:
    """Write linear HDR images into one OpenEXR file (float32, ZIP), atomically.

    Parameters
    ----------
    path : str or path-like
    layers : dict of str to numpy.ndarray of shape (h, w, 3)
        ``""`` for the main R, G, B channels; other names become ``NAME.R``, ``NAME.G``, ``NAME.B``.
    inputs : iterable
    overwrite : bool

    Returns
    -------
    pathlib.Path
    """
    import OpenEXR

    channels = {}
    for name, image in layers.items():
        image = np.asarray(image, dtype=np.float32)
        for c, letter in enumerate("RGB"):
            channels[f"{name}.{letter}" if name else letter] = np.ascontiguousarray(image[..., c])
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with AtomicOutput(path, inputs, overwrite=overwrite, kind="file", magic=MAGIC[".exr"]) as tmp:
        with OpenEXR.File(header, channels) as f:
            f.write(str(tmp))
    return Path(path)


def difference_stats(compressed: np.ndarray, raw: np.ndarray, mask: np.ndarray) -> dict:
    """RMSE and maximum of a rendering's difference to the raw rendering, over the shape's pixels.

    Parameters
    ----------
    compressed, raw : numpy.ndarray of shape (h, w, 3)
        Linear radiance.
    mask : numpy.ndarray of bool, shape (h, w)

    Returns
    -------
    dict
        ``rmse`` (over pixels and channels), ``max`` (largest absolute difference), ``relative_rmse`` (RMSE
        over the raw rendering's RMS), ``pixels`` (count).

    Examples
    --------
    >>> a = np.zeros((1, 2, 3)); b = np.ones((1, 2, 3)); m = np.array([[True, False]])
    >>> difference_stats(a, b, m)
    {'rmse': 1.0, 'max': 1.0, 'relative_rmse': 1.0, 'pixels': 1}
    """
    diff = (np.asarray(compressed, dtype=np.float64) - np.asarray(raw, dtype=np.float64))[mask]
    ref = np.asarray(raw, dtype=np.float64)[mask]
    if diff.size == 0:
        return {"rmse": 0.0, "max": 0.0, "relative_rmse": 0.0, "pixels": 0}
    rmse = float(np.sqrt(np.mean(diff ** 2)))
    rms = float(np.sqrt(np.mean(ref ** 2)))
    return {"rmse": rmse, "max": float(np.abs(diff).max()), "relative_rmse": rmse / rms if rms > 0 else 0.0,
            "pixels": int(mask.sum())}


def comparison_figure(path, compressed, raw, mask, exposure: float, title: str, inputs=(), *,
                      overwrite: bool = True) -> dict:
    """Write a PNG: the compressed rendering, the raw one and their difference with its colour scale.

    Parameters
    ----------
    path : str or path-like
    compressed, raw : numpy.ndarray of shape (h, w, 3)
        Linear radiance.
    mask : numpy.ndarray of bool, shape (h, w)
        The shape's pixels (where the numbers are taken).
    exposure : float
        One tone-mapping scale for both renderings.
    title : str
        First line of the figure's title.
    inputs : iterable
    overwrite : bool

    Returns
    -------
    dict
        :func:`difference_stats`.
    """
    from matplotlib.figure import Figure

    stats = difference_stats(compressed, raw, mask)
    diff = np.sqrt(np.mean((np.asarray(compressed, np.float64) - np.asarray(raw, np.float64)) ** 2, axis=-1))
    h, w = mask.shape
    fig = Figure(figsize=(13.5, 5.0), dpi=100)
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1, 1, 1.12]})
    for ax, image, name in ((axes[0], compressed, "compressed"), (axes[1], raw, "raw")):
        ax.imshow(pixels(image, exposure), interpolation="nearest")
        ax.set_title(name, fontsize=10)
    top = float(diff[mask].max()) if mask.any() else 0.0
    im = axes[2].imshow(np.where(mask, diff, np.nan), cmap="magma", vmin=0.0, vmax=top if top > 0 else 1.0,
                        interpolation="nearest")
    axes[2].set_facecolor("#202020")
    axes[2].set_title("|compressed - raw| (RMS over channels)", fontsize=10)
    bar = fig.colorbar(im, ax=axes[2], fraction=0.046, pad=0.04)
    bar.set_label("linear radiance")
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{title}\nRMSE {stats['rmse']:.4g} ({100 * stats['relative_rmse']:.2f} % of the raw RMS), "
                 f"max {stats['max']:.4g}, over {stats['pixels']} pixels; exposure {exposure:.3g}", fontsize=10)
    fig.tight_layout()
    with AtomicOutput(path, inputs, overwrite=overwrite, kind="file", magic=MAGIC[".png"]) as tmp:
        fig.savefig(tmp, format="png")
    return stats


def write_turntable(path, frames, inputs=(), *, fps: float = 12.0, overwrite: bool = True) -> Path:
    """Write frames as an animated GIF (looping) or an MP4 (H.264, needs ``imageio-ffmpeg``), atomically.

    Parameters
    ----------
    path : str or path-like
        ``.gif`` or ``.mp4``.
    frames : sequence of numpy.ndarray of uint8, shape (h, w, 3)
    inputs : iterable
    fps : float
        Frames per second.
    overwrite : bool

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ValueError
        Another suffix, or MP4 without ``imageio-ffmpeg``.
    """
    import imageio.v3 as iio

    path = Path(path)
    suffix = path.suffix.lower()
    frames = np.stack([np.asarray(f, dtype=np.uint8) for f in frames])
    if suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ValueError("writing .mp4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg); "
                             "a .gif needs nothing more") from None
        if frames.shape[1] % 2 or frames.shape[2] % 2:   # H.264 in yuv420p needs even sides
            frames = np.pad(frames, ((0, 0), (0, frames.shape[1] % 2), (0, frames.shape[2] % 2), (0, 0)))
    elif suffix != ".gif":
        raise ValueError(f"{path.name}: a turntable is written as .gif or .mp4")
    with AtomicOutput(path, inputs, overwrite=overwrite, kind="file", magic=MAGIC.get(suffix)) as tmp:
        if suffix == ".gif":
            iio.imwrite(tmp, frames, extension=".gif", duration=1000.0 / fps, loop=0)
        else:
            iio.imwrite(tmp, frames, extension=".mp4", plugin="FFMPEG", fps=fps, macro_block_size=1)
    return path
