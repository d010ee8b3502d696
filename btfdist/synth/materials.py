"""Synthetic BTFs: the project's built-in data, any size, computed lazily chunk by chunk.

A material is a height field and an albedo map taken from a texture photograph that scikit-image ships
(``skimage.data.brick()``, ``grass()``, ``gravel()``; grayscale, so colour comes from a per-material pair of
linear albedos, jittered by the seed). Each texel is shaded as

    L(v, l) = (albedo / pi + w * D * F * g(n.l) * g(n.v)) * max(n.l, 0) * shadow(l) * mask(v)

with the GGX distribution ``D``, Schlick's Fresnel ``F`` and the separable Smith masking-shadowing written as
``G1(x) / (2 x) = g(x) = 1 / (x + sqrt(a^2 + (1 - a^2) x^2))``, so ``L / (n.l)`` is reciprocal. Mesoscale
effects come from marching the height field: self-shadowing toward the light, masking toward the view (the
same function, so shadowing plus masking stays reciprocal), and a parallax offset of the lookup toward the
view. Values are linear HDR float32, radiance for unit irradiance normal to the light, so the cosine is in
the data (``cosine_in_data = True``).

Geometry: texel (y, x) sits at (x, y) in the surface plane, directions as in
:mod:`btfdist.model.directions`, heights in texel units along +z. The surface continues beyond the texture
(the photograph is extended by mirroring), so shadows near the edge are cast by the surface next to it.

Each dask chunk is rendered by its own task from the texture photograph, a halo of texels around its tile
and the direction lists: nothing is shared between tasks, so memory is flat in the texture size, and a
texel's value does not depend on the chunking (noise aside: it is seeded per chunk).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import dask.array as da
import numpy as np
from dask.base import tokenize

from ..model.directions import DirectionSet, direction_set
from ..model.layout import choose_tile, make_dataset
from ..io.stores import write_btf

__all__ = ["MATERIALS", "Material", "Mosaic", "surface_maps", "synthesize", "write_synthetic"]

# A texture of `size` texels shows a PHOTO_SPAN-pixel window of its photograph, at one to four pixels per
# texel: small textures keep their features (a brick stays several texels wide) and big ones use every pixel.
PHOTO_SPAN = 256
MAX_PIXELS_PER_TEXEL = 4.0
PHOTO_SIZE = 512  # skimage's brick, grass and gravel are 512 x 512
# Shadow and masking rays advance this many texels per step.
MARCH_STEP = 0.5
# Penetration depth (fraction of the relief) at which a ray counts as fully blocked: soft-edged shadows.
SOFTNESS = 0.1
# Beyond this elevation the march length (relief * tan theta) explodes; refuse such sets when there is relief.
MAX_THETA_WITH_RELIEF = 85.0


@dataclass(frozen=True)
class Material:
    """One material: a height field and albedo from a photograph, and a GGX specular lobe.

    Parameters
    ----------
    name : str
    texture : str or None
        Name of a ``skimage.data`` photograph giving the pattern ``p`` in [0, 1]; ``None``: ``p = 1``
        everywhere (uniform albedo ``bright``, flat).
    relief : float
        Height range in photograph pixels (``height = relief * p`` in texels at one pixel per texel).
    invert : bool
        Use ``1 - p`` for the height (brick mortar is light in the photo but lies low).
    dark, bright : (float, float, float)
        Linear RGB albedo at ``p = 0`` and ``p = 1``.
    contrast : float
        Albedo follows ``p ** contrast`` (above 1 keeps mid-tones near ``dark``: red bricks, grey mortar).
    roughness : float
        GGX alpha.
    f0 : float
        Schlick reflectance at normal incidence.
    specular : float
        Weight of the GGX lobe; 0 gives a pure Lambertian material.
    """

    name: str
    texture: str | None = None
    relief: float = 0.0
    invert: bool = False
    dark: tuple = (0.2, 0.2, 0.2)
    bright: tuple = (0.6, 0.6, 0.6)
    contrast: float = 1.0
    roughness: float = 0.5
    f0: float = 0.04
    specular: float = 1.0

    def __post_init__(self):
        if not (0.0 < self.roughness <= 1.0):
            raise ValueError(f"material {self.name!r}: roughness must be in (0, 1], got {self.roughness}")
        if not (0.0 <= self.f0 <= 1.0) or min(self.specular, self.relief) < 0.0 or self.contrast <= 0.0:
            raise ValueError(f"material {self.name!r}: need 0 <= f0 <= 1, specular >= 0, relief >= 0, contrast > 0")
        for colour in (self.dark, self.bright):
            if len(colour) != 3 or min(colour) < 0.0:
                raise ValueError(f"material {self.name!r}: albedos are 3 non-negative values, got {colour}")


@dataclass(frozen=True)
class Mosaic:
    """Several materials on a grid of square cells; cell (i, j) holds part ``(i + 2 j) % len(parts)``.

    Parameters
    ----------
    name : str
        Name of the mosaic.
    parts : tuple of Material
        The materials.
    cells : int
        Cells along the longer side of the texture (cell edge ``max(ny, nx) // cells`` texels, at least 1).
    """

    name: str
    parts: tuple
    cells: int = 4


MATERIALS = {
    m.name: m
    for m in (
        Material("brick", "brick", relief=5.0, invert=True, dark=(0.30, 0.08, 0.04), bright=(0.50, 0.47, 0.42),
                 contrast=3.0, roughness=0.7, f0=0.04, specular=0.6),
        Material("grass", "grass", relief=6.0, dark=(0.015, 0.04, 0.008), bright=(0.20, 0.42, 0.06),
                 roughness=0.35, f0=0.04, specular=1.0),
        Material("gravel", "gravel", relief=8.0, dark=(0.04, 0.04, 0.035), bright=(0.55, 0.50, 0.44),
                 roughness=0.45, f0=0.04, specular=0.8),
        Material("lambert", None, bright=(0.50, 0.40, 0.30), specular=0.0),
        Mosaic("mosaic", (
            Material("red-plastic", None, bright=(0.55, 0.05, 0.04), roughness=0.15, f0=0.04),
            Material("green-paint", None, bright=(0.08, 0.35, 0.10), roughness=0.5, f0=0.04),
            Material("dark-metal", None, bright=(0.03, 0.03, 0.03), roughness=0.3, f0=0.6),
        )),
    )
}


# --------------------------------------------------------------------------------------------------------
# maps


@lru_cache(maxsize=16)
def _photo(texture: str, pixels_per_texel: float) -> np.ndarray:
    """The photograph as a float64 pattern in [0, 1], blurred against aliasing at this scale (read-only)."""
    import skimage.data
    from scipy import ndimage

    img = np.asarray(getattr(skimage.data, texture)(), dtype=np.float64)
    if img.ndim == 3:
        img = img[..., :3].mean(axis=-1)
    lo, hi = np.percentile(img, [1, 99])
    img = np.clip((img - lo) / (hi - lo), 0.0, 1.0)
    # Half a texel of blur removes aliasing when one texel covers several pixels; at least 0.7 pixel keeps
    # the photo's pixel noise out of the normals.
    img = ndimage.gaussian_filter(img, sigma=max(0.5 * pixels_per_texel, 0.7), mode="mirror")
    img.flags.writeable = False
    return img


@dataclass(frozen=True, eq=False)
class _Scene:
    """Everything a chunk task needs: small and picklable."""

    material: Material | Mosaic
    shape: tuple  # (ny, nx)
    seed: int
    views: np.ndarray  # (V, 3) unit vectors
    lights: np.ndarray  # (L, 3)
    noise: float
    shadows: bool
    masking: bool
    parallax: bool

    @property
    def pixels_per_texel(self) -> float:
        return min(MAX_PIXELS_PER_TEXEL, max(1.0, PHOTO_SPAN / max(self.shape)))

    @property
    def parts(self) -> tuple:
        return self.material.parts if isinstance(self.material, Mosaic) else (self.material,)

    def relief(self, part: Material) -> float:
        """Relief of a part in texels."""
        return part.relief / self.pixels_per_texel if part.texture else 0.0

    @property
    def max_relief(self) -> float:
        return max(self.relief(p) for p in self.parts)

    def palette(self, part: Material) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dark, bright) albedo jittered by the seed, and the photo offset in pixels, for one part."""
        rng = np.random.default_rng([self.seed, *map(ord, part.name)])
        jitter = np.exp(0.1 * rng.standard_normal(3))  # about +-10 % per channel, same for dark and bright
        # The window into the photograph stays inside it where it fits, so no mirror seam shows.
        span = np.asarray(self.shape) * self.pixels_per_texel
        offset = rng.uniform(0.0, 1.0, size=2) * np.maximum(PHOTO_SIZE - span, 0.0)
        return np.asarray(part.dark) * jitter, np.asarray(part.bright) * jitter, offset

    def reference_height(self) -> float:
        """Height of the plane the images are rectified to (the mean height): the parallax pivot."""
        heights = []
        for part in self.parts:
            if part.texture is None:
                heights.append(0.0)
                continue
            mean = float(_photo(part.texture, self.pixels_per_texel).mean())
            heights.append(self.relief(part) * ((1.0 - mean) if part.invert else mean))
        return float(np.mean(heights))


def _part_maps(scene: _Scene, part: Material, yy: np.ndarray, xx: np.ndarray):
    """Height (texels) and albedo (3, ...) of one part at integer texel positions ``yy``, ``xx``."""
    dark, bright, offset = scene.palette(part)
    if part.texture is None:
        pattern = np.ones(yy.shape)
    else:
        from scipy import ndimage

        s = scene.pixels_per_texel
        coords = [offset[0] + (yy + 0.5) * s - 0.5, offset[1] + (xx + 0.5) * s - 0.5]
        # mode="mirror" continues the photograph by reflection in every direction: no seams, any extent.
        pattern = ndimage.map_coordinates(_photo(part.texture, s), coords, order=1, mode="mirror")
    height = scene.relief(part) * ((1.0 - pattern) if part.invert else pattern)
    albedo = dark[:, None, None] + (bright - dark)[:, None, None] * (pattern ** part.contrast)[None]
    return height, albedo


def _region_maps(scene: _Scene, y0: int, y1: int, x0: int, x1: int) -> dict:
    """Surface parameters on the texel rectangle [y0, y1) x [x0, x1) (global indices, may leave the texture).

    Returns height, normal (3, h, w), albedo (3, h, w), alpha, f0, specular weight.
    """
    # One texel more on each side for the central differences of the normals.
    yy, xx = np.meshgrid(np.arange(y0 - 1, y1 + 1), np.arange(x0 - 1, x1 + 1), indexing="ij")
    parts = scene.parts
    if len(parts) == 1:
        label = np.zeros(yy.shape, dtype=np.intp)
    else:
        cell = max(1, max(scene.shape) // scene.material.cells)
        label = (yy // cell + 2 * (xx // cell)) % len(parts)
    height = np.zeros(yy.shape)
    albedo = np.zeros((3,) + yy.shape)
    alpha, f0, spec = (np.zeros(yy.shape) for _ in range(3))
    for k, part in enumerate(parts):
        sel = label == k
        if not sel.any():
            continue
        h, a = _part_maps(scene, part, yy, xx)
        height[sel] = h[sel]
        albedo[:, sel] = a[:, sel]
        alpha[sel], f0[sel], spec[sel] = part.roughness, part.f0, part.specular
    normal = np.stack([
        -(height[1:-1, 2:] - height[1:-1, :-2]) / 2.0,  # -dh/dx
        -(height[2:, 1:-1] - height[:-2, 1:-1]) / 2.0,  # -dh/dy
        np.ones((y1 - y0, x1 - x0)),
    ])
    normal /= np.linalg.norm(normal, axis=0, keepdims=True)
    inner = (slice(1, -1), slice(1, -1))
    return {"height": height[inner], "normal": normal, "albedo": albedo[(slice(None),) + inner],
            "alpha": alpha[inner], "f0": f0[inner], "specular": spec[inner]}


def surface_maps(material="brick", size=64, seed: int = 0) -> dict:
    """The surface a synthetic BTF is rendered from, on its whole texel grid (NumPy arrays).

    Parameters
    ----------
    material : str or Material or Mosaic
        As for :func:`synthesize`.
    size : int or (int, int)
        Texels along y and x (an int: square).
    seed : int
        As for :func:`synthesize`.

    Returns
    -------
    dict
        ``height`` (ny, nx) in texels, ``normal`` (3, ny, nx) with components (x, y, z), ``albedo``
        (3, ny, nx) linear RGB, ``alpha`` / ``f0`` / ``specular`` (ny, nx): the GGX parameters.
    """
    ny, nx = _shape(size)
    scene = _Scene(_material(material), (ny, nx), int(seed), np.zeros((1, 3)), np.zeros((1, 3)), 0.0,
                   False, False, False)
    return _region_maps(scene, 0, ny, 0, nx)


# --------------------------------------------------------------------------------------------------------
# rendering


def _sample(grid: np.ndarray, py: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``grid`` (..., h, w) at local positions; clamps at the border (the halo avoids it)."""
    from scipy import ndimage

    if grid.ndim == 2:
        return ndimage.map_coordinates(grid, [py, px], order=1, mode="nearest")
    return np.stack([_sample(g, py, px) for g in grid])


def _visibility(height: np.ndarray, py, px, h0, direction, relief: float) -> np.ndarray:
    """Soft visibility in [0, 1] of the points (py, px) at heights h0 toward ``direction``, by ray marching.

    ``height`` is the local height grid the positions index. The ray rises ``cot(theta)`` per texel; past
    ``relief * tan(theta)`` it clears every height, so the march stops there.
    """
    sin_t = math.hypot(direction[0], direction[1])
    if relief <= 0.0 or sin_t < 1e-12:
        return np.ones(np.shape(py))
    ux, uy, slope = direction[0] / sin_t, direction[1] / sin_t, direction[2] / sin_t
    worst = np.zeros(np.shape(py))
    reach = relief / slope
    for s in np.arange(1, math.ceil(reach / MARCH_STEP) + 1) * MARCH_STEP:
        above = _sample(height, py + s * uy, px + s * ux) - (h0 + s * slope)
        np.maximum(worst, above, out=worst)
    return np.clip(1.0 - worst / (SOFTNESS * relief), 0.0, 1.0)


def _reach(scene: _Scene, vectors: np.ndarray) -> int:
    """Texels a march or parallax offset can travel for these directions."""
    if scene.max_relief <= 0.0:
        return 0
    z = np.clip(vectors[:, 2], 1e-12, 1.0)
    tan = np.sqrt(np.maximum(1.0 - z * z, 0.0)) / z
    return int(math.ceil(scene.max_relief * float(tan.max())))


def _render_tile(scene: _Scene, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    """Render the chunk btf[:, :, :, y0:y1, x0:x1] as float32."""
    ty, tx = y1 - y0, x1 - x0
    n_view, n_light = len(scene.views), len(scene.lights)
    relief = scene.max_relief
    reach = max(_reach(scene, scene.views), _reach(scene, scene.lights))
    # Parallax moves lookups up to `reach` texels off the tile; rays then march up to `reach` further.
    pad1 = (reach + 1) if scene.parallax else 0
    pad2 = pad1 + reach + 2
    big = _region_maps(scene, y0 - pad2, y1 + pad2, x0 - pad2, x1 + pad2)
    hgrid = big["height"]  # what the rays march over
    shift = pad2 - pad1  # maps -> hgrid coordinates
    inner = (Ellipsis, slice(shift, hgrid.shape[0] - shift), slice(shift, hgrid.shape[1] - shift))
    maps = {name: grid[inner] for name, grid in big.items()}  # what the parallax-shifted lookups read
    # Texel centres of the tile, in the coordinates of hgrid and of maps.
    ty_idx, tx_idx = np.meshgrid(np.arange(ty, dtype=np.float64), np.arange(tx, dtype=np.float64), indexing="ij")
    ty_idx, tx_idx = ty_idx.ravel() + pad1, tx_idx.ravel() + pad1
    h_tile = maps["height"][pad1:pad1 + ty, pad1:pad1 + tx].ravel()

    shadow_maps = None
    if scene.shadows and relief > 0:
        gy, gx = np.meshgrid(np.arange(maps["height"].shape[0], dtype=np.float64),
                             np.arange(maps["height"].shape[1], dtype=np.float64), indexing="ij")
        shadow_maps = np.stack([
            _visibility(hgrid, gy + shift, gx + shift, maps["height"], light, relief) for light in scene.lights
        ])  # (L, h1, w1)

    out = np.empty((n_view, n_light, 3, ty * tx), dtype=np.float32)
    h_ref = scene.reference_height()
    rng = np.random.default_rng([scene.seed, 0x5EED, y0, x0]) if scene.noise > 0 else None
    for iv, v in enumerate(scene.views):
        shifted = scene.parallax and relief > 0 and v[2] < 1.0
        if shifted:
            # The view ray through the reference plane at p meets the surface near p - (h_ref - h) v_xy / v_z.
            k = (h_ref - h_tile) / v[2]
            py, px = ty_idx - k * v[1], tx_idx - k * v[0]

            def take(grid):
                return _sample(grid, py, px)
        else:
            py, px = ty_idx, tx_idx

            def take(grid):  # on the texel grid: exact values, no interpolation
                return grid[..., pad1:pad1 + ty, pad1:pad1 + tx].reshape(grid.shape[:-2] + (-1,))
        n = take(maps["normal"])
        if shifted:
            n /= np.linalg.norm(n, axis=0, keepdims=True)
        albedo, alpha, f0, w = take(maps["albedo"]), take(maps["alpha"]), take(maps["f0"]), take(maps["specular"])
        h0 = take(maps["height"])
        mask = _visibility(hgrid, py + shift, px + shift, h0, v, relief) if scene.masking else 1.0
        shadow = 1.0 if shadow_maps is None else take(shadow_maps)  # (L, T)

        n_v = v @ n  # (T,)
        n_l = scene.lights @ n  # (L, T)
        half = scene.lights + v
        half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)  # l = -v only at the horizon
        n_h = np.clip(half @ n, 0.0, 1.0)  # (L, T)
        v_h = np.clip(half @ v, 0.0, 1.0)[:, None]  # (L, 1); equals l.h
        a2 = alpha * alpha
        ggx = a2 / (np.pi * (n_h * n_h * (a2 - 1.0) + 1.0) ** 2)
        fresnel = f0 + (1.0 - f0) * (1.0 - v_h) ** 5
        nl, nv = np.maximum(n_l, 0.0), np.maximum(n_v, 0.0)
        g_l = 1.0 / (nl + np.sqrt(a2 + (1.0 - a2) * nl * nl))
        g_v = 1.0 / (nv + np.sqrt(a2 + (1.0 - a2) * nv * nv))
        spec = w * ggx * fresnel * g_l * g_v  # (L, T): D F G1 G1 / (4 n.l n.v)
        visible = nl * (n_v > 0) * shadow * mask  # (L, T)
        radiance = (albedo[None] / np.pi + spec[:, None]) * visible[:, None]  # (L, 3, T)
        if rng is not None:
            # Multiplicative Gaussian sensor noise; negative draws are clamped to zero (radiance is >= 0).
            radiance *= 1.0 + scene.noise * rng.standard_normal(radiance.shape)
            np.maximum(radiance, 0.0, out=radiance)
        out[iv] = radiance
    return out.reshape(n_view, n_light, 3, ty, tx)


def _render_block(scene: _Scene, block_info=None):
    (y0, y1), (x0, x1) = block_info[None]["array-location"][3:]
    return _render_tile(scene, y0, y1, x0, x1)


# --------------------------------------------------------------------------------------------------------
# public entry points


def _material(material) -> Material | Mosaic:
    if isinstance(material, (Material, Mosaic)):
        return material
    try:
        return MATERIALS[str(material).lower()]
    except KeyError:
        raise ValueError(f"unknown material {material!r}; choose one of {', '.join(MATERIALS)}") from None


def _shape(size) -> tuple[int, int]:
    ny, nx = (size, size) if np.ndim(size) == 0 else tuple(size)
    if not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s >= 1 for s in (ny, nx)):
        raise ValueError(f"size must be a positive integer or a (y, x) pair of them, got {size!r}")
    return int(ny), int(nx)


def _directions(sampling) -> tuple[DirectionSet, DirectionSet, str]:
    if isinstance(sampling, (tuple, list)) and len(sampling) == 2 and not np.isscalar(sampling[0]):
        views, lights = direction_set(sampling[0]), direction_set(sampling[1])
    else:
        views = lights = direction_set(sampling)
    name = views.name if views == lights else "custom"
    return views, lights, name


def _tile(chunk_texels, shape, itemsize=4) -> tuple[int, int]:
    ny, nx = shape[3:]
    if chunk_texels is None:
        return choose_tile(shape, itemsize)
    if np.ndim(chunk_texels) == 1:
        ty, tx = (int(c) for c in chunk_texels)
    else:
        n = int(chunk_texels)
        if n < 1:
            raise ValueError(f"chunk_texels must be positive, got {chunk_texels!r}")
        # Whole rows, or a piece of one row: each chunk stays a contiguous range of matrix columns.
        ty, tx = (max(1, n // nx), nx) if n >= nx else (1, n)
    if ty < 1 or tx < 1:
        raise ValueError(f"chunk tile must be positive, got {chunk_texels!r}")
    return min(ty, ny), min(tx, nx)


def synthesize(material="brick", size=64, sampling="ubo2003", seed: int = 0, *, noise: float = 0.0,
               shadows: bool = True, masking: bool = True, parallax: bool = True, chunk_texels=None):
    """A synthetic raw BTF, dask-backed and lazy: each chunk is rendered by its own task.

    Parameters
    ----------
    material : str or Material or Mosaic
        One of :data:`MATERIALS` (``"brick"``, ``"grass"``, ``"gravel"``, ``"lambert"``, ``"mosaic"``) or a
        custom definition.
    size : int or (int, int)
        Texels along y and x (an int: square).
    sampling : str or DirectionSet or (views, lights)
        ``"ubo2003"`` (81 x 81), ``"ubo2014"`` (151 x 151), one set used for both, or a pair of sets.
    seed : int
        Seeds the albedo palette jitter, the window into the photograph and the noise.
    noise : float
        Relative standard deviation of multiplicative Gaussian sensor noise (0: none).
    shadows, masking, parallax : bool
        Mesoscale self-shadowing, masking and parallax.
    chunk_texels : int or (int, int), optional
        Texels per chunk (whole rows when at least one row; a piece of a row otherwise) or a (y, x) tile;
        default 64-128 MiB chunks (:func:`btfdist.model.layout.choose_tile`).

    Returns
    -------
    xarray.Dataset
        A raw BTF (float32, finite, >= 0) whose ``btf`` is a lazy dask array.
    """
    mat = _material(material)
    ny, nx = _shape(size)
    views, lights, sampling_name = _directions(sampling)
    noise = float(noise)
    if not (math.isfinite(noise) and noise >= 0.0):
        raise ValueError(f"noise must be a finite number >= 0, got {noise!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    scene = _Scene(mat, (ny, nx), int(seed), views.vectors(), lights.vectors(), noise,
                   bool(shadows), bool(masking), bool(parallax))
    max_theta = max(views.theta.max(), lights.theta.max())
    if scene.max_relief > 0 and max_theta > MAX_THETA_WITH_RELIEF:
        raise ValueError(
            f"directions reach theta = {max_theta:g} degrees; a material with relief supports up to "
            f"{MAX_THETA_WITH_RELIEF:g} (ray marches grow as tan(theta))"
        )
    shape = (len(views), len(lights), 3, ny, nx)
    ty, tx = _tile(chunk_texels, shape)
    chunks = tuple((c,) for c in shape[:3]) + (_split(ny, ty), _split(nx, tx))
    name = f"synth-{mat.name}-{tokenize(scene, chunks)}"
    data = da.map_blocks(_render_block, scene=scene, chunks=chunks, dtype=np.float32,
                         meta=np.empty((0,) * 5, dtype=np.float32), name=name)
    flags = f"noise={noise:g} shadows={bool(shadows)} masking={bool(masking)} parallax={bool(parallax)}"
    source = f"btfdist synth: material={mat.name} size={ny}x{nx} sampling={sampling_name} seed={seed} {flags}"
    attrs = {"synth_material": mat.name, "synth_seed": int(seed), "synth_noise": noise,
             "synth_shadows": bool(shadows), "synth_masking": bool(masking), "synth_parallax": bool(parallax)}
    return make_dataset(data, views.theta, views.phi, lights.theta, lights.phi, ("R", "G", "B"),
                        sampling=sampling_name, color_space="linear sRGB", cosine_in_data=True,
                        units="relative radiance (unit irradiance normal to the light)", source=source, attrs=attrs)


def _split(n: int, width: int) -> tuple[int, ...]:
    return tuple(min(width, n - a) for a in range(0, n, width))


def write_synthetic(path, material="brick", size=64, sampling="ubo2003", seed: int = 0, *, noise: float = 0.0,
                    shadows: bool = True, masking: bool = True, parallax: bool = True, tile=None, dtype=None,
                    compressor: str | None = None, overwrite: bool = False):
    """Render a synthetic BTF straight into a Zarr store, chunk by chunk (flat memory at any size).

    Parameters
    ----------
    path : str or path-like
        Target store directory.
    material : str or Material or Mosaic
        As for :func:`synthesize`.
    size : int or (int, int)
        Texels along y and x (an int: square).
    sampling : str or DirectionSet or (views, lights)
        As for :func:`synthesize`.
    seed : int
        As for :func:`synthesize`.
    noise : float
        Relative standard deviation of multiplicative sensor noise (0: none).
    shadows, masking, parallax : bool
        Mesoscale self-shadowing, masking and parallax.
    tile : (int, int), optional
        (y, x) chunk extent, also the render chunks; default :func:`btfdist.model.layout.choose_tile` for the
        on-disk dtype.
    dtype : {None, "float16", "float32", "float64"}
        On-disk dtype; default float32.
    compressor : {None, "none", "zstd"}
        As for :func:`btfdist.io.stores.write_btf`.
    overwrite : bool
        As for :func:`btfdist.io.stores.write_btf`.

    Returns
    -------
    pathlib.Path
        The written store.
    """
    options = dict(noise=noise, shadows=shadows, masking=masking, parallax=parallax)
    ds = synthesize(material, size, sampling, seed, chunk_texels=tile, **options)
    if tile is None:
        # Render in the chunks that will be stored (64-128 MiB of the on-disk dtype): no rechunk on write.
        itemsize = np.dtype(np.float32 if dtype is None else dtype).itemsize
        tile = choose_tile(ds["btf"].shape, itemsize)
        if tile != ds["btf"].data.chunksize[3:]:
            ds = synthesize(material, size, sampling, seed, chunk_texels=tile, **options)
    return write_btf(ds, path, overwrite=overwrite, tile=tile, dtype=dtype, compressor=compressor)
