"""Scripted SITL recordings with exact truth, for ``pipetrack eval`` and the perception bench.

A *pass* (:class:`ScenarioPass`) flies the vehicle along the scenario's target pipe (its
first pipe, else its riser: :meth:`sitl.world.World.target`) instead of letting the guidance
fly it, so every detector and method sees the same frames and the attitude is exactly what the
issue asks for: roll and pitch oscillating +-10 deg. At time ``t`` the vehicle is over the
point of the pipe axis at arc length ``s0 + v t`` (``v``: the mission's speed, travelling
the way the scenario's vehicle starts heading; ``s0``: one metre past the axis point nearest
the scenario's start), ``offset_m + sway_m sin(2 pi t / sway_period_s)`` to starboard of it,
at the mission's standoff above the pipe top (+- ``heave_m``), heading along the pipe's
horizontal direction there plus ``yaw_deg sin(...)``, with roll ``roll_deg sin(...)`` and
pitch ``pitch_deg sin(...)`` (:class:`PassSpec`; incommensurate periods, so frames do not
repeat). On the ``straight`` scenario this is :func:`pass_pose`, the pass of
``pipetrack bench perception``.

:func:`record_pass` renders every camera of the rig at the scenario's optics (water, seafloor
texture, lamps, seeded noise: :class:`sitl.simulator.Simulator` builds them), and records,
per frame (:class:`StereoSample`):

- the renderer's exact truth: each camera's two silhouette edges and projected axis of the
  target pipe (not of debris, buoyancy modules or other pipes), and the count of pixels that
  see a pipe (and the mask, on request);
- the true axis in the level frame where it crosses x = 1 m (seed 000's reference plane;
  :func:`axis_at_x1_level`), from the true position and heading at capture;
- the echo sounder's range, through the wire: :class:`sitl.echosounder.SimEchoSounder` pings
  at its own rate with the true nearest return in its beam cone (as
  ``sitl.simulator.Simulator._beam_range_m`` computes it), its bytes go through
  :class:`drivers.echosounder.TritechFramer`, and a frame gets the latest parsed range at or
  before its capture (no older than :data:`RANGE_MAX_AGE_S`, as the follower uses it);
- roll and pitch through the wire: :class:`sitl.imu.SimVN100` streams ``$VNYMR`` at its own
  rate, :class:`drivers.imu.VN100Framer` parses it, and the attitude is interpolated
  (:func:`attitude_at`) at the frame's capture stamp minus the configured camera-IMU offset
  (issue 5, item 3). The IMU and the echo sounder free-run with start phases that never
  coincide with a frame, so interpolation is always exercised.

Camera clock: a frame's stamp is its true capture time plus ``camera_clock_offset_s`` (a
camera clock ahead of the IMU's); ``time_offset_s`` is the compensation the service applies
(``[cameras] time_offset_s``, "camera clock minus IMU clock"). Equal values cancel.

``resolution`` scales every camera's intrinsics to another image size (seed 001's camera is
400 x 300): :func:`scaled_rig`. Everything is seeded and deterministic.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # numpy, the SITL and the drivers are imported when a pass is recorded
    import numpy as np
    from numpy.typing import NDArray

    from companion.geometry.rig import Rig
    from drivers.echosounder import RangeSample
    from drivers.imu import AttitudeSample
    from sitl.scenario import Scenario
    from sitl.world import Pipe, World

__all__ = [
    "RANGE_MAX_AGE_S",
    "REFERENCE_SIZE_PX",
    "PassSpec",
    "Pose",
    "Recording",
    "ScenarioPass",
    "StereoSample",
    "attitude_at",
    "axis_at_x1_level",
    "parse_resolution",
    "pass_pose",
    "record_pass",
    "render_straight_pairs",
    "scaled_rig",
]

#: (north, east, down) of the vehicle reference point (m) and (roll, pitch, yaw) (rad).
Pose = tuple[tuple[float, float, float], tuple[float, float, float]]

#: A frame uses the latest echo range no older than this, s (as ``PipeFollower`` does).
RANGE_MAX_AGE_S = 0.5
#: The image size the visibility threshold :data:`companion.sim.lockstep.VISIBLE_MIN_PX` is
#: stated for; other sizes scale it by their pixel count.
REFERENCE_SIZE_PX = (640, 480)
#: Start phases of the free-running IMU and echo sounder, s before the first frame's period:
#: arbitrary, chosen so that no sample falls on a frame time.
_IMU_START_S = -0.4929
_ECHO_START_S = -0.457
#: Central-difference step for the IMU's rates and accelerations, s.
_DIFF_STEP_S = 1e-3


@dataclass(frozen=True, slots=True)
class StereoSample:
    """One rendered frame set with its truth and the wire-parsed sensor data.

    :param t_s: true capture time, s (simulation clock).
    :param images: BGR images by camera name (``left``, ``right``).
    :param edges_px: per camera, the target pipe's two true silhouette edges as (n, 2) pixel
        polylines (None when that edge is out of view), or None when neither is in view.
    :param centre_px: per camera, the target's projected axis (pixels), or None.
    :param visible_px: per camera, the number of pixels that see a pipe (any cylinder).
    :param roll_rad, pitch_rad: the vehicle's true attitude at capture.
    :param truth_point_level_m, truth_direction_level: the true pipe axis in the level frame
        (direction with x >= 0); in a recording, the point is where it crosses x = 1 m.
    :param yaw_rad: the true heading at capture.
    :param position_ned_m: the true position of the reference point, NED, m.
    :param stamp_t_s: the frame's capture stamp on the camera clock, s.
    :param imu_roll_rad, imu_pitch_rad: the IMU's attitude interpolated at the stamp minus
        the configured offset (None outside the IMU stream or without one).
    :param range_m: the echo sounder's latest parsed range for this frame, m (None: no echo,
        none fresh, or no echo sounder).
    :param true_range_m: the true beam range at that ping, m (None: nothing in the beam).
    :param masks: per camera, the renderer's (H, W) pipe mask, when recorded.
    """

    t_s: float
    images: dict[str, NDArray[np.uint8]]
    edges_px: dict[str, tuple[NDArray[np.float64] | None, NDArray[np.float64] | None] | None]
    centre_px: dict[str, NDArray[np.float64] | None]
    visible_px: dict[str, int]
    roll_rad: float
    pitch_rad: float
    truth_point_level_m: NDArray[np.float64]
    truth_direction_level: NDArray[np.float64]
    yaw_rad: float = 0.0
    position_ned_m: NDArray[np.float64] | None = None
    stamp_t_s: float | None = None
    imu_roll_rad: float | None = None
    imu_pitch_rad: float | None = None
    range_m: float | None = None
    true_range_m: float | None = None
    masks: dict[str, NDArray[np.bool_]] | None = None


@dataclass(frozen=True, slots=True)
class PassSpec:
    """The scripted pass (module docstring). Lengths in m, angles in deg, periods in s.

    :param speed_mps: along-track speed; None takes the scenario's ``mission.speed_mps``.
    :param standoff_m: height of the reference point above the pipe top; None takes the
        scenario's ``mission.standoff_m``.
    :param lead_m: the pass starts this far along the pipe past the axis point nearest the
        scenario's start position.
    :param offset_m: mean lateral offset, to starboard of the direction of travel.
    """

    speed_mps: float | None = None
    standoff_m: float | None = None
    lead_m: float = 1.0
    offset_m: float = 0.2
    sway_m: float = 0.35
    sway_period_s: float = 5.3
    heave_m: float = 0.05
    heave_period_s: float = 9.1
    roll_deg: float = 10.0
    roll_period_s: float = 3.7
    pitch_deg: float = 10.0
    pitch_period_s: float = 4.9
    pitch_phase_rad: float = 1.0
    yaw_deg: float = 8.0
    yaw_period_s: float = 6.7
    yaw_phase_rad: float = 0.5

    def __post_init__(self) -> None:
        for name in ("sway_period_s", "heave_period_s", "roll_period_s", "pitch_period_s",
                     "yaw_period_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        if self.speed_mps is not None and not (math.isfinite(self.speed_mps)
                                               and self.speed_mps >= 0.0):
            raise ValueError(f"speed_mps must be finite and >= 0, got {self.speed_mps!r}")


def pass_pose(t_s: float) -> Pose:
    """The ``straight`` scenario's pass (:class:`ScenarioPass` with the default
    :class:`PassSpec` there): (north, east, down) of the vehicle (m) and (roll, pitch, yaw)
    (rad) at ``t_s``. Incommensurate periods, so the frames do not repeat."""
    north = 2.0 + 0.3 * t_s
    east = 0.2 + 0.35 * math.sin(2.0 * math.pi * t_s / 5.3)
    down = 8.36 + 0.05 * math.sin(2.0 * math.pi * t_s / 9.1)
    roll = math.radians(10.0 * math.sin(2.0 * math.pi * t_s / 3.7))
    pitch = math.radians(10.0 * math.sin(2.0 * math.pi * t_s / 4.9 + 1.0))
    yaw = math.radians(8.0 * math.sin(2.0 * math.pi * t_s / 6.7 + 0.5))
    return (north, east, down), (roll, pitch, yaw)


def _point_and_tangent(
    axis_ned_m: NDArray[np.float64], arclength_m: NDArray[np.float64], s_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The axis point at arc length ``s_m`` (clamped to the pipe) and the unit tangent there,
    interpolated between the vertex tangents (the mean of the adjacent segments' directions),
    so that it turns smoothly through a bend sampled as a polyline."""
    import numpy as np

    seg, vertex = _segments_and_vertex_tangents(axis_ned_m)
    s = min(max(s_m, float(arclength_m[0])), float(arclength_m[-1]))
    i = int(np.clip(np.searchsorted(arclength_m, s, side="right") - 1, 0, len(seg) - 1))
    span = float(arclength_m[i + 1] - arclength_m[i])
    f = (s - float(arclength_m[i])) / span if span > 0.0 else 0.0
    point = axis_ned_m[i] + f * seg[i]
    tangent = (1.0 - f) * vertex[i] + f * vertex[i + 1]
    return point, tangent / np.linalg.norm(tangent)


#: The last polyline's segments and vertex tangents (a pipe's axis is the same array frame
#: after frame; a riser's changes with time): the polyline itself, kept so that it is the
#: same object and not one at a reused address.
_VERTEX_CACHE: list[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]] = []


def _segments_and_vertex_tangents(
    axis_ned_m: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A polyline's segment vectors and its unit vertex tangents (the mean of the adjacent
    segments' directions; the end segments' at the ends)."""
    import numpy as np

    if _VERTEX_CACHE and _VERTEX_CACHE[0][0] is axis_ned_m:
        return _VERTEX_CACHE[0][1], _VERTEX_CACHE[0][2]
    seg = np.diff(axis_ned_m, axis=0)
    unit = seg / np.maximum(np.linalg.norm(seg, axis=1, keepdims=True), 1e-12)
    vertex = np.vstack([unit[:1], unit[:-1] + unit[1:], unit[-1:]])
    vertex /= np.maximum(np.linalg.norm(vertex, axis=1, keepdims=True), 1e-12)
    _VERTEX_CACHE[:] = [(axis_ned_m, seg, vertex)]
    return seg, vertex


class ScenarioPass:
    """The scripted pass along a scenario's target pipe (module docstring).

    :param world: the scenario's world (``sitl.simulator.build_world``).
    :param scenario: the scenario (start position and heading, mission speed and standoff).
    :param spec: the pass's sway, heave and attitude oscillations.
    """

    def __init__(self, world: World, scenario: Scenario, spec: PassSpec | None = None) -> None:
        import numpy as np

        self.world = world
        self.spec = spec or PassSpec()
        v = scenario.vehicle
        start = np.array([v.start_ne_m[0], v.start_ne_m[1], v.start_depth_m])
        _, k, s_start = world.target(0.0).nearest(start)
        heading = math.atan2(float(k[1]), float(k[0]))
        # Travel the way the scenario's vehicle starts out heading (a riser is walked from its
        # touchdown toward the hang-off, against its arc length).
        self.direction = 1.0 if math.cos(heading - math.radians(v.start_yaw_deg)) >= 0 else -1.0
        self.s0_m = s_start + self.direction * self.spec.lead_m
        self.speed_mps = (
            scenario.mission.speed_mps if self.spec.speed_mps is None else self.spec.speed_mps
        )
        self.standoff_m = (
            scenario.mission.standoff_m if self.spec.standoff_m is None else self.spec.standoff_m
        )

    def pose(self, t_s: float) -> Pose:
        """(north, east, down) (m) and (roll, pitch, yaw) (rad) of the vehicle at ``t_s``."""
        sp = self.spec
        pipe = self.world.target(t_s)
        q, tangent = _point_and_tangent(
            pipe.axis_ned_m, pipe.arclength_m, self.s0_m + self.direction * self.speed_mps * t_s
        )
        heading = math.atan2(self.direction * float(tangent[1]), self.direction * float(tangent[0]))
        lateral = sp.offset_m + sp.sway_m * math.sin(2.0 * math.pi * t_s / sp.sway_period_s)
        north = float(q[0]) - math.sin(heading) * lateral
        east = float(q[1]) + math.cos(heading) * lateral
        down = (
            float(q[2])
            - pipe.radius_m
            - self.standoff_m
            + sp.heave_m * math.sin(2.0 * math.pi * t_s / sp.heave_period_s)
        )
        roll = math.radians(sp.roll_deg * math.sin(2.0 * math.pi * t_s / sp.roll_period_s))
        pitch = math.radians(
            sp.pitch_deg * math.sin(2.0 * math.pi * t_s / sp.pitch_period_s + sp.pitch_phase_rad)
        )
        yaw = heading + math.radians(
            sp.yaw_deg * math.sin(2.0 * math.pi * t_s / sp.yaw_period_s + sp.yaw_phase_rad)
        )
        return (north, east, down), (roll, pitch, math.remainder(yaw, 2.0 * math.pi))


def axis_at_x1_level(
    pipe: Pipe, position_ned_m: NDArray[np.float64], yaw_rad: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The true pipe axis in the level frame, as seed 000 measures it: the point where the
    axis polyline crosses the plane x = 1 m (the crossing nearest the x axis when there are
    several) and the smoothly interpolated tangent there, oriented with x >= 0. When the axis
    does not cross x = 1 m, the axis point horizontally nearest the vehicle and its segment's
    direction (``Pipe.nearest``, as ``sitl.simulator.Simulator.truth``).

    :returns: (point_m, direction) in level, both (3,).
    """
    import numpy as np

    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    R_level_world = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    P = (pipe.axis_ned_m - position_ned_m) @ R_level_world.T
    x = P[:, 0] - 1.0
    idx = np.flatnonzero((x[:-1] * x[1:] <= 0.0) & (x[:-1] != x[1:]))
    if len(idx):
        f = x[idx] / (x[idx] - x[idx + 1])
        points = P[idx] + f[:, None] * (P[idx + 1] - P[idx])
        best = int(np.argmin(np.hypot(points[:, 1], points[:, 2])))
        i = int(idx[best])
        seg_len = float(np.linalg.norm(pipe.axis_ned_m[i + 1] - pipe.axis_ned_m[i]))
        s_m = float(pipe.arclength_m[i]) + float(f[best]) * seg_len
        _, tangent = _point_and_tangent(pipe.axis_ned_m, pipe.arclength_m, s_m)
        point = points[best]
        direction = R_level_world @ tangent
    else:
        q, k, _ = pipe.nearest(position_ned_m)
        point = R_level_world @ (q - position_ned_m)
        direction = R_level_world @ k
    return point, (direction if direction[0] >= 0.0 else -direction)


def attitude_at(samples: Sequence[AttitudeSample], t_s: float) -> tuple[float, float] | None:
    """Roll and pitch (rad) at ``t_s``, linear in time between the two samples around it
    (samples sorted by ``t_s``); None outside their span (no extrapolation)."""
    if not samples or t_s < samples[0].t_s or t_s > samples[-1].t_s:
        return None
    i = bisect.bisect_left([s.t_s for s in samples], t_s)
    after = samples[i]
    if i == 0 or after.t_s == t_s:
        return after.roll_rad, after.pitch_rad
    before = samples[i - 1]
    span = after.t_s - before.t_s
    f = (t_s - before.t_s) / span if span > 0.0 else 1.0
    return (
        before.roll_rad + f * (after.roll_rad - before.roll_rad),
        before.pitch_rad + f * (after.pitch_rad - before.pitch_rad),
    )


def parse_resolution(text: str) -> tuple[int, int]:
    """``"400x300"`` -> (400, 300).

    :raises ValueError: unless it is two positive integers joined by ``x`` (at most 8192).
    """
    parts = text.lower().split("x")
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"expected WIDTHxHEIGHT (e.g. 400x300), got {text!r}") from None
    if not (0 < w <= 8192 and 0 < h <= 8192):
        raise ValueError(f"image size must be 1..8192 px each way, got {text!r}")
    return w, h


def scaled_rig(rig: Rig, width_px: int, height_px: int) -> Rig:
    """The rig with every camera's intrinsics scaled to ``width_px`` x ``height_px``: fx and
    cx by the width ratio, fy and cy by the height ratio, about pixel centres at integer
    coordinates (``c' = (c + 0.5) s - 0.5``); distortion is in normalized coordinates and does
    not change, nor does the field of view.

    :raises ValueError: for a non-positive size.
    """
    from companion.geometry.camera import MountedCamera

    if width_px < 1 or height_px < 1:
        raise ValueError(f"image size must be positive, got {width_px}x{height_px}")
    cameras = {}
    for name, mc in rig.cameras.items():
        cam = mc.camera
        sx, sy = width_px / cam.width_px, height_px / cam.height_px
        K = cam.K.copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        scaled = dataclasses.replace(cam, width_px=width_px, height_px=height_px, K=K)
        cameras[name] = MountedCamera(scaled, mc.mount)
    return dataclasses.replace(rig, cameras=cameras)


@dataclass(frozen=True, slots=True)
class Recording:
    """A recorded pass: the frames and the sensor streams as the drivers parsed them.

    :param rig: the rig the cameras were rendered with (scaled, with the scenario's pipe
        diameter); evaluate with this one.
    :param attitude: every IMU sample, as :class:`drivers.imu.VN100Framer` parsed them.
    :param ranges: every echo sounder sample, as :class:`drivers.echosounder.TritechFramer`
        parsed them.
    :param imu_health, echo_health: the framers' :class:`drivers.base.LinkHealth` counters.
    :param pass_spec: the pass flown, with the speed and standoff it used; None for a custom
        pose function.
    :param visible_min_px: pixels a camera must see of a pipe for it to count as visible
        (:data:`companion.sim.lockstep.VISIBLE_MIN_PX`, scaled by the image's pixel count).
    """

    scenario: str
    seed: int
    rig: Rig
    rate_hz: float
    samples: tuple[StereoSample, ...]
    attitude: tuple[AttitudeSample, ...]
    ranges: tuple[RangeSample, ...]
    imu_health: dict[str, object]
    echo_health: dict[str, object]
    time_offset_s: float
    camera_clock_offset_s: float
    pass_spec: PassSpec | None
    visible_min_px: int

    @property
    def width_px(self) -> int:
        return next(iter(self.rig.cameras.values())).camera.width_px

    @property
    def height_px(self) -> int:
        return next(iter(self.rig.cameras.values())).camera.height_px

    @property
    def has_masks(self) -> bool:
        """Whether every frame kept the renderer's pipe masks (``record_pass(keep_masks=)``)."""
        return bool(self.samples) and all(s.masks is not None for s in self.samples)

    def visible(self, sample: StereoSample, camera: str) -> bool:
        """Whether ``camera`` sees the target pipe in ``sample``: enough pipe pixels and at
        least one of its silhouette edges in view."""
        return (
            sample.visible_px.get(camera, 0) >= self.visible_min_px
            and sample.edges_px.get(camera) is not None
        )


def _rig_for(scenario: Scenario, rig_path: str | None) -> Rig:
    """The scenario's rig (its own, else the shipped one) looking for the scenario's pipe."""
    from companion.geometry.rig import DEFAULT_RIG_PATH, load_rig

    rig = load_rig(rig_path or scenario.rig or DEFAULT_RIG_PATH)
    if scenario.pipes:
        return rig.with_pipe_diameter(scenario.pipes[0].diameter_m)
    if scenario.riser is not None:
        return rig.with_pipe_diameter(scenario.riser.diameter_m)
    return rig


def _imu_truth(pose: Callable[[float], Pose], t_s: float) -> object:
    """The :class:`sitl.imu.ImuTruth` of a scripted pose at ``t_s``: body rates from
    ``R^T dR/dt`` and the specific force from the position's second derivative (central
    differences)."""
    import numpy as np

    from sitl.frames import R_from_rpy
    from sitl.imu import ImuTruth, specific_force_body

    h = _DIFF_STEP_S
    (p_m, r_m), (p_0, r_0), (p_p, r_p) = pose(t_s - h), pose(t_s), pose(t_s + h)
    R = R_from_rpy(*r_0)
    omega = R.T @ ((R_from_rpy(*r_p) - R_from_rpy(*r_m)) / (2.0 * h))
    accel = (np.array(p_p) - 2.0 * np.array(p_0) + np.array(p_m)) / (h * h)
    force = specific_force_body(R, accel)
    return ImuTruth(
        r_0[0], r_0[1], r_0[2],
        float(omega[2, 1]), float(omega[0, 2]), float(omega[1, 0]),
        (float(force[0]), float(force[1]), float(force[2])),
    )


def _target_cylinders(world: World, cylinders: Sequence[object], t_s: float) -> set[int]:
    """Indices of the cylinders that belong to the target pipe: its radius, and both end
    points on its axis polyline (debris, buoyancy modules and other pipes are not the pipe)."""
    import numpy as np

    target = world.target(t_s)
    axis = target.axis_ned_m
    a, ab = axis[:-1], np.diff(axis, axis=0)
    ab2 = np.maximum((ab * ab).sum(axis=1), 1e-12)

    def on_axis(p: NDArray[np.float64]) -> bool:
        t = np.clip(((p - a) * ab).sum(axis=1) / ab2, 0.0, 1.0)
        return bool(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)) < 1e-3)

    out = set()
    for i, c in enumerate(cylinders):
        if abs(c.radius_m - target.radius_m) <= 1e-9 and on_axis(  # type: ignore[attr-defined]
            np.asarray(c.start_ned_m)  # type: ignore[attr-defined]
        ) and on_axis(np.asarray(c.end_ned_m)):  # type: ignore[attr-defined]
            out.add(i)
    return out


def _polyline_length(p: NDArray[np.float64] | None) -> float:
    import numpy as np

    if p is None or len(p) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def record_pass(
    scenario: str | Scenario,
    n_frames: int,
    *,
    seed: int | None = None,
    resolution: tuple[int, int] | None = None,
    rig_path: str | None = None,
    pass_spec: PassSpec | None = None,
    pose: Callable[[float], Pose] | None = None,
    lamps: bool = True,
    sensors: bool = True,
    rate_hz: float = 10.0,
    time_offset_s: float = 0.0,
    camera_clock_offset_s: float = 0.0,
    keep_masks: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> Recording:
    """Record ``n_frames`` frame sets of a scripted pass over ``scenario`` (module docstring).

    :param scenario: a built-in name, a scenario file, or a loaded scenario.
    :param seed: the simulator's seed (floor texture, marine snow, camera, IMU and echo
        noise); None takes the scenario's.
    :param resolution: (width, height) of every camera, px; None keeps the rig's.
    :param rig_path: a rig TOML; None takes the scenario's, else the shipped rig.
    :param pass_spec: the pass; None is :class:`PassSpec`'s defaults.
    :param pose: a pose function to fly instead of the scenario's pass (``pass_spec`` is then
        unused).
    :param lamps: the scenario's lamps (its default); False leaves daylight only.
    :param rate_hz: the frame rate: frame ``k`` (from 1) is captured at ``k / rate_hz`` s.
    :param sensors: stream the IMU and the echo sounder through their framers; False leaves
        ``imu_*`` and ``range_m`` None (faster; the truth attitude is still recorded).
    :param time_offset_s: camera-IMU offset the attitude lookup subtracts from the stamps, s.
    :param camera_clock_offset_s: how far the camera clock runs ahead of the IMU's, s.
    :param keep_masks: keep the renderer's pipe masks.
    :param progress: called with (frames done, frames) after every frame set.
    :raises ValueError: if ``n_frames < 1`` or a size is not positive.
    :raises sitl.scenario.ScenarioError: for a bad scenario.
    :raises companion.errors.RigError: for a bad rig.
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    import functools

    import numpy as np

    from companion.autopilot.transport import BytePipe
    from companion.sim.lockstep import VISIBLE_MIN_PX, camera_specs
    from drivers.echosounder import NoEchoPolicy, TritechFramer
    from drivers.imu import ImuMount, VN100Framer
    from sitl.acoustics import beam_range_batch_m
    from sitl.frames import R_body_forward, R_from_rpy
    from sitl.scenario import load_scenario
    from sitl.simulator import EchoMount, Simulator

    scen = load_scenario(scenario) if isinstance(scenario, str) else scenario
    rig = _rig_for(scen, rig_path)
    if resolution is not None:
        rig = scaled_rig(rig, *resolution)
    if not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz!r}")
    echo_mount = (
        EchoMount(rig.echosounder.position_m, rig.echosounder.rpy_deg)
        if rig.echosounder is not None
        else None
    )
    seed_used = scen.seed if seed is None else seed
    # The simulator builds the world, the cameras, the optics and the sensors with their
    # seeded noise, exactly as a mission would; its physics and autopilot are not run.
    sim = Simulator(scen, camera_specs(rig, rate_hz), echo_mount, BytePipe.pair()[0],
                    seed=seed_used)
    world = sim.world
    spec = pass_spec or PassSpec()
    pose_fn: Callable[[float], Pose]
    if pose is None:
        scripted = ScenarioPass(world, scen, spec)
        pose_fn = scripted.pose
        # Record the pass as flown: the mission's speed and standoff filled in.
        spec = dataclasses.replace(
            spec, speed_mps=scripted.speed_mps, standoff_m=scripted.standoff_m
        )
    else:
        pose_fn = pose
    step_s = 1.0 / rate_hz
    t_frames = [step_s * (k + 1) for k in range(n_frames)]
    t_end = t_frames[-1] + 1.0

    attitude: list[AttitudeSample] = []
    ranges: list[tuple[RangeSample, float | None]] = []
    imu_framer = VN100Framer(ImuMount())
    echo_framer = TritechFramer(
        no_echo=NoEchoPolicy(
            kind="max" if sim.echo_spec.no_echo == "max" else "zero",
            max_range_m=sim.echo_spec.max_range_m,
        )
    )
    if sensors:
        j, t = 0, _IMU_START_S
        while t <= t_end:
            data = sim.imu.step(t, _imu_truth(pose_fn, t))  # type: ignore[arg-type]
            attitude += imu_framer.data_received(data, t)
            j += 1
            t = _IMU_START_S + j / sim.imu.spec.rate_hz
        if sim.echo is not None and echo_mount is not None:
            beam_body = R_body_forward(np.array(echo_mount.rpy_deg))[:, 0]
            mount_body = np.array(echo_mount.position_m)
            j, t = 0, _ECHO_START_S
            while t <= t_end:
                p_ping, rpy = pose_fn(t)
                R = R_from_rpy(*rpy)
                true_m = beam_range_batch_m(
                    functools.partial(world.rays_range_m, t_s=t),
                    np.array(p_ping) + R @ mount_body,
                    R @ beam_body,
                    sim.echo_spec.beamwidth_deg,
                    sim.echo_spec.max_range_m,
                )
                for sample in echo_framer.data_received(sim.echo.step(t, true_m), t):
                    ranges.append((sample, true_m))
                j += 1
                t = _ECHO_START_S + j / sim.echo_spec.rate_hz
    range_times = [r.t_s for r, _ in ranges]

    static = None if world.riser is not None else tuple(world.cylinders(0.0))
    static_target = None if static is None else _target_cylinders(world, static, 0.0)
    width, height = next(iter(rig.cameras.values())).camera.width_px, next(
        iter(rig.cameras.values())
    ).camera.height_px
    visible_min = max(
        1,
        round(VISIBLE_MIN_PX * width * height / (REFERENCE_SIZE_PX[0] * REFERENCE_SIZE_PX[1])),
    )
    samples = []
    for k, t in enumerate(t_frames):
        pos_t, (roll, pitch, yaw) = pose_fn(t)
        pos = np.array(pos_t)
        R = R_from_rpy(roll, pitch, yaw)
        cylinders = static if static is not None else tuple(world.cylinders(t))
        target_ids = (
            static_target if static_target is not None else _target_cylinders(world, cylinders, t)
        )
        images, edges, centres, visible, masks = {}, {}, {}, {}, {}
        for name, cam in sim.cameras.items():
            frame = cam.render(
                t, R, pos, cylinders, sim.seafloor_plane, sim.water_optics,
                sim.lamps if lamps else None,
            )
            images[name] = frame.image
            visible[name] = int(frame.truth.visible_px)
            if keep_masks:
                masks[name] = frame.truth.mask
            groups = [g for g in frame.truth.pipes if g.cylinders and g.cylinders[0] in target_ids]
            # A burial gap or an occluding module splits the pipe: the longest stretch in view.
            group = max(
                groups,
                key=lambda g: _polyline_length(g.edges_px[0]) + _polyline_length(g.edges_px[1]),
                default=None,
            )
            pair = group.edges_px if group is not None else (None, None)
            edges[name] = (
                None
                if pair[0] is None and pair[1] is None
                else tuple(None if e is None else np.asarray(e, dtype=np.float64) for e in pair)
            )
            centres[name] = (
                None if group is None or group.centre_px is None
                else np.asarray(group.centre_px, dtype=np.float64)
            )
        point, direction = axis_at_x1_level(world.target(t), pos, yaw)
        stamp = t + camera_clock_offset_s
        lookup = stamp - time_offset_s
        att = attitude_at(attitude, lookup) if attitude else None
        range_m = true_range = None
        i = bisect.bisect_right(range_times, lookup + 1e-9) - 1
        if i >= 0 and lookup - range_times[i] <= RANGE_MAX_AGE_S:
            range_m, true_range = ranges[i][0].range_m, ranges[i][1]
        samples.append(
            StereoSample(
                t, images, edges, centres, visible, roll, pitch, point, direction,  # type: ignore[arg-type]
                yaw_rad=yaw,
                position_ned_m=pos,
                stamp_t_s=stamp,
                imu_roll_rad=None if att is None else att[0],
                imu_pitch_rad=None if att is None else att[1],
                range_m=range_m,
                true_range_m=true_range,
                masks=masks if keep_masks else None,
            )
        )
        if progress is not None:
            progress(k + 1, n_frames)
    return Recording(
        scenario=scen.name,
        seed=seed_used,
        rig=rig,
        rate_hz=rate_hz,
        samples=tuple(samples),
        attitude=tuple(attitude),
        ranges=tuple(r for r, _ in ranges),
        imu_health=imu_framer.health.as_dict(),
        echo_health=echo_framer.health.as_dict(),
        time_offset_s=time_offset_s,
        camera_clock_offset_s=camera_clock_offset_s,
        pass_spec=None if pose is not None else spec,
        visible_min_px=visible_min,
    )


def render_straight_pairs(
    n_pairs: int, seed: int = 0, *, lamps: bool = True, step_s: float = 0.1
) -> list[StereoSample]:
    """Render ``n_pairs`` stereo pairs of the ``straight`` scenario along :func:`pass_pose`,
    one every ``step_s`` (10 Hz by default), with the default rig's cameras (640 x 480): the
    pairs of ``pipetrack bench perception`` (:func:`record_pass` without the sensor streams).

    :param seed: seed of the simulator (floor texture, marine snow, camera noise).
    :param lamps: the scenario's lamps on (its default); False leaves daylight only, an
        evenly lit floor like seed 000's pool.
    :raises ValueError: if ``n_pairs < 1`` or ``step_s <= 0``.
    """
    if not step_s > 0.0:
        raise ValueError(f"step_s must be > 0, got {step_s}")
    from companion.geometry.rig import DEFAULT_RIG_PATH

    recording = record_pass(
        "straight",
        n_pairs,
        seed=seed,
        rig_path=str(DEFAULT_RIG_PATH),
        pose=pass_pose,
        lamps=lamps,
        sensors=False,
        rate_hz=1.0 / step_s,
    )
    return list(recording.samples)
