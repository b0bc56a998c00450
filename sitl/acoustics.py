"""Acoustic beam geometry: the nearest return inside a conical beam, by ray sampling.

A single-beam echo sounder reports the range of the first echo above its detection
threshold. Within its main lobe that is, to first order, the nearest surface anywhere in
the cone, not the surface on the beam axis: over a pipe, a down-looking altimeter reads
the pipe top as soon as the pipe enters the footprint. :func:`beam_range_m` approximates
the cone by a central ray plus rings of rays and returns the smallest range any of them
hits.

Sampling (documented because the result depends on it):

- the cone half-angle is ``beamwidth_deg / 2`` (``beamwidth_deg`` is the full -3 dB
  width, conical);
- ray 0 is the beam axis;
- ring ``k`` (``k = 1 .. n_rings``) holds ``n_per_ring`` rays at the off-axis angle
  ``half_angle * k / n_rings``, evenly spaced in azimuth, ring ``k`` rotated by
  ``pi * (n_rings - k) / n_per_ring`` so that consecutive rings interleave; the outermost
  ring lies on the cone edge and starts at azimuth 0;
- the azimuth origin is fixed by the axis alone (see :func:`cone_directions`), so the same
  axis always gives the same rays.

With the defaults (2 rings of 6) a ping costs 13 ray casts. A target narrower than the gap
between neighbouring rays (about ``range * half_angle * 2 pi / n_per_ring`` on the outer
ring) can slip between them; raise ``n_per_ring`` for thin targets at long range.

What a ray hits, including whether a buried pipe stretch returns an echo, is the world's
business: this module only aims the rays.

The Tritech Micron Echosounder beamwidth is not in ``shared/reference/protocols.md`` and no
datasheet page was found with the search tool: the echo sounder spec defaults to 6 deg
conical, marked unverified there.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["RayRange", "RaysRange", "beam_range_batch_m", "beam_range_m", "cone_directions"]

Vec3 = NDArray[np.float64]

#: ``ray_range(origin_ned_m, unit_direction_ned, max_range_m) -> range_m | None``: distance
#: along a unit ray to the first surface, or None when nothing is hit within max_range_m.
#: :meth:`sitl.world.World.ray_range_m` has this signature.
RayRange = Callable[[Vec3, Vec3, float], float | None]

#: ``rays_range(origin_ned_m, unit_directions_ned (m, 3), max_range_m) -> ranges_m (m,)``,
#: ``inf`` (or nan) where a ray hits nothing within max_range_m: the batched form, as
#: :meth:`sitl.world.World.rays_range_m`.
RaysRange = Callable[[Vec3, NDArray[np.float64], float], NDArray[np.float64]]


def _unit(v: ArrayLike, name: str) -> Vec3:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {a.shape}")
    n = float(np.linalg.norm(a))
    if not (math.isfinite(n) and n > 0.0):
        raise ValueError(f"{name} must be a finite non-zero vector, got {a!r}")
    return a / n


def cone_directions(
    axis: ArrayLike, beamwidth_deg: float, n_rings: int = 2, n_per_ring: int = 6
) -> NDArray[np.float64]:
    """Unit ray directions sampling a cone, in the frame ``axis`` is expressed in.

    The azimuth origin ``e1`` is the unit vector along ``axis x w``, where ``w`` is the
    coordinate axis least aligned with ``axis`` (first such index on ties); ``e2 = axis x
    e1``. Ring ray ``j`` of ring ``k`` is ``cos(a) axis + sin(a) (cos(b) e1 + sin(b) e2)``
    with ``a = half_angle k / n_rings`` and ``b = 2 pi j / n_per_ring + pi (n_rings - k)
    / n_per_ring``. For a beam along NED +z (straight down) ``e1`` is +y (east): the
    first outer-ring ray leans toward east.

    :param axis: beam axis, any non-zero length.
    :param beamwidth_deg: full cone angle in degrees, in [0, 180); 0 gives the axis only.
    :param n_rings: number of rings besides the central ray, >= 0.
    :param n_per_ring: rays per ring, >= 1.
    :returns: array of shape ``(1 + n_rings * n_per_ring, 3)`` (``(1, 3)`` when the
        beamwidth or ``n_rings`` is 0); row 0 is the axis.
    :raises ValueError: on a zero or non-finite axis or an out-of-range parameter.
    """
    k_axis = _unit(axis, "axis")
    if not (math.isfinite(beamwidth_deg) and 0.0 <= beamwidth_deg < 180.0):
        raise ValueError(f"beamwidth_deg must be in [0, 180), got {beamwidth_deg!r}")
    if n_rings < 0:
        raise ValueError(f"n_rings must be >= 0, got {n_rings!r}")
    if n_per_ring < 1:
        raise ValueError(f"n_per_ring must be >= 1, got {n_per_ring!r}")
    if beamwidth_deg == 0.0 or n_rings == 0:
        return k_axis[None, :].copy()
    # e1 = axis x w (w: the coordinate axis least aligned with the axis), e2 = axis x e1;
    # in scalars: three-vector numpy calls cost more than the arithmetic.
    kx, ky, kz = (float(v) for v in k_axis)
    mags = (abs(kx), abs(ky), abs(kz))
    i = mags.index(min(mags))
    if i == 0:  # w = x: axis x x = (0, kz, -ky)
        ax, ay, az = 0.0, kz, -ky
    elif i == 1:  # w = y: (-kz, 0, kx)
        ax, ay, az = -kz, 0.0, kx
    else:  # w = z: (ky, -kx, 0)
        ax, ay, az = ky, -kx, 0.0
    n = math.sqrt(ax * ax + ay * ay + az * az)
    ax, ay, az = ax / n, ay / n, az / n
    basis = np.array([
        [kx, ky, kz],
        [ax, ay, az],
        [ky * az - kz * ay, kz * ax - kx * az, kx * ay - ky * ax],
    ])
    # Every ping of a sounder has the same cone: only the basis (axis, e1, e2) changes.
    dirs: NDArray[np.float64] = (
        _cone_coefficients(float(beamwidth_deg), int(n_rings), int(n_per_ring)) @ basis
    )
    return dirs


@functools.lru_cache(maxsize=16)
def _cone_coefficients(beamwidth_deg: float, n_rings: int, n_per_ring: int) -> NDArray[np.float64]:
    """The rays of :func:`cone_directions` in the basis (axis, e1, e2): shape (1 + n_rings
    n_per_ring, 3), row 0 the axis (read-only)."""
    half_rad = math.radians(beamwidth_deg) / 2.0
    rings = np.arange(1, n_rings + 1, dtype=np.float64)
    alpha = half_rad * rings / n_rings  # (n_rings,)
    j = np.arange(n_per_ring, dtype=np.float64)
    stagger = math.pi * (n_rings - rings[:, None]) / n_per_ring
    beta = 2.0 * math.pi * j[None, :] / n_per_ring + stagger
    ca = np.broadcast_to(np.cos(alpha)[:, None], beta.shape)
    sa = np.sin(alpha)[:, None]
    ring = np.stack([ca, sa * np.cos(beta), sa * np.sin(beta)], axis=-1).reshape(-1, 3)
    out = np.vstack([[1.0, 0.0, 0.0], ring])
    out.flags.writeable = False
    return out


def _check_origin_and_max(origin_ned_m: ArrayLike, max_range_m: float) -> Vec3:
    origin = np.asarray(origin_ned_m, dtype=np.float64)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise ValueError(f"origin_ned_m must be 3 finite values, got {origin!r}")
    if not (math.isfinite(max_range_m) and max_range_m > 0.0):
        raise ValueError(f"max_range_m must be finite and > 0, got {max_range_m!r}")
    return origin


def beam_range_m(
    ray_range: RayRange,
    origin_ned_m: ArrayLike,
    axis_ned: ArrayLike,
    beamwidth_deg: float,
    max_range_m: float,
    n_rings: int = 2,
    n_per_ring: int = 6,
) -> float | None:
    """Nearest return inside a conical beam (see the module docstring for the sampling).

    :param ray_range: the world's ray caster, see :data:`RayRange`.
    :param origin_ned_m: transducer position in world NED, m.
    :param axis_ned: beam axis in world NED (normalised here).
    :param beamwidth_deg: full cone angle, degrees, in [0, 180).
    :param max_range_m: farthest range that counts, m (> 0); passed to every ray.
    :param n_rings: rings of rays around the axis (0: the axis alone).
    :param n_per_ring: rays per ring.
    :returns: the smallest range any ray hits, m, or None when no ray hits within
        ``max_range_m``.
    :raises ValueError: on a malformed origin, axis or parameter.
    """
    origin = _check_origin_and_max(origin_ned_m, max_range_m)
    best: float | None = None
    for direction in cone_directions(axis_ned, beamwidth_deg, n_rings, n_per_ring):
        r = ray_range(origin, direction, max_range_m)
        if r is not None and r <= max_range_m and (best is None or r < best):
            best = float(r)
    return best


def beam_range_batch_m(
    rays_range: RaysRange,
    origin_ned_m: ArrayLike,
    axis_ned: ArrayLike,
    beamwidth_deg: float,
    max_range_m: float,
    n_rings: int = 2,
    n_per_ring: int = 6,
) -> float | None:
    """:func:`beam_range_m` with a batched ray caster: one call for all the rays.

    Same sampling and result; ``rays_range`` is e.g. ``World.rays_range_m``.

    :raises ValueError: on a malformed origin, axis or parameter, or if ``rays_range``
        returns the wrong number of ranges.
    """
    origin = _check_origin_and_max(origin_ned_m, max_range_m)
    dirs = cone_directions(axis_ned, beamwidth_deg, n_rings, n_per_ring)
    ranges = np.asarray(rays_range(origin, dirs, max_range_m), dtype=np.float64)
    if ranges.shape != (dirs.shape[0],):
        raise ValueError(f"rays_range returned shape {ranges.shape}, expected ({dirs.shape[0]},)")
    valid = np.isfinite(ranges) & (ranges <= max_range_m)
    return float(ranges[valid].min()) if valid.any() else None
