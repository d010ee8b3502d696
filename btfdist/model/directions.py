"""Direction sets of the hemisphere: the shipped UBO samplings, custom sets, and coordinate conversions.

Angles are in degrees: ``theta`` from the surface normal (+z), ``phi`` counter-clockwise from +x, so a
direction is ``(sin theta cos phi, sin theta sin phi, cos theta)``. The x and y axes are those of the texel
grid (increasing ``x`` and ``y`` index).

Parabolic coordinates map the hemisphere onto the unit disc: ``(u, v) = (x, y) / (1 + z)``. The normal goes
to the centre, the horizon (theta = 90) to the unit circle, and radius grows as ``tan(theta / 2)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "DirectionSet", "UBO2003", "UBO2014", "direction_set", "from_parabolic", "from_vectors",
    "ring_set", "to_parabolic", "to_vectors",
]

# theta may reach the horizon; phi is accepted in either common convention, [0, 360) or [-180, 180).
THETA_RANGE = (0.0, 90.0)
PHI_RANGE = (-360.0, 360.0)


def check_angles(theta, phi, what: str = "directions") -> tuple[np.ndarray, np.ndarray]:
    """Return ``theta``, ``phi`` as float64 1-D arrays after checking shape, finiteness and range.

    Raises
    ------
    ValueError
        With one line naming the first problem.
    """
    theta = np.asarray(theta, dtype=np.float64)
    phi = np.asarray(phi, dtype=np.float64)
    if theta.ndim != 1 or phi.ndim != 1:
        raise ValueError(f"{what}: theta and phi must be 1-D lists, got shapes {theta.shape} and {phi.shape}")
    if theta.size != phi.size:
        raise ValueError(f"{what}: {theta.size} theta values but {phi.size} phi values; give one pair per direction")
    if theta.size == 0:
        raise ValueError(f"{what}: no directions given")
    for name, values, (lo, hi) in (("theta", theta, THETA_RANGE), ("phi", phi, PHI_RANGE)):
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"{what}: {name}[{i}] is {values[i]}; every angle must be a finite number of degrees")
        out = (values < lo) | (values > hi)
        if out.any():
            i = int(np.argmax(out))
            raise ValueError(
                f"{what}: {name}[{i}] = {values[i]} is outside [{lo:g}, {hi:g}] degrees "
                "(angles are in degrees, not radians)"
            )
    return theta, phi


@dataclass(frozen=True, eq=False)
class DirectionSet:
    """An ordered list of hemisphere directions.

    Parameters
    ----------
    theta, phi : array-like of shape (n,)
        Degrees; ``theta`` in [0, 90], ``phi`` in [-360, 360].
    name : str
        Recorded in a dataset's ``sampling`` attribute (``"ubo2003-81"``, ``"custom"``, ...).
    """

    theta: np.ndarray
    phi: np.ndarray
    name: str = "custom"

    def __post_init__(self):
        theta, phi = check_angles(self.theta, self.phi, what=f"direction set {self.name!r}")
        theta.flags.writeable = False
        phi.flags.writeable = False
        object.__setattr__(self, "theta", theta)
        object.__setattr__(self, "phi", phi)

    def __len__(self) -> int:
        return int(self.theta.size)

    def __eq__(self, other) -> bool:
        if not isinstance(other, DirectionSet):
            return NotImplemented
        return (self.name == other.name and np.array_equal(self.theta, other.theta)
                and np.array_equal(self.phi, other.phi))

    __hash__ = None  # mutable-looking arrays inside: not hashable on purpose

    def vectors(self) -> np.ndarray:
        """Unit vectors, shape (n, 3).

        Returns
        -------
        numpy.ndarray
            Shape (n, 3), float64, (x, y, z) with z the surface normal.
        """
        return to_vectors(self.theta, self.phi)

    def parabolic(self) -> np.ndarray:
        """Parabolic-map coordinates, shape (n, 2).

        Returns
        -------
        numpy.ndarray
            Shape (n, 2), float64: :func:`to_parabolic` of the set's angles.
        """
        return to_parabolic(self.theta, self.phi)


def ring_set(thetas, counts, offsets=None, *, name: str = "custom", wrap: bool = False) -> DirectionSet:
    """Build a set of rings: ``counts[i]`` azimuths at elevation ``thetas[i]``.

    ``phi = offsets[i] + k * 360 / counts[i]`` for ``k = 0 .. counts[i] - 1``; with ``wrap`` the angles are
    wrapped to [-180, 180).

    Parameters
    ----------
    thetas : array-like of float
        Elevation of each ring, degrees (1-D).
    counts : array-like of int
        Directions on each ring (positive integers, same length).
    offsets : array-like of float, optional
        Azimuth of each ring's first direction, degrees; default 0.
    name : str
        Name of the set.
    wrap : bool
        Wrap phi to [-180, 180).

    Returns
    -------
    DirectionSet
        ``sum(counts)`` directions, ring by ring.

    Raises
    ------
    ValueError
        If the lists are not 1-D of one length or a count is not a positive integer.
    """
    thetas = np.asarray(thetas, dtype=np.float64)
    counts = np.asarray(counts)
    offsets = np.zeros(thetas.shape) if offsets is None else np.asarray(offsets, dtype=np.float64)
    if not (thetas.ndim == counts.ndim == offsets.ndim == 1 and thetas.size == counts.size == offsets.size):
        raise ValueError("ring_set: thetas, counts and offsets must be 1-D lists of the same length")
    if counts.size and (not np.issubdtype(counts.dtype, np.integer) or counts.min() < 1):
        raise ValueError(f"ring_set: counts must be positive integers, got {counts.tolist()}")
    theta, phi = [], []
    for t, c, o in zip(thetas, counts, offsets):
        k = np.arange(int(c))
        theta.append(np.full(int(c), t))
        phi.append(o + k * 360.0 / int(c))
    theta = np.concatenate(theta) if theta else np.empty(0)
    phi = np.concatenate(phi) if phi else np.empty(0)
    if wrap:
        phi = (phi + 180.0) % 360.0 - 180.0
    return DirectionSet(theta, phi, name)


# Bonn's UBO2003 sampling (81 directions), used for both view and light.
UBO2003 = ring_set([0, 15, 30, 45, 60, 75], [1, 6, 12, 18, 20, 24], name="ubo2003-81")

# Bonn's UBO2014 dome 1 (151 directions): rings with alternating azimuth offsets, phi in [-180, 180).
UBO2014 = ring_set(
    [0, 11, 23.5, 30, 37.5, 45, 52.5, 60, 67.5, 75],
    [1, 6, 12, 12, 12, 18, 18, 24, 24, 24],
    [0, 15, 0, 15, 0, 0, 7.5, 0, 7.5, 0],
    name="ubo2014-151",
    wrap=True,
)

_SHIPPED = {"ubo2003": UBO2003, "ubo2003-81": UBO2003, "ubo2014": UBO2014, "ubo2014-151": UBO2014}


def direction_set(spec="ubo2003", phi=None, *, name: str = "custom") -> DirectionSet:
    """Return a direction set by name, pass one through, or build a custom one.

    Parameters
    ----------
    spec : {"ubo2003", "ubo2014"} or DirectionSet or array-like of theta
        A shipped name (``"ubo2003-81"`` and ``"ubo2014-151"`` also work, any case), an existing set, or the
        theta list of a custom set (then ``phi`` is required).
    phi : array-like, optional
        Azimuths of a custom set, degrees.
    name : str
        Name of a custom set.

    Returns
    -------
    DirectionSet
        The shipped set, ``spec`` itself, or a new custom set.

    Raises
    ------
    ValueError
        For an unknown name or invalid custom angles.
    """
    if isinstance(spec, DirectionSet):
        return spec
    if isinstance(spec, str):
        try:
            return _SHIPPED[spec.lower()]
        except KeyError:
            raise ValueError(f"unknown direction set {spec!r}; choose 'ubo2003' or 'ubo2014', or give angle lists")
    if phi is None:
        raise ValueError("a custom direction set needs both theta and phi lists")
    return DirectionSet(spec, phi, name)


def to_vectors(theta, phi) -> np.ndarray:
    """Unit vectors of shape (..., 3) from angles in degrees.

    Parameters
    ----------
    theta, phi : array-like
        Elevation from the normal (+z) and azimuth from +x, degrees, of broadcastable shapes.

    Returns
    -------
    numpy.ndarray
        Shape (..., 3), float64: ``(sin t cos p, sin t sin p, cos t)``.
    """
    t = np.deg2rad(np.asarray(theta, dtype=np.float64))
    p = np.deg2rad(np.asarray(phi, dtype=np.float64))
    s = np.sin(t)
    return np.stack([s * np.cos(p), s * np.sin(p), np.cos(t)], axis=-1)


def from_vectors(vectors) -> tuple[np.ndarray, np.ndarray]:
    """Angles ``(theta, phi)`` in degrees from vectors of shape (..., 3); phi in [-180, 180].

    Vectors need not be unit length. At the pole (x = y = 0) phi is 0.

    Parameters
    ----------
    vectors : array-like
        Shape (..., 3), (x, y, z) with z the surface normal; non-zero.

    Returns
    -------
    theta : numpy.ndarray
        Elevation from +z, degrees in [0, 180], shape (...).
    phi : numpy.ndarray
        Azimuth from +x, degrees in [-180, 180], shape (...).
    """
    v = np.asarray(vectors, dtype=np.float64)
    r = np.linalg.norm(v, axis=-1)
    theta = np.rad2deg(np.arccos(np.clip(v[..., 2] / r, -1.0, 1.0)))
    phi = np.rad2deg(np.arctan2(v[..., 1], v[..., 0]))
    return theta, phi


def to_parabolic(theta, phi) -> np.ndarray:
    """Parabolic-map coordinates (..., 2) of directions given in degrees: ``(x, y) / (1 + z)``.

    Parameters
    ----------
    theta, phi : array-like
        Elevation from the normal and azimuth, degrees, of broadcastable shapes.

    Returns
    -------
    numpy.ndarray
        Shape (..., 2), float64; inside the unit disc for the upper hemisphere.
    """
    v = to_vectors(theta, phi)
    return v[..., :2] / (1.0 + v[..., 2:3])


def from_parabolic(uv) -> tuple[np.ndarray, np.ndarray]:
    """Angles ``(theta, phi)`` in degrees from parabolic coordinates (..., 2) inside the unit disc.

    Parameters
    ----------
    uv : array-like
        Parabolic coordinates, shape (..., 2), with ``|uv| <= 1``.

    Returns
    -------
    theta : numpy.ndarray
        Elevation from +z, degrees, shape (...).
    phi : numpy.ndarray
        Azimuth from +x, degrees, shape (...); with theta the inverse of :func:`to_parabolic`.

    Raises
    ------
    ValueError
        If a point lies outside the unit disc.
    """
    uv = np.asarray(uv, dtype=np.float64)
    r2 = np.sum(uv * uv, axis=-1, keepdims=True)
    if np.any(r2 > 1.0 + 1e-12):
        raise ValueError("parabolic coordinates must lie in the unit disc (|uv| <= 1)")
    # Inverse of (x, y)/(1 + z) on the unit sphere: x, y = 2 uv / (1 + r^2), z = (1 - r^2) / (1 + r^2).
    xy = 2.0 * uv / (1.0 + r2)
    z = (1.0 - r2) / (1.0 + r2)
    return from_vectors(np.concatenate([xy, z], axis=-1))


