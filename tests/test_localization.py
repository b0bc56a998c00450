"""Localization methods against analytic truth: exact silhouettes of a known cylinder."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from companion.follower import pipe_errors
from companion.geometry.frames import R_level_body
from companion.geometry.lines import PipeLine
from companion.geometry.rig import DEFAULT_RIG_PATH, load_rig
from companion.localization import Localizer
from companion.perception.base import Detection, EdgeLine

RIG = load_rig(DEFAULT_RIG_PATH)
#: The same rig with a single-ray echo sounder, for exact analytic ranges.
RAY_RIG = dataclasses.replace(RIG, echosounder_beamwidth_deg=0.0)


def _silhouette_pixels(name: str, axis_level: PipeLine, radius: float, R_lb: np.ndarray):
    """Exact tangent points of the cylinder seen from a camera, projected with OpenCV."""
    return _tube_silhouette_pixels(
        name, lambda x: (axis_level.point_at_x(x), axis_level.direction), radius, R_lb
    )


def _tube_silhouette_pixels(
    name: str, axis_at, radius: float, R_lb: np.ndarray, samples: int = 40
):
    """Exact silhouette of a tube of ``radius`` around a smooth axis, seen from a camera.

    ``axis_at(x)`` gives the axis point at level x and its unit tangent there. Each circular
    cross-section (in the plane normal to the tangent) touches the silhouette where the ray
    from the camera centre c grazes it: at q + r (cos(b) u +- sin(b) e), u the unit
    direction from q to c across the axis, e = t x u, cos(b) = r / |c - q| across the axis
    (the surface normal of a tube at q + r u is u, so this is exact for a bent axis too).
    """
    cam = RIG.cameras[name]
    c_level = R_lb @ cam.centre_body
    edges = []
    for sign in (+1, -1):
        pts = []
        for x in np.linspace(1.0, 4.0, samples):
            q, a = axis_at(x)
            w = c_level - q
            w_perp = w - (w @ a) * a
            d = np.linalg.norm(w_perp)
            u = w_perp / d
            e = np.cross(a, u)
            beta = math.acos(radius / d)
            pts.append(q + radius * (math.cos(beta) * u + sign * math.sin(beta) * e))
        pts_level = np.array(pts)
        pts_body = pts_level @ R_lb  # R_lb^T applied row-wise: level -> body
        p_opt = (pts_body - cam.centre_body) @ cam.R_body_optical
        uv, _ = cv2.projectPoints(p_opt, np.zeros(3), np.zeros(3), cam.camera.K, cam.camera.D)
        uv = uv.reshape(-1, 2)
        inside = (uv[:, 0] > 0) & (uv[:, 0] < 640) & (uv[:, 1] > 0) & (uv[:, 1] < 480)
        uv = uv[inside]
        assert len(uv) >= 5, f"pipe not visible in {name}"
        edges.append(EdgeLine(uv, tuple(uv[0]), tuple(uv[-1])))
    mid0 = 0.5 * (np.array(edges[0].p0_px) + np.array(edges[1].p0_px))
    mid1 = 0.5 * (np.array(edges[0].p1_px) + np.array(edges[1].p1_px))
    centre = EdgeLine(np.vstack([mid0, mid1]), tuple(mid0), tuple(mid1))
    return Detection((edges[0], edges[1]), centre, 1.0)


def _echo_range(truth: PipeLine, R_lb: np.ndarray) -> float:
    """The single-ray echo range: to the seafloor one radius below the axis, or to the pipe
    when the ray meets it first."""
    m = RIG.echosounder
    assert m is not None
    r = RIG.pipe_radius_m
    floor_z = float(truth.point_at_x(0.0)[2]) + r
    return _brute_force_first_return(R_lb @ m.position, R_lb @ m.axis_body, 0.0, floor_z,
                                     truth, r, n=0)


CASES = [
    # (y0, z0, theta_deg, roll_deg, pitch_deg)
    (0.0, 1.57, 0.0, 0.0, 0.0),
    (0.3, 1.6, 5.0, 3.0, -2.0),
    (-0.4, 1.9, -8.0, -6.0, 4.0),
    (0.15, 1.8, 4.0, 10.0, -10.0),
    (0.1, 1.6, -3.0, -10.0, 6.0),
]


@pytest.mark.parametrize("method", ["stereo", "mono-echo", "mono-diameter", "fused"])
@pytest.mark.parametrize(("y0", "z0", "theta_deg", "roll_deg", "pitch_deg"), CASES)
def test_methods_recover_a_flat_pipe(method, y0, z0, theta_deg, roll_deg, pitch_deg):
    r = RIG.pipe_radius_m
    truth = PipeLine.from_params(y0, z0, math.radians(theta_deg), 0.0)
    roll, pitch = math.radians(roll_deg), math.radians(pitch_deg)
    R_lb = R_level_body(roll, pitch)
    dets = {n: _silhouette_pixels(n, truth, r, R_lb) for n in ("left", "right")}
    if method not in ("stereo", "fused"):
        dets = {"left": dets["left"], "right": None}
    range_m = _echo_range(truth, R_lb)  # the axis lies one radius above a flat seafloor
    loc = Localizer(RAY_RIG).localize(
        dets, range_m=range_m, roll_rad=roll, pitch_rad=pitch, method=method
    )
    assert loc is not None and loc.method == method
    est, ref = loc.line.summary_at(1.0), truth.summary_at(1.0)
    tol = 2e-3 if method == "mono-diameter" else 1e-4
    assert est.y_m == pytest.approx(ref.y_m, abs=tol)
    assert est.z_m == pytest.approx(ref.z_m, abs=tol)
    assert est.theta_deg == pytest.approx(ref.theta_deg, abs=0.05)
    assert est.phi_deg == pytest.approx(ref.phi_deg, abs=0.05)


def test_auto_prefers_fused_and_falls_back():
    r = RIG.pipe_radius_m
    truth = PipeLine.from_params(0.1, 1.6, 0.05, 0.0)
    R_lb = np.eye(3)
    dets = {n: _silhouette_pixels(n, truth, r, R_lb) for n in ("left", "right")}
    loc = Localizer(RAY_RIG)
    range_m = _echo_range(truth, R_lb)
    # More constraints than one method needs: fused.
    got = loc.localize(dets, range_m=None, roll_rad=0, pitch_rad=0)
    assert got.method == "fused" and got.cameras == ("left", "right")
    mono = {"left": None, "right": dets["right"]}
    got = loc.localize(mono, range_m=range_m, roll_rad=0, pitch_rad=0)
    assert got.method == "fused" and got.cameras == ("right",)
    # Without a diameter-consistent view, fused is rejected and auto falls back: a rig whose
    # configured diameter is twice the pipe's makes one camera + echo contradict.
    wrong = Localizer(RAY_RIG.with_pipe_diameter(4 * r))
    got = wrong.localize(mono, range_m=range_m, roll_rad=0, pitch_rad=0)
    assert got is not None and got.method in ("fused", "mono-echo")
    got = loc.localize(mono, range_m=range_m, roll_rad=0, pitch_rad=0, method="mono-echo")
    assert got.method == "mono-echo" and got.cameras == ("right",)
    got = loc.localize(mono, range_m=None, roll_rad=0, pitch_rad=0)
    assert got.method == "mono-diameter"
    assert loc.localize({"left": None, "right": None}, range_m=2.0, roll_rad=0, pitch_rad=0) is None


def test_stereo_from_two_stretches_of_a_bend_is_rejected_by_the_diameter():
    """Each camera sees a straight pipe, but not the same one (a bend: the left camera's
    stretch is turned 6 deg from the right camera's). Both bisector planes are exact, yet
    their intersection is no pipe axis: it is not one radius from the edge planes."""
    r = RIG.pipe_radius_m
    R_lb = np.eye(3)
    near = PipeLine.from_params(0.1, 1.6, 0.0, 0.0)
    turned = PipeLine.from_params(0.1, 1.6, math.radians(6.0), 0.0)
    dets = {"left": _silhouette_pixels("left", near, r, R_lb),
            "right": _silhouette_pixels("right", turned, r, R_lb)}
    loc = Localizer(RAY_RIG)
    assert loc.localize(dets, range_m=None, roll_rad=0, pitch_rad=0, method="stereo") is None
    # In auto mode the fused solution is rejected too (its tangent residuals are far beyond
    # their noise), and the left camera alone still localizes it, by its known diameter.
    got = loc.localize(dets, range_m=None, roll_rad=0, pitch_rad=0)
    assert got is not None and got.method == "mono-diameter"
    assert got.line.summary_at(1.0).y_m == pytest.approx(near.summary_at(1.0).y_m, abs=2e-3)
    # The same pipe in both cameras passes the check (test_methods_recover_a_flat_pipe).
    same = {n: _silhouette_pixels(n, near, r, R_lb) for n in ("left", "right")}
    assert loc.localize(same, range_m=None, roll_rad=0, pitch_rad=0, method="stereo") is not None
    assert loc.localize(same, range_m=None, roll_rad=0, pitch_rad=0).method == "fused"


def test_pipe_errors_for_guidance():
    r = 0.07
    # Pipe 0.5 m to port, 1.57 m below, parallel to the heading: vehicle is to starboard.
    d, h, psi = pipe_errors(PipeLine.from_params(-0.5, 1.57, 0.0, 0.0), r)
    assert (d, h, psi) == pytest.approx((0.5, 1.5, 0.0))
    # Pipe heading 10 deg to starboard of the vehicle: the vehicle heading error is -10 deg.
    th = math.radians(10.0)
    d, h, psi = pipe_errors(PipeLine.from_params(0.0, 2.0, th, 0.0), r)
    assert psi == pytest.approx(-th) and d == pytest.approx(0.0, abs=1e-12)
    assert h == pytest.approx(2.0 - r)


@pytest.mark.parametrize("lateral_m", [0.0, 0.04])
def test_mono_echo_when_the_beam_returns_from_the_pipe_top(lateral_m):
    """Over the pipe, the down-looking beam sees the pipe, not the seafloor (0.14 m higher)."""
    r = RIG.pipe_radius_m
    echo = RIG.echosounder
    z0 = 1.57
    # Axis straight under the sounder, offset by lateral_m: the vertical ray hits the cylinder
    # at depth z0 - sqrt(r^2 - lateral^2).
    truth = PipeLine.from_params(echo.position_m[1] + lateral_m, z0, 0.0, 0.0)
    R_lb = np.eye(3)
    det = _silhouette_pixels("left", truth, r, R_lb)
    range_m = z0 - math.sqrt(r * r - lateral_m**2) - echo.position_m[2]
    loc = Localizer(RAY_RIG).localize(
        {"left": det, "right": None},
        range_m=range_m,
        roll_rad=0.0,
        pitch_rad=0.0,
        method="mono-echo",
    )
    est, ref = loc.line.summary_at(1.0), truth.summary_at(1.0)
    assert est.z_m == pytest.approx(ref.z_m, abs=2e-3)
    assert est.y_m == pytest.approx(ref.y_m, abs=2e-3)


def _brute_force_first_return(origin, axis, half_deg, floor_z, line, r, n=4000, seed=0):
    """Nearest return of many random rays in the cone: the floor or the (infinite) cylinder."""
    rng = np.random.default_rng(seed)
    helper = np.array([1.0, 0.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    # Uniform over the cone's solid angle.
    cos_t = rng.uniform(math.cos(math.radians(half_deg)), 1.0, n)
    sin_t = np.sqrt(1.0 - cos_t**2)
    phi = rng.uniform(0.0, 2.0 * math.pi, n)
    rays = cos_t[:, None] * axis + sin_t[:, None] * (
        np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
    )
    rays = np.vstack([axis, rays])
    best = np.inf
    for d in rays:
        if d[2] > 0:
            best = min(best, (floor_z - origin[2]) / d[2])
        a = line.direction
        w = origin - line.point_m
        dp, wp = d - (d @ a) * a, w - (w @ a) * a
        A, B, C = dp @ dp, 2 * dp @ wp, wp @ wp - r * r
        disc = B * B - 4 * A * C
        if disc >= 0 and A > 1e-12:
            t = (-B - math.sqrt(disc)) / (2 * A)
            if t > 0:
                best = min(best, t)
    return best


@pytest.mark.parametrize("lateral_m", [-0.3, -0.05, 0.0, 0.06, 0.12])
def test_mono_echo_with_a_beam_cone(lateral_m):
    """With a 6 deg beam the first return comes from the floor or from the pipe, whichever is
    nearer inside the cone; the localizer's cone model recovers the depth either way."""
    r = RIG.pipe_radius_m
    echo = RIG.echosounder
    truth = PipeLine.from_params(echo.position_m[1] + lateral_m, 1.57, 0.02, 0.0)
    R_lb = R_level_body(math.radians(2.0), math.radians(-1.5))
    det = _silhouette_pixels("left", truth, r, R_lb)
    origin = R_lb @ echo.position
    axis = R_lb @ echo.axis_body
    range_m = _brute_force_first_return(origin, axis, 3.0, 1.57 + r, truth, r)
    loc = Localizer(RIG).localize(
        {"left": det, "right": None},
        range_m=range_m,
        roll_rad=math.radians(2.0),
        pitch_rad=math.radians(-1.5),
        method="mono-echo",
    )
    est, ref = loc.line.summary_at(1.0), truth.summary_at(1.0)
    assert est.z_m == pytest.approx(ref.z_m, abs=0.01)
    assert est.y_m == pytest.approx(ref.y_m, abs=0.01)


def _perturbed(det: Detection, rng: np.random.Generator, sigma_px: float) -> Detection:
    """Each edge line moved by independent normal offsets (across the line) at its two ends,
    linearly in between: the line-level noise the covariance model assumes."""
    edges = []
    for e in det.edges:
        pts = e.points_px
        d = pts[-1] - pts[0]
        normal = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        s = np.linspace(0.0, 1.0, len(pts))[:, None]
        o0, o1 = rng.normal(0.0, sigma_px, 2)
        moved = pts + ((1.0 - s) * o0 + s * o1) * normal
        edges.append(EdgeLine(moved, tuple(moved[0]), tuple(moved[-1])))
    return Detection((edges[0], edges[1]), det.centre, det.confidence)


def _monte_carlo(method):
    """Predicted and empirical standard deviations of (y, z, theta, phi) at x = 1 m."""
    r = RIG.pipe_radius_m
    truth = PipeLine.from_params(0.2, 1.7, math.radians(4.0), 0.0)
    R_lb = R_level_body(math.radians(5.0), math.radians(-3.0))
    clean = {n: _silhouette_pixels(n, truth, r, R_lb) for n in ("left", "right")}
    if method == "mono-diameter":
        clean["right"] = None
    sigma_px = 0.7
    loc = Localizer(RAY_RIG, pixel_sigma_px=sigma_px, plane_floor_m=0.0)
    kw = dict(range_m=None, roll_rad=math.radians(5.0), pitch_rad=math.radians(-3.0))
    ref = loc.localize(clean, method=method, **kw)
    assert ref is not None
    predicted = np.sqrt(np.diag(ref.covariance_at_x1()))
    rng = np.random.default_rng(11)
    samples = []
    for _ in range(300):
        noisy = {n: (None if d is None else _perturbed(d, rng, sigma_px)) for n, d in clean.items()}
        got = loc.localize(noisy, method=method, **kw)
        assert got is not None and got.method == method
        s = got.at_x1
        samples.append([s.y_m, s.z_m, s.theta_deg, s.phi_deg])
    return predicted, np.std(np.array(samples), axis=0)


@pytest.mark.parametrize("method", ["stereo", "mono-diameter", "fused"])
def test_covariance_matches_monte_carlo_spread(method):
    """The propagated covariance against the spread of 300 noisy localizations (seeded)."""
    predicted, empirical = _monte_carlo(method)
    # 300 samples estimate a standard deviation to about 4 % (1 sigma); the linearisation
    # and the off-axis pixel scale add a few per cent (measured: 0.91..1.12).
    ratio = empirical / predicted
    assert np.all((ratio > 0.8) & (ratio < 1.25)), (ratio, empirical, predicted)


def test_fused_is_tighter_than_stereo_alone():
    """Two cameras plus the known diameter constrain the axis more than two bisectors."""
    stereo_predicted, stereo_empirical = _monte_carlo("stereo")
    fused_predicted, fused_empirical = _monte_carlo("fused")
    assert np.all(fused_predicted < stereo_predicted)
    assert np.all(fused_empirical < stereo_empirical)


# -- a bent pipe ---------------------------------------------------------------------------
def _sag_arc(y0: float, theta: float, z1: float, phi1: float, radius_m: float, sign: float):
    """A sag bend: the axis on a vertical circle of ``radius_m`` (level frame) over the
    heading ``theta``, through depth ``z1`` at x = 1 m with elevation ``phi1`` there, its
    elevation turning down ahead (``sign`` -1, a riser rising away from its touchdown) or up
    (+1). Returns ``axis_at(x) -> (point, unit tangent)``."""
    ct = math.cos(theta)
    # Horizontal distance along the heading h = x / cos(theta); the circle's centre in (h, z).
    ch = 1.0 / ct + sign * radius_m * math.sin(phi1)
    cz = z1 + sign * radius_m * math.cos(phi1)

    def at(x: float):
        root = math.sqrt(radius_m**2 - (x / ct - ch) ** 2)
        dz_dh = sign * (x / ct - ch) / root
        t = np.array([math.cos(theta), math.sin(theta), dz_dh])
        return np.array([x, y0 + x * math.tan(theta), cz - sign * root]), t / np.linalg.norm(t)

    return at


def _lay_curve(y1: float, slope: float, kappa_per_m: float, z: float):
    """A lay curve on a level seabed: y = y1 + slope (x - 1) + kappa (x - 1)^2 / 2."""

    def at(x: float):
        t = np.array([1.0, slope + kappa_per_m * (x - 1.0), 0.0])
        u = x - 1.0
        return np.array([x, y1 + slope * u + 0.5 * kappa_per_m * u * u, z]), t / np.linalg.norm(t)

    return at


def _truth_at_x1(axis_at) -> tuple[float, float, float, float]:
    """(y_m, z_m, theta_deg, phi_deg) of the analytic axis at x = 1 m (its tangent there)."""
    p, t = axis_at(1.0)
    theta = math.degrees(math.atan2(t[1], t[0]))
    return float(p[1]), float(p[2]), theta, math.degrees(math.atan2(t[2], math.hypot(t[0], t[1])))


#: (axis, roll_deg, pitch_deg): bends of 25 m radius (the riser's sag bend turns its elevation
#: by up to ~2.3 deg per metre) and a lay curve of the same curvature, under roll and pitch.
BENDS = {
    "sag-down": (_sag_arc(0.1, math.radians(3.0), 1.6, math.radians(-10.0), 25.0, -1.0), 4, -3),
    "sag-up": (_sag_arc(-0.2, math.radians(-4.0), 1.7, math.radians(5.0), 25.0, +1.0), -8, 6),
    "lay": (_lay_curve(0.15, math.tan(math.radians(4.0)), 0.04, 1.6), 10, -10),
}


def _bent_localize(name: str, cameras: tuple[str, ...], **kw):
    axis_at, roll_deg, pitch_deg = BENDS[name]
    roll, pitch = math.radians(roll_deg), math.radians(pitch_deg)
    R_lb = R_level_body(roll, pitch)
    dets = {
        n: _tube_silhouette_pixels(n, axis_at, RIG.pipe_radius_m, R_lb, samples=120)
        if n in cameras
        else None
        for n in ("left", "right")
    }
    loc = Localizer(RAY_RIG, **kw).localize(
        dets, range_m=None, roll_rad=roll, pitch_rad=pitch, method="fused"
    )
    assert loc is not None
    s = loc.at_x1
    truth = _truth_at_x1(axis_at)
    return np.array([s.y_m, s.z_m, s.theta_deg, s.phi_deg]) - np.array(truth), loc


@pytest.mark.parametrize("name", list(BENDS))
def test_fused_gives_the_tangent_of_a_bent_pipe_at_x1(name):
    """Both cameras see 1-4 m of a bent pipe (its exact silhouette); the fused axis is its
    tangent at x = 1 m, where a straight line through the seen stretch leans by degrees."""
    err, loc = _bent_localize(name, ("left", "right"))
    assert np.all(np.abs(err[:2]) < 0.015), err  # m
    assert np.all(np.abs(err[2:]) < 0.15), err  # deg
    straight, _ = _bent_localize(name, ("left", "right"), curvature_sigma_per_m=None)
    assert np.max(np.abs(straight[2:])) > 1.0, straight
    # The bent fit's covariance is finite and covers the tangent's error.
    sd = np.sqrt(np.diag(loc.covariance_at_x1()))
    assert np.all(np.isfinite(sd)) and np.all(np.abs(err) < 3.0 * sd)


@pytest.mark.parametrize("camera", ["left", "right"])
def test_one_camera_gives_the_tangent_of_a_sag_bend(camera):
    """One camera and the known diameter (the riser's usual case when the other camera loses
    it): the elevation is weaker (the distance comes from the edges' small angle), but the
    bend is still read, several times closer than a straight line's lean."""
    err, _ = _bent_localize("sag-down", (camera,))
    straight, _ = _bent_localize("sag-down", (camera,), curvature_sigma_per_m=None)
    assert np.all(np.abs(err[:2]) < 0.015), err
    assert np.all(np.abs(err[2:]) < 0.35), err
    assert abs(err[3]) < 0.2 * abs(straight[3]), (err, straight)


def test_a_straight_pipe_keeps_the_straight_fit():
    """No bend in view: the stretches' planes agree, and the fused axis is the straight fit
    (the curvature would only add noise to the tangent extrapolated to x = 1 m)."""
    truth = PipeLine.from_params(0.15, 1.8, math.radians(4.0), 0.0)
    R_lb = R_level_body(math.radians(10.0), math.radians(-10.0))
    dets = {
        n: _tube_silhouette_pixels(
            n, lambda x: (truth.point_at_x(x), truth.direction), RIG.pipe_radius_m, R_lb, 120
        )
        for n in ("left", "right")
    }
    kw = dict(range_m=None, roll_rad=math.radians(10.0), pitch_rad=math.radians(-10.0))
    bent = Localizer(RAY_RIG).localize(dets, method="fused", **kw)
    straight = Localizer(RAY_RIG, curvature_sigma_per_m=None).localize(dets, method="fused", **kw)
    np.testing.assert_allclose(bent.covariance, straight.covariance, rtol=1e-9)
    np.testing.assert_allclose(bent.line.params(), straight.line.params(), atol=1e-12)
    with pytest.raises(ValueError, match="curvature_sigma_per_m"):
        Localizer(RAY_RIG, curvature_sigma_per_m=-0.1)


def _perturbed_stretches(det: Detection, rng: np.random.Generator, sigma_px: float) -> Detection:
    """Each half of each edge (the localizer's two stretches, by sample count) moved across
    the edge by independent normal offsets at its two ends, linearly in between: the
    line-level noise the bent fit's covariance assumes for every stretch."""
    edges = []
    for e in det.edges:
        pts = e.points_px.copy()
        n = len(pts)
        for lo, hi in ((0, n // 2), (n // 2, n)):
            d = pts[hi - 1] - pts[lo]
            normal = np.array([-d[1], d[0]]) / np.linalg.norm(d)
            s = np.linspace(0.0, 1.0, hi - lo)[:, None]
            o0, o1 = rng.normal(0.0, sigma_px, 2)
            pts[lo:hi] += ((1.0 - s) * o0 + s * o1) * normal
        edges.append(EdgeLine(pts, tuple(pts[0]), tuple(pts[-1])))
    return Detection((edges[0], edges[1]), det.centre, det.confidence)


def test_bent_covariance_matches_monte_carlo_spread():
    """The bent fit's propagated covariance against the spread of 200 noisy localizations of
    the sag bend (seeded), with the noise its model states: each stretch's two ends off by
    ``pixel_sigma`` (small, so that the bend stays significant in every sample)."""
    axis_at, roll_deg, pitch_deg = BENDS["sag-down"]
    roll, pitch = math.radians(roll_deg), math.radians(pitch_deg)
    R_lb = R_level_body(roll, pitch)
    clean = {
        n: _tube_silhouette_pixels(n, axis_at, RIG.pipe_radius_m, R_lb, samples=120)
        for n in ("left", "right")
    }
    sigma_px = 0.05
    loc = Localizer(RAY_RIG, pixel_sigma_px=sigma_px, plane_floor_m=0.0)
    kw = dict(range_m=None, roll_rad=roll, pitch_rad=pitch, method="fused")
    ref = loc.localize(clean, **kw)
    predicted = np.sqrt(np.diag(ref.covariance_at_x1()))
    rng = np.random.default_rng(17)
    samples = []
    for _ in range(200):
        got = loc.localize(
            {n: _perturbed_stretches(d, rng, sigma_px) for n, d in clean.items()}, **kw
        )
        s = got.at_x1
        samples.append([s.y_m, s.z_m, s.theta_deg, s.phi_deg])
    empirical = np.std(np.array(samples), axis=0)
    ratio = empirical / predicted
    assert np.all((ratio > 0.75) & (ratio < 1.33)), (ratio, empirical, predicted)
