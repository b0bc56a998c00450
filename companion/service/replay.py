"""``pipetrack replay LOG``: re-run perception and tracking offline on a mission log.

The mission log holds, in the order the service's core thread used them, every input the
follower saw: echo ranges (``range``, with whether they were used), IMU samples (``imu``),
the autopilot's ATTITUDE (``attitude``) and LOCAL_POSITION_NED (``position``), the images
of each processed frame set (``frame``, written before the set's ``estimate``), and the
control ticks (``tick``) at which the follower carried its track forward. Replay feeds them
in that order to a fresh :class:`~companion.follower.PipeFollower` built from the recorded
configuration and rig, on a link that has no autopilot (:class:`ReplayLink`: its attitude
and position come from the log), and compares what it gets with what was logged:

- per frame set: detected or not per camera, localized or not, the method, and the axis at
  x = 1 m of level (``y_m``, ``z_m``, ``theta_deg``, ``phi_deg``);
- per tick where the live follower computed its MPC state: the cross-track ``d``, the height
  ``h`` and the heading error ``psi_e`` from the replayed track.

Exact agreement is not expected: the logged images are JPEG re-encodings of the frames
perception saw (quality ``--jpeg-quality`` of ``pipetrack run``, 90 by default), and without
a position estimate the live track was carried by the commanded velocity, which replay does
not reproduce (no control runs). Frame sets whose images were not logged
(``--log-images N``) are skipped and counted.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from companion.autopilot.link import AttitudeSample as LinkAttitude
from companion.autopilot.link import LocalPosition
from companion.autopilot.transport import BytePipe, PipeMavfile
from companion.errors import PipetrackError
from companion.service.missionlog import KIND_IMAGE, ReadStats, read_log
from companion.service.runtime import AttitudeBlender, AttitudeHistory, ServiceLink
from drivers.echosounder import RangeSample

__all__ = ["ReplayError", "ReplayLink", "load_mission", "replay_mission"]

log = logging.getLogger(__name__)


class ReplayError(PipetrackError):
    """The log cannot be replayed (no mission record, no images, unreadable config)."""


class ReplayLink(ServiceLink):
    """A :class:`ServiceLink` with no autopilot behind it: the attitude and the position come
    from logged samples, and nothing sent goes anywhere.

    :param clock: the replay clock (the logged time of the record being replayed).
    """

    def __init__(self, clock: Callable[[], float], blender: AttitudeBlender) -> None:
        _ours, _theirs = BytePipe.pair()
        self._keep = _theirs  # the other end must live as long as the link writes to it
        super().__init__(PipeMavfile(_ours), clock, blender=blender)
        # The live link's attitude_at does not extrapolate: neither does the replayed one.
        self.autopilot_history = AttitudeHistory(hold_s=0.0)
        self._replay_position: LocalPosition | None = None

    def add_attitude(self, sample: LinkAttitude) -> None:
        self.autopilot_history.add(sample)

    def set_position(self, position: LocalPosition) -> None:
        self._replay_position = position

    def attitude_at(self, t_s: float) -> LinkAttitude | None:
        return self.blender.attitude_at(t_s, self.autopilot_history.at)

    @property
    def attitude(self) -> LinkAttitude | None:
        return self.autopilot_history.latest

    @property
    def local_position(self) -> LocalPosition | None:
        return self._replay_position


def load_mission(
    header: dict[str, Any], config_path: Path | None, rig_path: Path | None
) -> tuple[Any, Any]:
    """The configuration and rig of a mission: given ones, else those recorded in its
    ``mission`` record (the config file's text, the rig path, the pipe diameter in use).

    :raises ReplayError: if the recorded configuration cannot be loaded.
    :raises PipetrackError: (ConfigError, RigError) for a bad given file.
    """
    from companion.config import ServiceConfig, load_service_config
    from companion.geometry.rig import load_rig

    if config_path is not None:
        config = load_service_config(config_path)
    elif header.get("config_text"):
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "pipetrack.toml"
            path.write_text(str(header["config_text"]), encoding="utf-8")
            try:
                config = load_service_config(path)
            except PipetrackError as err:
                raise ReplayError(f"the configuration recorded in the log: {err}") from err
    else:
        config = ServiceConfig()
    recorded_rig = header.get("rig_path")
    rig_file = rig_path or (Path(recorded_rig) if recorded_rig else config.rig_path)
    config = dataclasses.replace(config, rig_path=Path(rig_file))
    rig = load_rig(rig_file)
    diameter = header.get("pipe_diameter_m")
    if rig_path is None and isinstance(diameter, int | float) and diameter > 0:
        rig = rig.with_pipe_diameter(float(diameter))
    return config, rig


@dataclasses.dataclass
class _Compare:
    sets: int = 0
    skipped_no_images: int = 0
    localized_logged: int = 0
    localized_replayed: int = 0
    both: int = 0
    same_method: int = 0
    detection_agree: int = 0
    detection_total: int = 0
    dy: list[float] = dataclasses.field(default_factory=list)
    dz: list[float] = dataclasses.field(default_factory=list)
    dtheta: list[float] = dataclasses.field(default_factory=list)
    dphi: list[float] = dataclasses.field(default_factory=list)
    track_status_agree: int = 0
    track_status_total: int = 0
    dd: list[float] = dataclasses.field(default_factory=list)
    dh: list[float] = dataclasses.field(default_factory=list)
    dpsi: list[float] = dataclasses.field(default_factory=list)


def _stats(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"median": None, "p95": None, "max": None, "n": 0}
    a = np.abs(np.asarray(values, dtype=float))
    return {
        "median": round(float(np.median(a)), 6),
        "p95": round(float(np.percentile(a, 95)), 6),
        "max": round(float(a.max()), 6),
        "n": int(a.size),
    }


def replay_mission(
    log_path: Path,
    *,
    config_path: Path | None = None,
    rig_path: Path | None = None,
    tolerance_m: float = 0.02,
    tolerance_deg: float = 1.0,
) -> dict[str, Any]:
    """Replay a mission log and report the agreement with the logged estimates.

    :param log_path: the mission directory (or one chunk file).
    :param config_path, rig_path: override the recorded configuration / rig.
    :param tolerance_m, tolerance_deg: a replayed localization "agrees" when its axis at
        x = 1 m is within these of the logged one (position, both angles).
    :returns: the report (JSON-ready): counts, agreement fractions, and median / p95 / max
        absolute differences (metres and degrees).
    :raises ReplayError: for a log without a mission record or without any image.
    :raises MissionLogError: if the log cannot be read.
    """
    from companion.follower import PipeFollower

    stats = ReadStats()
    records = read_log(log_path, stats)
    first = next(records, None)
    if first is None or first.type != "mission":
        raise ReplayError(f"{log_path}: the log does not start with a mission record")
    header = first.json()
    config, rig = load_mission(header, config_path, rig_path)
    now = [float(first.t_s)]
    blender = AttitudeBlender(use_imu=bool(header.get("imu")))
    link = ReplayLink(lambda: now[0], blender)
    # Replayed as fast as it runs: no wall-time bound on the MPC (a loaded computer must not
    # change what the replay decides).
    follower = _LazyFollower(lambda: PipeFollower(rig, config, link, realtime=False))
    cmp = _Compare()
    within = 0
    bad_records = 0
    frames: dict[int, dict[str, Any]] = {}
    for rec in records:
        now[0] = max(now[0], rec.t_s)
        try:
            within += _replay_record(rec, link, follower, frames, cmp, tolerance_m,
                                     tolerance_deg)
        except (KeyError, TypeError, ValueError) as err:
            # A record without a field replay needs (another writer, an older schema).
            bad_records += 1
            log.debug("record at t = %.3f s not replayed: %r", rec.t_s, err)
    if cmp.sets == 0:
        raise ReplayError(
            f"{log_path}: no frame set with logged images (was it run with --log-images 0?)"
        )
    both = max(cmp.both, 1)
    return {
        "log": str(log_path),
        "records": stats.records,
        "torn_tail_bytes": stats.torn_tail_bytes,
        "corrupt_bytes": stats.corrupt_bytes,
        "records_not_replayed": bad_records,
        "frame_sets": cmp.sets,
        "skipped_no_images": cmp.skipped_no_images,
        "localized_logged": cmp.localized_logged,
        "localized_replayed": cmp.localized_replayed,
        "both_localized": cmp.both,
        "method_agreement": round(cmp.same_method / both, 4),
        "detection_agreement": round(cmp.detection_agree / max(cmp.detection_total, 1), 4),
        "within_tolerance": round(within / both, 4),
        "tolerance": {"position_m": tolerance_m, "angle_deg": tolerance_deg},
        "y_m": _stats(cmp.dy),
        "z_m": _stats(cmp.dz),
        "theta_deg": _stats(cmp.dtheta),
        "phi_deg": _stats(cmp.dphi),
        "track": {
            "status_agreement": round(cmp.track_status_agree / max(cmp.track_status_total, 1),
                                      4),
            "cross_track_m": _stats(cmp.dd),
            "height_m": _stats(cmp.dh),
            "heading_deg": _stats(cmp.dpsi),
        },
    }


class _LazyFollower:
    """The follower, built on first use: building the MPC takes seconds, and a log without
    images needs none. Until then the newest range is kept (that is all the follower keeps
    of them), and ticks need nothing (a follower without a track computes no state)."""

    def __init__(self, build: Callable[[], Any]) -> None:
        self._build = build
        self._follower: Any = None
        self._range: RangeSample | None = None

    @property
    def built(self) -> bool:
        return self._follower is not None

    def get(self) -> Any:
        if self._follower is None:
            self._follower = self._build()
            if self._range is not None:
                self._follower.on_range(self._range)
        return self._follower

    def on_range(self, sample: RangeSample) -> None:
        if self._follower is None:
            self._range = sample
        else:
            self._follower.on_range(sample)

    def mpc_state(self, t_s: float) -> Any:
        follower = self.get()
        try:
            # The behaviour machine's REACQUIRE coasts on a lost track (issue 7).
            return follower.mpc_state(t_s, allow_lost=True)
        except TypeError:
            return follower.mpc_state(t_s)


def _replay_record(
    rec: Any,
    link: ReplayLink,
    follower: _LazyFollower,
    frames: dict[int, dict[str, Any]],
    cmp: _Compare,
    tol_m: float,
    tol_deg: float,
) -> int:
    """Feed one record to the follower; 1 when it was an estimate that agrees, else 0.

    :raises KeyError, TypeError, ValueError: for a record missing a field.
    """
    blender = link.blender
    if rec.kind == KIND_IMAGE:
        meta = rec.json()
        image = rec.image()
        if image is not None:
            frames.setdefault(int(meta.get("set", -1)), {})[str(meta.get("camera"))] = image
        return 0
    doc = rec.json()
    kind = doc.get("type")
    if kind == "attitude":
        link.add_attitude(_link_attitude(doc))
    elif kind == "imu":
        blender.imu.add(_link_attitude(doc))
    elif kind == "position":
        link.set_position(_position(doc))
    elif kind == "range" and doc.get("used", True):
        raw = doc.get("raw", "")
        follower.on_range(RangeSample(
            float(doc["t_s"]), doc.get("range_m"), str(doc.get("fmt", "")),
            raw.encode("latin-1", "replace") if isinstance(raw, str) else b"",
        ))
    elif kind == "estimate":
        images = frames.pop(int(doc.get("set", -1)), None)
        frames.clear()  # older sets can no longer come
        if not images:
            cmp.skipped_no_images += 1
            return 0
        blender.use_imu = bool(doc.get("use_imu", blender.use_imu))
        result = follower.get().on_frames(float(doc["t_s"]), images)
        return int(_compare_estimate(cmp, doc, result, follower.get(), tol_m, tol_deg))
    elif kind == "tick" and doc.get("state") is not None:
        # The live follower carried its track to this time (it computed an MPC state):
        # so does the replayed one.
        state = doc.get("state")
        blender.use_imu = bool(doc.get("use_imu", blender.use_imu))
        x = follower.mpc_state(float(doc["t_s"])) if follower.built else None
        if x is not None and state is not None:
            cmp.dd.append(float(x[0]) - float(state[0]))
            cmp.dh.append(float(x[1]) - float(state[1]))
            cmp.dpsi.append(math.degrees(math.remainder(float(x[2]) - float(state[2]),
                                                        2 * math.pi)))
    return 0


def _compare_estimate(
    cmp: _Compare,
    doc: dict[str, Any],
    result: Any,
    follower: Any,
    tol_m: float,
    tol_deg: float,
) -> bool:
    from companion.geometry.lines import PipeLine

    cmp.sets += 1
    logged = doc.get("localization")
    loc = result.localization
    for name, det in (doc.get("detections") or {}).items():
        cmp.detection_total += 1
        if (det is None) == (result.detections.get(name) is None):
            cmp.detection_agree += 1
    track = doc.get("track") or {}
    cmp.track_status_total += 1
    if track.get("status") == follower.tracker.status(float(doc["t_s"])).value:
        cmp.track_status_agree += 1
    cmp.localized_logged += logged is not None
    cmp.localized_replayed += loc is not None
    if logged is None or loc is None:
        return False
    cmp.both += 1
    cmp.same_method += logged.get("method") == loc.method
    try:
        ref = PipeLine.make(np.asarray(logged["point_m"]), np.asarray(logged["direction"]))
        a, b = ref.summary_at(1.0), loc.line.summary_at(1.0)
    except (ValueError, KeyError):
        return False
    dy, dz = b.y_m - a.y_m, b.z_m - a.z_m
    dth, dph = b.theta_deg - a.theta_deg, b.phi_deg - a.phi_deg
    cmp.dy.append(dy)
    cmp.dz.append(dz)
    cmp.dtheta.append(dth)
    cmp.dphi.append(dph)
    return math.hypot(dy, dz) <= tol_m and abs(dth) <= tol_deg and abs(dph) <= tol_deg


def _link_attitude(doc: dict[str, Any]) -> LinkAttitude:
    """An ``attitude`` or ``imu`` record as the link's attitude type."""
    rates = doc.get("rate_radps")
    if rates is None:
        rates = [doc.get("rollspeed", 0.0), doc.get("pitchspeed", 0.0), doc.get("yawspeed", 0.0)]
    return LinkAttitude(
        t_s=float(doc["t_s"]),
        time_boot_ms=int(doc.get("time_boot_ms", 0) or 0),
        roll_rad=float(doc["roll_rad"]),
        pitch_rad=float(doc["pitch_rad"]),
        yaw_rad=float(doc["yaw_rad"]),
        rollspeed=float(rates[0] or 0.0),
        pitchspeed=float(rates[1] or 0.0),
        yawspeed=float(rates[2] or 0.0),
    )


def _position(doc: dict[str, Any]) -> LocalPosition:
    return LocalPosition(
        t_s=float(doc["t_s"]),
        time_boot_ms=int(doc.get("time_boot_ms", 0) or 0),
        north_m=float(doc["north_m"]),
        east_m=float(doc["east_m"]),
        down_m=float(doc["down_m"]),
        vn_mps=float(doc.get("vn_mps") or 0.0),
        ve_mps=float(doc.get("ve_mps") or 0.0),
        vd_mps=float(doc.get("vd_mps") or 0.0),
    )

