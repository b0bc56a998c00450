"""Localize the pipe axis in the ``level`` frame from detections, the echo sounder and attitude.

Every method intersects planes (DESIGN.md, "The geometry in one idea"):

``stereo``
    the left and right bisector planes (each spanned by a camera centre and the pipe axis);
``mono-echo``
    one camera's bisector plane and the seafloor plane lifted by the pipe radius, the seafloor
    coming from the raw echo range along the echo sounder's beam, rotated by roll and pitch;
``mono-diameter``
    one camera's two tangent (edge) planes: they meet in a line through the camera centre
    parallel to the axis, and their half angle ``a`` gives the distance ``r / sin(a)``;
``fused``
    every camera's tangent planes, the echo depth and the radius prior in one least squares
    (:mod:`companion.localization.fusion`). Where the views show a bend (a riser's sag bend,
    a lay curve), the axis is fitted as a parabola in level x from the planes of each edge's
    two halves, and reported as its tangent at x = 1 m (:meth:`Localizer._bent_fit`): a
    straight line through the 1.5-4 m the cameras see leans toward that stretch's mean
    direction.

Planes are built in body and rotated to level with ``R_level_body = Ry(pitch) Rx(roll)``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from companion.geometry.camera import MountedCamera
from companion.geometry.frames import R_level_body, cross3, unit_rows
from companion.geometry.lines import (
    DegenerateGeometryError,
    PipeLine,
    PipeSummary,
    Plane,
    bisector_plane,
    intersect_planes,
    plane_through_rays,
)
from companion.geometry.rig import Rig
from companion.localization.echo_model import axis_depth_roots, cone_rays, pick_axis_depth
from companion.localization.fusion import (
    PLANE_FLOOR_M,
    AxisConstraint,
    AxisFit,
    depth_constraint,
    fit_axis,
    level_constraint,
    plane_constraints,
)
from companion.perception.base import Detection, EdgeLine

log = logging.getLogger(__name__)

Method = Literal["auto", "stereo", "mono-echo", "mono-diameter", "fused"]
#: Every method :meth:`Localizer.localize` accepts.
METHODS: tuple[str, ...] = ("auto", "stereo", "mono-echo", "mono-diameter", "fused")

#: Relative standard deviation of the configured pipe radius in the fused method (as-built
#: data, coating and marine growth).
_RADIUS_REL_SIGMA = 0.05
#: Model uncertainty of mono-echo's "the pipe lies on a horizontal floor", rad.
_LEVEL_SIGMA_RAD = math.radians(1.0)
#: Echo depth standard deviation: a fixed part and a part per metre of range, m. The depth
#: rests on a model (flat floor one radius below the axis, first return in the cone) whose
#: errors are centimetres on real seabeds: measured 2.1 cm std on the straight scenario.
_ECHO_SIGMA_M = (0.02, 0.01)
#: An echo depth further than this many standard deviations from a stereo axis is left out.
_ECHO_GATE = 3.0
#: Huber threshold of the fused least squares, in standard deviations.
_FUSED_HUBER_K = 2.0
#: A fused solution whose chi-square per degree of freedom exceeds this is inconsistent
#: (e.g. the cameras saw different stretches of a bend, or the echo hit something else).
_FUSED_MAX_CHI2_PER_DOF = 25.0

#: Standard deviation of the zero-mean prior on the fused axis' curvatures d2y/dx2 and d2z/dx2,
#: 1/m (None: always a straight axis). A weak prior: a riser's sag bend is ~0.04 /m (2.3 deg of
#: elevation per metre); measured on the riser pass, 0.05 shrinks it to a 0.24 deg mean angle
#: error, 0.1 to 0.07, 0.2 to 0.01.
_CURVATURE_SIGMA_PER_M: float | None = 0.2
#: The bent fit replaces the straight one when its curvatures' significance (squared, in
#: their residual-scaled standard deviations; 2 degrees of freedom) reaches this. Measured:
#: on straight pipes the 95th percentile is ~20, on the riser the 5th is ~25.
_CURVATURE_MIN_Q = 25.0
#: Gauss-Newton steps of each pass of the bent fit (each pass places its constraints along the
#: previous pass' axis, the first along the converged straight fit's, and starts from it).
_BENT_ITERATIONS = (1, 1)
#: The chi-square per degree of freedom that scales the significance never drops below this
#: (exact synthetic views would otherwise divide by zero).
_MIN_CHI2_PER_DOF = 1e-6
#: The bent fit is tried only when two consecutive stretch planes of an edge differ by at
#: least this many plane sigmas (``pixel_sigma / f``). Measured: the largest such turn is
#: under 2.4 sigma in 95 % of the frames on straight pipes, above 3.8 in 95 % on the riser.
_BEND_SCREEN_SIGMAS = 3.0
#: Stretches each edge is cut into for the bent fit.
_EDGE_STRETCHES = 2
#: An edge is cut only when each stretch keeps at least this many samples: a plane through a
#: few samples turns with their noise.
_MIN_STRETCH_SAMPLES = 15
#: Where the bent axis' tangent is reported (level x, m): the Table 1 summary's x.
_TANGENT_X_M = 1.0

#: Where along the stereo axis (level x, m) its tangency to the edge planes is checked.
_CHECK_X_M = (1.0, 3.0)
#: The tangency tolerance never drops below this, m (thin pipes).
_TANGENT_TOL_MIN_M = 0.02


@dataclass(frozen=True, slots=True)
class Localization:
    """One localized pipe axis in the level frame.

    :param covariance: 4x4 covariance of (y0_m, z0_m, theta_rad, phi_rad), the axis' crossing of
        x = 0 and its angles (see :meth:`PipeLine.params`).
    :param min_angle_deg: the weakest angle between the intersected planes.
    """

    method: str
    line: PipeLine
    covariance: NDArray[np.float64]
    min_angle_deg: float
    cameras: tuple[str, ...]

    @property
    def at_x1(self) -> PipeSummary:
        return self.line.summary_at(1.0)

    def covariance_at_x1(self) -> NDArray[np.float64]:
        """Covariance of (y_m, z_m, theta_deg, phi_deg) of :attr:`at_x1` (first order)."""
        y0, z0, theta, phi = self.line.params()

        def summary(p: NDArray[np.float64]) -> NDArray[np.float64]:
            s = PipeLine.from_params(*(float(v) for v in p)).summary_at(1.0)
            return np.array([s.y_m, s.z_m, s.theta_deg, s.phi_deg])

        p0 = np.array([y0, z0, theta, phi])
        jac = np.zeros((4, 4))
        for k in range(4):
            h = 1e-6
            dp = np.zeros(4)
            dp[k] = h
            jac[:, k] = (summary(p0 + dp) - summary(p0 - dp)) / (2.0 * h)
        out: NDArray[np.float64] = jac @ self.covariance @ jac.T
        return out


class Localizer:
    """Turns detections into a pipe axis.

    :param rig: the sensor rig (cameras, echo sounder mount, pipe diameter).
    :param min_plane_angle_deg: planes closer than this to parallel are degenerate.
    :param pixel_sigma_px: the standard deviation of a detected edge line's position at each
        end of the detected stretch, px; it sets every method's covariance.
    :param plane_floor_m: distance-independent plane uncertainty (model error), m.
    :param tangent_tol_frac: a stereo axis whose distances to the four edge planes (which a
        true axis meets all at one radius) spread by more than this fraction of their mean, and
        by at least 2 cm, is rejected as inconsistent.
    """

    def __init__(
        self,
        rig: Rig,
        *,
        min_plane_angle_deg: float = 2.0,
        pixel_sigma_px: float = 0.7,
        tangent_tol_frac: float = 0.25,
        plane_floor_m: float = PLANE_FLOOR_M,
        curvature_sigma_per_m: float | None = _CURVATURE_SIGMA_PER_M,
        curvature_min_q: float = _CURVATURE_MIN_Q,
    ) -> None:
        if curvature_sigma_per_m is not None and not curvature_sigma_per_m > 0.0:
            raise ValueError(f"curvature_sigma_per_m must be > 0, got {curvature_sigma_per_m!r}")
        self.plane_floor_m = plane_floor_m
        self.curvature_sigma_per_m = curvature_sigma_per_m
        self.curvature_min_q = curvature_min_q
        self.rig = rig
        self.tangent_tol_frac = tangent_tol_frac
        self.min_plane_angle_deg = min_plane_angle_deg
        self.pixel_sigma_px = pixel_sigma_px
        self._views: dict[str, _View] = {}
        # The echo range's candidate axis depths per camera (and range), also once per call:
        # fused and its mono-echo start solve the same range against the same bisector.
        self._echo_roots: dict[tuple[str, float], list[float]] = {}
        # The echo sounder's beam cone, sampled once in body: each frame rotates it to level.
        self._cone_body: NDArray[np.float64] | None = (
            cone_rays(rig.echosounder.axis_body, rig.echosounder_beamwidth_deg)
            if rig.echosounder is not None
            else None
        )

    # -- planes --------------------------------------------------------------------------
    def edge_plane_body(self, cam: MountedCamera, edge: EdgeLine) -> Plane:
        """The plane through the camera centre and one detected edge, in body."""
        return plane_through_rays(_edge_rays_body(cam, edge), cam.centre_body)

    def bisector_body(self, cam: MountedCamera, det: Detection) -> tuple[Plane, Plane, Plane]:
        """The bisector plane and both edge planes of one camera's detection, in body."""
        pa = self.edge_plane_body(cam, det.edges[0])
        pb = self.edge_plane_body(cam, det.edges[1])
        mid = np.array([0.5 * (np.array(det.centre.p0_px) + np.array(det.centre.p1_px))])
        inside = cam.centre_body + cam.ray_body(mid)[0]
        return bisector_plane(pa, pb, inside), pa, pb

    # -- methods ---------------------------------------------------------------------------
    def localize(
        self,
        detections: dict[str, Detection | None],
        *,
        range_m: float | None,
        roll_rad: float,
        pitch_rad: float,
        method: Method = "auto",
        prior: PipeLine | None = None,
    ) -> Localization | None:
        """Localize by the requested method, or by the best available with ``auto``.

        :param prior: the tracker's predicted axis (level frame), used to pick between
            ambiguous echo solutions.

        Returns None when the inputs do not support the method or the geometry is degenerate
        (logged at debug level with the reason).
        """
        seen: list[str] = [
            n for n in ("left", "right") if detections.get(n) and n in self.rig.cameras
        ]
        R = R_level_body(roll_rad, pitch_rad)
        # Each camera's planes are built once per call: fused and its single-method start
        # and checks all use the same views.
        self._views = {}
        self._echo_roots = {}
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r} (choose from {', '.join(METHODS)})")
        has_echo = range_m is not None and self.rig.echosounder is not None
        order: list[str]
        if method == "auto":
            # Fused when more constraints are available than one method needs.
            order = ["stereo", "mono-echo", "mono-diameter"]
            if len(seen) == 2 or (seen and has_echo):
                order.insert(0, "fused")
        else:
            order = [method]
        for m in order:
            try:
                loc = self._single(m, seen, detections, R, range_m if has_echo else None, prior)
            except DegenerateGeometryError as err:
                log.debug("%s localization degenerate: %s", m, err)
                continue
            if loc is not None:
                return loc
        return None

    def _single(
        self,
        method: str,
        seen: list[str],
        detections: dict[str, Detection | None],
        R: NDArray[np.float64],
        range_m: float | None,
        prior: PipeLine | None,
    ) -> Localization | None:
        """One method, or None when its inputs are missing.

        :raises DegenerateGeometryError: when the inputs are there but the geometry fails.
        """
        if method == "fused" and seen:
            return self._fused(seen, detections, R, range_m, prior)
        if method == "stereo" and len(seen) == 2:
            return self._stereo(detections, R)
        if method == "mono-echo" and seen and range_m is not None:
            return self._mono_echo(seen[0], detections, R, range_m, prior)
        if method == "mono-diameter" and seen:
            return self._mono_diameter(seen[0], detections, R)
        return None

    def _planes_level(
        self,
        name: str,
        detections: dict[str, Detection | None],
        R: NDArray[np.float64],
        *,
        stretches: bool = False,
    ) -> _View:
        """One camera's bisector plane and its two edge planes, in level (built once per
        :meth:`localize` call), with the edges' stretch planes if ``stretches`` (only the
        fused bent fit uses them)."""
        cached = self._views.get(name)
        if cached is not None and (cached.stretched or not stretches):
            return cached
        self._views[name] = view = self._build_view(name, detections, R, stretches)
        return view

    def _build_view(
        self,
        name: str,
        detections: dict[str, Detection | None],
        R: NDArray[np.float64],
        with_stretches: bool,
    ) -> _View:
        cam = self.rig.cameras[name]
        det = detections[name]
        assert det is not None
        pa, pb, stretches = _edge_planes_body(cam, det, with_stretches=with_stretches)
        (u0, v0), (u1, v1) = det.centre.p0_px, det.centre.p1_px
        # The centre line's middle and its two ends, undistorted in one call.
        body_rays = cam.ray_body(np.array([[0.5 * (u0 + u1), 0.5 * (v0 + v1)], [u0, v0], [u1, v1]]))
        bis = bisector_plane(pa, pb, cam.centre_body + body_rays[0])
        rays = unit_rows(body_rays[1:] @ R.T)
        mean_ray = 0.5 * (rays[0] + rays[1])
        centre = R @ cam.centre_body
        # Edge planes oriented with the pipe on their positive side (as the bisector's).
        inside = centre + mean_ray
        pa, pb = pa.rotated(R), pb.rotated(R)
        if pa.signed_distance_m(inside) < 0.0:
            pa = Plane(-pa.normal, -pa.offset_m)
        if pb.signed_distance_m(inside) < 0.0:
            pb = Plane(-pb.normal, -pb.offset_m)
        sigma_rad = self.pixel_sigma_px / min(cam.camera.fx, cam.camera.fy)
        if stretches is not None:
            # To level, and oriented with the pipe on their positive side (as the edges').
            normals = stretches[0] @ R.T
            normals[normals @ mean_ray < 0.0] *= -1.0
            stretches = (normals, stretches[1] @ R.T)
        return _View(
            name,
            bis.rotated(R),
            pa,
            pb,
            cam,
            det,
            centre,
            rays,
            sigma_rad,
            self.plane_floor_m,
            stretches,
            with_stretches,
        )

    def _stereo(
        self, detections: dict[str, Detection | None], R: NDArray[np.float64]
    ) -> Localization:
        views = [self._planes_level(name, detections, R) for name in ("left", "right")]
        fit = intersect_planes([v.bisector for v in views], min_angle_deg=self.min_plane_angle_deg)
        # Independent check: every edge plane is tangent to the pipe, so the axis runs at the
        # same distance (the radius) from all four, all along. Two cameras that saw different
        # stretches of a bending pipe give bisector planes that share no axis, and the
        # intersection of those nearly parallel planes (0.2 m apart) can then be far off. The
        # check needs no configured diameter: a wrong one must not disable stereo.
        axis_points = np.array([fit.line.point_at_x(x_m) for x_m in _CHECK_X_M])
        tangents = [t for v in views for t in (v.edge_a, v.edge_b)]
        # Every tangent plane's distance to every check point, in one product.
        normals = np.array([t.normal for t in tangents])
        offsets = np.array([[t.offset_m] for t in tangents])
        dists = np.abs(normals @ axis_points.T - offsets).ravel().tolist()
        spread = max(dists) - min(dists)
        mean_m = sum(dists) / len(dists)
        if spread > max(self.tangent_tol_frac * mean_m, _TANGENT_TOL_MIN_M):
            raise DegenerateGeometryError(
                f"stereo axis is not equidistant from the edge planes ({min(dists):.3f}.."
                f"{max(dists):.3f} m): the cameras saw different stretches of a bend?"
            )
        constraints = [c for v in views for c in v.constraints(fit.line, "plane")]
        return self._result("stereo", fit.line, fit.min_angle_deg, views, constraints)

    def _echo_depth(
        self,
        view: _View,
        R: NDArray[np.float64],
        range_m: float,
        prior: PipeLine | None,
    ) -> AxisConstraint:
        """The echo sounder's depth of the axis, solved against one camera's bisector plane.

        The axis depth is the one at which the sounder's first return inside its beam cone
        (floor one radius below the axis, or the pipe itself) equals the measured range
        (:mod:`companion.localization.echo_model`).
        """
        mount = self.rig.echosounder
        assert mount is not None
        origin = R @ mount.position
        beam = R @ mount.axis_body
        assert self._cone_body is not None
        rays = self._cone_body @ R.T
        prior_z = None
        if prior is not None:
            try:
                prior_z = float(prior.point_at_x(0.0)[2])
            except DegenerateGeometryError:
                prior_z = None
        key = (view.name, range_m)
        roots = self._echo_roots.get(key)
        if roots is None:
            roots = axis_depth_roots(range_m, view.bisector, origin, rays, self.rig.pipe_radius_m)
            self._echo_roots[key] = roots
        z = pick_axis_depth(roots, range_m, prior_z)
        footprint_x = float((origin + range_m * beam)[0])
        sigma = _ECHO_SIGMA_M[0] + _ECHO_SIGMA_M[1] * range_m
        return depth_constraint(footprint_x, z, sigma)

    def _mono_echo(
        self,
        name: str,
        detections: dict[str, Detection | None],
        R: NDArray[np.float64],
        range_m: float,
        prior: PipeLine | None,
    ) -> Localization:
        """Camera plane against the horizontal plane of the axis, found from the echo range."""
        view = self._planes_level(name, detections, R)
        depth = self._echo_depth(view, R, range_m, prior)
        fit = intersect_planes(
            [view.bisector, Plane(np.array([0.0, 0.0, 1.0]), depth.value)],
            min_angle_deg=self.min_plane_angle_deg,
        )
        constraints = [
            *view.constraints(fit.line, "plane"),
            depth,
            level_constraint(_LEVEL_SIGMA_RAD),
        ]
        return self._result("mono-echo", fit.line, fit.min_angle_deg, [view], constraints)

    def _mono_diameter(
        self, name: str, detections: dict[str, Detection | None], R: NDArray[np.float64]
    ) -> Localization:
        view = self._planes_level(name, detections, R)
        pa, pb = view.edge_a, view.edge_b
        direction = cross3(pa.normal, pb.normal)
        sin_full = math.sqrt(float(direction @ direction))
        if sin_full < math.sin(math.radians(0.05)):
            raise DegenerateGeometryError("edge planes are parallel: pipe too far for its diameter")
        direction /= sin_full
        cos_full = abs(float(pa.normal @ pb.normal))
        half = 0.5 * math.atan2(sin_full, cos_full)
        dist = self.rig.pipe_radius_m / math.sin(half)
        # Towards the pipe inside the bisector plane, perpendicular to the axis direction.
        toward = cross3(direction, view.bisector.normal)
        if toward @ (view.end_rays[0] + view.end_rays[1]) < 0.0:  # against the mean ray
            toward = -toward
        line = PipeLine.make(view.centre_m + dist * toward, direction)
        constraints = view.constraints(line, "tangent")
        return self._result("mono-diameter", line, math.degrees(2.0 * half), [view], constraints)

    def _fused(
        self,
        names: list[str],
        detections: dict[str, Detection | None],
        R: NDArray[np.float64],
        range_m: float | None,
        prior: PipeLine | None,
    ) -> Localization:
        """Every constraint at once: each camera's two tangent planes, the echo depth, and
        the configured radius as a prior (two cameras measure the radius themselves).

        Starts from the best single method; a solution whose residuals are inconsistent
        with their standard deviations is rejected (:data:`_FUSED_MAX_CHI2_PER_DOF`).
        """
        # With the stretch planes for the bent fit: built first, the single methods below
        # reuse these views.
        views = [self._planes_level(n, detections, R, stretches=True) for n in names]
        singles: dict[str, Localization] = {}
        # Mono-diameter is only the fallback start and check: skipped when stereo works.
        for single in ("stereo", "mono-diameter"):
            try:
                loc = self._single(single, names, detections, R, None, prior)
            except DegenerateGeometryError as err:
                log.debug("fused: no %s start: %s", single, err)
                continue
            if loc is not None:
                singles[single] = loc
                break
        # The echo depth rests on a flat-floor model that fails near bends, rocks, free
        # spans and risers; against a solution that does not use it (stereo, else the
        # known diameter) it is an outlier test, not a vote.
        check = singles.get("stereo") or singles.get("mono-diameter")
        depth = None
        if range_m is not None:
            echo_prior = prior or (check.line if check is not None else None)
            depth = self._echo_depth(views[0], R, range_m, echo_prior)
        if depth is not None and check is not None:
            z_check = float(check.line.point_at_x(depth.x_m)[2])
            sigma = math.hypot(depth.sigma, math.sqrt(max(float(check.covariance[1, 1]), 0.0)))
            if abs(z_check - depth.value) > _ECHO_GATE * sigma:
                log.debug(
                    "fused: echo depth %.3f m disagrees with %s %.3f m",
                    depth.value,
                    check.method,
                    z_check,
                )
                depth = None
        start = singles.get("stereo")
        if start is None and depth is not None:
            try:
                start = self._mono_echo(names[0], detections, R, range_m or 0.0, prior)
            except DegenerateGeometryError as err:
                log.debug("fused: no mono-echo start: %s", err)
        start = start or singles.get("mono-diameter")
        if start is None:
            raise DegenerateGeometryError("no single method to start the fused solution from")
        radius = self.rig.pipe_radius_m
        extra = [] if depth is None else [depth]
        fit = fit_axis(
            [c for v in views for c in v.constraints(start.line, "tangent")] + extra,
            start.line,
            radius_m=radius,
            radius_sigma_m=_RADIUS_REL_SIGMA * radius,
            huber_k=_FUSED_HUBER_K,
        )
        bent = self._bent_fit(views, fit, extra)
        if bent is not None:
            fit = bent
        if fit.dof > 0 and fit.chi2 > _FUSED_MAX_CHI2_PER_DOF * fit.dof:
            raise DegenerateGeometryError(
                f"fused constraints are inconsistent (chi2 {fit.chi2:.0f} for {fit.dof} dof)"
            )
        # Residuals larger than their stated noise mean the model is off (a bend, an echo
        # off the pipe's shoulder): widen the covariance accordingly, never narrow it.
        scale = max(1.0, fit.chi2 / fit.dof) if fit.dof > 0 else 1.0
        return Localization(
            "fused", fit.line, fit.covariance * scale, start.min_angle_deg, tuple(names)
        )

    def _bent_fit(
        self, views: list[_View], straight: AxisFit, extra: list[AxisConstraint]
    ) -> AxisFit | None:
        """The fused axis as a parabola in level x, reported as its tangent at x = 1 m, when
        the views show a bend; None when they do not (or cannot).

        One plane per edge averages a bend's turn, so a straight fit leans toward the mean
        direction of the seen stretch (1.5-4 m ahead), not the tangent at x = 1 m. Here each
        edge is cut into :data:`_EDGE_STRETCHES` stretches along its length, each its own
        tangent plane through the camera centre, compared with the chord of the bent axis
        over that stretch (:attr:`AxisConstraint.chord_half_m`), and
        :func:`~companion.localization.fusion.fit_axis` fits the curvatures with a weak
        zero-mean prior (:attr:`curvature_sigma_per_m`), in two passes (the
        constraints sit where each stretch's end rays meet the axis, first the straight
        one, then the bent one).

        The parabola replaces the straight fit only when (1) every edge is long enough to
        cut, (2) some edge's stretch planes turn by :data:`_BEND_SCREEN_SIGMAS` plane sigmas
        (a cheap screen: a straight pipe's edge is one plane), (3) its residuals are
        consistent, and (4) its curvatures are significant: ``kappa^T C^-1 kappa`` with
        ``C`` scaled by the fit's chi-square per degree of freedom (the pixel noise model is
        conservative, so its own scale would call every bend noise) is at least
        :attr:`curvature_min_q`. On a straight pipe the curvature would only add noise to
        the extrapolated tangent.
        """
        if self.curvature_sigma_per_m is None:
            return None
        # A stub of an edge (a few samples at the image border) is trusted as a straight
        # line only: cut, its stretches turn with their noise.
        if any(v.stretches is None for v in views):
            return None
        # A cheap screen first: a straight pipe's edge is one plane, so its stretches' planes
        # agree up to noise; fit a bend only where some edge's turn by a few plane sigmas.
        if not any(_stretch_turn_rad(v) >= _BEND_SCREEN_SIGMAS * v.sigma_rad for v in views):
            return None
        radius = self.rig.pipe_radius_m
        bent = straight
        # Twice: the constraints are placed along the axis (where each end ray meets it),
        # first the straight one's, then the bent one's.
        for iterations in _BENT_ITERATIONS:
            constraints = [
                c for v in views for c in _stretch_constraints(v, bent.line, bent.curvature_per_m)
            ]
            bent = fit_axis(
                constraints + extra,
                bent.line,
                radius_m=radius,
                radius_sigma_m=_RADIUS_REL_SIGMA * radius,
                huber_k=_FUSED_HUBER_K,
                curvature_sigma_per_m=self.curvature_sigma_per_m,
                tangent_x_m=_TANGENT_X_M,
                iterations=iterations,
                initial_curvature_per_m=bent.curvature_per_m,
            )
        if bent.dof > 0 and bent.chi2 > _FUSED_MAX_CHI2_PER_DOF * bent.dof:
            return None
        assert bent.curvature_covariance is not None
        kappa = np.array(bent.curvature_per_m)
        q = float(kappa @ np.linalg.solve(bent.curvature_covariance, kappa))
        q /= max(bent.chi2 / max(bent.dof, 1), _MIN_CHI2_PER_DOF)
        return bent if q >= self.curvature_min_q else None

    def _result(
        self,
        method: str,
        line: PipeLine,
        min_angle_deg: float,
        views: list[_View],
        constraints: list[AxisConstraint],
    ) -> Localization:
        """The localization with its covariance propagated from the method's constraints."""
        try:
            cov = fit_axis(constraints, line, radius_m=self.rig.pipe_radius_m, iterations=0)
        except DegenerateGeometryError as err:
            raise DegenerateGeometryError(f"{method}: {err}") from err
        names = tuple(v.name for v in views)
        return Localization(method, line, cov.covariance, min_angle_deg, names)


def _edge_rays_body(cam: MountedCamera, edge: EdgeLine) -> NDArray[np.float64]:
    """Unit rays (body) through one edge's samples, undistorted."""
    if edge.points_norm is not None:
        return cam.ray_body_normalized(edge.points_norm)
    return cam.ray_body(edge.points_px)


def _edge_planes_body(
    cam: MountedCamera, det: Detection, *, with_stretches: bool = True
) -> tuple[Plane, Plane, tuple[NDArray[np.float64], NDArray[np.float64]] | None]:
    """Both edge planes of one detection (through the camera centre, in body) and, when
    ``with_stretches`` and every edge is long enough to cut, the planes of
    :data:`_EDGE_STRETCHES` stretches of
    each: their unit normals (2 x stretches, 3) and each stretch's first and last ray
    (2 x stretches, 2, 3), body, unoriented; None for the stretches otherwise.

    A plane through the centre that best contains unit rays has the normal least aligned
    with them: the eigenvector of their scatter ``sum v v^T`` with the smallest eigenvalue
    (:func:`companion.geometry.lines.plane_through_rays` takes the same vector as a
    singular vector). A whole edge's scatter is the sum of its stretches', so all the
    planes of a view are one batched eigen-decomposition.

    :raises DegenerateGeometryError: when an edge's rays span no plane (all parallel).
    """
    scatters: list[NDArray[np.float64]] = []
    ends: list[NDArray[np.float64]] = []
    whole: list[int] = []  # where each edge's own scatter sits in ``scatters``
    stretch: list[int] = []
    for edge in det.edges:
        rays = _edge_rays_body(cam, edge)
        if len(rays) < 2:
            raise DegenerateGeometryError("need at least two rays for a plane")
        whole.append(len(scatters))
        if not with_stretches or len(rays) < _EDGE_STRETCHES * _MIN_STRETCH_SAMPLES:
            scatters.append(rays.T @ rays)
            continue
        # In order along the edge, whatever order the detector reported its samples in.
        along = np.subtract(edge.p1_px, edge.p0_px)
        rays = rays[np.argsort(np.asarray(edge.points_px) @ along, kind="stable")]
        n = len(rays)
        cuts = [n * k // _EDGE_STRETCHES for k in range(_EDGE_STRETCHES + 1)]
        parts = [rays[lo:hi].T @ rays[lo:hi] for lo, hi in zip(cuts[:-1], cuts[1:], strict=True)]
        scatters.append(sum(parts[1:], parts[0]))
        stretch += range(len(scatters), len(scatters) + len(parts))
        scatters += parts
        first_last = [i for lo, hi in zip(cuts[:-1], cuts[1:], strict=True) for i in (lo, hi - 1)]
        ends.append(rays[first_last])
    values, vectors = np.linalg.eigh(np.array(scatters))
    normals = vectors[:, :, 0]
    # The second eigenvalue is the square of plane_through_rays' second singular value.
    if (values[whole, 1] < 1e-18).any():
        raise DegenerateGeometryError("rays are parallel")
    centre = cam.centre_body
    pa, pb = (Plane(normals[i], float(normals[i] @ centre)) for i in whole)  # unit normals
    if len(stretch) < len(det.edges) * _EDGE_STRETCHES:
        return pa, pb, None
    return pa, pb, (normals[stretch], np.concatenate(ends).reshape(-1, 2, 3))


def _stretch_turn_rad(view: _View) -> float:
    """The largest angle between consecutive stretch planes of one edge of ``view``, rad."""
    assert view.stretches is not None
    # A few dot products of 3-vectors: Python floats beat numpy's per-call overhead here.
    normals = view.stretches[0].tolist()  # edge by edge, stretch by stretch
    cos = min(
        abs(sum(p * q for p, q in zip(normals[i], normals[i + 1], strict=True)))
        for edge in range(2)
        for i in range(edge * _EDGE_STRETCHES, (edge + 1) * _EDGE_STRETCHES - 1)
    )
    return math.acos(min(1.0, cos))


def _stretch_constraints(
    view: _View, line: PipeLine, curvature_per_m: tuple[float, float] = (0.0, 0.0)
) -> list[AxisConstraint]:
    """Tangent constraints of the stretches of each edge of ``view`` (:func:`_edge_planes_body`),
    each placed at the axis points nearest its two end rays (as
    :func:`companion.localization.fusion.plane_constraints` places a whole edge's), the axis
    being ``line`` bent by ``curvature_per_m`` about x = :data:`_TANGENT_X_M` (as
    :func:`companion.localization.fusion.fit_axis` bends it); each stretch's plane is
    uncertain by the view's angle, as a whole edge's is (its two ends each ``pixel_sigma``
    off). Vectorised over the stretches: this runs on every fused frame.
    """
    assert view.stretches is not None
    normals, end_rays = view.stretches
    centre = view.centre_m
    offsets = normals @ centre
    v = end_rays.reshape(-1, 3)
    a, p0 = line.direction, line.point_m
    slope = a / a[0]  # d(point)/dx of the line
    kappa = np.array([0.0, *curvature_per_m])

    def axis(
        x: NDArray[np.float64], k: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The axis bent by ``k``: its points at level x and its unit tangents there."""
        u = (x - _TANGENT_X_M)[:, None]
        point = p0 + (x - p0[0])[:, None] * slope + 0.5 * u * u * k
        tangent = slope + u * k
        return point, unit_rows(tangent)

    # Level x of the axis points nearest each end ray: the closest points of the ray and
    # the axis' tangent line, first the straight line's (one point and direction for every
    # ray), then twice more along a bent axis (a far ray grazes the axis, so its nearest
    # point moves far along it as the axis bends).
    q0 = p0 - p0[0] * slope
    d0 = slope / math.sqrt(float(slope @ slope))
    w0 = centre - q0
    b = v @ d0
    t = (float(d0 @ w0) - b * (v @ w0)) / np.maximum(1.0 - b * b, 1e-9)
    x = q0[0] + t * d0[0]
    for _ in range(2 if any(curvature_per_m) else 0):
        q, d = axis(x, kappa)
        w = centre - q
        b = np.einsum("ij,ij->i", v, d)
        den = np.maximum(1.0 - b * b, 1e-9)
        t = (np.einsum("ij,ij->i", d, w) - b * np.einsum("ij,ij->i", v, w)) / den
        x = q[:, 0] + t * d[:, 0]
    x_ends = x.reshape(-1, 2)
    lo_x, hi_x = x_ends.min(axis=1), x_ends.max(axis=1)
    # A short stretch still constrains the direction over half a metre (as plane_constraints).
    mid, seen_half = 0.5 * (lo_x + hi_x), 0.5 * (hi_x - lo_x)
    half = np.maximum(seen_half, 0.2)
    xs = np.column_stack([mid - half, mid + half])
    pts, _ = axis(xs.ravel(), kappa)
    diff = pts - centre
    dist = np.sqrt(np.einsum("ij,ij->i", diff, diff)).reshape(-1, 2)
    sigma = np.hypot(view.sigma_rad * dist, view.floor_m)
    # Python floats for the constraints (numpy scalars would slow every use downstream).
    xs_m, sigmas = xs.tolist(), sigma.tolist()
    offsets_m, halves_m = offsets.tolist(), seen_half.tolist()
    return [
        AxisConstraint(
            "tangent",
            xs_m[k][j],
            sigmas[k][j],
            normal=normals[k],
            offset_m=offsets_m[k],
            chord_half_m=halves_m[k],
        )
        for k in range(len(normals))
        for j in (0, 1)
    ]


@dataclass(frozen=True, slots=True)
class _View:
    """What one camera's detection says about the axis, in level."""

    name: str
    bisector: Plane
    edge_a: Plane
    edge_b: Plane
    camera: MountedCamera
    detection: Detection
    centre_m: NDArray[np.float64]
    end_rays: NDArray[np.float64]
    sigma_rad: float
    floor_m: float
    #: The edges' stretches (:func:`_edge_planes_body`) in level: unit normals oriented
    #: with the pipe on their positive side, and end rays; None when an edge is too short
    #: or they were not asked for.
    stretches: tuple[NDArray[np.float64], NDArray[np.float64]] | None
    #: Whether the stretches were asked for (None then means an edge is too short).
    stretched: bool

    def constraints(self, line: PipeLine, kind: str) -> list[AxisConstraint]:
        """``"plane"``: the bisector; ``"tangent"``: both edge planes; near ``line``."""
        if kind == "plane":  # the mean of the two edge planes
            planes, sigma_rad = [self.bisector], self.sigma_rad / math.sqrt(2.0)
        else:
            planes, sigma_rad = [self.edge_a, self.edge_b], self.sigma_rad
        return plane_constraints(
            planes, self.centre_m, line, self.end_rays, sigma_rad, kind=kind, floor_m=self.floor_m
        )
