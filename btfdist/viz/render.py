"""Rendering a BTF on a shape under a directional light: what ``btfdist render`` draws.

The scene (the same in the browser viewer's shader, :mod:`btfdist.viz.viewer`):

- World frame: the plane is ``z = 0`` with normal +z and the texture's x and y along world x and y. The
  sphere (radius 1, centre 0) and the cylinder (radius 1, axis along world y, ``|y| <= 1``, no caps) face
  the default camera with their point ``(0, 0, 1)``.
- Camera: orthographic, looking from the direction ``view = (theta, phi)`` (degrees, as the BTF's angles:
  ``(sin t cos p, sin t sin p, cos t)``) toward the origin. Screen down is world +y projected onto the image
  plane (world -z for a camera on the y axis), screen right is ``forward x down``. The image spans
  ``[-h, h]^2`` of the image plane, ``h`` = 1 for the plane (a frontal plane at ``size = nx`` puts pixel
  centres on texel centres) and 1.1 for the sphere and the cylinder. Image row 0 is the top, so a frontal
  plane shows texel row y = 0 at the top, as ``btfdist decode`` does.
- Texture coordinates: plane ``u = (x + 1) / 2``, ``v = (y + 1) / 2``; sphere ``u = atan2(x, z) / 2 pi +
  1/2`` (longitude about y), ``v = acos(-y) / pi``; cylinder ``u`` the same, ``v = (y + 1) / 2``. Each is
  multiplied by the shape's repeat (default plane 1 x 1, sphere 2 x 1, cylinder 3 x 1: texels about square)
  and wraps.
- Local frame: tangent ``t = (cos l, 0, -sin l)`` along increasing u (plane: world x), normal n,
  bitangent ``n x t`` (along increasing v). Light and view directions in that frame are what the BTF is
  decoded at (:func:`btfdist.model.sampling.decode_at`).
- Radiance: the decoded value times the light's intensity where the light is above the local horizon, 0
  where it is not; if the BTF was measured without the cosine (``cosine_in_data`` false) it is multiplied by
  ``n . l``. Pixels that miss the shape are 0.

Arrays follow the namespace asked for (NumPy, or CuPy to render on the GPU).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..model.directions import to_vectors
from ..model.sampling import make_query, sampler_for

__all__ = ["SHAPES", "Geometry", "Rendering", "camera", "geometry", "render", "turntable_angles"]

#: The shapes ``btfdist render`` draws.
SHAPES = ("plane", "sphere", "cylinder")
#: Default texture repeats (along u, along v) per shape: texels about square.
REPEAT = {"plane": (1, 1), "sphere": (2, 1), "cylinder": (3, 1)}
#: Half the image side, in world units, per shape.
EXTENT = {"plane": 1.0, "sphere": 1.1, "cylinder": 1.1}


def camera(view):
    """The camera's frame for a view direction.

    Parameters
    ----------
    view : (float, float)
        (theta, phi) in degrees of the direction toward the camera.

    Returns
    -------
    toward : numpy.ndarray of shape (3,)
        Unit vector toward the camera.
    right, down : numpy.ndarray of shape (3,)
        The image's axes in world coordinates.

    Examples
    --------
    >>> [v.round(6).tolist() for v in camera((0, 0))]
    [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    """
    toward = to_vectors(float(view[0]), float(view[1]))
    down = np.array([0.0, 1.0, 0.0]) - toward[1] * toward
    if np.linalg.norm(down) < 1e-6:
        down = np.array([0.0, 0.0, -1.0]) - toward[2] * toward
    down /= np.linalg.norm(down)
    right = np.cross(-toward, down)
    return toward, right / np.linalg.norm(right), down


@dataclass(frozen=True)
class Geometry:
    """The pixels a shape covers and their surface frames.

    Parameters
    ----------
    mask : array of bool, shape (size, size)
        Pixels that see the shape.
    uv : array of shape (N, 2)
        Texture coordinates of the covered pixels (row-major order), before wrapping.
    normal, tangent, bitangent : array of shape (N, 3)
        The local frame (z, x, y of the BTF) at each covered pixel.
    toward : numpy.ndarray of shape (3,)
        Toward the camera.
    """

    mask: object
    uv: object
    normal: object
    tangent: object
    bitangent: object
    toward: np.ndarray


def geometry(shape: str = "sphere", size: int = 512, view=(0.0, 0.0), repeat=None, xp=np) -> Geometry:
    """Cast one ray per pixel centre onto the shape (orthographic camera).

    Parameters
    ----------
    shape : {"plane", "sphere", "cylinder"}
    size : int
        Pixels per side.
    view : (float, float)
        Camera direction (theta, phi), degrees.
    repeat : (float, float), optional
        Texture repeats along u and v; default :data:`REPEAT`.
    xp : module
        NumPy or CuPy.

    Returns
    -------
    Geometry
    """
    if shape not in SHAPES:
        raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
    size = int(size)
    if size < 1:
        raise ValueError(f"size must be a positive number of pixels, got {size}")
    ru, rv = REPEAT[shape] if repeat is None else (float(repeat[0]), float(repeat[1]))
    toward, right, down = camera(view)
    h = EXTENT[shape]
    s = (xp.arange(size, dtype=xp.float64) + 0.5) / size * 2.0 - 1.0
    sy, sx = xp.meshgrid(s * h, s * h, indexing="ij")
    o = sx[..., None] * xp.asarray(right) + sy[..., None] * xp.asarray(down)   # the image plane through 0
    tw = xp.asarray(toward)
    if shape == "plane":   # p = o + s toward with p_z = 0
        if float(toward[2]) <= 1e-9:
            hit = xp.zeros((size, size), dtype=bool)
            p = o
        else:
            p = o - (o[..., 2] / float(toward[2]))[..., None] * tw
            hit = (xp.abs(p[..., 0]) <= 1.0) & (xp.abs(p[..., 1]) <= 1.0)
        p = p[hit]
        n_hit = p.shape[0]
        normal = xp.broadcast_to(xp.asarray([0.0, 0.0, 1.0]), (n_hit, 3))
        tangent = xp.broadcast_to(xp.asarray([1.0, 0.0, 0.0]), (n_hit, 3))
        uv = xp.stack([(p[:, 0] + 1.0) / 2.0 * ru, (p[:, 1] + 1.0) / 2.0 * rv], axis=1)
    else:
        if shape == "sphere":   # o is perpendicular to toward: the front point is o + sqrt(1 - |o|^2) toward
            r2 = (o * o).sum(axis=-1)
            hit = r2 <= 1.0
            p = o + xp.sqrt(xp.where(hit, 1.0 - r2, 0.0))[..., None] * tw
        else:                   # x^2 + z^2 = 1 along o + s toward: the larger root faces the camera
            a = float(toward[0] ** 2 + toward[2] ** 2)
            if a < 1e-12:       # looking along the axis: only the rim, which has no width
                hit = xp.zeros((size, size), dtype=bool)
                p = o
            else:
                b = o[..., 0] * float(toward[0]) + o[..., 2] * float(toward[2])
                c = o[..., 0] ** 2 + o[..., 2] ** 2 - 1.0
                disc = b * b - a * c
                hit = disc >= 0
                p = o + ((-b + xp.sqrt(xp.where(hit, disc, 0.0))) / a)[..., None] * tw
                hit &= xp.abs(p[..., 1]) <= 1.0
        p = p[hit]
        lon = xp.arctan2(p[:, 0], p[:, 2])
        if shape == "sphere":
            normal = p / xp.sqrt((p * p).sum(axis=1, keepdims=True))
            v = xp.arccos(xp.clip(-normal[:, 1], -1.0, 1.0)) / math.pi
        else:
            normal = xp.stack([p[:, 0], xp.zeros_like(p[:, 0]), p[:, 2]], axis=1)
            normal = normal / xp.sqrt((normal * normal).sum(axis=1, keepdims=True))
            v = (p[:, 1] + 1.0) / 2.0
        tangent = xp.stack([xp.cos(lon), xp.zeros_like(lon), -xp.sin(lon)], axis=1)
        uv = xp.stack([(lon / (2 * math.pi) + 0.5) * ru, v * rv], axis=1)
    bitangent = xp.cross(normal, tangent)
    return Geometry(hit, uv, normal, tangent, bitangent, toward)


@dataclass(frozen=True)
class Rendering:
    """A rendered image.

    Parameters
    ----------
    hdr : array of float32, shape (size, size, n_channel)
        Linear radiance per pixel (0 off the shape).
    mask : array of bool, shape (size, size)
        Pixels on the shape.
    channels : list of str
    shape : str
    light, view : (float, float)
        The light's and the camera's (theta, phi), degrees.
    """

    hdr: object
    mask: object
    channels: list
    shape: str
    light: tuple
    view: tuple

    def rgb(self) -> np.ndarray:
        """The image as RGB on the host.

        Returns
        -------
        numpy.ndarray of float64, shape (size, size, 3)
            The first three channels (a single channel is repeated).
        """
        hdr = self.hdr.get() if hasattr(self.hdr, "get") else np.asarray(self.hdr)
        if hdr.shape[-1] >= 3:
            return hdr[..., :3].astype(np.float64)
        return np.repeat(hdr[..., :1].astype(np.float64), 3, axis=-1)


def render(source, *, shape: str = "sphere", size: int = 512, light=(45.0, 30.0), view=(0.0, 0.0), repeat=None,
           rank=None, intensity: float = 1.0, xp=np, dtype=np.float32) -> Rendering:
    """Render a BTF on a shape under a directional light (see the module docstring for the scene).

    Parameters
    ----------
    source : xarray.Dataset or btfdist.model.sampling.Sampler
        A compressed BTF of any kind, a raw BTF, or a sampler of one (reuse it across frames: it keeps the
        chunks it read).
    shape : {"plane", "sphere", "cylinder"}
    size : int
        Pixels per side.
    light, view : (float, float)
        (theta, phi) in degrees, world frame: the direction toward the light and toward the camera.
    repeat : (float, float), optional
        Texture repeats (u, v); default per shape (:data:`REPEAT`).
    rank : int, optional
        Render with the first ``rank`` components.
    intensity : float
        The light's irradiance normal to it.
    xp : module
        NumPy, or CuPy to render on the GPU.
    dtype : numpy dtype
        Of the decode.

    Returns
    -------
    Rendering
    """
    sampler = sampler_for(source)
    geo = geometry(shape, size, view, repeat, xp)
    size = int(size)
    C = len(sampler.channels)
    hdr = xp.zeros((size * size, C), dtype=dtype)
    lw = xp.asarray(to_vectors(float(light[0]), float(light[1])))
    frame = xp.stack([geo.tangent, geo.bitangent, geo.normal], axis=1)       # (N, 3 axes, 3)
    local_l = frame @ lw
    local_v = frame @ xp.asarray(geo.toward)
    local_v = xp.concatenate([local_v[:, :2], xp.maximum(local_v[:, 2:], 0.0)], axis=1)   # silhouette rounding
    local_v /= xp.sqrt((local_v * local_v).sum(axis=1, keepdims=True))
    local_l /= xp.sqrt((local_l * local_l).sum(axis=1, keepdims=True))
    lit = local_l[:, 2] > 0
    pixels = xp.flatnonzero(geo.mask.reshape(-1))
    sel = xp.flatnonzero(lit)
    if sel.size:
        query = make_query(sampler, geo.uv[sel], local_l[sel], local_v[sel])
        values = sampler.evaluate(query, rank=rank, dtype=dtype)
        if not sampler.cosine_in_data:
            values = values * local_l[sel, 2:3].astype(dtype)
        hdr[pixels[sel]] = (values * float(intensity)).astype(dtype)
    return Rendering(hdr.reshape(size, size, C), geo.mask, list(sampler.channels), shape,
                     (float(light[0]), float(light[1])), (float(view[0]), float(view[1])))


def turntable_angles(start, frames: int) -> list[tuple[float, float]]:
    """``frames`` directions going once round in phi from ``start = (theta, phi)``.

    Parameters
    ----------
    start : (float, float)
    frames : int

    Returns
    -------
    list of (float, float)

    Examples
    --------
    >>> turntable_angles((45, 10), 4)
    [(45.0, 10.0), (45.0, 100.0), (45.0, 190.0), (45.0, 280.0)]
    """
    if int(frames) < 1:
        raise ValueError(f"a turntable needs at least one frame, got {frames}")
    return [(float(start[0]), float(start[1]) + 360.0 * i / int(frames)) for i in range(int(frames))]
