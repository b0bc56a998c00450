"""Weighted least squares over plane and depth constraints on the pipe axis, with covariance.

Every localization method is a set of constraints on the axis (level frame), each with a
standard deviation from the sensor model:

- **plane** (a camera's bisector plane): the axis lies in it. Measured as the signed
  distance of two axis points from the plane, at the two ends of the stretch the camera
  saw.
- **tangent** (one of a camera's edge planes, oriented so the pipe is on its positive
  side): the axis runs one radius inside it, at both ends of the stretch.
- **depth** (the echo sounder): the axis depth at the sounder's footprint equals the depth
  that explains the measured range (:func:`companion.localization.echo_model.solve_axis_depth`).
- **level** (the mono-echo assumption that the pipe lies on a horizontal floor): the axis
  elevation angle is zero, with a model uncertainty.
- **radius prior**: the configured pipe radius, with a relative uncertainty, when the
  radius is a free parameter (the fused method; two cameras then measure it).

A plane from an image line is uncertain by its angle, ``pixel_sigma / f`` radians, where
``pixel_sigma`` is the standard deviation of the line's position at each end of the
detected stretch: at a point a distance ``d`` from the camera centre that moves the plane
by ``d`` times that angle, so each plane residual's standard deviation is
``hypot(sigma_rad * d, floor)``. A bisector plane is the mean of two edge planes, so its
angle is uncertain by ``sigma_rad / sqrt(2)``.

The unknowns are the axis parameters ``(y0, z0, theta, phi)`` of
:meth:`companion.geometry.lines.PipeLine.from_params` and, optionally, the radius and the
axis' curvatures (a parabola in level x whose tangent at ``x_ref`` is that line: a bend seen
over a few metres, with a zero-mean prior on each curvature). The
solution is Gauss-Newton on the whitened residuals with an analytic Jacobian; the
covariance is ``(J^T J)^-1`` at the solution (first-order propagation of the sensor
noise), so it is the same formula for every method, and the chi-square of the whitened
residuals tests their consistency.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.geometry.frames import Vec3
from companion.geometry.lines import DegenerateGeometryError, PipeLine, Plane

__all__ = [
    "AxisConstraint",
    "AxisFit",
    "depth_constraint",
    "fit_axis",
    "level_constraint",
    "plane_constraints",
    "PLANE_FLOOR_M",
]

#: Default plane residual floor, m: model error of a real detection (a pipe that is not
#: quite straight, edge bias) that does not shrink with distance; added in quadrature.
PLANE_FLOOR_M = 0.001
#: The axis must not run closer to x-perpendicular than this (the parameters need a_x > 0).
_MAX_THETA_RAD = math.radians(80.0)


@dataclass(frozen=True, slots=True)
class AxisConstraint:
    """One scalar measurement of the axis.

    ``kind`` is ``"plane"``, ``"tangent"``, ``"depth"`` or ``"level"``. For planes,
    ``normal``/``offset_m`` define it and ``x_m`` is where along level x the axis point is
    taken; for depth, ``x_m`` and ``value`` (the axis z) apply; for level, ``value`` is the
    elevation angle (0). ``sigma`` is in metres (radians for level).

    ``chord_half_m``: for a plane fitted to a stretch of a bent pipe's edge, half that
    stretch's length along level x (m). The fitted plane follows the chord of the bend over
    the stretch, not its tangent, so a curved fit compares it with the axis' chord: the
    least-squares line of the parabola over the stretch, which at the stretch's ends lies
    ``kappa * h^2 / 3`` inside the parabola (for samples uniform in x). Zero for a point
    measurement (and it has no effect on a straight fit).
    """

    kind: str
    x_m: float
    sigma: float
    normal: Vec3 | None = None
    offset_m: float = 0.0
    value: float = 0.0
    chord_half_m: float = 0.0


@dataclass(frozen=True, slots=True)
class AxisFit:
    """The least-squares axis.

    :param covariance: 4x4 covariance of ``(y0_m, z0_m, theta_rad, phi_rad)`` (radius
        uncertainty marginalised in, when it was free).
    :param chi2: sum of squared whitened residuals; ``dof`` = residuals - unknowns.
    :param curvature_per_m: ``(d2y/dx2, d2z/dx2)`` of a curved fit (1/m), zero for a line.
    :param curvature_covariance: their 2x2 covariance (1/m^2), None for a line.
    """

    line: PipeLine
    radius_m: float
    covariance: NDArray[np.float64]
    chi2: float
    dof: int
    curvature_per_m: tuple[float, float] = (0.0, 0.0)
    curvature_covariance: NDArray[np.float64] | None = None


def _stretch_x(line: PipeLine, centre_m: Vec3, rays: NDArray[np.float64]) -> tuple[float, float]:
    """Level x of the axis points nearest each ray (the ends of the stretch a camera saw)."""
    # Scalar arithmetic on 3-vectors: numpy's per-call overhead dominates at this size.
    ax, ay, az = line.direction.tolist()
    px, py, pz = line.point_m.tolist()
    cx, cy, cz = centre_m.tolist()
    wx, wy, wz = cx - px, cy - py, cz - pz
    a_w = ax * wx + ay * wy + az * wz
    xs = []
    for vx, vy, vz in rays.tolist():
        # Closest points of the ray C + t v and the line P + s a.
        b = ax * vx + ay * vy + az * vz
        den = 1.0 - b * b
        if den < 1e-9:
            continue
        s = (a_w - b * (vx * wx + vy * wy + vz * wz)) / den
        xs.append(px + s * ax)
    if not xs:
        xs = [1.0]
    lo, hi = min(xs), max(xs)
    if hi - lo < 0.4:  # a short view still constrains the direction over half a metre
        mid = 0.5 * (lo + hi)
        lo, hi = mid - 0.2, mid + 0.2
    return lo, hi


def plane_constraints(
    plane: Plane | Sequence[Plane],
    centre_m: Vec3,
    line: PipeLine,
    end_rays: NDArray[np.float64],
    sigma_rad: float,
    *,
    kind: str = "plane",
    floor_m: float = PLANE_FLOOR_M,
) -> list[AxisConstraint]:
    """Two constraints from one plane through ``centre_m``, at the ends of the seen stretch
    (from each of several planes through it, in their order: they share the two points).

    :param line: a first estimate of the axis, to place the two points.
    :param end_rays: unit rays (level) from the camera centre through the two ends of the
        detected centre line.
    :param sigma_rad: the plane's angular standard deviation.
    :param floor_m: a distance-independent standard deviation added in quadrature, m.
    """
    points = []
    for x in _stretch_x(line, centre_m, end_rays):
        try:
            p = line.point_at_x(x)
        except DegenerateGeometryError:
            p = line.point_m
        dist = math.dist(p.tolist(), centre_m.tolist())
        points.append((x, math.hypot(sigma_rad * dist, floor_m)))
    planes = [plane] if isinstance(plane, Plane) else plane
    return [
        AxisConstraint(kind, x, sigma, normal=pl.normal, offset_m=pl.offset_m)
        for pl in planes
        for x, sigma in points
    ]


def depth_constraint(x_m: float, z_m: float, sigma_m: float) -> AxisConstraint:
    """The axis depth ``z_m`` (level) at ``x_m``, from the echo sounder."""
    return AxisConstraint("depth", x_m, sigma_m, value=z_m)


def level_constraint(sigma_rad: float) -> AxisConstraint:
    """The pipe lies horizontally (elevation 0), with ``sigma_rad`` of model uncertainty."""
    return AxisConstraint("level", 0.0, sigma_rad)


_KINDS = frozenset({"plane", "tangent", "depth", "level"})


@dataclass(frozen=True, slots=True)
class _Stacked:
    """The constraints as whitened coefficient arrays (one row each), so that residuals and
    Jacobian are a few vector operations instead of a Python loop per constraint per
    Gauss-Newton iteration.

    Every kind is one linear form in the axis point ``(x, py, pz)`` at the row's ``x_m``, the
    elevation ``phi`` and the radius, divided by the row's sigma::

        r = wy * py + wz * pz + wl * phi - wt * radius + wc

    plane: ``(ny, nz, 0, 0, nx x - offset)``; tangent: the same with ``wt = 1`` (the axis
    runs one radius inside); depth: ``(0, 1, 0, 0, -z)``; level: ``(0, 0, 1, 0, -value)``
    (all times ``1 / sigma``).
    """

    x_m: NDArray[np.float64]
    chord_shift: NDArray[np.float64]  # h^2 / 3 of each row's stretch, m^2
    wy: NDArray[np.float64]
    wz: NDArray[np.float64]
    wl: NDArray[np.float64]
    wt: NDArray[np.float64]
    wc: NDArray[np.float64]

    @staticmethod
    def of(constraints: Sequence[AxisConstraint]) -> _Stacked:
        unknown = {c.kind for c in constraints} - _KINDS
        if unknown:
            raise ValueError(f"unknown constraint kind(s): {', '.join(sorted(unknown))}")
        # Row by row in Python floats, then one array: for the few tens of rows of a fit this
        # costs a fraction of building each column with numpy.
        rows = np.array([_Stacked._row(c) for c in constraints], dtype=np.float64).reshape(-1, 7)
        x, chord_shift, wy, wz, wl, wt, wc = rows.T
        return _Stacked(x_m=x, chord_shift=chord_shift, wy=wy, wz=wz, wl=wl, wt=wt, wc=wc)

    @staticmethod
    def _row(c: AxisConstraint) -> tuple[float, float, float, float, float, float, float]:
        """One constraint's ``(x_m, chord_shift, wy, wz, wl, wt, wc)`` (see the class)."""
        inv_sigma = 1.0 / c.sigma
        chord_shift = c.chord_half_m * c.chord_half_m / 3.0
        if c.kind in ("plane", "tangent"):
            nx, ny, nz = (0.0, 0.0, 0.0) if c.normal is None else c.normal.tolist()
            wt = inv_sigma if c.kind == "tangent" else 0.0
            wc = (nx * c.x_m - c.offset_m) * inv_sigma
            return c.x_m, chord_shift, ny * inv_sigma, nz * inv_sigma, 0.0, wt, wc
        wc = -c.value * inv_sigma
        if c.kind == "depth":
            return c.x_m, chord_shift, 0.0, inv_sigma, 0.0, 0.0, wc
        return c.x_m, chord_shift, 0.0, 0.0, inv_sigma, 0.0, wc  # level


class _Model:
    """The residuals and Jacobian of one fit: :class:`_Stacked` rows plus the priors, with
    everything that does not depend on the parameters computed once per
    :func:`fit_axis` call rather than once per Gauss-Newton step.

    The residuals are linear in every parameter but ``theta`` (whose column is zero in
    :attr:`jac_fixed`, the Jacobian's constant part): ``r = jac_fixed @ params + r_const``
    plus each row's ``x tan(theta)`` and ``x tan(phi) / cos(theta)`` terms of the axis point;
    only the ``theta`` and ``phi`` columns of the Jacobian change from step to step.
    """

    def __init__(
        self,
        stacked: _Stacked,
        radius_prior: tuple[float, float] | None,
        fixed_radius_m: float,
        layout: _Layout,
        n_params: int,
    ) -> None:
        c = stacked
        n_meas = self.n_meas = len(c.x_m)
        n_radius = 1 if radius_prior is not None else 0
        n_prior = n_radius + (2 if layout.curvature is not None else 0)
        # Each row's y and z weights times its x: every step's theta and phi terms are
        # combinations of these two columns (see residuals).
        self.x_w = np.column_stack([c.x_m * c.wy, c.x_m * c.wz])
        jac = np.zeros((n_meas + n_prior, n_params))
        r_const = np.zeros(n_meas + n_prior)
        jac[:n_meas, 0] = c.wy
        jac[:n_meas, 1] = c.wz
        # The level constraint's phi (plus each step's phi-dependent part of the axis point).
        jac[:n_meas, 3] = c.wl
        r_const[:n_meas] = c.wc
        row = n_meas
        if layout.radius is not None:
            jac[:n_meas, layout.radius] = -c.wt
        else:  # tangent planes at the fixed radius
            r_const[:n_meas] -= c.wt * fixed_radius_m
        if radius_prior is not None:
            assert layout.radius is not None
            r0, sigma_r = radius_prior
            jac[row, layout.radius] = 1.0 / sigma_r
            r_const[row] = -r0 / sigma_r
            row += 1
        if layout.curvature is not None:
            # The bent axis: the tangent line at x_ref plus half the curvatures (second
            # derivatives of y and z by level x) times the squared distance from x_ref, so
            # that (y0, z0, theta, phi) stay the tangent line there; a stretch's plane sees
            # its chord (AxisConstraint.chord_half_m).
            k = layout.curvature
            bend = 0.5 * (c.x_m - layout.tangent_x_m) ** 2 - c.chord_shift
            jac[:n_meas, k] = c.wy * bend
            jac[:n_meas, k + 1] = c.wz * bend
            # Zero-mean prior on each curvature: a straight axis unless the views say otherwise.
            inv_k = 1.0 / layout.curvature_sigma_per_m
            jac[row, k] = inv_k
            jac[row + 1, k + 1] = inv_k
        self.jac_fixed = jac
        self.r_const = r_const

    def residuals(
        self, params: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Whitened residuals and their Jacobian by ``params`` ((y0, z0, theta, phi), then
        the radius and the two curvatures when they are free, as the layout places them)."""
        theta, phi = float(params[2]), float(params[3])
        n_meas = self.n_meas
        ct, tt = math.cos(theta), math.tan(theta)
        cp, tp = math.cos(phi), math.tan(phi)
        # The axis point at level x is (x, y0 + x tan(theta), z0 + x tan(phi) / cos(theta))
        # (plus the bend): its linear part is in jac_fixed; its theta and phi terms, with
        # d(py)/d(theta) = x / cos^2 theta and d(pz)/d(theta, phi) =
        # (x tan(phi) tan(theta) / cos(theta), x / (cos^2 phi cos theta)), are the x-weighted
        # y and z weights times these coefficients: the residual term, then the two columns.
        coefficients = np.array(
            [[tt, 1.0 / (ct * ct), 0.0], [tp / ct, tp * tt / ct, 1.0 / (cp * cp * ct)]]
        )
        terms = self.x_w @ coefficients
        r = self.jac_fixed @ params + self.r_const
        r[:n_meas] += terms[:, 0]
        jac = self.jac_fixed.copy()
        jac[:n_meas, 2] = terms[:, 1]
        jac[:n_meas, 3] += terms[:, 2]
        return r, jac


@dataclass(frozen=True, slots=True)
class _Layout:
    """Where the optional unknowns sit in the parameter vector (None: not an unknown)."""

    radius: int | None
    curvature: int | None
    curvature_sigma_per_m: float
    tangent_x_m: float


def fit_axis(
    constraints: Sequence[AxisConstraint],
    initial: PipeLine,
    *,
    radius_m: float,
    radius_sigma_m: float | None = None,
    iterations: int = 10,
    huber_k: float | None = None,
    curvature_sigma_per_m: float | None = None,
    tangent_x_m: float = 1.0,
    initial_curvature_per_m: tuple[float, float] = (0.0, 0.0),
) -> AxisFit:
    """Gauss-Newton least squares of the axis over ``constraints``, from ``initial``.

    :param radius_m: the pipe radius; fixed unless ``radius_sigma_m`` is given, in which
        case it is a free unknown with that prior standard deviation.
    :param huber_k: with a value, iteratively reweighted least squares with Huber's loss:
        a constraint whose whitened residual exceeds ``k`` is down-weighted by ``k / |r|``,
        so one bad measurement (an echo off a rock) bends the axis less. The covariance
        then uses the final weights.
    :param curvature_sigma_per_m: with a value, the axis is a parabola in level x, not a
        line: two more unknowns, the curvatures ``d2y/dx2`` and ``d2z/dx2`` (1/m), each
        with a zero-mean prior of this standard deviation, and the fitted line is the
        parabola's tangent at ``tangent_x_m`` (a sag bend or a lay curve seen over a few
        metres then does not bias the angle there toward the mean direction of the seen
        stretch). The covariance is the tangent line's, with the curvatures marginalised in.
    :param tangent_x_m: where (level x, m) the curved axis' tangent is reported.
    :param initial_curvature_per_m: the curvatures to start from (with ``initial`` as the
        tangent line at ``tangent_x_m``), 1/m.
    :raises DegenerateGeometryError: when the constraints do not determine the axis (a
        singular normal matrix) or the solution turns perpendicular to level x.
    """
    free_radius = radius_sigma_m is not None
    if curvature_sigma_per_m is not None and not curvature_sigma_per_m > 0.0:
        raise ValueError(f"curvature_sigma_per_m must be > 0, got {curvature_sigma_per_m!r}")
    curved = curvature_sigma_per_m is not None
    layout = _Layout(
        radius=4 if free_radius else None,
        curvature=(5 if free_radius else 4) if curved else None,
        curvature_sigma_per_m=1.0 if curvature_sigma_per_m is None else curvature_sigma_per_m,
        tangent_x_m=tangent_x_m,
    )
    start = initial.params()
    params = np.array(
        [
            *start,
            *([radius_m] if free_radius else []),
            *(initial_curvature_per_m if curved else []),
        ],
        dtype=np.float64,
    )
    prior = (radius_m, float(radius_sigma_m)) if radius_sigma_m is not None else None
    model = _Model(_Stacked.of(constraints), prior, radius_m, layout, len(params))
    # Each row's Huber weight on its squared residual (all one without huber_k).
    row_weights = np.ones(len(model.jac_fixed))
    for _ in range(iterations):
        r, jac = model.residuals(params)
        if huber_k is not None:
            row_weights = np.minimum(1.0, huber_k / np.maximum(np.abs(r), 1e-12))
            jac_t = jac.T * row_weights
        else:
            jac_t = jac.T
        # The weighted normal equations (4 to 7 unknowns): a fraction of lstsq's SVD cost per
        # step. A poorly conditioned system is caught by the singular values after the loop.
        try:
            step = np.linalg.solve(jac_t @ jac, jac_t @ -r)
        except np.linalg.LinAlgError as err:
            raise DegenerateGeometryError(f"axis least squares failed: {err}") from err
        params = params + step
        step_list = step.tolist()
        # A sum is finite only when every term is (inf and nan propagate): one check.
        if not math.isfinite(sum(step_list)):
            raise DegenerateGeometryError("axis least squares diverged")
        if abs(float(params[2])) > _MAX_THETA_RAD or abs(float(params[3])) > _MAX_THETA_RAD:
            raise DegenerateGeometryError("fitted axis turned perpendicular to level x")
        if max(map(abs, step_list[:4])) < 1e-9:
            break
    weights = np.sqrt(row_weights)
    r, jac = model.residuals(params)
    r, jac = r * weights, jac * weights[:, None]
    normal = jac.T @ jac
    # Conditioning, not just invertibility: a near-singular normal matrix is a degenerate view.
    sv = np.linalg.svd(jac, compute_uv=False)
    if sv[-1] < 1e-9 * max(float(sv[0]), 1e-300):
        raise DegenerateGeometryError("the constraints do not determine the axis")
    cov_full = np.asarray(np.linalg.inv(normal), dtype=np.float64)
    line = PipeLine.from_params(*(float(v) for v in params[:4]))
    k = layout.curvature
    return AxisFit(
        line=line,
        radius_m=float(params[4]) if free_radius else radius_m,
        covariance=cov_full[:4, :4],
        chi2=float(r @ r),
        dof=len(r) - len(params),
        curvature_per_m=(0.0, 0.0) if k is None else (float(params[k]), float(params[k + 1])),
        curvature_covariance=None if k is None else cov_full[k : k + 2, k : k + 2].copy(),
    )
