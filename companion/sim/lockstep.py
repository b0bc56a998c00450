"""Run the pipe follower against the SITL in lockstep, faster than real time.

Bytes still travel through the real wire formats: the simulated echo sounder emits Tritech
``3P3`` lines that the real :class:`drivers.echosounder.TritechFramer` parses, and the autopilot
emulator speaks MAVLink 2 through an in-memory byte pipe to the real pymavlink-based
:class:`companion.autopilot.link.AutopilotLink`. Camera frames are handed over as images with
their capture timestamps.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from companion.autopilot.link import AutopilotLink
from companion.autopilot.transport import BytePipe, PipeMavfile
from companion.config import ServiceConfig
from companion.evaluation.scenes import axis_at_x1_level
from companion.follower import FrameResult, PipeFollower
from companion.geometry.lines import PipeLine
from companion.geometry.rig import Rig
from drivers.echosounder import NoEchoPolicy, TritechFramer
from sitl.camera import RenderedFrame, SimCameraSpec
from sitl.scenario import Scenario
from sitl.simulator import EchoMount, Simulator, Truth
from sitl.truth import TruthRecorder

log = logging.getLogger(__name__)

#: A frame counts as "pipe visible" in a camera when at least this many pixels show the pipe.
VISIBLE_MIN_PX = 200
#: Seed 000 Table 2 categories, measured against truth at x = 1 m.
TP_POSITION_M = 0.10
TP_ANGLE_DEG = 3.0

#: Phases in which the vehicle follows its target (the ``track`` summary's ticks).
FOLLOW_PHASES = frozenset({"track", "riser-follow"})

#: The keys `pipetrack sim --json` always prints (a contract: issue 2; more may follow them).
SUMMARY_KEYS = (
    "scenario",
    "seed",
    "sim_time_s",
    "wall_time_s",
    "realtime_factor",
    "cross_track_rms_m",
    "cross_track_max_m",
    "standoff_rms_m",
    "heading_rms_deg",
    "frames",
    "pipe_visible_frames",
    "localized_frames",
    "true_positive_rate",
    "false_positive_rate",
    "collisions",
    "min_clearance_m",
    "tracked_length_m",
    "mpc_solve_ms",
)


@dataclass(slots=True)
class FrameRecord:
    t_s: float
    visible: dict[str, bool]
    method: str
    error_pos_m: float | None
    error_angle_deg: float | None
    true_positive: bool
    false_positive: bool


@dataclass(slots=True)
class TickRecord:
    t_s: float
    phase: str
    north_m: float
    east_m: float
    down_m: float
    cross_track_m: float
    height_above_top_m: float
    standoff_error_m: float
    heading_error_deg: float
    along_track_m: float
    clearance_m: float
    seafloor_depth_m: float
    tracking: bool
    setpoint: tuple[float, float, float, float]
    mpc_solve_ms: float | None
    mpc_success: bool | None


@dataclass(slots=True)
class MissionRun:
    scenario: Scenario
    seed: int
    duration_s: float
    wall_time_s: float = 0.0
    frames: list[FrameRecord] = field(default_factory=list)
    ticks: list[TickRecord] = field(default_factory=list)
    pipe_path_ne_m: list[tuple[float, float]] = field(default_factory=list)
    pipe_top_depth_m: list[float] = field(default_factory=list)
    events: list[tuple[float, str]] = field(default_factory=list)
    echo_frames: int = 0
    forward_echo_frames: int = 0
    echo_dropped: int = 0
    mpc_failures: int = 0


def camera_specs(rig: Rig, rate_hz: float) -> list[SimCameraSpec]:
    """The SITL's cameras, built from the rig (the SITL has no rig loader of its own)."""
    out = []
    for name, mc in rig.cameras.items():
        cam, mount = mc.camera, mc.mount
        out.append(
            SimCameraSpec(
                name=name,
                width=cam.width_px,
                height=cam.height_px,
                K=cam.K.copy(),
                D=cam.D.copy(),
                position_m=np.array(mount.position_m),
                rpy_deg=np.array(mount.rpy_deg),
                rate_hz=rate_hz,
            )
        )
    return out


def _truth_at_x1(sim: Simulator, truth: Truth) -> PipeLine:
    """The followed target's true axis where it crosses x = 1 m of level, with its tangent
    there (seed 000's reference, as ``pipetrack eval`` scores; the nearest segment's line
    would be the tangent under the vehicle, degrees off on a bend at x = 1 m)."""
    point, direction = axis_at_x1_level(
        sim.world.target(truth.t_s), truth.position_ned_m, truth.rpy_rad[2]
    )
    return PipeLine.make(point, direction)


def _score_frame(
    result: FrameResult, truth_line: PipeLine, visible: dict[str, bool]
) -> FrameRecord:
    any_visible = any(visible.values())
    loc = result.localization
    err_pos: float | None = None
    err_ang: float | None = None
    tp = fp = False
    if loc is not None:
        est = loc.line.summary_at(1.0)
        ref = truth_line.summary_at(1.0)
        err_pos = math.hypot(est.y_m - ref.y_m, est.z_m - ref.z_m)
        err_ang = max(abs(est.theta_deg - ref.theta_deg), abs(est.phi_deg - ref.phi_deg))
        good = err_pos <= TP_POSITION_M and err_ang <= TP_ANGLE_DEG
        tp = any_visible and good
        fp = (not any_visible) or not good
    return FrameRecord(result.t_s, visible, loc.method if loc else "none", err_pos, err_ang, tp, fp)


def run_lockstep(
    scenario: Scenario,
    rig: Rig,
    config: ServiceConfig,
    *,
    duration_s: float,
    seed: int,
    progress: Callable[[float], None] | None = None,
    truth_path: Path | None = None,
    operator: Sequence[tuple[float, bytes]] = (),
    render_workers: int | None = None,
) -> MissionRun:
    """Fly ``scenario`` for ``duration_s`` simulated seconds and record what happened.

    :param progress: called with the simulated time after every control tick.
    :param truth_path: write the SITL's per-frame ground truth there (JSON Lines).
    :param operator: ``(t_s, bytes)``: MAVLink bytes put on the autopilot's link at simulated
        time ``t_s``, as a ground station on the same MAVLink network would send them (a
        disarm, a mode change): a scripted operator, for rehearsing takeovers.
    :param render_workers: camera worker processes of the simulator
        (:class:`sitl.simulator.Simulator`; None: its default for this machine, 0: none). The
        run is the same for any value; they are stopped when the run ends, also on an error.
    """
    sim_end, service_end = BytePipe.pair()
    echo_mount = (
        EchoMount(rig.echosounder.position_m, rig.echosounder.rpy_deg) if rig.echosounder else None
    )
    with Simulator(
        scenario,
        camera_specs(rig, config.cameras.rate_hz),
        echo_mount,
        sim_end,
        seed=seed,
        render_workers=render_workers,
    ) as sim:
        return _fly(sim, service_end, rig, config, duration_s, seed, progress, truth_path,
                    operator)


def _fly(
    sim: Simulator,
    service_end: BytePipe,
    rig: Rig,
    config: ServiceConfig,
    duration_s: float,
    seed: int,
    progress: Callable[[float], None] | None,
    truth_path: Path | None,
    operator: Sequence[tuple[float, bytes]],
) -> MissionRun:
    """The body of :func:`run_lockstep`, on its simulator."""
    scenario = sim.scenario
    link = AutopilotLink(
        PipeMavfile(
            service_end,
            source_system=config.autopilot.gcs_sysid,
            source_component=config.autopilot.own_compid,
        ),
        sim.clock,
        gcs_sysid=config.autopilot.gcs_sysid,
        heartbeat_period_s=1.0 / config.autopilot.heartbeat_rate_hz,
    )
    # Simulated time: no wall-time bound on the MPC's solves, or a loaded computer would
    # change the run (a solve cut short steers differently).
    follower = PipeFollower(rig, config, link, realtime=False)
    no_echo = NoEchoPolicy(
        kind=config.echosounder.no_echo, max_range_m=config.echosounder.max_range_m
    )
    framer = TritechFramer(no_echo=no_echo)
    # The forward-looking sounder (clearance ahead; a riser rising ahead) has its own line.
    forward_framer = TritechFramer(no_echo=no_echo)
    run = MissionRun(scenario, seed, duration_s)
    pipe = sim.world.target(0.0)
    run.pipe_path_ne_m = [(float(p[0]), float(p[1])) for p in pipe.axis_ned_m]
    run.pipe_top_depth_m = [float(p[2]) - pipe.radius_m for p in pipe.axis_ned_m]
    control_dt = 1.0 / config.guidance.rate_hz
    next_control = 0.0
    recorder = TruthRecorder(truth_path) if truth_path is not None else None
    def on_frames(frames: dict[str, RenderedFrame], captured: Truth, t_s: float) -> None:
        # Frames arrive the scenario's camera latency after their capture; the follower and
        # the scoring take them at their capture time.
        link.poll()
        result = follower.on_frames(captured.t_s, {n: f.image for n, f in frames.items()})
        visible = {n: f.truth.visible_px >= VISIBLE_MIN_PX for n, f in frames.items()}
        run.frames.append(_score_frame(result, _truth_at_x1(sim, captured), visible))
        if recorder is not None:
            recorder.write(captured, frames)

    scripted = sorted(operator, key=lambda item: item[0])
    wall0 = time.perf_counter()
    while sim.t_s < duration_s - 1e-9:
        while scripted and scripted[0][0] <= sim.t_s + 1e-9:
            service_end.write(scripted.pop(0)[1])
        out = sim.step()
        t = out.t_s
        if out.echo_bytes:
            for sample in framer.data_received(out.echo_bytes, t):
                follower.on_range(sample)
        if out.forward_echo_bytes:
            for sample in forward_framer.data_received(out.forward_echo_bytes, t):
                follower.on_forward_range(sample)
        if out.frames and out.frame_truth is not None:
            on_frames(out.frames, out.frame_truth, t)
        if t + 1e-9 >= next_control:
            next_control += control_dt
            ctl = follower.control_tick(t)
            truth = sim.truth()  # computed once per step: a capture on it shares it
            heading_err = math.degrees(
                math.atan2(truth.pipe_direction_level[1], truth.pipe_direction_level[0])
            )
            run.ticks.append(
                TickRecord(
                    t_s=t,
                    phase=ctl.phase.value,
                    north_m=float(truth.position_ned_m[0]),
                    east_m=float(truth.position_ned_m[1]),
                    down_m=float(truth.position_ned_m[2]),
                    cross_track_m=truth.cross_track_m,
                    height_above_top_m=truth.height_above_top_m,
                    standoff_error_m=truth.height_above_top_m - follower.reference.standoff_m,
                    heading_error_deg=heading_err,
                    along_track_m=truth.along_track_m,
                    clearance_m=truth.clearance_m,
                    seafloor_depth_m=sim.world.seafloor.depth_at(
                        float(truth.position_ned_m[0]), float(truth.position_ned_m[1])
                    ),
                    tracking=ctl.state is not None,
                    setpoint=tuple(float(v) for v in ctl.setpoint),  # type: ignore[arg-type]
                    mpc_solve_ms=None if ctl.mpc is None else 1e3 * ctl.mpc.solve_time_s,
                    mpc_success=None if ctl.mpc is None else ctl.mpc.success,
                )
            )
            if progress is not None:
                progress(t)
    # The frames captured in the run's last latency: the service still sees them (a run of
    # D s holds D * rate frames), no control acts on them.
    for frames, captured in sim.flush_frames():
        on_frames(frames, captured, sim.t_s)
    run.wall_time_s = time.perf_counter() - wall0
    if recorder is not None:
        recorder.close()
    run.events = list(follower.events)
    run.echo_frames = framer.health.frames
    run.forward_echo_frames = forward_framer.health.frames
    run.echo_dropped = framer.health.dropped_lines + framer.health.checksum_errors
    run.mpc_failures = follower.mpc.failures
    return run


def _rms(values: NDArray[np.float64]) -> float:
    return float(np.sqrt(np.mean(values**2))) if len(values) else float("nan")


def summarize(run: MissionRun) -> dict[str, object]:
    """The ``--json`` summary (issue 2 lists the keys; they are a contract)."""
    ticks = run.ticks
    ct = np.array([t.cross_track_m for t in ticks])
    so = np.array([t.standoff_error_m for t in ticks])
    he = np.array([t.heading_error_deg for t in ticks])
    clearance = np.array([t.clearance_m for t in ticks])
    contacts = 0
    in_contact = False
    for c in clearance:
        if c <= 0.0 and not in_contact:
            contacts += 1
        in_contact = c <= 0.0
    # Distance along the target's axis (the truth's arc length: 3D, so a riser's climb counts)
    # in the direction the vehicle follows it: up a riser from its touchdown that is toward
    # decreasing arc length.
    direction = 1.0
    if len(ticks) >= 2 and ticks[-1].along_track_m < ticks[0].along_track_m:
        direction = -1.0
    tracked = 0.0
    for a, b in zip(ticks[:-1], ticks[1:], strict=False):
        if a.tracking and b.tracking:
            tracked += max(0.0, direction * (b.along_track_m - a.along_track_m))
    # The same errors over the ticks flown in TRACK or RISER-FOLLOW only (after the approach).
    following = [t for t in ticks if t.phase in FOLLOW_PHASES]
    ct_f = np.array([t.cross_track_m for t in following])
    so_f = np.array([t.standoff_error_m for t in following])
    frames = run.frames
    visible = [f for f in frames if any(f.visible.values())]
    solve = np.array([t.mpc_solve_ms for t in ticks if t.mpc_solve_ms is not None])
    sim_time = ticks[-1].t_s if ticks else 0.0
    return {
        "scenario": run.scenario.name,
        "seed": run.seed,
        "sim_time_s": round(sim_time, 3),
        "wall_time_s": round(run.wall_time_s, 3),
        "realtime_factor": round(sim_time / run.wall_time_s, 2) if run.wall_time_s else None,
        "cross_track_rms_m": round(_rms(ct), 4),
        "cross_track_max_m": round(float(np.max(np.abs(ct))), 4) if len(ct) else None,
        "standoff_rms_m": round(_rms(so), 4),
        "heading_rms_deg": round(_rms(he), 3),
        "frames": len(frames),
        "pipe_visible_frames": len(visible),
        "localized_frames": sum(f.method != "none" for f in frames),
        "true_positive_rate": round(sum(f.true_positive for f in frames) / len(visible), 4)
        if visible
        else None,
        "false_positive_rate": round(sum(f.false_positive for f in frames) / len(frames), 4)
        if frames
        else None,
        "collisions": contacts,
        "min_clearance_m": round(float(clearance.min()), 4) if len(clearance) else None,
        "tracked_length_m": round(tracked, 2),
        "mpc_solve_ms": {
            "median": round(float(np.median(solve)), 3) if len(solve) else None,
            "p99": round(float(np.percentile(solve, 99)), 3) if len(solve) else None,
        },
        "mpc_failures": run.mpc_failures,
        "methods": {
            m: sum(f.method == m for f in frames) for m in sorted({f.method for f in frames})
        },
        "echo_lines": run.echo_frames,
        "echo_dropped": run.echo_dropped,
        "events": [f"{t:.2f}s {e}" for t, e in run.events],
        "track": {
            "ticks": len(following),
            "cross_track_rms_m": round(_rms(ct_f), 4) if len(ct_f) else None,
            "standoff_rms_m": round(_rms(so_f), 4) if len(so_f) else None,
        },
        "forward_echo_lines": run.forward_echo_frames,
    }
