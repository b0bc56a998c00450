"""Service configuration: the schema of ``pipetrack.toml`` and its loader.

One TOML file configures the service; every key is optional and validated at load
into the frozen dataclasses below. Switching between the simulator and the vehicle
is a matter of URLs in this file, never a code branch. The reference of every key
is ``docs/config.md`` (generated from this schema by :func:`config_reference`);
the annotated example is ``companion/data/pipetrack.toml``.

Nothing here reads the home directory or environment variables: the only input is
the file named by the caller.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from companion.settings import describe, format_markdown, load_section, load_toml, setting

__all__ = [
    "DEFAULT_CONFIG_PATH",
    "DEFAULT_RIG_PATH",
    "STANDARD_BAUD_RATES",
    "AutopilotConfig",
    "BehaviourConfig",
    "CamerasConfig",
    "EchosounderConfig",
    "GuidanceConfig",
    "LocalizationConfig",
    "LogConfig",
    "PerceptionConfig",
    "PipeConfig",
    "RigConfig",
    "ServiceConfig",
    "TelemetryConfig",
    "TrackingConfig",
    "VehicleConfig",
    "config_reference",
    "load_service_config",
]

_DATA_DIR = Path(__file__).parent / "data"

#: The annotated example configuration shipped with the package (equal to the defaults).
DEFAULT_CONFIG_PATH = _DATA_DIR / "pipetrack.toml"
#: The rig used when ``[rig] path`` is empty.
DEFAULT_RIG_PATH = _DATA_DIR / "rigs" / "default" / "rig.toml"

#: Baud rates the Tritech echo sounders can be ordered with (1200 .. 115200).
STANDARD_BAUD_RATES = (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200)


@dataclass(frozen=True, slots=True)
class VehicleConfig:
    """``[vehicle]``: identity of this vehicle."""

    id: str = setting(
        "rov1",
        doc="Vehicle name; the Zenoh key segment under which telemetry is published.",
        pattern=r"[A-Za-z0-9_-]+",
    )


@dataclass(frozen=True, slots=True)
class RigConfig:
    """``[rig]``: which rig file (camera and echo sounder mounts, calibrations)."""

    path: str = setting(
        "",
        doc=(
            "Rig TOML file; empty = the built-in default rig. A relative path is relative"
            " to the directory of this config file (no ~ expansion)."
        ),
    )


@dataclass(frozen=True, slots=True)
class PipeConfig:
    """``[pipe]``: the pipe being followed."""

    diameter_m: float | None = setting(
        None,
        doc="Outer pipe diameter [m]; omit the key to take it from the rig's [pipe] table.",
        gt=0.0,
        max=5.0,
    )


@dataclass(frozen=True, slots=True)
class AutopilotConfig:
    """``[autopilot]``: the MAVLink link to the ArduSub autopilot."""

    url: str = setting(
        "tcp:127.0.0.1:5777",
        doc=(
            "MAVLink endpoint (pymavlink style: tcp:HOST:PORT, udpin:HOST:PORT,"
            " udpout:HOST:PORT, or a serial device); BlueOS serves tcp:127.0.0.1:5777."
        ),
        nonempty=True,
    )
    gcs_sysid: int = setting(
        255,
        doc=(
            "System id we send control messages and heartbeats as; must equal the"
            " autopilot's MAV_GCS_SYSID (SYSID_MYGCS) or ArduSub ignores them."
        ),
        min=1,
        max=255,
    )
    own_sysid: int = setting(
        1, doc="System id of the vehicle (the autopilot's SYSID_THISMAV).", min=1, max=255
    )
    own_compid: int = setting(
        191,
        doc="Our MAVLink component id (BlueOS components use 194; 191 avoids them).",
        min=1,
        max=255,
    )
    control_path: Literal["guided", "alt_hold"] = setting(
        "guided",
        doc=(
            "How setpoints reach the vehicle: guided = GUIDED velocity setpoints (needs a"
            " position estimate); alt_hold = ALT_HOLD with MANUAL_CONTROL, attitude and"
            " depth targets."
        ),
    )
    setpoint_rate_hz: float = setting(
        10.0,
        doc="Rate at which setpoints / MANUAL_CONTROL are sent [Hz].",
        min=10.0,
        max=50.0,
    )
    heartbeat_rate_hz: float = setting(
        1.0,
        doc="GCS HEARTBEAT rate [Hz]; ArduSub's GCS failsafe trips after 5 s without one.",
        min=0.5,
        max=10.0,
    )
    fault_action: Literal["hold_depth", "surface"] = setting(
        "hold_depth",
        doc=(
            "What the service commands on an internal fault, after neutral setpoints:"
            " hold_depth = switch to ALT_HOLD, surface = switch to SURFACE."
        ),
    )
    distance_sensor: bool = setting(
        True,
        doc=(
            "Forward the down echo sounder range to the autopilot as DISTANCE_SENSOR"
            " (orientation 25, cm, at the echo sounder rate); ArduSub uses it with"
            " RNGFND1_TYPE = 10."
        ),
    )
    signing_key_file: str = setting(
        "",
        doc=(
            "MAVLink 2 signing key file (64 hex digits, 32 raw bytes, or a MAVProxy"
            " passphrase); empty = no signing. While signing is on, unsigned messages are"
            " rejected. A relative path is relative to the working directory of the service."
        ),
    )
    tlog: bool = setting(
        True,
        doc="Write each mission's MAVLink traffic to mavlink.tlog in its mission log directory.",
    )


@dataclass(frozen=True, slots=True)
class EchosounderConfig:
    """``[echosounder]``: the altimeter / echo sounder serial link."""

    url: str = setting(
        "",
        doc=(
            "pyserial URL of the echo sounder (/dev/ttyUSB0, socket://HOST:PORT,"
            " hwgrep://VID:PID, loop://); empty = no echo sounder."
        ),
    )
    baud: int = setting(
        9600,
        doc="Serial baud rate, as ordered with the unit (Tritech default 9600).",
        choices=STANDARD_BAUD_RATES,
    )
    format: Literal["auto", "3P2", "3P3", "2P3", "mm", "nmea"] = setting(
        "auto",
        doc=(
            "Output format of the unit: 3P2 = xxx.xxm, 3P3 = xxx.xxxm, 2P3 = xx.xxxm,"
            " mm = integer millimetres, nmea = $xxDBT sentences, auto = detect per line."
        ),
    )
    no_echo: Literal["zero", "max"] = setting(
        "zero",
        doc=(
            "What the unit outputs when it hears no echo (its Zero / Max No Echo switch);"
            " such readings are reported as no echo, not as a range."
        ),
    )
    max_range_m: float = setting(
        50.0,
        doc=(
            "Maximum range of the unit [m]; readings at or beyond it are not ranges"
            ' (with no_echo = "max" they mean no echo).'
        ),
        gt=0.0,
        max=1000.0,
    )


@dataclass(frozen=True, slots=True)
class ImuConfig:
    """``[imu]``: an attitude sensor of the companion's own (drivers/imu)."""

    url: str = setting(
        "",
        doc=(
            "URL of the IMU: a serial device or pyserial URL for a VN-100 or an Xsens MTi"
            " (Xbus), can://INTERFACE/CHANNEL for an MTi on CAN; empty = use the autopilot's"
            " ATTITUDE messages."
        ),
    )
    format: Literal["auto", "vn100", "xsens", "can"] = setting(
        "auto",
        doc="Wire format: vn100 ($VNYMR/$VNQMR), xsens (Xbus MTData2), can; auto = detect.",
    )
    baud: int = setting(
        115200,
        doc="Serial baud rate (VN-100 and MTi factory default 115200).",
        choices=(*STANDARD_BAUD_RATES, 230400, 460800, 921600),
    )
    mount_rpy_deg: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0),
        doc=(
            "Roll, pitch, yaw of the sensor frame in the body frame [deg] (DESIGN.md mount"
            " convention); samples are reported in body after this rotation."
        ),
        min=-180.0,
        max=180.0,
    )


@dataclass(frozen=True, slots=True)
class CamerasConfig:
    """``[cameras]``: where the left / right camera frames come from."""

    left_url: str = setting("", doc="Source of the left camera frames; empty = no left camera.")
    right_url: str = setting("", doc="Source of the right camera frames; empty = no right camera.")
    time_offset_s: float = setting(
        0.0,
        doc=(
            "Camera clock minus IMU clock [s]; subtracted from frame capture times to"
            " pair frames with attitude samples."
        ),
        min=-5.0,
        max=5.0,
    )
    rate_hz: float = setting(
        10.0, doc="Frame rate requested from the cameras [Hz].", gt=0.0, max=120.0
    )


@dataclass(frozen=True, slots=True)
class PerceptionConfig:
    """``[perception]``: pipe detection in the images."""

    detector: Literal["pipetrack"] = setting(
        "pipetrack",
        doc=(
            "Pipe detector backend (pipetrack: flat-fielded colour segmentation, subpixel"
            " edges followed frame to frame; docs/perception.md)."
        ),
    )
    min_confidence: float = setting(
        0.4,
        doc=(
            "Detections below this confidence are discarded (0 .. 1). 0.4 keeps the faint"
            " but correct detections of turbid water; it adds no false positives in the"
            " built-in scenarios (pipetrack eval)."
        ),
        min=0.0,
        max=1.0,
    )


@dataclass(frozen=True, slots=True)
class LocalizationConfig:
    """``[localization]``: 3D pipe axis from the detections."""

    method: Literal["auto", "stereo", "mono-echo", "mono-diameter", "fused"] = setting(
        "auto",
        doc=(
            "stereo = intersect the left and right camera planes; mono-echo = one camera"
            " plane with the seafloor plane from the echo sounder; mono-diameter = one"
            " camera's two edge planes and the pipe diameter; fused = least squares over"
            " every available constraint; auto = fused when more constraints are available"
            " than one method needs, else the first of stereo, mono-echo, mono-diameter"
            " that works."
        ),
    )
    min_plane_angle_deg: float = setting(
        2.0,
        doc=(
            "Degeneracy threshold [deg]: planes meeting at a smaller angle are reported"
            " as degenerate instead of intersected."
        ),
        gt=0.0,
        max=45.0,
    )


@dataclass(frozen=True, slots=True)
class TrackingConfig:
    """``[tracking]``: filtering of the pipe axis over time."""

    gate_sigma: float = setting(
        3.5,
        doc="Measurements farther than this many standard deviations are rejected.",
        gt=0.0,
        max=20.0,
    )
    lost_after_s: float = setting(
        3.0,
        doc="The track is declared lost after this long without an accepted measurement [s].",
        gt=0.0,
        max=120.0,
    )
    process_noise_pos_m: float = setting(
        0.02,
        doc="Process noise: standard deviation of the pipe position drift per second [m].",
        min=0.0,
        max=10.0,
    )
    process_noise_angle_deg: float = setting(
        0.5,
        doc="Process noise: standard deviation of the pipe direction drift per second [deg].",
        min=0.0,
        max=45.0,
    )
    confirm_frames: int = setting(
        3,
        doc="A track restarts (after a loss, unless the coasted track agrees, or in place of"
        " one the measurements keep rejecting) only on this many consecutive measurements that"
        " agree with each other; 1 restarts on any one.",
        min=1,
        max=20,
    )


@dataclass(frozen=True, slots=True)
class GuidanceConfig:
    """``[guidance]``: the model-predictive controller that follows the pipe."""

    rate_hz: float = setting(10.0, doc="Controller update rate [Hz].", min=1.0, max=50.0)
    horizon: int = setting(20, doc="Prediction horizon [steps of 1/rate_hz].", min=5, max=100)
    standoff_m: float = setting(
        1.5,
        doc="Desired height of the vehicle reference point above the pipe top [m].",
        min=0.3,
        max=10.0,
    )
    speed_mps: float = setting(0.3, doc="Desired speed along the pipe [m/s].", min=0.0, max=1.5)
    min_clearance_m: float = setting(
        0.5,
        doc=(
            "Minimum height of the vehicle reference point above the pipe top [m] (the MPC's"
            " clearance constraint: soft, exact while it can be met)."
        ),
        min=0.0,
        max=10.0,
    )
    min_seafloor_clearance_m: float = setting(
        0.8,
        doc=(
            "Minimum height of the vehicle reference point above the seafloor [m], from the"
            " down echo sounder; raises the MPC's clearance floor where the pipe lies low."
        ),
        min=0.0,
        max=10.0,
    )
    min_forward_clearance_m: float = setting(
        1.5,
        doc=(
            "Minimum range ahead from the forward echo sounder [m]: the MPC may advance"
            " only as far as the range less this."
        ),
        min=0.0,
        max=50.0,
    )
    u_max_mps: float = setting(0.6, doc="Surge setpoint limit [m/s].", gt=0.0, max=3.0)
    v_max_mps: float = setting(0.6, doc="Sway setpoint limit [m/s].", gt=0.0, max=3.0)
    w_max_mps: float = setting(0.4, doc="Heave setpoint limit [m/s].", gt=0.0, max=3.0)
    r_max_degps: float = setting(20.0, doc="Yaw-rate setpoint limit [deg/s].", gt=0.0, max=180.0)
    cross_track_weight: float = setting(
        40.0, doc="MPC weight on the squared cross-track error [1/m^2].", min=0.0, max=1e6
    )
    standoff_weight: float = setting(
        40.0, doc="MPC weight on the squared standoff error [1/m^2].", min=0.0, max=1e6
    )
    heading_weight: float = setting(
        5.0, doc="MPC weight on the squared heading error [1/rad^2].", min=0.0, max=1e6
    )
    speed_weight: float = setting(
        10.0, doc="MPC weight on the squared along-track speed error [s^2/m^2].", min=0.0, max=1e6
    )
    input_weight: float = setting(
        1.0,
        doc="MPC weight on each setpoint's deviation from its steady-state value.",
        min=0.0,
        max=1e6,
    )
    input_rate_weight: float = setting(
        2.0, doc="MPC weight on each setpoint's change per step.", min=0.0, max=1e6
    )
    input_moves: int = setting(
        8,
        doc=(
            "Free setpoint moves over the horizon (move blocking; the first ones one step"
            " long); 0 = every step free."
        ),
        min=0,
        max=100,
    )
    solver: Literal["gn-qp", "sqpmethod", "ipopt"] = setting(
        "gn-qp",
        doc=(
            "gn-qp = our Gauss-Newton SQP on the condensed QP (dual active set); sqpmethod ="
            " CasADi's SQP with qrqp; ipopt = IPOPT (the benchmark's baseline)."
        ),
    )
    max_iter: int = setting(3, doc="Maximum SQP (QP) iterations per control step.", min=1, max=1000)
    max_solve_ms: float = setting(
        20.0,
        doc="Wall-time bound of one solve [ms] (checked between iterations; not sqpmethod;"
        " not in simulated time: pipetrack sim and replay solve to max_iter, so that their"
        " runs do not depend on the computer's load).",
        gt=0.0,
        max=1000.0,
    )
    disturbance_gain: float = setting(
        0.05,
        doc=(
            "Gain of the drift estimator per control tick (0 = off): the fraction of the"
            " model's one-step prediction error taken into the estimated drift."
        ),
        min=0.0,
        max=1.0,
    )
    compile: bool = setting(
        True,
        doc=(
            "Compile the MPC's model functions to C with the system C compiler and cache"
            " them (falls back to CasADi's virtual machine without a compiler)."
        ),
    )
    cache_dir: str = setting(
        "",
        doc=(
            "Directory of the compiled-code cache; empty = pipetrack-codegen in the system"
            " temporary directory. A relative path is relative to the working directory."
        ),
    )


@dataclass(frozen=True, slots=True)
class BehaviourConfig:
    """``[behaviour]``: the state machine around the MPC (companion.behaviour)."""

    target: Literal["auto", "pipe", "riser"] = setting(
        "auto",
        doc=(
            "What is followed: pipe = TRACK, riser = RISER-FOLLOW, auto = RISER-FOLLOW while"
            " the tracked axis is steeper than riser_slope_deg."
        ),
    )
    search_route_ne_m: tuple[tuple[float, float], ...] = setting(
        (),
        doc=(
            "Expected route of the pipe, [north, east] points in the autopilot's local frame"
            " [m]; empty = the line ahead along the heading at engagement."
        ),
    )
    search_half_width_m: float = setting(
        12.0,
        doc="Largest half-width of the search zigzag across the route [m].",
        gt=0.0,
        max=1000.0,
    )
    search_widen_m: float = setting(
        3.0, doc="Growth of the zigzag's half-width per leg [m].", gt=0.0, max=1000.0
    )
    search_leg_advance_m: float = setting(
        4.0, doc="Advance along the route per zigzag leg [m].", gt=0.0, max=1000.0
    )
    search_speed_mps: float = setting(0.4, doc="Speed while searching [m/s].", gt=0.0, max=2.0)
    search_timeout_s: float = setting(
        900.0, doc="ABORT after this long in SEARCH without a pipe [s].", gt=0.0, max=86400.0
    )
    acquire_speed_mps: float = setting(
        0.15, doc="Speed along the pipe while converging onto it [m/s].", min=0.0, max=2.0
    )
    acquire_cross_track_m: float = setting(
        0.25, doc="ACQUIRE -> TRACK: largest cross-track error [m].", gt=0.0, max=10.0
    )
    acquire_height_m: float = setting(
        0.25, doc="ACQUIRE -> TRACK: largest standoff error [m].", gt=0.0, max=10.0
    )
    acquire_heading_deg: float = setting(
        15.0, doc="ACQUIRE -> TRACK: largest heading error [deg].", gt=0.0, max=90.0
    )
    acquire_confirm_s: float = setting(
        1.0, doc="ACQUIRE -> TRACK: time within those bounds [s].", min=0.0, max=60.0
    )
    reacquire_coast_m: float = setting(
        10.0,
        doc="REACQUIRE: distance coasted along the last estimate [m].",
        min=0.0,
        max=1000.0,
    )
    reacquire_widen_m: float = setting(
        1.0,
        doc="REACQUIRE: growth of the sweep's half-width per leg after coasting [m].",
        gt=0.0,
        max=100.0,
    )
    reacquire_leg_m: float = setting(
        4.0, doc="REACQUIRE: advance along the estimate per sweep leg [m].", gt=0.0, max=100.0
    )
    reacquire_max_m: float = setting(
        30.0,
        doc="REACQUIRE -> SEARCH after this distance without a pipe [m].",
        gt=0.0,
        max=10000.0,
    )
    riser_slope_deg: float = setting(
        12.0, doc="target = auto: RISER-FOLLOW above this axis slope [deg].", gt=0.0, max=89.0
    )
    riser_module_clearance_m: float = setting(
        0.9,
        doc=(
            "RISER-FOLLOW: clearance floor above the riser top raised by this [m], for the"
            " buoyancy modules."
        ),
        min=0.0,
        max=20.0,
    )
    abort_action: Literal["stop", "hold", "surface"] = setting(
        "stop",
        doc=(
            "ABORT: stop = zero setpoints (the autopilot holds depth and heading), hold ="
            " switch to ALT_HOLD, surface = switch to SURFACE."
        ),
    )
    abort_after_mpc_failures: int = setting(
        50, doc="ABORT after this many consecutive MPC failures (fault).", min=1, max=100000
    )


@dataclass(frozen=True, slots=True)
class TelemetryConfig:
    """``[telemetry]``: field telemetry and operator commands over Zenoh."""

    enabled: bool = setting(
        True,
        doc="Publish telemetry under pipetrack/ID/ (ID = vehicle.id) over Zenoh; false = no Zenoh.",
    )
    zenoh_config: str = setting(
        "",
        doc=(
            "Zenoh JSON5 config file; empty = Zenoh defaults. A relative path is relative"
            " to the directory of this config file; so are the credential and certificate"
            " paths inside it."
        ),
    )
    rate_hz: float = setting(
        2.0,
        doc=(
            "Publication rate of state, pose, pipe and setpoint [Hz], each unless its own"
            " key (state_rate_hz, ...) is set."
        ),
        gt=0.0,
        max=50.0,
    )
    state_rate_hz: float | None = setting(
        None, doc="Rate of pipetrack/ID/state [Hz]; unset = rate_hz.", gt=0.0, max=50.0
    )
    pose_rate_hz: float | None = setting(
        None, doc="Rate of pipetrack/ID/pose [Hz]; unset = rate_hz.", gt=0.0, max=50.0
    )
    pipe_rate_hz: float | None = setting(
        None, doc="Rate of pipetrack/ID/pipe [Hz]; unset = rate_hz.", gt=0.0, max=50.0
    )
    setpoint_rate_hz: float | None = setting(
        None, doc="Rate of pipetrack/ID/setpoint [Hz]; unset = rate_hz.", gt=0.0, max=50.0
    )
    health_rate_hz: float = setting(1.0, doc="Rate of pipetrack/ID/health [Hz].", gt=0.0, max=50.0)
    events_max_per_s: float = setting(
        20.0,
        doc=(
            "Mission events are sent as they happen, up to this many per second (burst of"
            " the same size); the excess is dropped and counted."
        ),
        gt=0.0,
        max=1000.0,
    )
    preview_rate_hz: float = setting(
        0.5,
        doc="Rate of the JPEG preview of each camera, pipetrack/ID/preview/CAMERA [Hz]; 0 = off.",
        min=0.0,
        max=10.0,
    )
    preview_width_px: int = setting(
        320, doc="Width the preview is scaled down to [px] (aspect kept).", min=64, max=1920
    )
    preview_jpeg_quality: int = setting(
        70, doc="JPEG quality of the preview (OpenCV IMWRITE_JPEG_QUALITY).", min=10, max=95
    )
    commands: bool = setting(
        True,
        doc=(
            "Serve operator commands on pipetrack/ID/cmd. Only declared when the Zenoh"
            " config enables authentication (usrpwd or mTLS) and access_control with default"
            " deny; otherwise refused with an error in the log."
        ),
    )


@dataclass(frozen=True, slots=True)
class LogConfig:
    """``[log]``: the mission log."""

    dir: str = setting(
        "missions",
        doc=(
            "Directory the mission logs are written to; a relative path is relative to the"
            " working directory of the service at run time."
        ),
        nonempty=True,
    )


@dataclass(frozen=True, slots=True)
class ServiceConfig:
    """The whole service configuration, as loaded from ``pipetrack.toml``.

    ``rig_path`` and ``zenoh_config_path`` are not TOML keys: :func:`load_service_config`
    resolves them from ``rig.path`` and ``telemetry.zenoh_config`` against the
    directory of the config file. A ``ServiceConfig`` built in code keeps the default
    rig unless ``rig_path`` is given.
    """

    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    rig: RigConfig = field(default_factory=RigConfig)
    pipe: PipeConfig = field(default_factory=PipeConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    echosounder: EchosounderConfig = field(default_factory=EchosounderConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    cameras: CamerasConfig = field(default_factory=CamerasConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    localization: LocalizationConfig = field(default_factory=LocalizationConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    behaviour: BehaviourConfig = field(default_factory=BehaviourConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    log: LogConfig = field(default_factory=LogConfig)
    #: Resolved rig file (existence is checked by the rig loader, not here).
    rig_path: Path = field(default=DEFAULT_RIG_PATH, metadata={"derived": True})
    #: Resolved Zenoh config file, or None for Zenoh's defaults.
    zenoh_config_path: Path | None = field(default=None, metadata={"derived": True})


def _resolve(config_dir: Path, value: str) -> Path:
    """``value`` as a path; relative paths are taken from ``config_dir``."""
    p = Path(value)
    return p if p.is_absolute() else Path(os.path.abspath(config_dir / p))


def load_service_config(path: str | os.PathLike[str] | None) -> ServiceConfig:
    """Load and validate the service configuration.

    :param path: the TOML file, or ``None`` for all defaults (no file is read then).
    :returns: the validated configuration, with ``rig_path`` and
        ``zenoh_config_path`` resolved relative to the file's directory.
    :raises ConfigError: if the file is missing, unreadable, not TOML, or any key is
        unknown, of the wrong type or out of range; ``str(err)`` is one line naming
        the file and the dotted key.
    """
    if path is None:
        return ServiceConfig()
    config_path = Path(path)
    cfg = load_section(ServiceConfig, load_toml(config_path), path=config_path)
    config_dir = config_path.parent
    rig_path = DEFAULT_RIG_PATH if cfg.rig.path == "" else _resolve(config_dir, cfg.rig.path)
    zenoh = cfg.telemetry.zenoh_config
    zenoh_path = None if zenoh == "" else _resolve(config_dir, zenoh)
    return dataclasses.replace(cfg, rig_path=rig_path, zenoh_config_path=zenoh_path)


_TABLE_DOCS = {
    "vehicle": "Identity of this vehicle.",
    "rig": "Which rig file describes the sensor mounts and calibrations.",
    "pipe": "The pipe being followed.",
    "autopilot": "The MAVLink link to the ArduSub autopilot.",
    "echosounder": "The echo sounder (altimeter) serial link.",
    "imu": "The companion's own IMU, if it has one.",
    "cameras": "Where the camera frames come from.",
    "perception": "Pipe detection in the images.",
    "localization": "3D pipe axis from the detections.",
    "tracking": "Filtering of the pipe axis over time.",
    "guidance": "The model-predictive controller that follows the pipe.",
    "behaviour": "The behaviours around the MPC: search, acquire, track, reacquire, riser"
    " follow, abort.",
    "telemetry": "Field telemetry and operator commands over Zenoh.",
    "log": "The mission log.",
}


def config_reference(heading_level: int = 3) -> str:
    """The Markdown key reference of ``pipetrack.toml`` (the tables of docs/config.md).

    :param heading_level: number of ``#`` in each table heading.
    :returns: Markdown text, one heading and table per TOML table.
    """
    return format_markdown(
        describe(ServiceConfig),
        heading_level=heading_level,
        table_doc=lambda table: _TABLE_DOCS.get(table, ""),
    )
