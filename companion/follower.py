"""The pipe follower: perception -> localization -> tracking -> guidance -> autopilot setpoints.

This is the service's core, with no threads, sockets or clocks of its own: the caller feeds it
samples with their timestamps and calls :meth:`PipeFollower.control_tick` at the guidance rate.
The lockstep simulator (``pipetrack sim``) drives it on simulated time; the real-time service
(issue 8) drives it from its reader threads on the monotonic clock. Both run this same code.
"""

from __future__ import annotations

import enum
import logging
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.autopilot.control import make_control_path
from companion.autopilot.link import AutopilotLink, CommandHandle
from companion.behaviour import (
    MPC_BEHAVIOURS,
    Behaviour,
    BehaviourInputs,
    BehaviourMachine,
    Decision,
)
from companion.config import GuidanceConfig, ServiceConfig
from companion.geometry.frames import R_level_body
from companion.geometry.lines import DegenerateGeometryError, PipeLine
from companion.geometry.rig import Rig
from companion.localization import Localization, Localizer
from companion.perception import Detection, Expectation, PipetrackDetector
from companion.tracking import PipeTracker, TrackStatus, VehicleMotion
from companion.tracking.projection import confirmed, track_expectations
from drivers.echosounder import RangeSample
from guidance import MpcConfig, MpcReference, MpcResult, MpcWeights, PipeMpc, ReducedModel
from guidance.standoff import RiserProfile, cone_range_m, cone_rays, depth_shift_for_range_m

log = logging.getLogger(__name__)

#: Echo samples kept to match frames to (at 10 Hz: the last 3 s).
_RANGE_HISTORY = 30
#: An echo sample further than this from a frame's capture time is not used with it, s.
_RANGE_MAX_AGE_S = 0.5


class Phase(enum.Enum):
    """What the follower is doing: engaging the autopilot, then one of the behaviours of
    :mod:`companion.behaviour` (same values), or standing by after an operator takeover."""

    CONNECTING = "connecting"  # waiting for the autopilot's heartbeat
    ARMING = "arming"
    GUIDED = "engaging-guided"
    SEARCH = Behaviour.SEARCH.value
    ACQUIRE = Behaviour.ACQUIRE.value
    TRACK = Behaviour.TRACK.value
    RISER_FOLLOW = Behaviour.RISER_FOLLOW.value
    REACQUIRE = Behaviour.REACQUIRE.value
    ABORT = Behaviour.ABORT.value
    STANDBY = "standby"  # the operator disarmed or changed mode: send nothing


#: The phases in which the behaviour machine flies the vehicle.
ENGAGED = frozenset(Phase(b.value) for b in Behaviour)

#: Gains of the SEARCH steering: yaw rate per heading error (1/s), heave per altitude error
#: (1/s); about 3x slower than the autopilot's own loops (sitl.autopilot.ControlGains).
SEARCH_YAW_GAIN = 0.8
SEARCH_ALTITUDE_GAIN = 0.5


#: Seconds between attempts to arm and engage GUIDED after the autopilot refused.
ENGAGE_RETRY_S = 5.0

#: Bounds of the estimated drift (guidance.model): cross-track and heave 0.3 m/s, heading
#: 0.1 rad/s (a bend of 4 m radius at 0.4 m/s), velocity-loop biases 0.3 m/s^2, 0.3 rad/s^2.
DRIFT_LIMITS = np.array([0.3, 0.3, 0.1, 0.3, 0.3, 0.3, 0.3])
#: Largest one-tick prediction error taken into the drift estimate, per state (m, m, rad,
#: m/s...): a larger one is a jump of the estimate (a new localization, a gust of the
#: autopilot's own transients), not a drift, and is clipped to this.
DRIFT_ERROR_CLIP = np.array([0.02, 0.02, 0.01, 0.02, 0.02, 0.02, 0.01])
#: Behaviours in which the drift is estimated: steady following only (while converging the
#: model mismatch of large transients is not a drift).
DRIFT_BEHAVIOURS = frozenset({Behaviour.TRACK, Behaviour.RISER_FOLLOW})


#: Standard deviations of the riser-top depth measurements (guidance.standoff): from the
#: camera track (its height), the down echo sounder (range quantisation and footprint on a
#: curved top) and the forward one (plus the grade's error over the distance ahead, per m).
CAMERA_DEPTH_SIGMA_M = 0.05
CAMERA_GRADE_SIGMA = 0.03
DOWN_ECHO_SIGMA_M = 0.03
FORWARD_ECHO_SIGMA_M = 0.05
FORWARD_ECHO_SIGMA_PER_M = 0.03
#: A forward return nearer than the followed target would be, were it this much higher than
#: estimated (m), is an obstacle ahead; one at or beyond it is the target (a riser rising
#: ahead, the seafloor its pipe lies on), which the height constraint already keeps clear.
FORWARD_TARGET_TOLERANCE_M = 0.5
#: The forward-looking sounder is taken at the reference point with its beam along body x
#: (the rig has no mount for it; its few centimetres of offset are within its sigma).
FORWARD_BEAM_BODY = np.array([1.0, 0.0, 0.0])
#: Largest shift (m) of the riser's depth an echo may explain (search interval upper end).
MAX_ECHO_SHIFT_M = 30.0
#: Longer than this (s) after the cameras last tracked the riser, a down echo corrects its
#: depth only when it comes from the riser below (ECHO_ON_RISER_*), and the forward one not
#: at all: the coasted axis may have drifted off the swaying riser (0.05 m/s), and what the
#: beams then hit beside it is no measure of its depth.
ECHO_WINDOW_S = 10.0
#: A down echo this much nearer (m; a buoyancy module's top) or farther than the estimated
#: riser top still comes from the riser below: the vehicle is over it (the lateral hold).
ECHO_ON_RISER_ABOVE_M = 0.6
ECHO_ON_RISER_BELOW_M = 0.25
#: Lateral hold over a riser while the cameras do not see it: after this long (s) without a
#: down echo from the riser, the reference sweeps sideways about where the last one came
#: from, at LATERAL_SWEEP_MPS, to corners LATERAL_SWEEP_STEP_M further out each leg, up to
#: LATERAL_SWEEP_MAX_M; the next echo from the riser fixes the reference there.
LATERAL_MISS_S = 1.0
LATERAL_SWEEP_MPS = 0.25
LATERAL_SWEEP_STEP_M = 0.25
LATERAL_SWEEP_MAX_M = 1.2


def build_mpc(g: GuidanceConfig, *, realtime: bool = True) -> PipeMpc:
    """The MPC of the ``[guidance]`` table: the identified model at ``1 / rate_hz``, the
    weights and limits given there, and the rollout compiled and cached when ``compile``.

    :param realtime: bound each solve's wall time by ``max_solve_ms`` (on the vehicle a late
        setpoint is worse than a less converged one); False leaves only the iteration limit,
        so that a run in simulated time does not depend on how loaded the computer is."""
    dt_s = 1.0 / g.rate_hz
    r_max = math.radians(g.r_max_degps)
    weights = MpcWeights(
        cross_track=g.cross_track_weight,
        standoff=g.standoff_weight,
        heading=g.heading_weight,
        speed=g.speed_weight,
        input=(g.input_weight,) * 4,
        input_rate=(g.input_rate_weight,) * 4,
    )
    config = MpcConfig(
        horizon_steps=g.horizon,
        dt_s=dt_s,
        weights=weights,
        u_max_mps=g.u_max_mps,
        v_max_mps=g.v_max_mps,
        w_max_mps=g.w_max_mps,
        r_max_radps=r_max,
        min_clearance_m=g.min_clearance_m,
        input_moves=None if g.input_moves == 0 else min(g.input_moves, g.horizon),
        solver=g.solver,
        max_iter=g.max_iter,
        max_wall_time_s=(
            None if g.solver == "sqpmethod" or not realtime else g.max_solve_ms / 1e3
        ),
    )
    hook = None
    if g.compile and g.solver == "gn-qp":
        from pathlib import Path

        from companion.codegen import compiled

        cache = Path(g.cache_dir) if g.cache_dir else None
        hook = lambda fn: compiled(fn, cache)  # noqa: E731
    return PipeMpc(config, ReducedModel(dt_s=dt_s), compile_function=hook)


@dataclass(slots=True)
class FrameResult:
    """What one camera frame set produced."""

    t_s: float
    detections: dict[str, Detection | None]
    localization: Localization | None
    range_m: float | None
    roll_rad: float
    pitch_rad: float


@dataclass(slots=True)
class ControlOutput:
    t_s: float
    phase: Phase
    setpoint: NDArray[np.float64]  # u, v, w (m/s, body FRD) and yaw rate (rad/s)
    mpc: MpcResult | None
    state: NDArray[np.float64] | None  # MPC state [d, h, psi_e, u, v, w, r]


@dataclass(slots=True)
class _Motion:
    """Last known vehicle motion for carrying the track between frames."""

    t_s: float | None = None
    yaw_rad: float | None = None
    velocity_level: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))


class PipeFollower:
    """Composes the detector, localizer, tracker and MPC around an autopilot link.

    :param rig: the sensor rig.
    :param config: the validated service configuration.
    :param link: the autopilot link (any transport).
    :param realtime: the service runs in real time (see :func:`build_mpc`); False for runs
        in simulated time (``pipetrack sim``, replay), which then do not depend on the load.
    """

    def __init__(
        self, rig: Rig, config: ServiceConfig, link: AutopilotLink, *, realtime: bool = True
    ) -> None:
        self.rig = rig
        self.config = config
        self.link = link
        # One detector per camera: each fits its lines in that camera's undistorted coordinates.
        self.detectors = {n: PipetrackDetector(mc.camera) for n, mc in rig.cameras.items()}
        self.localizer = Localizer(rig, min_plane_angle_deg=config.localization.min_plane_angle_deg)
        self.tracker = PipeTracker.from_config(config.tracking)
        g = config.guidance
        self.mpc = build_mpc(g, realtime=realtime)
        self.reference = MpcReference(standoff_m=g.standoff_m, speed_mps=g.speed_mps)
        self.behaviour = BehaviourMachine(config.behaviour, g.speed_mps)
        ap = config.autopilot
        # GUIDED velocity or ALT_HOLD sticks, from [autopilot] control_path.
        self.control = make_control_path(
            ap.control_path,
            link,
            setpoint_rate_hz=ap.setpoint_rate_hz,
            fault_action=ap.fault_action,
        )
        self.phase = Phase.CONNECTING
        # The echo samples of the last seconds: a frame reaches the service after its
        # capture (transfer, decode), and takes the echo sampled nearest its capture time.
        self._ranges: deque[RangeSample] = deque(maxlen=_RANGE_HISTORY)
        self._last_forward: RangeSample | None = None
        self._motion = _Motion()
        self._u_prev = np.zeros(4)
        # Drift estimator (offset-free MPC): the estimate and the last state it saw.
        self.drift = np.zeros(7)
        self._drift_prev: tuple[NDArray[np.float64], NDArray[np.float64], float] | None = None
        self._mpc_failed = False
        self._travelled_m = 0.0
        self._last_tick_s: float | None = None
        self._dr_position_ne = np.zeros(2)  # dead reckoning when no position estimate
        self._just_engaged = False
        self._pending: CommandHandle | None = None
        self._retry_at_s = -math.inf
        self._confirmed = False  # a heartbeat has shown us armed and in GUIDED
        self.events: list[tuple[float, str]] = []
        # The riser's top under the vehicle from cameras and echo sounders (RISER-FOLLOW).
        self.profile = RiserProfile()
        self._profile_t_s: float | None = None
        self._depth_dr_m = 0.0  # integrated vertical velocity when there is no depth
        self._forward_is_target = False
        self._camera_t_s = -math.inf
        self._echo_on_riser = False
        # Lateral hold: the cross-track (about the coasted axis) of the last echo from the
        # riser, when it came, and the reference offset flown now.
        self._lateral_hit_m: float | None = None
        self._lateral_hit_t_s = 0.0
        self.lateral_offset_m = 0.0
        self._lateral_side = 1.0

    # -- inputs ------------------------------------------------------------------------------
    def on_range(self, sample: RangeSample) -> None:
        """A parsed echo sounder sample (range along the beam, or no echo)."""
        self._ranges.append(sample)
        if self.config.autopilot.distance_sensor and self.link.connected:
            # ArduSub's MAVLink rangefinder (RNGFND1_TYPE = 10, orientation 25).
            self.link.send_distance_sensor(
                sample.range_m, max_m=self.config.echosounder.max_range_m
            )

    def on_forward_range(self, sample: RangeSample) -> None:
        """A parsed sample of the forward-looking echo sounder (clearance ahead)."""
        self._last_forward = sample

    def abort(self, reason: str) -> None:
        """Operator command: ABORT at the next control tick (``[behaviour] abort_action``)."""
        self.behaviour.abort(f"command: {reason}")

    def _forward_room_m(self, t_s: float) -> float:
        """How far the vehicle may still advance: the forward range less the minimum clearance
        ahead (inf without a fresh echo, or when the echo comes from the followed target
        itself: :meth:`_classify_forward`)."""
        r = self._fresh_forward_m(t_s)
        if r is None or self._forward_is_target:
            return math.inf
        return max(0.0, r - self.config.guidance.min_forward_clearance_m)

    def _fresh_forward_m(self, t_s: float) -> float | None:
        """The forward sounder's last range, m; None without an echo or when it is more than
        :data:`_RANGE_MAX_AGE_S` away from ``t_s``."""
        s = self._last_forward
        if s is None or s.range_m is None or abs(t_s - s.t_s) > _RANGE_MAX_AGE_S:
            return None
        return s.range_m

    def _level_rotation(self, t_s: float) -> NDArray[np.float64]:
        att = self.link.attitude_at(t_s)
        if att is None:
            return np.eye(3)
        return np.asarray(R_level_body(att.roll_rad, att.pitch_rad), dtype=np.float64)

    def _axis_for_ranges(
        self,
        line: PipeLine,
        h_m: float,
        grade: float | None,
        *,
        below_m: tuple[float, float] | None = None,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The followed axis in the level frame for the range predictions: the tracked line's
        horizontal course, through the point horizontally nearest the vehicle with its top
        ``h_m`` below the reference point, at ``grade`` (dz per horizontal m; the tracked
        slope if None). ``below_m``: (x, y) of a sounder the axis is put right under instead
        (an echo from the riser below says it is there, whatever the coasted axis says)."""
        y0, z0, _theta, _phi = line.params()
        a = np.asarray(line.direction, dtype=np.float64)
        ah = math.hypot(float(a[0]), float(a[1]))
        s = -(y0 * float(a[1])) / (ah * ah)
        point = np.array([s * float(a[0]), y0 + s * float(a[1]), h_m + self.rig.pipe_radius_m])
        if below_m is not None:
            point[:2] = below_m
        if grade is not None:
            a = np.array([float(a[0]), float(a[1]), grade * ah])
        return point, a / float(np.linalg.norm(a))

    def _classify_forward(self, t_s: float, x: NDArray[np.float64] | None) -> None:
        """Is the forward return the followed target (a riser rising ahead, the seafloor its
        pipe lies on) or an obstacle? The target would return no nearer than the tracked axis
        raised by FORWARD_TARGET_TOLERANCE_M."""
        self._forward_is_target = False
        r = self._fresh_forward_m(t_s)
        line = self.tracker.line
        if r is None or x is None or line is None:
            return
        grade = self.profile.grade if self.profile.initialized else None
        h = self.profile.depth_m - self._vehicle_depth_m() if self.profile.initialized else x[1]
        point, axis = self._axis_for_ranges(line, float(h), grade)
        rays = cone_rays(self._level_rotation(t_s) @ FORWARD_BEAM_BODY, self._half_beam_rad())
        raised = point - np.array([0.0, 0.0, FORWARD_TARGET_TOLERANCE_M])
        self._forward_is_target = cone_range_m(
            np.zeros(3), rays, raised, axis, self.rig.pipe_radius_m
        ) <= r

    def _half_beam_rad(self) -> float:
        return 0.5 * math.radians(self.rig.echosounder_beamwidth_deg)

    def _vehicle_depth_m(self) -> float:
        """The vehicle's depth (m): the autopilot's local position, else integrated."""
        lp = self.link.local_position
        return lp.down_m if lp is not None else self._depth_dr_m

    def _lateral_hold(self, t_s: float, d_m: float) -> None:
        """Keep over the riser by its down echoes while the cameras do not see it.

        The coasted axis stays where the cameras last saw the riser, which sways: the
        reference is held where the last down echo from the riser (or a module) came from,
        and when none has come for LATERAL_MISS_S, it sweeps sideways about that place, first
        toward the side the riser was last found moving to, until one does (``d_m``: the
        cross-track about the coasted axis).
        """
        if self.tracker.status(t_s) is TrackStatus.TRACKING:
            self._lateral_hit_m = None
            self.lateral_offset_m = 0.0
            return
        if self._lateral_hit_m is None:
            # Just lost: where the cameras last had it.
            self._lateral_hit_m, self._lateral_hit_t_s = 0.0, t_s
        if self._echo_on_riser:
            if t_s - self._lateral_hit_t_s > LATERAL_MISS_S:
                # Found again after a sweep: the riser has moved that way since.
                self._lateral_side = 1.0 if d_m >= self._lateral_hit_m else -1.0
            self._lateral_hit_m, self._lateral_hit_t_s = d_m, t_s
            self.lateral_offset_m = d_m
            return
        missed = t_s - self._lateral_hit_t_s - LATERAL_MISS_S
        if missed > 0.0:
            # First toward the side the riser was last found moving to.
            self.lateral_offset_m = self._lateral_hit_m + self._lateral_side * sweep_offset_m(
                LATERAL_SWEEP_MPS * missed, LATERAL_SWEEP_STEP_M, LATERAL_SWEEP_MAX_M
            )

    def _riser_height(
        self, t_s: float, x: NDArray[np.float64], slope: float
    ) -> tuple[float, float] | None:
        """Height above the riser's top and its grade from :attr:`profile`, after this tick's
        camera track and echoes (:mod:`guidance.standoff`); None before a first fix.

        The camera's height and slope count only while it tracks. Down echoes from a
        buoyancy module's top (nearer) and from the seafloor beside the riser are gated out
        of the depth, though a module's top still tells that the riser is below
        (:meth:`_lateral_hold`); the forward echo counts when it comes from the riser
        rising ahead (:meth:`_classify_forward`). See ECHO_WINDOW_S.
        """
        depth = self._vehicle_depth_m()
        prof = self.profile
        last = self._profile_t_s
        self._profile_t_s = t_s
        if last is not None and t_s > last:
            dt = t_s - last
            along = float(x[3] * math.cos(x[2]) - x[4] * math.sin(x[2]))
            prof.predict(along * dt, dt)
        if self.tracker.status(t_s) is TrackStatus.TRACKING:
            self._camera_t_s = t_s
            prof.update_grade(slope, CAMERA_GRADE_SIGMA)
            prof.update_depth(depth + float(x[1]), CAMERA_DEPTH_SIGMA_M)
        line = self.tracker.line
        if not prof.initialized or line is None:
            return None
        R = self._level_rotation(t_s)
        half = self._half_beam_rad()
        h_now = prof.depth_m - depth
        echo = self._fresh_range_m(t_s)
        mount = self.rig.echosounder
        self._echo_on_riser = False
        if echo is not None and mount is not None and h_now > 0.05:
            origin = R @ mount.position
            shift = self._echo_depth_shift_m(
                echo, origin, R @ mount.axis_body, line, h_now, prof.grade, half
            )
            # Something on the riser below (its top, a module's nearer top), not the seafloor.
            self._echo_on_riser = shift is not None and -ECHO_ON_RISER_ABOVE_M <= shift <= (
                ECHO_ON_RISER_BELOW_M
            )
            if shift is not None and (
                t_s - self._camera_t_s <= ECHO_WINDOW_S or self._echo_on_riser
            ):
                prof.update_depth(prof.depth_m + shift, DOWN_ECHO_SIGMA_M)
        if t_s - self._camera_t_s > ECHO_WINDOW_S:
            return prof.depth_m - depth, prof.grade
        fwd = self._fresh_forward_m(t_s)
        h_now = prof.depth_m - depth
        if fwd is not None and self._forward_is_target and h_now > 0.05:
            shift = self._echo_depth_shift_m(
                fwd, np.zeros(3), R @ FORWARD_BEAM_BODY, line, h_now, prof.grade, half
            )
            if shift is not None:
                sigma = FORWARD_ECHO_SIGMA_M + FORWARD_ECHO_SIGMA_PER_M * fwd
                prof.update_depth(prof.depth_m + shift, sigma)
        return prof.depth_m - depth, prof.grade

    def _echo_depth_shift_m(
        self,
        range_m: float,
        origin_m: NDArray[np.float64],
        beam_level: NDArray[np.float64],
        line: PipeLine,
        h_m: float,
        grade: float,
        half_beam_rad: float,
    ) -> float | None:
        """How much deeper (m) the riser's top must lie than ``h_m`` below the reference
        point for a sounder at ``origin_m`` (level) with its beam along ``beam_level`` to
        return ``range_m`` first; the axis is put right under the sounder, at ``grade``.
        None when no shift explains the range (:func:`guidance.standoff.depth_shift_for_range_m`).
        """
        point, axis = self._axis_for_ranges(
            line, h_m, grade, below_m=(float(origin_m[0]), float(origin_m[1]))
        )
        return depth_shift_for_range_m(
            range_m, origin_m, cone_rays(beam_level, half_beam_rad), point, axis,
            self.rig.pipe_radius_m, shift_min_m=0.05 - h_m, shift_max_m=MAX_ECHO_SHIFT_M,
            tol_m=2e-3,
        )  # fmt: skip

    def _fresh_range_m(self, t_s: float) -> float | None:
        """The range of the echo sample nearest ``t_s`` (a capture time), m; None when that
        sample had no echo or is more than :data:`_RANGE_MAX_AGE_S` away from ``t_s``."""
        s = min(self._ranges, key=lambda r: abs(r.t_s - t_s), default=None)
        if s is None or s.range_m is None or abs(t_s - s.t_s) > _RANGE_MAX_AGE_S:
            return None
        return s.range_m

    def on_frames(self, t_capture_s: float, images: dict[str, NDArray[np.uint8]]) -> FrameResult:
        """Detect, localize and update the track with images captured at ``t_capture_s``."""
        t_imu = t_capture_s - self.config.cameras.time_offset_s
        att = self.link.attitude_at(t_imu)
        roll, pitch = (att.roll_rad, att.pitch_rad) if att is not None else (0.0, 0.0)
        min_conf = self.config.perception.min_confidence
        self._predict_track(t_capture_s)
        expected = self._expected_edges(t_capture_s, R_level_body(roll, pitch), images)
        detections: dict[str, Detection | None] = {}
        for name, img in images.items():
            det = self.detectors[name].detect(img, expected=expected.get(name))
            detections[name] = det if det is not None and det.confidence >= min_conf else None
        detections = confirmed(detections)
        range_m = self._fresh_range_m(t_capture_s)
        loc = self.localizer.localize(
            detections,
            range_m=range_m,
            roll_rad=roll,
            pitch_rad=pitch,
            method=self.config.localization.method,
            prior=self.tracker.line,
        )
        if loc is not None:
            self.tracker.update(t_capture_s, loc.line, loc.covariance)
        return FrameResult(t_capture_s, detections, loc, range_m, roll, pitch)

    def _expected_edges(
        self, t_s: float, R_level_body: NDArray[np.float64], images: dict[str, NDArray[np.uint8]]
    ) -> Mapping[str, Expectation]:
        """Where the track, carried to ``t_s``, puts the pipe's edges in each image (the
        detector searches there when it finds nothing by itself); none once it is lost."""
        sizes = {n: (int(img.shape[1]), int(img.shape[0])) for n, img in images.items()}
        return track_expectations(self.tracker, t_s, self.rig, R_level_body, sizes)

    def _predict_track(self, t_s: float) -> None:
        """Carry the track to ``t_s`` with the vehicle's motion since the last prediction."""
        att = self.link.attitude_at(t_s)
        yaw = att.yaw_rad if att is not None else None
        vel = self._velocity_level(yaw)
        m = self._motion
        if m.t_s is not None and t_s > m.t_s:
            dt = t_s - m.t_s
            dyaw = (
                0.0
                if (yaw is None or m.yaw_rad is None)
                else math.remainder(yaw - m.yaw_rad, 2 * math.pi)
            )
            avg = 0.5 * (vel + m.velocity_level)
            self.tracker.predict(t_s, VehicleMotion(avg * dt, dyaw))
        else:
            self.tracker.predict(t_s, VehicleMotion(np.zeros(3), 0.0))
        self._motion = _Motion(t_s, yaw, vel)

    def _velocity_level(self, yaw_rad: float | None) -> NDArray[np.float64]:
        """Vehicle velocity in the level frame: from the autopilot's LOCAL_POSITION_NED when it
        has a position estimate, else the last commanded body velocity (dead reckoning)."""
        lp = self.link.local_position
        if lp is not None and yaw_rad is not None:
            c, s = math.cos(yaw_rad), math.sin(yaw_rad)
            vn, ve, vd = lp.vn_mps, lp.ve_mps, lp.vd_mps
            return np.array([c * vn + s * ve, -s * vn + c * ve, vd])
        return np.array(self._u_prev[:3], dtype=np.float64)

    # -- control -------------------------------------------------------------------------------
    def mpc_state(self, t_s: float, *, allow_lost: bool = False) -> NDArray[np.float64] | None:
        """[d, h, psi_e, u, v, w, r] from the track carried to ``t_s`` and the measured motion.

        :param allow_lost: also from a lost track's last estimate, dead-reckoned with the
            vehicle's motion (REACQUIRE coasts along it).
        """
        status = self.tracker.status(t_s)
        usable = (TrackStatus.TRACKING, TrackStatus.COASTING)
        if status not in usable and not (allow_lost and status is TrackStatus.LOST):
            return None
        self._predict_track(t_s)
        line = self.tracker.line
        if line is None:
            return None
        try:
            d, h, psi_e = pipe_errors(line, self.rig.pipe_radius_m)
        except DegenerateGeometryError:
            return None
        v = self._motion.velocity_level
        att = self.link.attitude_at(t_s)
        r = att.yawspeed if att is not None else float(self._u_prev[3])
        return np.array([d, h, psi_e, v[0], v[1], v[2], r])

    def tan_slope(self) -> float:
        """The tracked axis' slope ``tan(phi)`` in the level frame (0 without a track)."""
        line = self.tracker.line
        if line is None:
            return 0.0
        a = line.direction
        horizontal = math.hypot(float(a[0]), float(a[1]))
        # Steeper than 80 deg the height above the axis is no longer a usable coordinate;
        # the slope is capped there (tan 80 deg = 5.7).
        return float(np.clip(float(a[2]) / max(horizontal, 1e-9), -5.67, 5.67))

    def control_tick(self, t_s: float) -> ControlOutput:
        """Advance the engagement sequence and, when engaged, the behaviours; send a setpoint."""
        self.link.poll()
        self.link.tick()
        mpc_result: MpcResult | None = None
        x: NDArray[np.float64] | None = None
        setpoint = np.zeros(4)
        self._odometry(t_s)
        self._engage(t_s)
        if self._just_engaged or self.phase in ENGAGED:
            inputs = self._behaviour_inputs(t_s)
            prefix = ""
            if self._just_engaged:
                self._just_engaged = False
                decision = self.behaviour.engage(inputs)
                prefix = f"{self.control.mode} engaged; "
            else:
                decision = self.behaviour.step(inputs)
            if decision.transition is not None:
                _, to, cause = decision.transition
                self._set_phase(t_s, Phase(to.value), prefix + cause)
                if to is Behaviour.ACQUIRE:
                    # A new track: its drift is not the old one's.
                    self.drift[:] = 0.0
                    self._drift_prev = None
                if to is Behaviour.ABORT:
                    self._enter_abort(t_s, cause)
            if decision.behaviour in MPC_BEHAVIOURS:
                x, mpc_result, setpoint = self._fly_mpc(t_s, decision)
            elif decision.behaviour is Behaviour.SEARCH:
                setpoint = self._fly_search(t_s, decision)
            if decision.behaviour is Behaviour.ABORT:
                # Zero setpoints keep streaming (with the pilot-input keepalive) whatever the
                # abort action switched the autopilot to.
                setpoint = np.zeros(4)
                self.control.tick(t_s)
            else:
                u, v, w, r = (float(c) for c in setpoint)
                self.control.command(t_s, u, v, w, r)
            self._u_prev = setpoint
        return ControlOutput(t_s, self.phase, setpoint, mpc_result, x)

    def _odometry(self, t_s: float) -> None:
        """Distance travelled (for REACQUIRE) and a dead-reckoned position (for SEARCH without
        a position estimate), from the measured (or commanded) horizontal velocity."""
        last = self._last_tick_s
        self._last_tick_s = t_s
        if last is None or not t_s > last:
            return
        dt = t_s - last
        att = self.link.attitude_at(t_s)
        yaw = att.yaw_rad if att is not None else None
        vel = self._velocity_level(yaw)
        self._travelled_m += math.hypot(float(vel[0]), float(vel[1])) * dt
        self._depth_dr_m += float(vel[2]) * dt
        if yaw is not None:
            c, s = math.cos(yaw), math.sin(yaw)
            self._dr_position_ne += dt * np.array(
                [c * vel[0] - s * vel[1], s * vel[0] + c * vel[1]]
            )

    def _behaviour_inputs(self, t_s: float) -> BehaviourInputs:
        x = self.mpc_state(t_s, allow_lost=True)
        lp = self.link.local_position
        att = self.link.attitude_at(t_s)
        if lp is not None:
            position: tuple[float, float] | None = (lp.north_m, lp.east_m)
        else:
            position = (float(self._dr_position_ne[0]), float(self._dr_position_ne[1]))
        return BehaviourInputs(
            t_s=t_s,
            track=self.tracker.status(t_s).value,
            errors=None if x is None else (float(x[0]), float(x[1]), float(x[2])),
            tan_slope=self.tan_slope(),
            position_ne_m=position,
            yaw_rad=None if att is None else att.yaw_rad,
            travelled_m=self._travelled_m,
            mpc_failed=self._mpc_failed,
            standoff_m=self.reference.standoff_m,
        )

    def _fly_mpc(
        self, t_s: float, decision: Decision
    ) -> tuple[NDArray[np.float64] | None, MpcResult | None, NDArray[np.float64]]:
        """The MPC on the tracked (or, in REACQUIRE, coasted) axis."""
        allow_lost = decision.behaviour is Behaviour.REACQUIRE
        x = self.mpc_state(t_s, allow_lost=allow_lost)
        if x is None:
            return None, None, np.zeros(4)
        slope = self.tan_slope()
        g = self.config.guidance
        self._classify_forward(t_s, x)
        if decision.riser:
            fused = self._riser_height(t_s, x, slope)
            if fused is not None:
                # The standoff (and the grade) from the cameras and the echo sounders together.
                x = x.copy()
                x[1], slope = fused
            self._lateral_hold(t_s, float(x[0]))
        else:
            self.profile.reset()
            self._profile_t_s = None
            self._lateral_hit_m = None
            self.lateral_offset_m = 0.0
        if decision.behaviour in DRIFT_BEHAVIOURS:
            self._update_drift(x, slope)
        else:
            self._drift_prev = None
        x_mpc = x.copy()
        x_mpc[0] -= decision.cross_track_offset_m + self.lateral_offset_m
        ref = MpcReference(standoff_m=self.reference.standoff_m, speed_mps=decision.speed_mps)
        h_min = g.min_clearance_m + decision.min_height_extra_m
        echo = self._fresh_range_m(t_s)
        if echo is not None and self.tracker.status(t_s) is TrackStatus.TRACKING:
            # Seafloor clearance: where the echo comes from the seafloor (not the pipe) it
            # measures the altitude; hold the reference point min_seafloor_clearance_m above
            # it. Over the pipe the echo is about h, and this adds nothing.
            h_min = max(h_min, g.min_seafloor_clearance_m - (echo - float(x[1])))
        result = self.mpc.solve(
            x_mpc,
            self._u_prev,
            ref,
            self.drift,
            tan_slope=slope,
            min_height_m=h_min,
            forward_room_m=self._forward_room_m(t_s),
        )
        self._mpc_failed = not result.success
        # Cross-track and standoff errors for QGroundControl's value widgets.
        self.link.send_named_float("XTRACK", float(x[0]))
        self.link.send_named_float("STANDOFF", float(x[1]) - self.reference.standoff_m)
        setpoint = np.asarray(result.u_cmd, dtype=np.float64)
        if decision.behaviour in DRIFT_BEHAVIOURS:
            self._drift_prev = (x, setpoint.copy(), slope)
        return x, result, setpoint

    def _update_drift(self, x: NDArray[np.float64], slope: float) -> None:
        """Offset-free MPC: move the drift estimate toward the model's one-step prediction
        error, ``drift += gain * (x - x_predicted) / dt`` (clipped to plausible rates).

        The state after the last command is predicted with the model under the current
        estimate; what the model missed (a current the autopilot has not compensated yet, a
        bend, the autopilot integrators' slow part, a localization bias) accumulates in the
        drift, which the next solve then cancels.
        """
        gain = self.config.guidance.disturbance_gain
        prev = self._drift_prev
        if gain <= 0.0 or prev is None:
            return
        x_prev, u_prev, slope_prev = prev
        dt = self.mpc.model.dt_s
        predicted = self.mpc.model.step(
            x_prev, u_prev, disturbance=self.drift, tan_slope=slope_prev
        )
        error = x - predicted
        error[2] = math.remainder(float(error[2]), 2.0 * math.pi)
        error = np.clip(error, -DRIFT_ERROR_CLIP, DRIFT_ERROR_CLIP)
        self.drift = np.clip(self.drift + gain * error / dt, -DRIFT_LIMITS, DRIFT_LIMITS)

    def _fly_search(self, t_s: float, decision: Decision) -> NDArray[np.float64]:
        """Waypoint steering to the zigzag's next corner at the tracking altitude."""
        wp = decision.waypoint_ne_m
        att = self.link.attitude_at(t_s)
        g = self.config.guidance
        lp = self.link.local_position
        pos = (lp.north_m, lp.east_m) if lp is not None else tuple(self._dr_position_ne)
        if wp is None or att is None:
            return np.zeros(4)
        bearing = math.atan2(wp[1] - pos[1], wp[0] - pos[0])
        err = math.remainder(bearing - att.yaw_rad, 2.0 * math.pi)
        r_max = math.radians(g.r_max_degps)
        r = float(np.clip(SEARCH_YAW_GAIN * err, -r_max, r_max))
        # Slow down while turning toward the corner; never backwards.
        u = decision.speed_mps * max(0.2, math.cos(err))
        w = 0.0
        echo = self._fresh_range_m(t_s)
        if echo is not None:
            # Hold the altitude the vehicle will track at: the standoff above the pipe top.
            target = self.reference.standoff_m + 2.0 * self.rig.pipe_radius_m
            w = float(np.clip(SEARCH_ALTITUDE_GAIN * (echo - target), -g.w_max_mps, g.w_max_mps))
        return np.array([min(u, g.u_max_mps), 0.0, w, r])

    def _enter_abort(self, t_s: float, cause: str) -> None:
        action = self.config.behaviour.abort_action
        if action == "stop":
            self.control.neutral(t_s)
            return
        self.control.fault_action = "hold_depth" if action == "hold" else "surface"
        self._pending = self.control.fault(t_s, cause)

    def _engage(self, t_s: float) -> None:
        """Arm and switch to GUIDED; retry after a refusal; stand by if the pilot takes over.

        The follower never fights the operator: once engaged, a disarm or a mode change made
        by someone else puts it in STANDBY, where it sends nothing until restarted.
        """
        pending = self._pending
        if self.phase is Phase.CONNECTING:
            if self.link.connected and t_s >= self._retry_at_s:
                refusal = self.control.refusal()
                if refusal is not None:
                    # Do not arm a vehicle this path cannot steer; look again later.
                    self._retry_at_s = t_s + ENGAGE_RETRY_S
                    if not self.events or not self.events[-1][1].endswith(refusal):
                        self.events.append((t_s, f"{self.phase.value}: {refusal}"))
                        log.warning("cannot engage: %s", refusal)
                        self.link.send_statustext(f"pipetrack: {refusal}"[:50])
                    return
                self._set_phase(t_s, Phase.ARMING, "autopilot heartbeat seen")
                self._pending = self.link.arm()
        elif self.phase in (Phase.ARMING, Phase.GUIDED) and pending is not None and pending.done:
            if pending.accepted and self.phase is Phase.ARMING:
                self._set_phase(t_s, Phase.GUIDED, "armed")
                self._pending = self.control.engage()
            elif pending.accepted:
                # The behaviour machine takes over from here: control_tick logs its first
                # state with the cause "<mode> engaged; ...".
                self._just_engaged = True
                self._pending = None
            else:
                what = "arming" if self.phase is Phase.ARMING else self.control.mode
                reason = self._autopilot_reason(pending)
                self._retry_at_s = t_s + ENGAGE_RETRY_S
                self._set_phase(
                    t_s,
                    Phase.CONNECTING,
                    f"{what} {pending.state.value}{reason}; retry in {ENGAGE_RETRY_S:.0f} s",
                )
                self._pending = None
        elif self.phase in ENGAGED and self.phase is not Phase.ABORT:
            # The ACK comes before the next HEARTBEAT shows the new state: judge a takeover
            # only once a heartbeat has confirmed armed + GUIDED. (In ABORT the follower
            # itself may have changed the mode.)
            engaged = self.link.armed and self.link.mode_name == self.control.mode
            if engaged:
                self._confirmed = True
            elif self._confirmed:
                cause = (
                    "autopilot disarmed"
                    if not self.link.armed
                    else f"autopilot left {self.control.mode} ({self.link.mode_name})"
                )
                self._set_phase(t_s, Phase.STANDBY, cause)
                self.control.stop()  # never fight the operator

    def _autopilot_reason(self, handle: CommandHandle) -> str:
        """The autopilot's STATUSTEXT explaining a refusal, if it sent one since the command."""
        texts = [t for t in self.link.statustexts if t.t_s >= handle.created_t_s]
        return f" ({texts[-1].text})" if texts else ""

    def _set_phase(self, t_s: float, phase: Phase, cause: str) -> None:
        log.info("phase %s -> %s: %s", self.phase.value, phase.value, cause)
        self.events.append((t_s, f"{self.phase.value} -> {phase.value}: {cause}"))
        self.phase = phase
        self.link.send_statustext(f"pipetrack {phase.value}: {cause}"[:50])


def sweep_offset_m(path_m: float, step_m: float, max_m: float) -> float:
    """A sideways search ``path_m`` metres along its way: out to ``+step_m``, across to
    ``-2 step_m``, back to ``+3 step_m``..., each corner one ``step_m`` further out, up to
    ``max_m`` (then between ``+-max_m``)."""
    pos, k = 0.0, 1
    left = max(0.0, path_m)
    while True:
        corner = (1.0 if k % 2 else -1.0) * min(max_m, k * step_m)
        leg = abs(corner - pos)
        if left <= leg:
            return pos + math.copysign(left, corner - pos)
        left -= leg
        pos = corner
        k += 1


def pipe_errors(line: PipeLine, pipe_radius_m: float) -> tuple[float, float, float]:
    """Cross-track, height above the pipe top, and heading error of the vehicle, from the pipe
    axis in its level frame (the vehicle's reference point is the origin).

    ``d`` is positive when the vehicle is to starboard of the pipe's direction, ``h`` positive
    above the pipe, ``psi_e`` = vehicle heading minus pipe heading.
    """
    y0, z0, theta, _phi = line.params()
    a = line.direction
    ah2 = float(a[0] ** 2 + a[1] ** 2)
    d = -y0 * math.cos(theta)
    # The axis point horizontally closest to the vehicle.
    s = -(y0 * float(a[1])) / ah2
    z_axis = z0 + s * float(a[2])
    return d, z_axis - pipe_radius_m, -theta
