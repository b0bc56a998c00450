"""The echo sounder's first-return model against ray geometry worked out by hand.

Setting for every case: the transducer at the level-frame origin, the candidate axis the
horizontal line y = y0, z = z in the camera plane y = y0 (normal +y), the floor one radius below
the axis. The root z of "predicted first return = measured range" then has closed forms.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.geometry.lines import DegenerateGeometryError, Plane
from companion.localization.echo_model import (
    _linspace,
    axis_depth_roots,
    cone_rays,
    pick_axis_depth,
    predicted_range_m,
    solve_axis_depth,
)

ORIGIN = np.zeros(3)
DOWN = np.array([0.0, 0.0, 1.0])
RADIUS_M = 0.15


def _plane(y0_m: float) -> Plane:
    return Plane(np.array([0.0, 1.0, 0.0]), y0_m)


@pytest.mark.parametrize("range_m", [0.6, 1.7, 4.2])
def test_single_ray_beside_the_pipe_sees_the_floor(range_m: float) -> None:
    # The vertical ray passes 0.5 m beside a 0.15 m radius pipe: it meets the floor at z + r.
    z = solve_axis_depth(range_m, _plane(0.5), ORIGIN, DOWN[None, :], RADIUS_M)
    assert z == pytest.approx(range_m - RADIUS_M, abs=1e-6)


@pytest.mark.parametrize("y0_m", [0.0, 0.05, 0.12])
def test_single_ray_over_the_pipe_sees_its_surface(y0_m: float) -> None:
    # The ray at lateral offset y0 meets the cylinder sqrt(r^2 - y0^2) above the axis.
    range_m = 1.5
    z = solve_axis_depth(range_m, _plane(y0_m), ORIGIN, DOWN[None, :], RADIUS_M)
    assert z == pytest.approx(range_m + math.sqrt(RADIUS_M**2 - y0_m**2), abs=1e-6)


def test_wide_cone_over_the_floor_returns_along_its_axis() -> None:
    # A vertical cone over a flat floor: the shortest ray to a horizontal plane is the vertical
    # one, whatever the cone's width.
    rays = cone_rays(DOWN, 20.0)
    z = solve_axis_depth(2.0, _plane(3.0), ORIGIN, rays, RADIUS_M)
    assert z == pytest.approx(2.0 - RADIUS_M, abs=1e-6)


def test_tilted_cone_returns_along_its_most_vertical_ray() -> None:
    # Pitched 30 deg with a 20 deg beam: the nearest floor return is on the ring's edge closest
    # to vertical, at h / cos(30 - 10 deg) if that edge ray is sampled, so the root is the
    # height h = range * cos(angle of the most vertical sampled ray) below the transducer.
    axis = np.array([math.sin(math.radians(30.0)), 0.0, math.cos(math.radians(30.0))])
    rays = cone_rays(axis, 20.0)
    cos_best = float(rays[:, 2].max())
    assert cos_best == pytest.approx(math.cos(math.radians(20.0)), abs=1e-3)
    range_m = 2.5
    z = solve_axis_depth(range_m, _plane(4.0), ORIGIN, rays, RADIUS_M)
    assert z + RADIUS_M == pytest.approx(range_m * cos_best, abs=1e-6)


def test_prediction_is_the_nearest_surface_for_each_depth() -> None:
    depths = np.array([0.5, 1.0, 2.0])
    got = predicted_range_m(depths, _plane(0.0), ORIGIN, DOWN[None, :], RADIUS_M)
    np.testing.assert_allclose(got, depths - RADIUS_M, atol=1e-12)  # the pipe's top


def test_a_range_no_depth_explains_is_degenerate() -> None:
    with pytest.raises(DegenerateGeometryError, match="no pipe depth"):
        solve_axis_depth(0.0, _plane(0.5), ORIGIN, DOWN[None, :], RADIUS_M)


def test_a_horizontal_camera_plane_is_degenerate() -> None:
    with pytest.raises(DegenerateGeometryError, match="horizontal"):
        solve_axis_depth(1.0, Plane(DOWN, 1.0), ORIGIN, DOWN[None, :], RADIUS_M)


@pytest.mark.parametrize("y0_m", [0.05, 0.12, 0.2, 0.35])
def test_root_matches_a_dense_bisection_across_ray_changes(y0_m: float) -> None:
    # A full 20 deg cone beside and over the pipe's shoulder: the first return switches
    # between rays (and between pipe and floor) as the depth changes, so the residual has
    # kinks. A 200-step bisection of the same residual (one depth per evaluation) is the
    # reference; the solver's few vectorised rounds must land within a millimetre of it.
    rays = cone_rays(DOWN, 20.0)
    plane = _plane(y0_m)
    z_true = 2.3
    range_m = float(predicted_range_m(np.array([z_true]), plane, ORIGIN, rays, RADIUS_M)[0])

    def f(z: float) -> float:
        return float(predicted_range_m(np.array([z]), plane, ORIGIN, rays, RADIUS_M)[0]) - range_m

    lo, hi = z_true - 0.05, z_true + 0.05
    assert f(lo) < 0.0 < f(hi)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) < 0.0 else (lo, mid)
    z = solve_axis_depth(range_m, plane, ORIGIN, rays, RADIUS_M, prior_z_m=z_true)
    assert z == pytest.approx(0.5 * (lo + hi), abs=1e-3)
    assert z == pytest.approx(z_true, abs=1e-3)


def test_roots_are_found_then_picked_by_the_prior() -> None:
    # The vertical ray over the axis (y0 = 0) meets the pipe's top first: the axis is one
    # radius below the range. Beside the pipe (y0 = 0.5 m > r) it meets the floor: the axis is
    # one radius above it. One root each.
    range_m = 1.2
    over = axis_depth_roots(range_m, _plane(0.0), ORIGIN, DOWN[None, :], RADIUS_M)
    beside = axis_depth_roots(range_m, _plane(0.5), ORIGIN, DOWN[None, :], RADIUS_M)
    assert over == pytest.approx([range_m + RADIUS_M], abs=1e-6)
    assert beside == pytest.approx([range_m - RADIUS_M], abs=1e-6)
    # Picking: nearest the prior, else the deepest; none is an error.
    assert pick_axis_depth([1.0, 2.0, 3.0], range_m, 1.8) == 2.0
    assert pick_axis_depth([1.0, 2.0, 3.0], range_m, None) == 3.0
    with pytest.raises(DegenerateGeometryError, match="no pipe depth"):
        pick_axis_depth([], range_m, None)


def test_linspace_is_numpys() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        lo = float(rng.uniform(-5.0, 5.0))
        hi = lo + float(rng.uniform(0.0, 5.0))
        for n in (2, 17, 32):
            np.testing.assert_array_equal(_linspace(lo, hi, n), np.linspace(lo, hi, n))
