"""The echo sounder as a measurement: the nearest return inside its beam cone.

A Tritech-style altimeter reports the range of the first echo, i.e. the nearest surface inside
its beam, not the range along its axis. Over a pipe that surface is often the pipe itself. To
use a range with one camera (DESIGN.md: "camera + echo sounder"), :func:`solve_axis_depth`
finds the depth of the pipe axis at which the predicted first return equals the measured one,
given that the axis lies in the camera's bisector plane and rests one radius above a horizontal
seafloor (in the level frame). The prediction samples the cone with rings of rays and
intersects each with the floor plane and the pipe cylinder, so both cases (floor or pipe
return) come out of one model and no case analysis is needed.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion.geometry.frames import Vec3
from companion.geometry.lines import DegenerateGeometryError, Plane

Rays = NDArray[np.float64]


def cone_rays(axis: Vec3, beamwidth_deg: float, rings: int = 4, per_ring: int = 16) -> Rays:
    """Unit rays filling a cone of full angle ``beamwidth_deg`` around ``axis`` (incl. the axis).

    Ring k of ``rings`` sits at k/rings of the half angle; the outer ring is the beam's edge.
    """
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    if beamwidth_deg <= 0.0:
        return a[None, :]
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(a, helper)
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    half = math.radians(0.5 * beamwidth_deg)
    out = [a]
    for k in range(1, rings + 1):
        ang = half * k / rings
        for j in range(per_ring):
            phi = 2.0 * math.pi * (j + 0.5 * (k % 2)) / per_ring
            out.append(math.cos(ang) * a + math.sin(ang) * (math.cos(phi) * u + math.sin(phi) * v))
    return np.array(out)


def predicted_range_m(
    z_axis_m: NDArray[np.float64],
    plane: Plane,
    origin_m: Vec3,
    rays: Rays,
    radius_m: float,
) -> NDArray[np.float64]:
    """First-return range for each candidate axis depth (level frame, z down).

    The candidate axis is the horizontal line where ``plane`` cuts z = z_axis; the floor is
    the horizontal plane one radius below it. Returns inf where no ray returns.

    :raises DegenerateGeometryError: when ``plane`` is horizontal.
    """
    return _EchoGeometry(plane, origin_m, rays, radius_m).predicted_range_m(z_axis_m)


class _EchoGeometry:
    """What :func:`predicted_range_m` needs that does not depend on the candidate depths,
    computed once: :func:`axis_depth_roots` evaluates it on the same plane and rays three
    times per range (the scan and two refinement rounds of a root)."""

    def __init__(self, plane: Plane, origin_m: Vec3, rays: Rays, radius_m: float) -> None:
        n = plane.normal
        nh2 = float(n[0] ** 2 + n[1] ** 2)
        if nh2 < 1e-12:
            raise DegenerateGeometryError("camera plane is horizontal: it has no horizontal line")
        self.offset_m, self.n_z, self.nh2 = plane.offset_m, float(n[2]), nh2
        self.n_h = np.array([n[0], n[1], 0.0])  # the normal's horizontal part
        self.origin_m, self.radius_m = origin_m, radius_m
        a = np.array([n[1], -n[0], 0.0]) / math.sqrt(nh2)  # n x z-hat: every line's direction
        # The sounder's position across the lines (its component along them dropped).
        self.origin_perp = origin_m - float(origin_m @ a) * a
        # The floor below is met first by the steepest ray going down (None: no ray goes down).
        dz_max = float(rays[:, 2].max())
        self.dz_max = dz_max if dz_max > 1e-9 else None
        # The rays' components across the lines, and the quadratic's coefficients of them:
        # |w + t d|^2 = r^2 across the lines is A t^2 + B t + C = 0 with A = |d|^2, B = 2 w.d.
        d_perp = rays - (rays @ a)[:, None] * a[None, :]  # (k, 3)
        self.d_perp_2T = 2.0 * d_perp.T  # (3, k)
        A = np.einsum("kj,kj->k", d_perp, d_perp)[None, :]  # (1, k)
        self.four_A = 4.0 * A
        self.A_ok = A > 1e-12  # the rays not parallel to the lines
        self.two_A = np.where(self.A_ok, 2.0 * A, 1.0)  # no division by zero where not ok

    def predicted_range_m(self, z_axis_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """See :func:`predicted_range_m`."""
        radius_m = self.radius_m
        z = np.asarray(z_axis_m, dtype=np.float64)
        # The point of each line nearest the z axis is (s n_x, s n_y, z), with
        # n_x x + n_y y = d - n_z z; it has no component along the lines, so the sounder's
        # offset from the line, across it, is origin_perp minus that point.
        s = (self.offset_m - self.n_z * z) / self.nh2
        w_perp = self.origin_perp - s[:, None] * self.n_h  # (m, 3)
        w_perp[:, 2] -= z
        # Floor: z_floor = z + r, at range (z + r - z_origin) / d_z along a ray going down: the
        # nearest is along the steepest ray (the same number as the minimum over the rays, as
        # a correctly rounded division is monotonic in its divisor).
        drop = z + radius_m - self.origin_m[2]
        if self.dz_max is None:
            t_floor = np.full(len(z), np.inf)
        else:
            t_floor = np.where(drop > 0.0, drop / self.dz_max, np.inf)
        # Cylinder of radius r about each candidate line (locally infinite).
        B = w_perp @ self.d_perp_2T  # (m, k)
        C = (np.einsum("mj,mj->m", w_perp, w_perp) - radius_m**2)[:, None]  # (m, 1)
        disc = B * B - self.four_A * C
        ok = (disc >= 0.0) & self.A_ok
        t_near = (-B - np.sqrt(np.where(ok, disc, 0.0))) / self.two_A
        t_cyl = np.where(ok & (t_near > 0.0), t_near, np.inf)
        out: NDArray[np.float64] = np.minimum(t_floor, t_cyl.min(axis=1))
        return out


def solve_axis_depth(
    range_m: float,
    plane: Plane,
    origin_m: Vec3,
    rays: Rays,
    radius_m: float,
    *,
    prior_z_m: float | None = None,
    n_grid: int = 32,
) -> float:
    """The axis depth (level z, m) whose predicted first return equals ``range_m``.

    Scans depths from just below the transducer to well past the range, refines every sign
    change of (predicted - measured) by bisection, and returns the root nearest ``prior_z_m``
    (the tracker's prediction) or, without a prior, the deepest root.

    :raises DegenerateGeometryError: when no depth explains the range.
    """
    roots = axis_depth_roots(range_m, plane, origin_m, rays, radius_m, n_grid=n_grid)
    return pick_axis_depth(roots, range_m, prior_z_m)


def axis_depth_roots(
    range_m: float,
    plane: Plane,
    origin_m: Vec3,
    rays: Rays,
    radius_m: float,
    *,
    n_grid: int = 32,
) -> list[float]:
    """Every axis depth (level z, m) found whose predicted first return equals ``range_m``
    (:func:`solve_axis_depth` before it picks one; empty when none does).

    :raises DegenerateGeometryError: when ``plane`` is horizontal.
    """
    z0 = float(origin_m[2]) + 0.02
    z1 = float(origin_m[2]) + range_m + 2.0 * radius_m + 0.5
    grid = _linspace(z0, z1, n_grid)
    echo = _EchoGeometry(plane, origin_m, rays, radius_m)
    f = echo.predicted_range_m(grid) - range_m
    return [
        _refine_root(float(grid[i]), float(grid[i + 1]), float(f[i]), range_m, echo)
        for i in _sign_changes(f)
    ]


def pick_axis_depth(roots: list[float], range_m: float, prior_z_m: float | None) -> float:
    """The root of :func:`axis_depth_roots` nearest ``prior_z_m``, or the deepest without one.

    :raises DegenerateGeometryError: when there is no root.
    """
    if not roots:
        raise DegenerateGeometryError(f"no pipe depth explains an echo range of {range_m:.3f} m")
    if prior_z_m is not None:
        return min(roots, key=lambda z: abs(z - prior_z_m))
    return max(roots)


#: Root refinement: rounds of evenly spaced samples across the bracketing interval. Each round
#: shrinks it by _REFINE_POINTS - 1 with one vectorised evaluation, where bisection would need
#: one (equally costly: the cost is per call, not per depth) evaluation per halving; two
#: rounds take the scan's grid step (~8 cm with the default 32 depths) to ~0.3 mm, and the
#: linear interpolation in the last interval is exact where the first return comes from one
#: surface (floor, pipe top: linear in depth) and within ~0.3 mm across a change of the
#: returning ray (a kink), far below the sounder's centimetres of noise. (Each round costs
#: as much as the scan; this runs on every frame with an echo.)
_REFINE_POINTS = 17
_REFINE_ROUNDS = 2


def _linspace(start: float, stop: float, num: int) -> NDArray[np.float64]:
    """``np.linspace(start, stop, num)`` (num >= 2), the same numbers by the same arithmetic
    (``arange * step + start``, the last set to ``stop``) without its generic-input overhead,
    which costs more than the rest of a refinement round's bookkeeping."""
    out = np.arange(num, dtype=np.float64) * ((stop - start) / (num - 1))
    out += start
    out[-1] = stop
    return out


def _sign_changes(f: NDArray[np.float64]) -> NDArray[np.intp]:
    """Indices i where f changes sign between i and i + 1, both finite (inf: no return)."""
    finite = np.isfinite(f)
    s = np.sign(f)
    change = finite[:-1] & finite[1:] & (s[:-1] != s[1:])
    return np.flatnonzero(change)


def _refine_root(
    lo: float,
    hi: float,
    f_lo: float,
    range_m: float,
    echo: _EchoGeometry,
) -> float:
    """A root of predicted - measured range inside [lo, hi], where f(lo) = ``f_lo`` and the
    sign changes: the first sign change of each round's samples brackets the next round."""
    f_hi = -f_lo
    for _ in range(_REFINE_ROUNDS):
        zs = _linspace(lo, hi, _REFINE_POINTS)
        fs = echo.predicted_range_m(zs) - range_m
        fs[0] = f_lo  # the end points are known; recomputing them could flip a zero's sign
        s = np.sign(fs)
        change = np.flatnonzero(s[:-1] != s[1:])
        if len(change) == 0:  # the sign change was at an end (f == 0 there)
            break
        i = int(change[0])
        lo, hi, f_lo, f_hi = float(zs[i]), float(zs[i + 1]), float(fs[i]), float(fs[i + 1])
    if np.isfinite(f_lo) and np.isfinite(f_hi) and f_hi != f_lo:
        return lo + (hi - lo) * f_lo / (f_lo - f_hi)
    return 0.5 * (lo + hi)
