"""Frames, projection and plane geometry against analytic truth and OpenCV."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.geometry.camera import MountedCamera, PinholeCamera
from companion.geometry.frames import (
    Mount,
    R_level_body,
    cross3,
    rot_x,
    rot_y,
    rot_z,
    rotation_from_rpy,
    rpy_from_rotation,
    unit_rows,
)
from companion.geometry.lines import (
    DegenerateGeometryError,
    PipeLine,
    Plane,
    bisector_plane,
    intersect_planes,
)


def _camera(D: tuple[float, ...] = (0, 0, 0, 0, 0)) -> PinholeCamera:
    K = np.array([[500.0, 0, 320.0], [0, 500.0, 240.0], [0, 0, 1.0]])
    return PinholeCamera("test", 640, 480, K, np.array(D, dtype=float))


@pytest.mark.parametrize(
    ("body_point", "pixel"),
    [
        ((2.0, 0.0, 1.400415), (320.000, 240.000)),
        ((2.0, 0.5, 1.400415), (422.394, 240.001)),
        ((2.0, 0.0, 1.0), (320.000, 165.855)),
    ],
)
def test_design_md_projection_vector(body_point, pixel):
    cam = MountedCamera(_camera(), Mount((0.0, 0.0, 0.0), (0.0, -35.0, 0.0)))
    uv = cam.project_body(np.array([body_point]))[0]
    assert uv == pytest.approx(pixel, abs=1.5e-3)


def test_pitch_down_looks_down_and_optical_axes():
    m = Mount((0.0, 0.0, 0.0), (0.0, -35.0, 0.0))
    axis = m.axis_body
    assert axis[2] > 0  # z is down in body: the camera looks down
    assert math.degrees(math.atan2(axis[2], axis[0])) == pytest.approx(35.0)
    # Image right is starboard, image down is (mostly) down for an upright camera.
    R = Mount((0, 0, 0), (0, 0, 0)).R_body_optical
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-12)


def test_echosounder_pointing_down():
    np.testing.assert_allclose(Mount((0, 0, 0), (0, -90, 0)).axis_body, [0, 0, 1], atol=1e-12)


def test_elementary_rotations_are_right_handed():
    np.testing.assert_allclose(rot_z(math.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rot_y(math.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rot_x(math.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-3.0, 3.0),
    st.floats(-1.5, 1.5),
    st.floats(-3.1, 3.1),
)
def test_rpy_round_trip(roll, pitch, yaw):
    R = rotation_from_rpy(roll, pitch, yaw)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert rpy_from_rotation(R) == pytest.approx((roll, pitch, yaw), abs=1e-9)
    # level = world with the heading removed
    np.testing.assert_allclose(rot_z(-yaw) @ R, R_level_body(roll, pitch), atol=1e-12)


def test_distortion_matches_opencv_and_inverts():
    D = (-0.21, 0.05, 0.001, -0.0015, -0.004)
    cam = _camera(D)
    rng = np.random.default_rng(4)
    p = np.column_stack([rng.uniform(-0.5, 0.5, 200), rng.uniform(-0.4, 0.4, 200), np.ones(200)])
    ours = cam.project_optical(p)
    theirs, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), cam.K, np.array(D))
    np.testing.assert_allclose(ours, theirs.reshape(-1, 2), atol=1e-9)
    back = cam.pixels_to_normalized(ours)
    np.testing.assert_allclose(back, p[:, :2], atol=1e-7)


def test_two_planes_meet_in_the_known_line():
    point = np.array([0.0, 0.3, 1.6])
    direction = np.array([0.95, 0.2, 0.05])
    direction /= np.linalg.norm(direction)
    n1 = np.cross(direction, [0.0, 0.0, 1.0])
    n2 = np.cross(direction, [0.0, 1.0, 0.3])
    fit = intersect_planes([Plane.through(point, n1), Plane.through(point, n2)])
    line = fit.line
    np.testing.assert_allclose(line.direction, direction, atol=1e-12)
    np.testing.assert_allclose(np.cross(line.point_m - point, direction), 0.0, atol=1e-12)
    assert fit.rms_residual_m == pytest.approx(0.0, abs=1e-12)


def test_near_parallel_planes_are_reported():
    a = Plane(np.array([0.0, 0.0, 1.0]), 1.0)
    tilt = math.radians(0.5)
    b = Plane(np.array([0.0, math.sin(tilt), math.cos(tilt)]), 1.0)
    with pytest.raises(DegenerateGeometryError, match="from parallel"):
        intersect_planes([a, b], min_angle_deg=2.0)
    assert intersect_planes([a, b], min_angle_deg=0.1).min_angle_deg == pytest.approx(0.5)


def test_bisector_of_tangent_planes_contains_the_axis():
    # Cylinder axis along x at (y, z) = (0.4, 1.5), radius 0.2, seen from the origin.
    c, r = np.array([0.4, 1.5]), 0.2
    dist = float(np.linalg.norm(c))
    half = math.asin(r / dist)
    base = math.atan2(c[1], c[0])
    planes = []
    for sign in (+1, -1):
        ang = base + sign * half
        # tangent plane contains the x axis direction and the ray at angle `ang` in the y-z plane
        ray = np.array([0.0, math.cos(ang), math.sin(ang)])
        planes.append(Plane.through(np.zeros(3), np.cross([1.0, 0.0, 0.0], ray)))
    bis = bisector_plane(planes[0], planes[1], np.array([5.0, 0.4, 1.5]))
    for x in (0.0, 3.0):
        assert bis.signed_distance_m(np.array([x, 0.4, 1.5])) == pytest.approx(0.0, abs=1e-12)


def test_pipe_summary_at_x1():
    line = PipeLine.make(np.array([3.0, 0.5, 2.0]), np.array([-1.0, -0.1, -0.02]))
    assert line.direction[0] > 0
    s = line.summary_at(1.0)
    # direction (1, 0.1, 0.02): y and z change by 0.1 and 0.02 per metre of x
    assert s.y_m == pytest.approx(0.5 - 2.0 * 0.1)
    assert s.z_m == pytest.approx(2.0 - 2.0 * 0.02)
    assert s.theta_deg == pytest.approx(math.degrees(math.atan2(0.1, 1.0)))
    assert s.phi_deg == pytest.approx(math.degrees(math.atan2(0.02, math.hypot(1.0, 0.1))))
    y0, z0, th, ph = line.params()
    again = PipeLine.from_params(y0, z0, th, ph)
    np.testing.assert_allclose(again.point_at_x(1.0), line.point_at_x(1.0), atol=1e-12)


def test_two_plane_closed_form_agrees_with_the_least_squares_route():
    # Two planes take the closed form; equal weights send the same pair through the SVD and
    # least squares of the general case, which must find the same line, angle and residual.
    rng = np.random.default_rng(7)
    for _ in range(50):
        point = rng.normal(size=3)
        direction = np.array([1.0, *rng.normal(scale=0.3, size=2)])
        planes = [Plane.through(point, np.cross(direction, rng.normal(size=3))) for _ in range(2)]
        try:
            closed = intersect_planes(planes, min_angle_deg=2.0)
        except DegenerateGeometryError:
            with pytest.raises(DegenerateGeometryError):
                intersect_planes(planes, weights=[1.0, 1.0], min_angle_deg=2.0)
            continue
        general = intersect_planes(planes, weights=[1.0, 1.0], min_angle_deg=2.0)
        np.testing.assert_allclose(closed.line.direction, general.line.direction, atol=1e-12)
        np.testing.assert_allclose(closed.line.point_m, general.line.point_m, atol=1e-9)
        assert closed.min_angle_deg == pytest.approx(general.min_angle_deg, abs=1e-9)
        assert closed.rms_residual_m == pytest.approx(0.0, abs=1e-12)


def test_cross3_and_unit_rows_are_the_textbook_operations():
    a, b = np.array([1.0, 2.0, 3.0]), np.array([-2.0, 0.5, 4.0])
    # Hand-expanded determinant: (2*4 - 3*0.5, 3*(-2) - 1*4, 1*0.5 - 2*(-2)).
    np.testing.assert_array_equal(cross3(a, b), [6.5, -10.0, 4.5])
    rows = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, -2.0], [1.0, 2.0, 2.0]])
    expected = [[0.6, 0.8, 0.0], [0.0, 0.0, -1.0], [1 / 3, 2 / 3, 2 / 3]]
    np.testing.assert_allclose(unit_rows(rows), expected, atol=1e-15)
