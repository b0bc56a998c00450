"""Localize the pipe axis in the ``level`` frame from detections, the echo sounder and attitude.

Every method intersects planes (DESIGN.md, "The geometry in one idea"):

``stereo``
    the left and right bisector planes (each spanned by a camera centre and the pipe axis);
``mono-echo``
    one camera's bisector plane and the seafloor plane lifted by the pipe radius, the seafloor
    coming from the raw echo range along the echo sounder's beam, rotated by roll and pitch;
``mono-diameter``
    one camera's two tangent (edge) planes: they meet in a line through the camera centre
    parallel to the axis, and their half angle ``a`` gives the distance ``r / sin(a)``.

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
from companion.geometry.frames import R_level_body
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
from companion.localization.echo_model import cone_rays, solve_axis_depth
from companion.localization.fusion import (
    PLANE_FLOOR_M,
    AxisConstraint,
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
    ) -> None:
        self.plane_floor_m = plane_floor_m
        self.rig = rig
        self.tangent_tol_frac = tangent_tol_frac
        self.min_plane_angle_deg = min_plane_angle_deg
        self.pixel_sigma_px = pixel_sigma_px
        self._views: dict[str, _View] = {}
        # The echo sounder's beam cone, sampled once in body: each frame rotates it to level.
        self._cone_body: NDArray[np.float64] | None = (
            cone_rays(rig.echosounder.axis_body, rig.echosounder_beamwidth_deg)
            if rig.echosounder is not None
            else None
        )

    # -- planes --------------------------------------------------------------------------
    def edge_plane_body(self, cam: MountedCamera, edge: EdgeLine) -> Plane:
        if edge.points_norm is not None:
            rays = cam.ray_body_normalized(edge.points_norm)
        else:
            rays = cam.ray_body(edge.points_px)
        return plane_through_rays(rays, cam.centre_body)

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
        self, name: str, detections: dict[str, Detection | None], R: NDArray[np.float64]
    ) -> _View:
        """One camera's bisector plane and its two edge planes, in level (built once per
        :meth:`localize` call)."""
        cached = self._views.get(name)
        if cached is not None:
            return cached
        self._views[name] = view = self._build_view(name, detections, R)
        return view

    def _build_view(
        self, name: str, detections: dict[str, Detection | None], R: NDArray[np.float64]
    ) -> _View:
        cam = self.rig.cameras[name]
        det = detections[name]
        assert det is not None
        bis, pa, pb = self.bisector_body(cam, det)
        ends = np.array([det.centre.p0_px, det.centre.p1_px], dtype=np.float64)
        rays = cam.ray_body(ends) @ R.T
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        centre = R @ cam.centre_body
        # Edge planes oriented with the pipe on their positive side (as the bisector's).
        inside = centre + rays.mean(axis=0)
        pa, pb = pa.rotated(R), pb.rotated(R)
        if pa.signed_distance_m(inside) < 0.0:
            pa = Plane(-pa.normal, -pa.offset_m)
        if pb.signed_distance_m(inside) < 0.0:
            pb = Plane(-pb.normal, -pb.offset_m)
        sigma_rad = self.pixel_sigma_px / min(cam.camera.fx, cam.camera.fy)
        return _View(
            name, bis.rotated(R), pa, pb, cam, det, centre, rays, sigma_rad, self.plane_floor_m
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
        axis_points = [fit.line.point_at_x(x_m) for x_m in _CHECK_X_M]
        tangents = [t for v in views for t in (v.edge_a, v.edge_b)]
        dists = [abs(t.signed_distance_m(q)) for t in tangents for q in axis_points]
        spread = max(dists) - min(dists)
        if spread > max(self.tangent_tol_frac * float(np.mean(dists)), _TANGENT_TOL_MIN_M):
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
        z = solve_axis_depth(
            range_m, view.bisector, origin, rays, self.rig.pipe_radius_m, prior_z_m=prior_z
        )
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
        direction = np.cross(pa.normal, pb.normal)
        sin_full = float(np.linalg.norm(direction))
        if sin_full < math.sin(math.radians(0.05)):
            raise DegenerateGeometryError("edge planes are parallel: pipe too far for its diameter")
        direction /= sin_full
        cos_full = abs(float(pa.normal @ pb.normal))
        half = 0.5 * math.atan2(sin_full, cos_full)
        dist = self.rig.pipe_radius_m / math.sin(half)
        # Towards the pipe inside the bisector plane, perpendicular to the axis direction.
        toward = np.cross(direction, view.bisector.normal)
        if toward @ view.end_rays.mean(axis=0) < 0.0:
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
        views = [self._planes_level(n, detections, R) for n in names]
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
        constraints: list[AxisConstraint] = [
            c for v in views for c in v.constraints(start.line, "tangent")
        ]
        if depth is not None:
            constraints.append(depth)
        radius = self.rig.pipe_radius_m
        fit = fit_axis(
            constraints,
            start.line,
            radius_m=radius,
            radius_sigma_m=_RADIUS_REL_SIGMA * radius,
            huber_k=_FUSED_HUBER_K,
        )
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

    def constraints(self, line: PipeLine, kind: str) -> list[AxisConstraint]:
        """``"plane"``: the bisector; ``"tangent"``: both edge planes; near ``line``."""
        if kind == "plane":  # the mean of the two edge planes
            planes, sigma_rad = [self.bisector], self.sigma_rad / math.sqrt(2.0)
        else:
            planes, sigma_rad = [self.edge_a, self.edge_b], self.sigma_rad
        return [
            c
            for p in planes
            for c in plane_constraints(
                p, self.centre_m, line, self.end_rays, sigma_rad, kind=kind, floor_m=self.floor_m
            )
        ]
