"""Non-blocking MAVLink link to an ArduSub autopilot.

:class:`AutopilotLink` wraps a pymavlink ``mavfile`` (a real connection from
:func:`~companion.autopilot.transport.open_mavlink`, or a
:class:`~companion.autopilot.transport.PipeMavfile` in lockstep simulation).
It never blocks and never sleeps: :meth:`AutopilotLink.poll` drains what has
arrived and drives command retries, :meth:`AutopilotLink.tick` sends the
companion heartbeat when due.  All times come from the injected ``clock``
(seconds; simulated or monotonic).

Commands return a :class:`CommandHandle` whose state moves from ``PENDING`` to
``ACCEPTED``, ``REJECTED`` or ``TIMEOUT``; a COMMAND_LONG is resent with its
confirmation field incremented every ``retry_s`` until ``retries`` resends
were made (ArduSub ignores a mode change sent before it is ready, so retrying
is necessary, see ardusub-observed.md).

ArduSub facts used here: HEARTBEAT type 12 (submarine) / autopilot 3
(ArduPilot); custom_mode numbers including 20 MOTOR_DETECT and 21 SURFTRAK,
which pymavlink's ``mode_mapping_sub`` lacks; GLOBAL_POSITION_INT.relative_alt
in mm, negative at depth; MANUAL_CONTROL is taken only from MAV_GCS_SYSID and
only when ``target`` is the vehicle (``ArduSub/GCS_MAVLink_Sub.cpp@000430d6``),
and its absence for FS_PILOT_TIMEOUT (3 s) disarms the vehicle in every mode
(``ArduSub/failsafe.cpp@01218cc``), so every setpoint carries a neutral one;
EKF_STATUS_REPORT.flags tell whether the autopilot has a horizontal position
estimate (``Sub::ekf_position_ok``: absolute horizontal position, and not in
constant-position mode once armed).

Parameters are read and written with PARAM_REQUEST_READ / PARAM_SET and the
PARAM_VALUE answer (:meth:`AutopilotLink.request_param`,
:meth:`AutopilotLink.set_param`), with the same retry rules as commands.

Every message received and sent can be written to a ``.tlog``
(:class:`~companion.autopilot.tlog.TlogWriter`), the format MAVProxy, MAVExplorer
and ``mavutil.mavlink_connection(path)`` read.
"""

from __future__ import annotations

import bisect
import enum
import logging
import math
import struct
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

log = logging.getLogger(__name__)

#: ArduSub custom_mode numbers (ArduSub/mode.h).
MODE_NUMBERS: dict[str, int] = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "CIRCLE": 7,
    "SURFACE": 9,
    "POSHOLD": 16,
    "MANUAL": 19,
    "MOTOR_DETECT": 20,
    "SURFTRAK": 21,
}
MODE_NAMES: dict[int, str] = {number: name for name, number in MODE_NUMBERS.items()}

#: SET_POSITION_TARGET_LOCAL_NED type_mask: position (0x007), acceleration
#: (0x1C0) and yaw (0x400) ignored; velocity and yaw rate used.
TYPE_MASK_VELOCITY_YAW_RATE = 0x007 | 0x1C0 | 0x400
#: SET_POSITION_TARGET_GLOBAL_INT type_mask with only z (depth) used:
#: 0b0000111111111011, lat/lon (bits 0, 1) and everything else ignored.
TYPE_MASK_DEPTH_ONLY = 0x0FFB
#: SET_ATTITUDE_TARGET type_mask for ALT_HOLD: body rates (bits 0-2) and
#: thrust (bit 6, "throttle ignore") ignored: ArduSub's ALT_HOLD then uses the
#: attitude for 5 s and keeps holding depth (mode_althold.cpp).
TYPE_MASK_ATTITUDE_ALT_HOLD = 0x07 | 0x40
#: MANUAL_CONTROL z at rest: 0..1000 with 500 neutral (hold depth / no thrust).
MANUAL_Z_NEUTRAL = 500

#: Streams requested from the autopilot by :meth:`AutopilotLink.request_streams`
#: by default (msg id -> Hz): ATTITUDE for the camera frames, depth
#: (GLOBAL_POSITION_INT), LOCAL_POSITION_NED where the vehicle has it,
#: SYS_STATUS and EKF_STATUS_REPORT (position estimate).
DEFAULT_STREAMS_HZ: dict[int, float] = {
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 50.0,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 2.0,
}

# EKF_STATUS_REPORT flags (MAVLink EKF_STATUS_FLAGS).
_EKF_POS_HORIZ_ABS = 16
_EKF_CONST_POS_MODE = 128
_EKF_PRED_POS_HORIZ_ABS = 512

_FORCE_ARM_MAGIC = 21196.0
_MAX_MESSAGES_PER_POLL = 100_000
_UINT32 = 0xFFFFFFFF


class CommandState(enum.Enum):
    """Life cycle of a :class:`CommandHandle`."""

    PENDING = "pending"
    ACCEPTED = "accepted"
    REJECTED = "rejected"
    TIMEOUT = "timeout"


class CommandHandle:
    """A COMMAND_LONG in flight; updated by :meth:`AutopilotLink.poll`.

    :ivar command: MAV_CMD id.
    :ivar params: the seven parameters.
    :ivar state: current :class:`CommandState`.
    :ivar result: MAV_RESULT of the COMMAND_ACK, None until one arrived.
    :ivar attempts: number of times the command was sent.
    """

    __slots__ = (
        "command",
        "params",
        "created_t_s",
        "state",
        "result",
        "attempts",
        "last_sent_t_s",
        "in_progress",
    )

    def __init__(self, command: int, params: tuple[float, ...], created_t_s: float) -> None:
        self.command = command
        self.params = params
        self.created_t_s = created_t_s
        self.state = CommandState.PENDING
        self.result: int | None = None
        self.attempts = 0
        self.last_sent_t_s: float | None = None
        self.in_progress = False

    @property
    def done(self) -> bool:
        """True once the state is no longer PENDING."""
        return self.state is not CommandState.PENDING

    @property
    def accepted(self) -> bool:
        """True if the autopilot answered MAV_RESULT_ACCEPTED."""
        return self.state is CommandState.ACCEPTED

    def __repr__(self) -> str:
        return (
            f"CommandHandle(command={self.command}, state={self.state.value}, "
            f"result={self.result}, attempts={self.attempts})"
        )


class ParamHandle:
    """A PARAM_REQUEST_READ or PARAM_SET in flight; updated by :meth:`AutopilotLink.poll`.

    Done (ACCEPTED) when a PARAM_VALUE with the name arrives; for a PARAM_SET the
    value must then equal the one asked for (within float32 rounding), else it is
    REJECTED (the autopilot kept another value). TIMEOUT after the retries.

    :ivar name: parameter name (at most 16 characters).
    :ivar value: the value the autopilot reported, None until then.
    """

    __slots__ = (
        "name",
        "wanted",
        "param_type",
        "created_t_s",
        "state",
        "value",
        "attempts",
        "last_sent_t_s",
    )

    def __init__(
        self, name: str, wanted: float | None, param_type: int, created_t_s: float
    ) -> None:
        self.name = name
        self.wanted = wanted
        self.param_type = param_type
        self.created_t_s = created_t_s
        self.state = CommandState.PENDING
        self.value: float | None = None
        self.attempts = 0
        self.last_sent_t_s: float | None = None

    @property
    def done(self) -> bool:
        """True once the state is no longer PENDING."""
        return self.state is not CommandState.PENDING

    @property
    def accepted(self) -> bool:
        """True if the autopilot reported the parameter (with the wanted value for a set)."""
        return self.state is CommandState.ACCEPTED

    def __repr__(self) -> str:
        return f"ParamHandle({self.name!r}, state={self.state.value}, value={self.value})"


class MessageLog(Protocol):
    """Where the link copies every message it receives and sends (a ``.tlog`` writer)."""

    def write(self, msgbuf: bytes) -> None:
        """Record one whole MAVLink frame."""


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """One ATTITUDE message.

    ``t_s`` is the receive time on the link's clock; ``time_boot_ms`` the
    autopilot's timestamp.  Angles in rad (ZYX roll, pitch, yaw of body in
    NED), ``rollspeed``/``pitchspeed``/``yawspeed`` body rates in rad/s.
    """

    t_s: float
    time_boot_ms: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float


@dataclass(frozen=True, slots=True)
class LocalPosition:
    """One LOCAL_POSITION_NED: position (m) and velocity (m/s) in local NED."""

    t_s: float
    time_boot_ms: int
    north_m: float
    east_m: float
    down_m: float
    vn_mps: float
    ve_mps: float
    vd_mps: float


@dataclass(frozen=True, slots=True)
class DepthSample:
    """Depth from GLOBAL_POSITION_INT: ``depth_m = -relative_alt / 1000``."""

    t_s: float
    time_boot_ms: int
    depth_m: float


@dataclass(frozen=True, slots=True)
class StatusText:
    """A STATUSTEXT from the autopilot (MAV_SEVERITY, 0 = emergency)."""

    t_s: float
    severity: int
    text: str


class AutopilotLink:
    """Companion-side MAVLink state and commands for one ArduSub autopilot.

    :param conn: a pymavlink ``mavfile``; its ``mav`` source ids are ours
        (default 255/191: the GCS id, so ArduSub's GCS failsafe sees us,
        and the onboard-computer component).
    :param clock: returns the current time in seconds; the only time source.
    :param gcs_sysid: system id for pilot-input messages (MANUAL_CONTROL),
        which ArduSub only accepts from MAV_GCS_SYSID.
    :param retry_s: interval between command resends.
    :param retries: number of resends before a command times out.
    :param heartbeat_period_s: period of :meth:`tick`'s heartbeat.
    :param attitude_history: number of ATTITUDE samples kept for
        :meth:`attitude_at`.
    :param statustext_history: number of STATUSTEXTs kept.
    :param autopilot_sysid: only an ArduSub heartbeat from this system id is
        taken as the autopilot (MAV_SYSID); None takes the first one seen.
    :param streams_hz: message id -> rate requested with
        MAV_CMD_SET_MESSAGE_INTERVAL as soon as the autopilot is found (e.g.
        :data:`DEFAULT_STREAMS_HZ`); None requests nothing.
    :param message_log: every message received and sent is copied there
        (a :class:`~companion.autopilot.tlog.TlogWriter`).
    :raises ValueError: for a non-positive ``retry_s`` or negative ``retries``.
    """

    def __init__(
        self,
        conn: Any,
        clock: Callable[[], float],
        *,
        gcs_sysid: int = 255,
        retry_s: float = 1.0,
        retries: int = 3,
        heartbeat_period_s: float = 1.0,
        attitude_history: int = 256,
        statustext_history: int = 64,
        autopilot_sysid: int | None = None,
        streams_hz: Mapping[int, float] | None = None,
        message_log: MessageLog | None = None,
    ) -> None:
        if retry_s <= 0.0 or retries < 0:
            raise ValueError("retry_s must be > 0 and retries >= 0")
        self._conn = conn
        self._clock = clock
        self.gcs_sysid = gcs_sysid
        self._autopilot_sysid = autopilot_sysid
        self._streams_hz = dict(streams_hz) if streams_hz else {}
        self._log = message_log
        if message_log is not None:
            conn.mav.set_send_callback(self._log_sent)
        self._ekf_flags: int | None = None
        self._pilot_gain: float | None = None
        self._params: dict[str, float] = {}
        self._param_pending: dict[str, ParamHandle] = {}
        self.stream_requests: list[CommandHandle] = []
        self._retry_s = retry_s
        self._retries = retries
        self._heartbeat_period_s = heartbeat_period_s
        self._t0_s = clock()

        self._target: tuple[int, int] | None = None
        self._mode: int | None = None
        self._base_mode = 0
        self._system_status: int | None = None
        self._last_heartbeat_t_s: float | None = None
        self._last_sent_heartbeat_t_s: float | None = None

        self._attitudes: deque[AttitudeSample] = deque(maxlen=attitude_history)
        self._local_position: LocalPosition | None = None
        self._depth: DepthSample | None = None
        self._statustexts: deque[StatusText] = deque(maxlen=statustext_history)
        self._pending: dict[int, deque[CommandHandle]] = {}
        self._bad_messages = 0
        #: Reads that failed at the transport (a reset TCP connection), counted.
        self.transport_errors = 0

    # ------------------------------------------------------------ identity

    @property
    def source_ids(self) -> tuple[int, int]:
        """Our (system, component) ids, as the connection encodes them."""
        return int(self._conn.mav.srcSystem), int(self._conn.mav.srcComponent)

    @property
    def autopilot(self) -> tuple[int, int] | None:
        """(sysid, compid) of the autopilot, once its HEARTBEAT was seen."""
        return self._target

    @property
    def connected(self) -> bool:
        """True once an ArduSub heartbeat was seen."""
        return self._target is not None

    @property
    def mode(self) -> int | None:
        """ArduSub custom_mode from the last HEARTBEAT."""
        return self._mode

    @property
    def mode_name(self) -> str | None:
        """Mode name (``"GUIDED"``...), ``"MODE_<n>"`` for unknown numbers."""
        if self._mode is None:
            return None
        return MODE_NAMES.get(self._mode, f"MODE_{self._mode}")

    @property
    def armed(self) -> bool:
        """SAFETY_ARMED flag of the last HEARTBEAT."""
        return bool(self._base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def base_mode(self) -> int:
        """base_mode of the last HEARTBEAT."""
        return self._base_mode

    @property
    def system_status(self) -> int | None:
        """MAV_STATE of the last HEARTBEAT."""
        return self._system_status

    @property
    def last_heartbeat_t_s(self) -> float | None:
        """Clock time the last autopilot HEARTBEAT was received."""
        return self._last_heartbeat_t_s

    # ----------------------------------------------------------- telemetry

    @property
    def attitude(self) -> AttitudeSample | None:
        """Latest ATTITUDE."""
        return self._attitudes[-1] if self._attitudes else None

    @property
    def attitudes(self) -> tuple[AttitudeSample, ...]:
        """Buffered ATTITUDE samples, oldest first."""
        return tuple(self._attitudes)

    @property
    def local_position(self) -> LocalPosition | None:
        """Latest LOCAL_POSITION_NED."""
        return self._local_position

    @property
    def depth(self) -> DepthSample | None:
        """Latest depth from GLOBAL_POSITION_INT."""
        return self._depth

    @property
    def depth_m(self) -> float | None:
        """Latest depth in metres (positive down), None before any."""
        return None if self._depth is None else self._depth.depth_m

    @property
    def statustexts(self) -> tuple[StatusText, ...]:
        """Recent STATUSTEXTs, oldest first."""
        return tuple(self._statustexts)

    @property
    def bad_messages(self) -> int:
        """Count of undecodable chunks (BAD_DATA) received."""
        return self._bad_messages

    def attitude_at(self, t_s: float) -> AttitudeSample | None:
        """Attitude interpolated at clock time ``t_s`` (e.g. a camera timestamp).

        Linear in time between the two bracketing samples; yaw is interpolated
        along the short arc and wrapped to (-pi, pi].  Returns None outside the
        buffered time span (no extrapolation).
        """
        samples = self._attitudes
        if not samples or t_s < samples[0].t_s or t_s > samples[-1].t_s:
            return None
        # (A deque indexes in C: bisecting it by key costs log n lookups, where a list of
        # its times costs the whole buffer on every call, several times per frame.)
        i = bisect.bisect_left(samples, t_s, key=_sample_time_s)
        after = samples[i]
        if after.t_s == t_s or i == 0:
            return after
        before = samples[i - 1]
        span = after.t_s - before.t_s
        if span <= 0.0:
            return after
        f = (t_s - before.t_s) / span
        dyaw = _wrap_pi(after.yaw_rad - before.yaw_rad)
        return AttitudeSample(
            t_s=t_s,
            time_boot_ms=int(round(_lerp(before.time_boot_ms, after.time_boot_ms, f))),
            roll_rad=_lerp(before.roll_rad, after.roll_rad, f),
            pitch_rad=_lerp(before.pitch_rad, after.pitch_rad, f),
            yaw_rad=_wrap_pi(before.yaw_rad + f * dyaw),
            rollspeed=_lerp(before.rollspeed, after.rollspeed, f),
            pitchspeed=_lerp(before.pitchspeed, after.pitchspeed, f),
            yawspeed=_lerp(before.yawspeed, after.yawspeed, f),
        )

    # ---------------------------------------------------------------- poll

    def poll(self) -> int:
        """Read every available message, update state, drive command retries.

        :returns: number of messages decoded (BAD_DATA included).
        """
        now = self._clock()
        count = 0
        while count < _MAX_MESSAGES_PER_POLL:
            try:
                msg = self._conn.recv_msg()
            except OSError as err:
                # pymavlink's TCP link re-raises a reset after marking itself disconnected
                # (its writes swallow the same error): the loss shows as heartbeat age, as
                # on UDP or serial, and must not take the caller's loop down.
                self.transport_errors += 1
                if self.transport_errors == 1:
                    log.warning("autopilot link read failed: %s", err)
                break
            if msg is None:
                break
            count += 1
            self._handle(msg, now)
        self._service_commands(now)
        return count

    def _handle(self, msg: Any, now: float) -> None:
        msg_type = msg.get_type()
        if msg_type == "BAD_DATA":
            self._bad_messages += 1
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self._log is not None:
            self._log.write(bytes(msg.get_msgbuf()))
        if msg_type == "HEARTBEAT":
            self._handle_heartbeat(msg, src, now)
            return
        if self._target is None or src[0] != self._target[0]:
            return
        if msg_type == "STATUSTEXT":
            self._handle_statustext(msg, now)
        elif src != self._target:
            return
        elif msg_type == "PARAM_VALUE":
            self._handle_param_value(msg, now)
        elif msg_type == "EKF_STATUS_REPORT":
            self._ekf_flags = int(msg.flags)
        elif msg_type == "NAMED_VALUE_FLOAT":
            if _c_string(msg.name) == "PilotGain" and math.isfinite(msg.value):
                self._pilot_gain = float(msg.value)
        elif msg_type == "ATTITUDE":
            self._attitudes.append(
                AttitudeSample(
                    t_s=now,
                    time_boot_ms=int(msg.time_boot_ms),
                    roll_rad=float(msg.roll),
                    pitch_rad=float(msg.pitch),
                    yaw_rad=float(msg.yaw),
                    rollspeed=float(msg.rollspeed),
                    pitchspeed=float(msg.pitchspeed),
                    yawspeed=float(msg.yawspeed),
                )
            )
        elif msg_type == "LOCAL_POSITION_NED":
            self._local_position = LocalPosition(
                t_s=now,
                time_boot_ms=int(msg.time_boot_ms),
                north_m=float(msg.x),
                east_m=float(msg.y),
                down_m=float(msg.z),
                vn_mps=float(msg.vx),
                ve_mps=float(msg.vy),
                vd_mps=float(msg.vz),
            )
        elif msg_type == "GLOBAL_POSITION_INT":
            self._depth = DepthSample(
                t_s=now, time_boot_ms=int(msg.time_boot_ms), depth_m=-msg.relative_alt / 1000.0
            )
        elif msg_type == "COMMAND_ACK":
            self._handle_command_ack(msg, now)

    def _handle_heartbeat(self, msg: Any, src: tuple[int, int], now: float) -> None:
        if src == self.source_ids:
            return  # our own heartbeat echoed by a router
        if self._target is None:
            if (
                msg.type != mavlink2.MAV_TYPE_SUBMARINE
                or msg.autopilot != mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
            ):
                return
            if self._autopilot_sysid is not None and src[0] != self._autopilot_sysid:
                return
            self._target = src
            log.info("ArduSub autopilot found at %d/%d", src[0], src[1])
            self._request_configured_streams()
        elif src != self._target:
            return  # another component (camera manager, gimbal...)
        if self._mode != msg.custom_mode:
            log.info("autopilot mode %s", MODE_NAMES.get(msg.custom_mode, msg.custom_mode))
        was_armed = self.armed
        self._mode = int(msg.custom_mode)
        self._base_mode = int(msg.base_mode)
        self._system_status = int(msg.system_status)
        self._last_heartbeat_t_s = now
        if was_armed != self.armed:
            log.info("autopilot %s", "armed" if self.armed else "disarmed")

    def _handle_statustext(self, msg: Any, now: float) -> None:
        text = str(msg.text)
        previous = self._statustexts[-1] if self._statustexts else None
        self._statustexts.append(StatusText(t_s=now, severity=int(msg.severity), text=text))
        # ArduSub floods some texts (yaw alignment at 10 Hz): log changes only.
        if previous is None or previous.text != text:
            log.info("autopilot says (severity %d): %s", msg.severity, text)

    def _handle_command_ack(self, msg: Any, now: float) -> None:
        own_system, own_component = self.source_ids
        # target fields are MAVLink 2 extensions: 0 when absent (broadcast).
        if msg.target_system not in (0, own_system):
            return
        if msg.target_component not in (0, own_component):
            return
        queue = self._pending.get(int(msg.command))
        if not queue or queue[0].last_sent_t_s is None:
            return  # not waiting for this command (late or foreign ACK)
        handle = queue[0]
        result = int(msg.result)
        handle.result = result
        if result == mavlink2.MAV_RESULT_IN_PROGRESS:
            handle.in_progress = True
            handle.last_sent_t_s = now  # progress counts as an answer
            return
        if result == mavlink2.MAV_RESULT_ACCEPTED:
            handle.state = CommandState.ACCEPTED
        else:
            handle.state = CommandState.REJECTED
        self._finish(handle, now)
        log.info("command %d: %s (result %d)", handle.command, handle.state.value, result)

    def _finish(self, handle: CommandHandle, now: float) -> None:
        """Drop a finished head of queue and start the next command of that id."""
        queue = self._pending[handle.command]
        queue.popleft()
        if not queue:
            del self._pending[handle.command]
        elif self._target is not None:
            self._send_command(queue[0], now)

    def _service_commands(self, now: float) -> None:
        self._service_params(now)
        for queue in list(self._pending.values()):
            handle = queue[0]
            if self._target is None:
                # Not sent yet; give up after the full retry budget.
                if now - handle.created_t_s >= self._retry_s * (self._retries + 1):
                    for waiting in queue:
                        waiting.state = CommandState.TIMEOUT
                    del self._pending[handle.command]
                    log.warning("command %d timed out: no autopilot", handle.command)
                continue
            if handle.last_sent_t_s is None:
                self._send_command(handle, now)
            elif now - handle.last_sent_t_s >= self._retry_s - 1e-9:
                if handle.in_progress:
                    continue  # do not restart a running command
                if handle.attempts > self._retries:
                    handle.state = CommandState.TIMEOUT
                    log.warning(
                        "command %d timed out after %d attempts", handle.command, handle.attempts
                    )
                    self._finish(handle, now)
                else:
                    self._send_command(handle, now)

    def _send_command(self, handle: CommandHandle, now: float) -> None:
        assert self._target is not None
        confirmation = min(handle.attempts, 255)
        self._conn.mav.command_long_send(
            self._target[0], self._target[1], handle.command, confirmation, *handle.params
        )
        handle.attempts += 1
        handle.last_sent_t_s = now

    def _log_sent(self, mavmsg: Any) -> None:
        if self._log is not None:
            self._log.write(bytes(mavmsg.get_msgbuf()))

    def _request_configured_streams(self) -> None:
        if self._streams_hz:
            self.stream_requests = self.request_streams(self._streams_hz)

    # ----------------------------------------------------------- parameters

    def _handle_param_value(self, msg: Any, now: float) -> None:
        name = _c_string(msg.param_id)
        value = float(msg.param_value)
        self._params[name] = value
        handle = self._param_pending.pop(name, None)
        if handle is None:
            return
        handle.value = value
        if handle.wanted is None or _same_float32(value, handle.wanted):
            handle.state = CommandState.ACCEPTED
        else:
            handle.state = CommandState.REJECTED
            log.warning("param %s: asked %g, autopilot kept %g", name, handle.wanted, value)

    def _service_params(self, now: float) -> None:
        for name, handle in list(self._param_pending.items()):
            if self._target is None:
                if now - handle.created_t_s >= self._retry_s * (self._retries + 1):
                    handle.state = CommandState.TIMEOUT
                    del self._param_pending[name]
                continue
            if handle.last_sent_t_s is None:
                self._send_param(handle, now)
            elif now - handle.last_sent_t_s >= self._retry_s - 1e-9:
                if handle.attempts > self._retries:
                    handle.state = CommandState.TIMEOUT
                    del self._param_pending[name]
                    log.warning("param %s timed out after %d attempts", name, handle.attempts)
                else:
                    self._send_param(handle, now)

    def _send_param(self, handle: ParamHandle, now: float) -> None:
        assert self._target is not None
        name = handle.name.encode("ascii")
        if handle.wanted is None:
            self._conn.mav.param_request_read_send(self._target[0], self._target[1], name, -1)
        else:
            self._conn.mav.param_set_send(
                self._target[0], self._target[1], name, handle.wanted, handle.param_type
            )
        handle.attempts += 1
        handle.last_sent_t_s = now

    def _param_handle(self, name: str, wanted: float | None, param_type: int) -> ParamHandle:
        if not name or len(name) > 16 or not name.isascii():
            raise ValueError(f"a parameter name has 1..16 ASCII characters, got {name!r}")
        if wanted is not None and not math.isfinite(wanted):
            raise ValueError(f"non-finite value for {name}: {wanted}")
        now = self._clock()
        old = self._param_pending.pop(name, None)
        if old is not None:
            old.state = CommandState.TIMEOUT  # superseded
        handle = ParamHandle(name, wanted, param_type, now)
        self._param_pending[name] = handle
        if self._target is not None:
            self._send_param(handle, now)
        return handle

    def request_param(self, name: str) -> ParamHandle:
        """PARAM_REQUEST_READ by name; the handle gets the PARAM_VALUE answer.

        :raises ValueError: for an empty, non-ASCII or over 16-character name.
        """
        return self._param_handle(name, None, int(mavlink2.MAV_PARAM_TYPE_REAL32))

    def set_param(
        self, name: str, value: float, param_type: int = int(mavlink2.MAV_PARAM_TYPE_REAL32)
    ) -> ParamHandle:
        """PARAM_SET; accepted when the PARAM_VALUE echo carries ``value``.

        ArduPilot converts the float to the parameter's own type, so the type
        sent is informative only.

        :raises ValueError: for a bad name or a non-finite value.
        """
        return self._param_handle(name, float(value), param_type)

    @property
    def params(self) -> dict[str, float]:
        """Every parameter value received (PARAM_VALUE), by name."""
        return dict(self._params)

    # -------------------------------------------------------- vehicle state

    @property
    def ekf_flags(self) -> int | None:
        """EKF_STATUS_REPORT.flags, None before the first one."""
        return self._ekf_flags

    def position_estimate_problem(self) -> str | None:
        """Why the autopilot has no usable horizontal position estimate, or None if it has one.

        Judged like ``Sub::ekf_position_ok``: disarmed, an absolute or predicted
        absolute horizontal position is enough; armed, an absolute one without
        constant-position mode. Without EKF_STATUS_REPORT the fallback is whether
        LOCAL_POSITION_NED arrives (ArduSub sends it only with an EKF origin).
        """
        flags = self._ekf_flags
        if flags is None:
            if self._local_position is not None:
                return None
            return "no EKF_STATUS_REPORT and no LOCAL_POSITION_NED from the autopilot"
        if self.armed:
            ok = bool(flags & _EKF_POS_HORIZ_ABS) and not flags & _EKF_CONST_POS_MODE
        else:
            ok = bool(flags & (_EKF_POS_HORIZ_ABS | _EKF_PRED_POS_HORIZ_ABS))
        if ok:
            return None
        return (
            f"no horizontal position estimate (EKF flags 0x{flags:04x}: needs a DVL,"
            " GPS or external navigation)"
        )

    @property
    def pilot_gain(self) -> float | None:
        """ArduSub's joystick gain (NAMED_VALUE_FLOAT "PilotGain"), None before one arrived."""
        return self._pilot_gain

    @property
    def signing_rejected(self) -> int:
        """Messages dropped for a missing or wrong MAVLink 2 signature."""
        return int(self._conn.mav.signing.reject_count)

    # ------------------------------------------------------------ commands

    def command_long(self, command: int, *params: float) -> CommandHandle:
        """Send a COMMAND_LONG (up to 7 params, the rest 0) and return its handle.

        COMMAND_ACK carries only the command id, so commands with the same id
        are serialised: a second one waits until the first is answered or
        timed out, then is sent.  The first send happens now if the autopilot
        is known, else on the first :meth:`poll` after its heartbeat.

        :raises ValueError: for more than 7 params or non-finite params.
        """
        if len(params) > 7:
            raise ValueError("COMMAND_LONG has 7 params")
        padded = tuple(float(p) for p in params) + (0.0,) * (7 - len(params))
        if not all(math.isfinite(p) for p in padded):
            raise ValueError(f"non-finite COMMAND_LONG param in {padded}")
        now = self._clock()
        handle = CommandHandle(command, padded, now)
        queue = self._pending.setdefault(command, deque())
        queue.append(handle)
        if len(queue) == 1 and self._target is not None:
            self._send_command(handle, now)
        return handle

    def arm(self, *, force: bool = False) -> CommandHandle:
        """MAV_CMD_COMPONENT_ARM_DISARM(1); ``force`` adds the 21196 magic."""
        return self.command_long(
            mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, _FORCE_ARM_MAGIC if force else 0.0
        )

    def disarm(self, *, force: bool = False) -> CommandHandle:
        """MAV_CMD_COMPONENT_ARM_DISARM(0); ``force`` adds the 21196 magic."""
        return self.command_long(
            mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, _FORCE_ARM_MAGIC if force else 0.0
        )

    def set_mode(self, mode: str | int) -> CommandHandle:
        """MAV_CMD_DO_SET_MODE with CUSTOM_MODE_ENABLED and the ArduSub mode.

        :param mode: a name from :data:`MODE_NUMBERS` (case-insensitive) or a
            custom_mode number.
        :raises ValueError: for an unknown mode name.
        """
        if isinstance(mode, str):
            try:
                number = MODE_NUMBERS[mode.upper()]
            except KeyError:
                raise ValueError(f"unknown ArduSub mode {mode!r}") from None
        else:
            number = int(mode)
        return self.command_long(
            mavlink2.MAV_CMD_DO_SET_MODE,
            float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
            float(number),
        )

    def request_streams(self, streams_hz: Mapping[int, float]) -> list[CommandHandle]:
        """MAV_CMD_SET_MESSAGE_INTERVAL for each (message id, Hz); one handle each.

        ArduSub accepts a rate for a message it does not send yet (e.g.
        LOCAL_POSITION_NED before the EKF has an origin) and streams it once
        it has it, so "where present" needs no special case.
        """
        return [self.request_message_interval(mid, hz) for mid, hz in streams_hz.items()]

    def request_message_interval(self, msg_id: int, hz: float) -> CommandHandle:
        """MAV_CMD_SET_MESSAGE_INTERVAL: stream ``msg_id`` at ``hz``.

        :param hz: rate in Hz; ``hz <= 0`` disables the stream (interval -1).
        :raises ValueError: if ``hz`` is not finite.
        """
        if not math.isfinite(hz):
            raise ValueError(f"rate must be finite, got {hz}")
        interval_us = 1e6 / hz if hz > 0.0 else -1.0
        return self.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), interval_us)

    # ------------------------------------------------------------- outputs

    def send_heartbeat(self) -> None:
        """HEARTBEAT as an onboard controller (type 18, autopilot INVALID 8)."""
        self._conn.mav.heartbeat_send(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
            mavlink2.MAV_AUTOPILOT_INVALID,
            0,
            0,
            mavlink2.MAV_STATE_ACTIVE,
        )
        self._last_sent_heartbeat_t_s = self._clock()

    def tick(self, now: float | None = None) -> bool:
        """Send the heartbeat if one is due; returns whether it was sent.

        :param now: current time; the clock is read if None.
        """
        if now is None:
            now = self._clock()
        last = self._last_sent_heartbeat_t_s
        if last is not None and now - last < self._heartbeat_period_s - 1e-9:
            return False
        self.send_heartbeat()
        self._last_sent_heartbeat_t_s = now
        return True

    def send_velocity_body(
        self,
        u_mps: float,
        v_mps: float,
        w_mps: float,
        yaw_rate_radps: float,
        *,
        keepalive: bool = True,
    ) -> bool:
        """Velocity + yaw-rate setpoint in MAV_FRAME_BODY_FRD (GUIDED only).

        Forward, starboard, down velocities in the vehicle's yaw-rotated
        horizontal frame; yaw rate positive clockwise from above.  ArduSub
        drops the target to zero 3 s after the last one, so stream it.

        :param keepalive: also send a neutral MANUAL_CONTROL from the GCS
            sysid: ArduSub's pilot-input failsafe (FS_PILOT_INPUT = 2) disarms
            after FS_PILOT_TIMEOUT = 3 s without one, in GUIDED too.
        :returns: False (nothing sent) while the autopilot is unknown.
        :raises ValueError: for a non-finite value.
        """
        values = (u_mps, v_mps, w_mps, yaw_rate_radps)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"non-finite velocity setpoint {values}")
        if self._target is None:
            log.debug("velocity setpoint dropped: no autopilot yet")
            return False
        self._conn.mav.set_position_target_local_ned_send(
            self._time_boot_ms(),
            self._target[0],
            self._target[1],
            mavlink2.MAV_FRAME_BODY_FRD,
            TYPE_MASK_VELOCITY_YAW_RATE,
            0.0,
            0.0,
            0.0,
            u_mps,
            v_mps,
            w_mps,
            0.0,
            0.0,
            0.0,
            0.0,
            yaw_rate_radps,
        )
        if keepalive:
            self.send_manual_control(0, 0, MANUAL_Z_NEUTRAL, 0)
        return True

    def send_manual_control(self, x: int, y: int, z: int = MANUAL_Z_NEUTRAL, r: int = 0) -> bool:
        """MANUAL_CONTROL from the GCS sysid: x forward, y starboard, r yaw (-1000..1000),
        z vertical (0..1000, 500 neutral). No buttons.

        ArduSub maps x/y to forward/lateral thrust (1500 + x * 0.4 * gain us, open
        loop), r to a yaw rate and z to a climb rate in the depth-holding modes. The
        message is sent with system id ``gcs_sysid`` whatever the connection's own id,
        because ArduSub drops it from any other sender.

        :returns: False (nothing sent) while the autopilot is unknown.
        :raises ValueError: for a value out of its range.
        """
        ranges = (("x", x, -1000, 1000), ("y", y, -1000, 1000), ("z", z, 0, 1000))
        for name, value, lo, hi in (*ranges, ("r", r, -1000, 1000)):
            if not lo <= value <= hi:
                raise ValueError(f"MANUAL_CONTROL {name} must be in {lo}..{hi}, got {value}")
        if self._target is None:
            return False
        msg = self._conn.mav.manual_control_encode(
            self._target[0], int(x), int(y), int(z), int(r), 0
        )
        self._send_as(self.gcs_sysid, msg)
        return True

    def _send_as(self, sysid: int, msg: Any) -> None:
        """Send ``msg`` with source system ``sysid`` (sequence and signing stay per link)."""
        mav = self._conn.mav
        own = mav.srcSystem
        mav.srcSystem = sysid
        try:
            mav.send(msg)
        finally:
            mav.srcSystem = own

    def send_attitude_target(
        self, yaw_rad: float, *, roll_rad: float = 0.0, pitch_rad: float = 0.0
    ) -> bool:
        """SET_ATTITUDE_TARGET with thrust ignored: ALT_HOLD's heading (and roll/pitch).

        ArduSub's ALT_HOLD uses it for 5 s and ignores the pilot's yaw stick
        meanwhile; depth stays held (``mode_althold.cpp``). Angles ZYX, rad.

        :returns: False (nothing sent) while the autopilot is unknown.
        :raises ValueError: for a non-finite angle.
        """
        angles = (roll_rad, pitch_rad, yaw_rad)
        if not all(math.isfinite(a) for a in angles):
            raise ValueError(f"non-finite attitude target {angles}")
        if self._target is None:
            return False
        q = _quaternion_from_euler(roll_rad, pitch_rad, yaw_rad)
        self._conn.mav.set_attitude_target_send(
            self._time_boot_ms(),
            self._target[0],
            self._target[1],
            TYPE_MASK_ATTITUDE_ALT_HOLD,
            q,
            0.0,
            0.0,
            0.0,
            0.5,
        )
        return True

    def send_depth_target(self, depth_m: float) -> bool:
        """SET_POSITION_TARGET_GLOBAL_INT with only z: ALT_HOLD's depth target.

        ArduSub sets its depth target to ``alt`` (m, up positive, so ``-depth_m``)
        in ALT_HOLD whatever the frame; lat/lon are not used. A position target
        does not time out.

        :param depth_m: target depth below the surface, m (positive down).
        :returns: False (nothing sent) while the autopilot is unknown.
        :raises ValueError: for a non-finite depth.
        """
        if not math.isfinite(depth_m):
            raise ValueError(f"non-finite depth target {depth_m}")
        if self._target is None:
            return False
        self._conn.mav.set_position_target_global_int_send(
            self._time_boot_ms(),
            self._target[0],
            self._target[1],
            mavlink2.MAV_FRAME_GLOBAL_INT,
            TYPE_MASK_DEPTH_ONLY,
            0,
            0,
            -float(depth_m),
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        )
        return True

    def send_distance_sensor(
        self,
        range_m: float | None,
        *,
        min_m: float = 0.2,
        max_m: float = 50.0,
        sensor_id: int = 1,
        orientation: int = int(mavlink2.MAV_SENSOR_ROTATION_PITCH_270),
    ) -> None:
        """DISTANCE_SENSOR for ArduSub's MAVLink rangefinder (RNGFND1_TYPE = 10).

        Distances in cm (uint16), orientation 25 (down) by default, which must
        equal RNGFND1_ORIENT; type ULTRASOUND (acoustic), covariance unknown
        (255). A reading gets signal_quality 100; no echo (None) is sent as
        max + 1 cm with signal_quality 1 ("invalid"), which ArduSub does not use
        (RNGFND_SQ_MIN 90). ArduSub drops the reading after 500 ms, so send at
        10 Hz or more.

        :raises ValueError: for a non-finite or negative range, or min >= max.
        """
        if not (0.0 <= min_m < max_m) or not math.isfinite(max_m):
            raise ValueError(f"need 0 <= min_m < max_m, got {min_m}, {max_m}")
        if range_m is not None and not (math.isfinite(range_m) and range_m >= 0.0):
            raise ValueError(f"range must be finite and >= 0, got {range_m}")
        min_cm = int(round(min_m * 100.0))
        max_cm = min(65534, int(round(max_m * 100.0)))
        if range_m is None:
            current_cm, quality = max_cm + 1, 1
        else:
            current_cm, quality = min(65535, int(round(range_m * 100.0))), 100
        self._conn.mav.distance_sensor_send(
            self._time_boot_ms(),
            min_cm,
            max_cm,
            current_cm,
            mavlink2.MAV_DISTANCE_SENSOR_ULTRASOUND,
            sensor_id,
            orientation,
            255,
            signal_quality=quality,
        )

    def send_statustext(self, text: str, severity: int = int(mavlink2.MAV_SEVERITY_INFO)) -> None:
        """STATUSTEXT (shown by QGroundControl); ASCII, cut to 50 characters."""
        data = text.encode("ascii", "replace")[:50]
        self._conn.mav.statustext_send(int(severity), data)

    def send_named_float(self, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT (QGroundControl plots it): name up to 10 ASCII characters.

        :raises ValueError: for a longer or non-ASCII name.
        """
        if not name or len(name) > 10 or not name.isascii():
            raise ValueError(f"a NAMED_VALUE_FLOAT name has 1..10 ASCII characters: {name!r}")
        self._conn.mav.named_value_float_send(
            self._time_boot_ms(), name.encode("ascii"), float(value)
        )

    def _time_boot_ms(self) -> int:
        return int(round((self._clock() - self._t0_s) * 1000.0)) & _UINT32


def _c_string(raw: Any) -> str:
    """A fixed-size MAVLink char[] field as a string (pymavlink gives str or bytes)."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


def _same_float32(a: float, b: float) -> bool:
    """Equal after a round trip through float32 (the wire type of param values)."""
    return bool(struct.pack("<f", a) == struct.pack("<f", b))


def _quaternion_from_euler(roll: float, pitch: float, yaw: float) -> list[float]:
    """[w, x, y, z] of ZYX Euler angles (rad)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


def _sample_time_s(sample: AttitudeSample) -> float:
    return sample.t_s


def _lerp(a: float, b: float, f: float) -> float:
    return a + f * (b - a)


def _wrap_pi(angle_rad: float) -> float:
    return math.atan2(math.sin(angle_rad), math.cos(angle_rad))
