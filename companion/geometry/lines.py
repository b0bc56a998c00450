"""Planes, lines and their intersections: the geometry of pipe localization.

A plane is ``{p : n · p = offset_m}`` with a unit normal ``n``. A pipe is its axis line: a point
and a unit direction with non-negative x (DESIGN.md). Every localization method in
:mod:`companion.localization` reduces to intersecting planes expressed in the ``level`` frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.geometry.frames import Mat3, Vec3


class DegenerateGeometryError(ValueError):
    """Raised when planes are too close to parallel to define a line."""


@dataclass(frozen=True, slots=True)
class Plane:
    """The plane ``normal · p = offset_m`` (``normal`` is a unit vector)."""

    normal: Vec3
    offset_m: float

    @staticmethod
    def through(point_m: Vec3, normal: Vec3) -> Plane:
        """The plane through ``point_m`` with normal ``normal`` (normalised here)."""
        n = np.asarray(normal, dtype=np.float64)
        n = n / math.sqrt(float(n @ n))
        return Plane(n, float(n @ np.asarray(point_m, dtype=np.float64)))

    def rotated(self, R: Mat3) -> Plane:
        """The same plane after rotating space by ``R`` about the origin."""
        return Plane(R @ self.normal, self.offset_m)

    def signed_distance_m(self, point_m: Vec3) -> float:
        return float(self.normal @ point_m - self.offset_m)


@dataclass(frozen=True, slots=True)
class PipeSummary:
    """A pipe axis summarised where it crosses the plane x = x_m (seed 000's Table 1)."""

    y_m: float
    z_m: float
    theta_deg: float
    phi_deg: float


@dataclass(frozen=True, slots=True)
class PipeLine:
    """A pipe axis: ``point_m + s * direction``; direction is unit with x >= 0."""

    point_m: Vec3
    direction: Vec3

    @staticmethod
    def make(point_m: Vec3, direction: Vec3) -> PipeLine:
        """Normalise the direction, flip it to x >= 0, and move the point to x = 0 if possible."""
        a = np.asarray(direction, dtype=np.float64)
        a = a / math.sqrt(float(a @ a))
        if a[0] < 0.0:
            a = -a
        p = np.asarray(point_m, dtype=np.float64)
        if a[0] > 1e-9:
            p = p - (p[0] / a[0]) * a
        return PipeLine(p, a)

    @staticmethod
    def from_params(y0_m: float, z0_m: float, theta_rad: float, phi_rad: float) -> PipeLine:
        """From the crossing of x = 0 and the angles of :meth:`summary_at`."""
        a = np.array(
            [
                math.cos(phi_rad) * math.cos(theta_rad),
                math.cos(phi_rad) * math.sin(theta_rad),
                math.sin(phi_rad),
            ]
        )
        return PipeLine(np.array([0.0, y0_m, z0_m]), a)

    def params(self) -> tuple[float, float, float, float]:
        """(y0_m, z0_m, theta_rad, phi_rad) with (y0, z0) where the axis crosses x = 0."""
        a = self.direction
        if a[0] < 1e-6:
            raise DegenerateGeometryError(
                "pipe axis is perpendicular to x; it does not cross x = 0"
            )
        p = self.point_m - (self.point_m[0] / a[0]) * a
        theta = math.atan2(a[1], a[0])
        phi = math.atan2(a[2], math.hypot(a[0], a[1]))
        return float(p[1]), float(p[2]), theta, phi

    def point_at_x(self, x_m: float) -> Vec3:
        """The point of the axis in the plane x = x_m."""
        a = self.direction
        if a[0] < 1e-6:
            raise DegenerateGeometryError("pipe axis is perpendicular to x")
        out: Vec3 = self.point_m + ((x_m - self.point_m[0]) / a[0]) * a
        return out

    def summary_at(self, x_m: float = 1.0) -> PipeSummary:
        """y, z where the axis crosses x = x_m; theta = atan2(a_y, a_x), phi from the horizontal."""
        p = self.point_at_x(x_m)
        a = self.direction
        return PipeSummary(
            y_m=float(p[1]),
            z_m=float(p[2]),
            theta_deg=math.degrees(math.atan2(a[1], a[0])),
            phi_deg=math.degrees(math.atan2(a[2], math.hypot(a[0], a[1]))),
        )

    def transformed(self, R: Mat3, t_m: Vec3) -> PipeLine:
        """The line in frame A given ``p_A = R @ p_B + t_m`` (self is in frame B)."""
        return PipeLine.make(R @ self.point_m + t_m, R @ self.direction)


@dataclass(frozen=True, slots=True)
class LineFit:
    """A least-squares line from planes.

    :param min_angle_deg: the smallest angle between the planes' normals projected
        orthogonally to the line; small values mean weak (near-parallel) geometry.
    :param rms_residual_m: RMS distance of the planes from the fitted point.
    """

    line: PipeLine
    min_angle_deg: float
    rms_residual_m: float


def intersect_planes(
    planes: Sequence[Plane],
    weights: Sequence[float] | None = None,
    *,
    min_angle_deg: float = 2.0,
) -> LineFit:
    """Least-squares line common to two or more planes.

    The direction is the unit vector most orthogonal to all (weighted) normals, i.e. the right
    singular vector of the stacked normals with the smallest singular value. The point is the
    least-squares solution of ``n_i · p = d_i`` closest to the origin along the line.

    :raises DegenerateGeometryError: with fewer than two planes, or when the planes are within
        ``min_angle_deg`` of parallel (the second singular value is ``sin`` of that angle
        for two unit normals).
    """
    if len(planes) < 2:
        raise DegenerateGeometryError("need at least two planes")
    if len(planes) == 2 and weights is None:
        return _intersect_two_planes(planes[0], planes[1], min_angle_deg)
    w = np.ones(len(planes)) if weights is None else np.asarray(weights, dtype=np.float64)
    sw = np.sqrt(w / w.max())
    N = np.array([p.normal for p in planes]) * sw[:, None]
    d = np.array([p.offset_m for p in planes]) * sw
    _, s, vt = np.linalg.svd(N)
    direction = vt[-1]
    # For two unit normals at angle g, the singular values are sqrt(2)cos(g/2), sqrt(2)sin(g/2).
    angle_deg = math.degrees(2.0 * math.asin(min(1.0, float(s[1]) / math.sqrt(2.0))))
    if len(planes) > 2:
        angle_deg = math.degrees(math.asin(min(1.0, float(s[1]))))
    if angle_deg < min_angle_deg:
        raise DegenerateGeometryError(
            f"planes are {angle_deg:.2f} deg from parallel (limit {min_angle_deg:.2f} deg)"
        )
    # Solve [N; direction] p = [d; 0] in least squares: the point on the line nearest the origin.
    A = np.vstack([N, direction[None, :]])
    b = np.concatenate([d, [0.0]])
    point, *_ = np.linalg.lstsq(A, b, rcond=None)
    resid = N @ point - d
    rms = float(np.sqrt(np.mean(resid**2)))
    return LineFit(PipeLine.make(point, direction), angle_deg, rms)


def _intersect_two_planes(pa: Plane, pb: Plane, min_angle_deg: float) -> LineFit:
    """:func:`intersect_planes` of two planes in closed form (the stereo and mono-echo case,
    on every frame: an SVD and a least squares cost twenty times more than this).

    With ``u = n_a x n_b``, the line's direction is ``u / |u|``, the planes' angle is
    ``atan2(|u|, |n_a . n_b|)`` (what the SVD's second singular value gives for two unit
    normals), and the point of the line nearest the origin is
    ``(d_a (n_b x u) + d_b (u x n_a)) / |u|^2``: it satisfies both plane equations and
    ``u . p = 0`` exactly, the one solution of the (then square) least squares.
    """
    ax, ay, az = pa.normal.tolist()
    bx, by, bz = pb.normal.tolist()
    da, db = pa.offset_m, pb.offset_m
    ux, uy, uz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    uu = ux * ux + uy * uy + uz * uz
    angle_deg = math.degrees(math.atan2(math.sqrt(uu), abs(ax * bx + ay * by + az * bz)))
    if angle_deg < min_angle_deg:
        raise DegenerateGeometryError(
            f"planes are {angle_deg:.2f} deg from parallel (limit {min_angle_deg:.2f} deg)"
        )
    # n_b x u and u x n_a.
    bu = (by * uz - bz * uy, bz * ux - bx * uz, bx * uy - by * ux)
    ua = (uy * az - uz * ay, uz * ax - ux * az, ux * ay - uy * ax)
    point = [(da * bu[i] + db * ua[i]) / uu for i in range(3)]
    resid_a = ax * point[0] + ay * point[1] + az * point[2] - da
    resid_b = bx * point[0] + by * point[1] + bz * point[2] - db
    rms = math.sqrt(0.5 * (resid_a * resid_a + resid_b * resid_b))
    norm_u = math.sqrt(uu)
    direction = np.array([ux / norm_u, uy / norm_u, uz / norm_u])
    return LineFit(PipeLine.make(np.array(point), direction), angle_deg, rms)


def plane_through_rays(rays: NDArray[np.float64], origin_m: Vec3) -> Plane:
    """The plane through ``origin_m`` that best contains the given unit rays (n >= 2, shape (n, 3)).

    :raises DegenerateGeometryError: when the rays span no plane (all parallel).
    """
    if len(rays) < 2:
        raise DegenerateGeometryError("need at least two rays for a plane")
    _, s, vt = np.linalg.svd(rays, full_matrices=False)
    if s[1] < 1e-9:
        raise DegenerateGeometryError("rays are parallel")
    return Plane.through(origin_m, vt[-1])


def bisector_plane(edge_a: Plane, edge_b: Plane, inside_point_m: Vec3) -> Plane:
    """The bisector of two edge planes of a cylinder seen from one camera centre.

    Both planes pass through the camera centre. ``inside_point_m`` is any point seen between the
    two edges (for example on the ray through the image midpoint of the detected pipe). The
    normals are oriented so that the inside is on the positive side of both; the plane of points
    at equal angle from both is then ``(n_a - n_b) · p = d_a - d_b``. For a circular cylinder it
    contains the axis exactly.
    """
    na, da = edge_a.normal, edge_a.offset_m
    nb, db = edge_b.normal, edge_b.offset_m
    if na @ inside_point_m - da < 0.0:
        na, da = -na, -da
    if nb @ inside_point_m - db < 0.0:
        nb, db = -nb, -db
    n = na - nb
    norm = math.sqrt(float(n @ n))
    if norm < 1e-9:
        raise DegenerateGeometryError("edge planes coincide")
    return Plane(n / norm, (da - db) / norm)
