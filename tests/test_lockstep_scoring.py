"""`pipetrack sim` scores each frame against the truth at x = 1 m of level (README)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from companion.sim.lockstep import _truth_at_x1
from sitl.scenario import load_scenario
from sitl.simulator import Truth, build_world


def _polyline_distance_m(p: np.ndarray, poly: np.ndarray) -> float:
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))


def test_the_reference_is_the_axis_where_it_crosses_x_1m_on_a_bend() -> None:
    world = build_world(load_scenario("curved"))
    axis = world.target(0.0).axis_ned_m
    # Over the first bend of `curved` (40 m north, turning east), heading along the pipe there.
    i = int(np.argmin(np.abs(axis[:, 0] - 40.0) + 10.0 * (axis[:, 1] > 1.0)))
    k = min(i + 1, len(axis) - 1)
    yaw = math.atan2(axis[k, 1] - axis[i, 1], axis[k, 0] - axis[i, 0])
    position = axis[i] - np.array([0.0, 0.0, 1.7])
    truth = Truth(0.0, position, (0.0, 0.0, yaw), np.zeros(3), np.array([1.0, 0.0, 0.0]),
                  0.0, 1.5, 0.0, 1.5)
    line = _truth_at_x1(SimpleNamespace(world=world), truth)  # type: ignore[arg-type]
    p_level = line.point_at_x(1.0)
    c, s = math.cos(yaw), math.sin(yaw)
    p_world = position + np.array([c * p_level[0] - s * p_level[1],
                                   s * p_level[0] + c * p_level[1], p_level[2]])
    # Its point at x = 1 m lies on the true axis polyline, and its direction is the axis'
    # tangent there (the polyline a millimetre further on is on the line too, to first order).
    assert _polyline_distance_m(p_world, axis) < 1e-6
    ahead = line.point_at_x(1.05)
    p_ahead = position + np.array([c * ahead[0] - s * ahead[1], s * ahead[0] + c * ahead[1],
                                   ahead[2]])
    assert _polyline_distance_m(p_ahead, axis) < 5e-4
