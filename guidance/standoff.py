"""The standoff above a riser from the range sensors, through camera outages.

Over a riser's buoyancy modules the cameras lose the riser (the modules fill the view) while
the vehicle still has to hold its standoff above a riser that bends and sways. Seed 001 takes
the standoff from its sonar's shortest beam; here the down-looking echo sounder measures it
(over the riser, and over a module's top, which is nearer), the forward-looking one sees the
riser where it rises ahead, and the camera track gives the height and the slope while it has
the riser. :class:`RiserProfile` fuses them in a two-state Kalman filter on the depth of the
riser's top under the vehicle:

    state  [z_top_m, grade]    depth (m, down positive, any fixed datum) of the top of the
                               riser under the vehicle, and its change per metre travelled
                               along the riser's horizontal direction (= the model's tan_phi)
    predict over a horizontal advance ds (m) along the riser, in dt (s):
           z_top += grade * ds;   grade: random walk, q_grade^2 |ds| (the riser's bends);
           z_top: random walk, q_depth^2 dt (sway and heave of the riser)
    update with a depth measurement z (m) of standard deviation sigma, gated at gate_sigma
           (innovations beyond are rejected: a module's top, a miss onto the seafloor)
    update with a grade measurement (the tracked axis' slope)

The height above the riser's top is then ``z_top - vehicle_depth``. Pure numerics.

:func:`ray_cylinder_range_m`, :func:`cone_range_m` and :func:`depth_shift_for_range_m` give
the geometry of an echo sounder's range to a cylinder (a beam cone, the tracked axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = [
    "RiserProfile",
    "RiserProfileConfig",
    "cone_range_m",
    "cone_rays",
    "depth_shift_for_range_m",
    "ray_cylinder_range_m",
]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class RiserProfileConfig:
    """Noise and gating of :class:`RiserProfile`.

    :param q_depth_mps: random walk of the top's depth per sqrt(s) (m/sqrt(s)): the riser's
        own vertical motion.
    :param q_grade_per_sqrt_m: random walk of the grade per sqrt(m) travelled: its bends
        (a sag or hog bend of radius 30 m changes the grade by 1/30 per metre).
    :param gate_sigma: measurements whose innovation exceeds this many standard deviations
        are rejected.
    :param initial_sigma_m, initial_grade_sigma: the first estimate's uncertainty.
    :raises ValueError: on non-positive values.
    """

    q_depth_mps: float = 0.01
    q_grade_per_sqrt_m: float = 0.03
    gate_sigma: float = 3.0
    initial_sigma_m: float = 0.3
    initial_grade_sigma: float = 0.3

    def __post_init__(self) -> None:
        for name in ("q_depth_mps", "q_grade_per_sqrt_m", "gate_sigma", "initial_sigma_m",
                     "initial_grade_sigma"):  # fmt: skip
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")


class RiserProfile:
    """Two-state Kalman filter on the riser top's depth under the vehicle (module docstring).

    :ivar initialized: a first depth has been taken.
    :ivar accepted, rejected: depth measurements taken and gated out.
    """

    def __init__(self, config: RiserProfileConfig | None = None) -> None:
        self.config = RiserProfileConfig() if config is None else config
        self.x: FloatArray = np.zeros(2)
        self.P: FloatArray = np.zeros((2, 2))
        self.initialized = False
        self.accepted = 0
        self.rejected = 0

    def reset(self) -> None:
        """Forget the riser (a new target)."""
        self.initialized = False
        self.x[:] = 0.0
        self.P[:] = 0.0

    @property
    def depth_m(self) -> float:
        """Estimated depth of the riser's top under the vehicle (m)."""
        return float(self.x[0])

    @property
    def grade(self) -> float:
        """Estimated grade ``d z_top / d s`` (positive: the riser descends ahead)."""
        return float(self.x[1])

    @property
    def sigma_m(self) -> float:
        """Standard deviation of :attr:`depth_m` (m); inf before the first depth."""
        return math.sqrt(max(0.0, float(self.P[0, 0]))) if self.initialized else math.inf

    def predict(self, advance_m: float, dt_s: float) -> None:
        """Carry the estimate over a horizontal advance ``advance_m`` along the riser's
        direction (m, negative when backing) taking ``dt_s`` seconds."""
        if not self.initialized or not (math.isfinite(advance_m) and math.isfinite(dt_s)):
            return
        cfg = self.config
        F = np.array([[1.0, advance_m], [0.0, 1.0]])
        Q = np.diag([cfg.q_depth_mps**2 * max(dt_s, 0.0),
                     cfg.q_grade_per_sqrt_m**2 * abs(advance_m)])  # fmt: skip
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + Q

    def update_depth(self, depth_m: float, sigma_m: float, *, gate: bool = True) -> bool:
        """Take a measurement of the top's depth (m) with standard deviation ``sigma_m``.

        The first one initializes the filter (with ``initial_grade_sigma`` on a zero grade,
        unless :meth:`update_grade` came first). Returns False when it was gated out (or not
        finite).
        """
        if not (math.isfinite(depth_m) and math.isfinite(sigma_m) and sigma_m > 0.0):
            return False
        cfg = self.config
        if not self.initialized:
            self.x = np.array([depth_m, self.x[1]])
            g_var = self.P[1, 1] if self.P[1, 1] > 0.0 else cfg.initial_grade_sigma**2
            self.P = np.diag([sigma_m**2, g_var])
            self.initialized = True
            self.accepted += 1
            return True
        innovation = depth_m - self.x[0]
        s = self.P[0, 0] + sigma_m**2
        if gate and innovation**2 > cfg.gate_sigma**2 * s:
            self.rejected += 1
            return False
        k = self.P[:, 0] / s
        self.x = self.x + k * innovation
        self.P = self.P - np.outer(k, self.P[0, :])
        self.P = 0.5 * (self.P + self.P.T)
        self.accepted += 1
        return True

    def update_grade(self, grade: float, sigma: float) -> None:
        """Take a measurement of the grade (the tracked axis' ``tan_phi``)."""
        if not (math.isfinite(grade) and math.isfinite(sigma) and sigma > 0.0):
            return
        if not self.initialized:
            # Remember it for the first depth (the grade alone fixes no depth).
            self.x[1] = grade
            self.P = np.diag([0.0, sigma**2])
            return
        innovation = grade - self.x[1]
        s = self.P[1, 1] + sigma**2
        k = self.P[:, 1] / s
        self.x = self.x + k * innovation
        self.P = self.P - np.outer(k, self.P[1, :])
        self.P = 0.5 * (self.P + self.P.T)


def ray_cylinder_range_m(
    origin: npt.ArrayLike,
    direction: npt.ArrayLike,
    axis_point: npt.ArrayLike,
    axis_direction: npt.ArrayLike,
    radius_m: float,
) -> float | None:
    """Distance along a ray to the surface of an infinite cylinder, or None if it misses.

    :param origin, direction: the ray (any frame; ``direction`` need not be unit).
    :param axis_point, axis_direction: the cylinder's axis in the same frame.
    :param radius_m: its radius (m).
    :returns: the nearest non-negative distance (m, in units of a unit ``direction``); None
        when the ray misses, starts inside, or the input is degenerate.
    """
    o = np.asarray(origin, dtype=np.float64)
    e = np.asarray(direction, dtype=np.float64)
    p = np.asarray(axis_point, dtype=np.float64)
    a = np.asarray(axis_direction, dtype=np.float64)
    ne, na = float(np.linalg.norm(e)), float(np.linalg.norm(a))
    if ne == 0.0 or na == 0.0:
        return None
    e, a = e / ne, a / na
    # Components perpendicular to the axis: |w + t f|^2 = R^2.
    w = (o - p) - float((o - p) @ a) * a
    f = e - float(e @ a) * a
    A, B, C = float(f @ f), 2.0 * float(w @ f), float(w @ w) - radius_m**2
    if C <= 0.0 or A < 1e-12:
        return None  # inside the cylinder, or the ray is parallel to it
    disc = B * B - 4.0 * A * C
    if disc < 0.0:
        return None
    t = (-B - math.sqrt(disc)) / (2.0 * A)
    return t if t >= 0.0 else None


def cone_rays(axis: npt.ArrayLike, half_angle_rad: float, n: int = 8) -> FloatArray:
    """The beam's axis and ``n`` rays on its cone at ``half_angle_rad``, unit, shape (n+1, 3)."""
    e = np.asarray(axis, dtype=np.float64)
    e = e / float(np.linalg.norm(e))
    # Two unit vectors perpendicular to the axis.
    helper = np.array([0.0, 0.0, 1.0]) if abs(e[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(e, helper)
    u /= float(np.linalg.norm(u))
    v = np.cross(e, u)
    phi = 2.0 * np.pi * np.arange(n) / n
    c, s = math.cos(half_angle_rad), math.sin(half_angle_rad)
    ring = c * e[None, :] + s * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v)
    out: FloatArray = np.vstack([e, ring])
    return out


def cone_range_m(
    origin: npt.ArrayLike,
    rays: npt.ArrayLike,
    axis_point: npt.ArrayLike,
    axis_direction: npt.ArrayLike,
    radius_m: float,
) -> float:
    """Nearest return among ``rays`` (from :func:`cone_rays`) on a cylinder (m); inf if none
    hits (an echo sounder reports the nearest return inside its beam)."""
    o = np.asarray(origin, dtype=np.float64)
    E = np.asarray(rays, dtype=np.float64)
    p = np.asarray(axis_point, dtype=np.float64)
    a = np.asarray(axis_direction, dtype=np.float64)
    a = a / float(np.linalg.norm(a))
    # ray_cylinder_range_m for every ray at once.
    w = (o - p) - float((o - p) @ a) * a
    F = E - (E @ a)[:, None] * a[None, :]
    A = np.einsum("ij,ij->i", F, F)
    B = 2.0 * (F @ w)
    C = float(w @ w) - radius_m**2
    if C <= 0.0:
        return math.inf
    disc = B * B - 4.0 * A * C
    ok = (disc >= 0.0) & (A > 1e-12)
    if not np.any(ok):
        return math.inf
    t = (-B[ok] - np.sqrt(disc[ok])) / (2.0 * A[ok])
    t = t[t >= 0.0]
    return float(t.min()) if t.size else math.inf


def depth_shift_for_range_m(
    range_m: float,
    origin: npt.ArrayLike,
    rays: npt.ArrayLike,
    axis_point: npt.ArrayLike,
    axis_direction: npt.ArrayLike,
    radius_m: float,
    *,
    shift_min_m: float,
    shift_max_m: float,
    tol_m: float = 1e-3,
) -> float | None:
    """How far (m, down positive) the cylinder must move vertically for the nearest return
    in the beam to lie at ``range_m``: an echo sounder's range to the followed riser, turned
    into a correction of the riser's depth (frames with z down: the level frame).

    Bisection over ``[shift_min_m, shift_max_m]``: lowering the cylinder lengthens the range
    (the shifts must keep it below the sounder). Returns None when the range is shorter than
    the nearest the cylinder can be within the bounds (a return from something else, above
    it) or longer than the farthest.
    """
    if not (math.isfinite(range_m) and range_m > 0.0):
        return None
    p = np.asarray(axis_point, dtype=np.float64)
    z = np.array([0.0, 0.0, 1.0])

    def excess(shift_m: float) -> float:
        return cone_range_m(origin, rays, p + shift_m * z, axis_direction, radius_m) - range_m

    lo, hi = float(shift_min_m), float(shift_max_m)
    if excess(lo) > 0.0 or excess(hi) < 0.0:
        return None
    while hi - lo > tol_m:
        mid = 0.5 * (lo + hi)
        if excess(mid) < 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
