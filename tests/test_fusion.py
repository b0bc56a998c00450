"""The axis least squares (companion.localization.fusion) against a known axis.

Constraints are built from a true axis by geometry alone (planes that contain it, planes
tangent to a cylinder around it, its depth, its elevation), so the fit must return that axis;
with noise of the stated standard deviations added, the spread of many fits must match the
covariance the fit reports (first-order propagation is exact for small noise).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.geometry.lines import DegenerateGeometryError, PipeLine, Plane
from companion.localization.fusion import (
    AxisConstraint,
    depth_constraint,
    fit_axis,
    level_constraint,
    plane_constraints,
)

TRUE = (0.12, 1.65, math.radians(4.0), math.radians(1.5))  # y0, z0, theta, phi
RADIUS_M = 0.15


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _normals(line: PipeLine) -> list[np.ndarray]:
    """Four unit normals perpendicular to the axis, at different angles around it."""
    d = line.direction
    e1 = _unit(np.cross(d, [0.0, 0.0, 1.0]))
    e2 = np.cross(d, e1)
    return [_unit(math.cos(a) * e1 + math.sin(a) * e2) for a in (0.3, 1.2, 2.0, 2.9)]


def _constraints(line: PipeLine, sigma_m: float, kind: str) -> list[AxisConstraint]:
    """Each normal's plane, at two stretches of the axis (x = 0.5 and 2.0 m): containing the
    axis ("plane"), or one radius from it with the axis on its positive side ("tangent")."""
    out = []
    for n in _normals(line):
        for x in (0.5, 2.0):
            p = line.point_at_x(x)
            offset = float(n @ p) - (RADIUS_M if kind == "tangent" else 0.0)
            out.append(AxisConstraint(kind, x, sigma_m, normal=n, offset_m=offset))
    return out


@pytest.mark.parametrize("kind", ["plane", "tangent"])
def test_exact_constraints_give_the_axis_back(kind: str) -> None:
    truth = PipeLine.from_params(*TRUE)
    start = PipeLine.from_params(0.3, 1.4, math.radians(-3.0), math.radians(4.0))
    fit = fit_axis(_constraints(truth, 0.002, kind), start, radius_m=RADIUS_M)
    np.testing.assert_allclose(fit.line.params(), TRUE, atol=1e-9)
    assert fit.chi2 < 1e-12
    assert fit.dof == 8 - 4


def test_free_radius_is_measured_by_tangent_planes() -> None:
    truth = PipeLine.from_params(*TRUE)
    fit = fit_axis(
        _constraints(truth, 0.002, "tangent"),
        truth,
        radius_m=0.2,  # a wrong prior, loosely held: the planes measure 0.15 m
        radius_sigma_m=1.0,
    )
    assert fit.radius_m == pytest.approx(RADIUS_M, abs=1e-4)


def test_depth_and_level_pin_what_one_plane_leaves_free() -> None:
    # One camera's bisector plane (vertical, containing the axis) leaves z and phi free; the
    # echo sounder's depth and the level-floor assumption fix them.
    truth = PipeLine.from_params(0.1, 1.7, math.radians(5.0), 0.0)
    d = truth.direction
    n = _unit(np.cross(d, [0.0, 0.0, 1.0]))
    plane = [
        AxisConstraint("plane", x, 0.002, normal=n, offset_m=float(n @ truth.point_at_x(x)))
        for x in (0.5, 2.0)
    ]
    with pytest.raises(DegenerateGeometryError):
        fit_axis(plane, truth, radius_m=RADIUS_M)
    depth = depth_constraint(0.3, float(truth.point_at_x(0.3)[2]), 0.01)
    fit = fit_axis([*plane, depth, level_constraint(0.01)], PipeLine.from_params(0, 1, 0, 0.1),
                   radius_m=RADIUS_M)
    np.testing.assert_allclose(fit.line.params(), truth.params(), atol=1e-9)


def test_covariance_matches_the_spread_of_noisy_fits() -> None:
    rng = np.random.default_rng(5)
    truth = PipeLine.from_params(*TRUE)
    sigma_m = 0.003
    exact = _constraints(truth, sigma_m, "tangent")
    exact.append(depth_constraint(0.8, float(truth.point_at_x(0.8)[2]), 0.01))
    reported = fit_axis(exact, truth, radius_m=RADIUS_M).covariance
    estimates = []
    for _ in range(400):
        noisy = [
            AxisConstraint(
                c.kind, c.x_m, c.sigma, normal=c.normal,
                offset_m=c.offset_m + (rng.normal(0.0, c.sigma) if c.normal is not None else 0.0),
                value=c.value + (rng.normal(0.0, c.sigma) if c.kind == "depth" else 0.0),
            )
            for c in exact
        ]
        estimates.append(fit_axis(noisy, truth, radius_m=RADIUS_M).line.params())
    empirical = np.cov(np.array(estimates).T)
    # 400 samples: a variance is estimated to about +-7 % (1 sigma); allow 25 %.
    np.testing.assert_allclose(np.diag(empirical), np.diag(reported), rtol=0.25)
    corr_e = empirical / np.sqrt(np.outer(np.diag(empirical), np.diag(empirical)))
    corr_r = reported / np.sqrt(np.outer(np.diag(reported), np.diag(reported)))
    np.testing.assert_allclose(corr_e, corr_r, atol=0.15)


def test_huber_weights_limit_one_bad_depth() -> None:
    truth = PipeLine.from_params(*TRUE)
    good = _constraints(truth, 0.002, "tangent")
    bad = depth_constraint(0.8, float(truth.point_at_x(0.8)[2]) + 0.5, 0.01)  # 50 sigma off
    plain = fit_axis([*good, bad], truth, radius_m=RADIUS_M)
    robust = fit_axis([*good, bad], truth, radius_m=RADIUS_M, huber_k=1.5)
    z_true = float(truth.point_at_x(1.0)[2])
    err_plain = abs(float(plain.line.point_at_x(1.0)[2]) - z_true)
    err_robust = abs(float(robust.line.point_at_x(1.0)[2]) - z_true)
    assert err_robust < 0.5 * err_plain


def test_an_unknown_constraint_kind_is_an_error() -> None:
    truth = PipeLine.from_params(*TRUE)
    with pytest.raises(ValueError, match="unknown constraint kind"):
        fit_axis([AxisConstraint("sideways", 0.0, 1.0)], truth, radius_m=RADIUS_M)


# -- a bent axis ---------------------------------------------------------------------------
#: Curvatures (d2y/dx2, d2z/dx2) of the bent test axis, 1/m: a lay curve of 33 m radius and
#: a sag bend of 25 m (a riser near touchdown turns its elevation by ~2.3 deg per metre).
KAPPA = (0.03, -0.04)


def _bent_point(x: float, kappa: tuple[float, float] = KAPPA) -> np.ndarray:
    """The bent test axis at level x: the tangent line TRUE at x = 1 m plus half the
    curvatures times (x - 1)^2 in y and z."""
    line = PipeLine.from_params(*TRUE)
    u = x - 1.0
    return line.point_at_x(x) + 0.5 * u * u * np.array([0.0, *kappa])


def _bent_tangent(x: float) -> np.ndarray:
    a = PipeLine.from_params(*TRUE).direction
    return _unit(a / a[0] + (x - 1.0) * np.array([0.0, *KAPPA]))


def _around(tangent: np.ndarray) -> list[np.ndarray]:
    """Four unit normals perpendicular to ``tangent``, at different angles around it."""
    e1 = _unit(np.cross(tangent, [0.0, 0.0, 1.0]))
    e2 = np.cross(tangent, e1)
    return [_unit(math.cos(a) * e1 + math.sin(a) * e2) for a in (0.3, 1.2, 2.0, 2.9)]


def _bent_constraints(sigma_m: float) -> list[AxisConstraint]:
    """Planes tangent to the tube around the bent axis (the axis one radius inside), each
    touching it at one x between 0.8 and 4 m (what one short stretch of an edge sees)."""
    out = []
    for x in (0.8, 1.6, 2.4, 3.2, 4.0):
        p = _bent_point(x)
        for n in _around(_bent_tangent(x)):
            out.append(
                AxisConstraint("tangent", x, sigma_m, normal=n, offset_m=float(n @ p) - RADIUS_M)
            )
    return out


def test_a_bent_axis_is_fitted_as_its_tangent_at_x1() -> None:
    start = PipeLine.from_params(0.3, 1.4, math.radians(-3.0), math.radians(4.0))
    fit = fit_axis(_bent_constraints(0.002), start, radius_m=RADIUS_M, curvature_sigma_per_m=10.0)
    # The tangent line at x = 1 m, and the curvatures, as built (a weak prior: exact).
    np.testing.assert_allclose(fit.line.params(), TRUE, atol=1e-6)
    np.testing.assert_allclose(fit.curvature_per_m, KAPPA, atol=1e-6)
    assert fit.curvature_covariance is not None and fit.curvature_covariance.shape == (2, 2)
    # A straight fit of the same planes leans toward the mean direction of the stretch.
    straight = fit_axis(_bent_constraints(0.002), start, radius_m=RADIUS_M)
    assert abs(straight.line.params()[3] - TRUE[3]) > math.radians(2.0)


def test_a_stretch_plane_is_compared_with_the_chord_of_the_bend() -> None:
    """A plane fitted to a stretch of a bent pipe's edge is tangent to the tube around the
    axis' chord over that stretch (its least-squares line), not to the axis at the
    stretch's ends; with ``chord_half_m`` the fit models that, here against chords found
    by numpy's polyfit on the bent axis (densely sampled: the continuous chord)."""

    def chord_constraints(with_chord: bool) -> list[AxisConstraint]:
        out = []
        for lo, hi in ((0.8, 2.0), (2.0, 3.2), (1.4, 2.6), (2.6, 4.0)):
            xs = np.linspace(lo, hi, 20001)
            pts = np.array([_bent_point(x) for x in xs])
            fy, fz = np.polyfit(xs, pts[:, 1], 1), np.polyfit(xs, pts[:, 2], 1)

            def chord(x: float, fy=fy, fz=fz) -> np.ndarray:
                return np.array([x, np.polyval(fy, x), np.polyval(fz, x)])

            d = _unit(chord(1.0) - chord(0.0))
            for n in _around(d):
                for x in (lo, hi):
                    out.append(
                        AxisConstraint(
                            "tangent",
                            x,
                            0.002,
                            normal=n,
                            offset_m=float(n @ chord(x)) - RADIUS_M,
                            chord_half_m=0.5 * (hi - lo) if with_chord else 0.0,
                        )
                    )
        return out

    truth = PipeLine.from_params(*TRUE)
    fit = fit_axis(chord_constraints(True), truth, radius_m=RADIUS_M, curvature_sigma_per_m=10.0)
    np.testing.assert_allclose(fit.line.params(), TRUE, atol=1e-6)
    np.testing.assert_allclose(fit.curvature_per_m, KAPPA, atol=1e-6)
    # Compared with the axis at the stretch ends instead, the chords read as a weaker bend
    # and a shifted axis.
    naive = fit_axis(chord_constraints(False), truth, radius_m=RADIUS_M, curvature_sigma_per_m=10.0)
    assert abs(naive.line.point_at_x(1.0)[2] - truth.point_at_x(1.0)[2]) > 0.002


def test_bent_covariance_matches_the_spread_of_noisy_fits() -> None:
    rng = np.random.default_rng(7)
    truth = PipeLine.from_params(*TRUE)
    sigma_m = 0.003
    exact = _bent_constraints(sigma_m)
    exact.append(depth_constraint(0.8, float(_bent_point(0.8)[2]), 0.01))

    def noisy_fits(kappa_sigma: float) -> tuple[np.ndarray, np.ndarray]:
        reported = fit_axis(exact, truth, radius_m=RADIUS_M, curvature_sigma_per_m=kappa_sigma)
        estimates = []
        for _ in range(400):
            noisy = [
                AxisConstraint(
                    c.kind,
                    c.x_m,
                    c.sigma,
                    normal=c.normal,
                    offset_m=c.offset_m
                    + (rng.normal(0.0, c.sigma) if c.normal is not None else 0.0),
                    value=c.value + (rng.normal(0.0, c.sigma) if c.kind == "depth" else 0.0),
                )
                for c in exact
            ]
            fit = fit_axis(noisy, truth, radius_m=RADIUS_M, curvature_sigma_per_m=kappa_sigma)
            estimates.append(fit.line.params())
        return np.cov(np.array(estimates).T), reported.covariance

    # A weak prior: the covariance is the estimator's (400 samples: +-7 %; allow 25 %).
    empirical, reported = noisy_fits(10.0)
    np.testing.assert_allclose(np.diag(empirical), np.diag(reported), rtol=0.25)
    corr_e = empirical / np.sqrt(np.outer(np.diag(empirical), np.diag(empirical)))
    corr_r = reported / np.sqrt(np.outer(np.diag(reported), np.diag(reported)))
    np.testing.assert_allclose(corr_e, corr_r, atol=0.15)
    # The localizer's prior (0.2 /m) pulls the curvatures toward zero: the reported
    # (posterior) variances then bound the estimator's from above, never below.
    empirical, reported = noisy_fits(0.2)
    assert np.all(np.diag(empirical) < 1.25 * np.diag(reported))


def test_a_curvature_prior_must_be_positive() -> None:
    truth = PipeLine.from_params(*TRUE)
    with pytest.raises(ValueError, match="curvature_sigma_per_m"):
        fit_axis(_bent_constraints(0.002), truth, radius_m=RADIUS_M, curvature_sigma_per_m=0.0)


def test_planes_through_one_centre_share_their_two_points() -> None:
    # Two planes through the camera centre: the constraints of both at once are each plane's
    # own, in order (the stretch ends depend on the line and the rays, not on the plane).
    line = PipeLine.from_params(*TRUE)
    centre = np.array([0.0, 0.1, 0.0])
    end_rays = np.array([_unit(line.point_at_x(x) - centre) for x in (1.5, 3.5)])
    planes = [Plane.through(centre, n) for n in _normals(line)[:2]]
    both = plane_constraints(planes, centre, line, end_rays, 0.002, kind="tangent")
    one_by_one = [
        c
        for p in planes
        for c in plane_constraints(p, centre, line, end_rays, 0.002, kind="tangent")
    ]
    assert len(both) == len(one_by_one) == 4
    for a, b in zip(both, one_by_one, strict=True):
        assert (a.kind, a.x_m, a.sigma, a.offset_m) == (b.kind, b.x_m, b.sigma, b.offset_m)
        np.testing.assert_array_equal(a.normal, b.normal)
    # The two points are where the end rays pass the axis (here: through it), at x 1.5 and 3.5.
    assert [c.x_m for c in both] == pytest.approx([1.5, 3.5, 1.5, 3.5], abs=1e-9)
