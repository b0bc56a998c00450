"""A Kalman filter over the pipe line parameters in the level frame.

State ``x = [y0_m, z0_m, theta_rad, phi_rad]``: where the axis crosses the level plane x = 0
(the vehicle's reference point), and the axis' azimuth and elevation relative to the level frame.
Between measurements the state is carried with the vehicle's motion (the line is moved by the
vehicle's displacement and heading change, exactly, then the filterpy prediction inflates the
covariance). Updates are gated by the Mahalanobis distance.

A track restarts (after it was lost, unless the measurement agrees with the coasted track,
or in place of one that the measurements keep disagreeing with) only when ``confirm_frames``
consecutive measurements agree with each other: one wild localization (a pipe's end seen
end-on where it leaves the sediment, a piece of debris) must not become the track the
vehicle steers by. The candidates are carried with the vehicle's motion like the track, so
measurements from frames taken metres apart compare in one frame. The first track of a
mission starts on its first measurement: the mission starts with the operator's pipe in
view, and the behaviours decide between ACQUIRE and SEARCH on it when GUIDED is engaged.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray

from companion.geometry.frames import rot_z
from companion.geometry.lines import DegenerateGeometryError, PipeLine

if TYPE_CHECKING:
    from companion.config import TrackingConfig

log = logging.getLogger(__name__)


class TrackStatus(enum.Enum):
    NONE = "none"  # never initialised
    TRACKING = "tracking"  # updated recently
    COASTING = "coasting"  # predicted only, within lost_after_s
    LOST = "lost"


@dataclass(frozen=True, slots=True)
class VehicleMotion:
    """Vehicle motion over an interval, in the level frame at its start.

    :param translation_m: displacement of the reference point (level x, y, z), metres.
    :param yaw_change_rad: heading change, radians (positive clockwise seen from above).
    """

    translation_m: NDArray[np.float64]
    yaw_change_rad: float


class PipeTracker:
    """filterpy Kalman filter with motion-carried prediction, gating, coasting and loss.

    :param gate_sigma: reject updates whose Mahalanobis distance exceeds this.
    :param lost_after_s: without accepted updates for this long, the track is LOST.
    :param process_noise_pos_m, process_noise_angle_rad: random-walk noise per second.
    :param confirm_frames: consecutive measurements that must agree with each other (each
        within ``gate_sigma`` of the newest, with both covariances and the process noise of
        the time between them) before a track restarts; 1 restarts on any one.
    :raises ValueError: for ``confirm_frames`` < 1.
    """

    #: A track that rejects this many measurements in a row is replaced by what they agree
    #: on (persistent disagreement means the track is wrong, not the measurements).
    RESTART_AFTER_REJECTS = 5

    def __init__(
        self,
        *,
        gate_sigma: float = 3.5,
        lost_after_s: float = 3.0,
        process_noise_pos_m: float = 0.02,
        process_noise_angle_rad: float = math.radians(0.5),
        confirm_frames: int = 3,
    ) -> None:
        if confirm_frames < 1:
            raise ValueError(f"confirm_frames must be >= 1, got {confirm_frames}")
        self.gate_sigma = gate_sigma
        self.confirm_frames = confirm_frames
        self.lost_after_s = lost_after_s
        self._q = (
            np.array(
                [
                    process_noise_pos_m,
                    process_noise_pos_m,
                    process_noise_angle_rad,
                    process_noise_angle_rad,
                ]
            )
            ** 2
        )
        self.kf = KalmanFilter(dim_x=4, dim_z=4)
        self.kf.H = np.eye(4)
        self.kf.F = np.eye(4)
        self._initialised = False
        self._last_update_s: float | None = None
        self._t_s: float | None = None
        self.rejected = 0
        self.accepted = 0
        self._consecutive_rejects = 0
        #: Measurements not (yet) in the track, newest last: (time s, line, covariance), the
        #: lines carried to the current level frame by :meth:`predict`.
        self._candidates: list[tuple[float, PipeLine, NDArray[np.float64]]] = []

    @classmethod
    def from_config(cls, tracking: TrackingConfig) -> PipeTracker:
        """The tracker the service runs, from its ``[tracking]`` table."""
        return cls(
            gate_sigma=tracking.gate_sigma,
            lost_after_s=tracking.lost_after_s,
            process_noise_pos_m=tracking.process_noise_pos_m,
            process_noise_angle_rad=math.radians(tracking.process_noise_angle_deg),
            confirm_frames=tracking.confirm_frames,
        )

    def status(self, now_s: float) -> TrackStatus:
        if not self._initialised or self._last_update_s is None:
            return TrackStatus.NONE
        age = now_s - self._last_update_s
        if age > self.lost_after_s:
            return TrackStatus.LOST
        return TrackStatus.TRACKING if age < 0.5 else TrackStatus.COASTING

    @property
    def line(self) -> PipeLine | None:
        if not self._initialised:
            return None
        y0, z0, th, ph = (float(v) for v in self.kf.x.ravel())
        return PipeLine.from_params(y0, z0, th, ph)

    @property
    def covariance(self) -> NDArray[np.float64]:
        out: NDArray[np.float64] = np.array(self.kf.P, copy=True)
        return out

    def predict(self, t_s: float, motion: VehicleMotion) -> None:
        """Carry the line to time ``t_s`` given the vehicle's motion since the last call."""
        dt = 0.0 if self._t_s is None else max(0.0, t_s - self._t_s)
        self._t_s = t_s
        # Express lines in the new level frame: p' = Rz(-dpsi) (p - d).
        Rn = rot_z(-motion.yaw_change_rad)

        def carried(line: PipeLine) -> PipeLine:
            return PipeLine.make(Rn @ (line.point_m - motion.translation_m), Rn @ line.direction)

        self._candidates = [(t, carried(c), R) for t, c, R in self._candidates]
        if not self._initialised:
            return
        line = self.line
        assert line is not None
        moved = carried(line)
        try:
            self.kf.x = np.array(moved.params()).reshape(4, 1)
        except DegenerateGeometryError:
            log.warning("pipe axis turned perpendicular to the heading; track dropped")
            self._initialised = False
            return
        self.kf.Q = np.diag(self._q * max(dt, 1e-3))
        self.kf.predict()

    def update(self, t_s: float, line: PipeLine, covariance: NDArray[np.float64]) -> bool:
        """Fuse a measured line; returns False if it was gated out."""
        try:
            z = np.array(line.params())
        except DegenerateGeometryError:
            return False
        R = np.asarray(covariance, dtype=np.float64)
        if not self._initialised:
            self._start(t_s, z, R)
            self.accepted += 1
            return True
        innovation = _wrapped(z - self.kf.x.ravel())
        agrees = (
            float(innovation @ np.linalg.solve(self.kf.P + R, innovation)) <= self.gate_sigma**2
        )
        if self.status(t_s) is TrackStatus.LOST:
            # The coasted estimate (its covariance grown while coasting) vouches for a
            # measurement that agrees with it; any other waits for confirmation.
            if not (self._confirmed(t_s, line, z, R) or agrees):
                return False
            self._start(t_s, z, R)
            self.accepted += 1
            return True
        if not agrees:
            self.rejected += 1
            self._consecutive_rejects += 1
            # Persistent disagreement means the track is wrong, not the measurements: restart
            # on what they agree on (not on the last of a run of unrelated outliers).
            if (
                self._confirmed(t_s, line, z, R)
                and self._consecutive_rejects >= self.RESTART_AFTER_REJECTS
            ):
                self._start(t_s, z, R)
            return False
        self._consecutive_rejects = 0
        self._candidates.clear()
        # Pass the wrapped innovation through z so filterpy's y = z - Hx stays wrapped.
        self.kf.update((self.kf.x.ravel() + innovation).reshape(4, 1), R=R)
        self._last_update_s = t_s
        self.accepted += 1
        return True

    def _start(self, t_s: float, z: NDArray[np.float64], R: NDArray[np.float64]) -> None:
        """(Re)start the track at measurement ``z`` with covariance ``R`` (widened)."""
        self.kf.x = z.reshape(4, 1)
        self.kf.P = R * 4.0
        self._initialised = True
        self._last_update_s = t_s
        self._consecutive_rejects = 0
        self._candidates.clear()

    def _confirmed(
        self, t_s: float, line: PipeLine, z: NDArray[np.float64], R: NDArray[np.float64]
    ) -> bool:
        """Add a measurement that is not in the track to the candidates; True when it and the
        ``confirm_frames - 1`` before it agree (each within the gate of this one)."""
        self._candidates.append((t_s, line, R))
        del self._candidates[: -self.confirm_frames]
        if len(self._candidates) < self.confirm_frames:
            return False
        for t_i, line_i, R_i in self._candidates[:-1]:
            try:
                z_i = np.array(line_i.params())
            except DegenerateGeometryError:
                return False
            S = R_i + R + np.diag(self._q * max(t_s - t_i, 0.0))
            d = _wrapped(z - z_i)
            if float(d @ np.linalg.solve(S, d)) > self.gate_sigma**2:
                return False
        return True


def _wrapped(d: NDArray[np.float64]) -> NDArray[np.float64]:
    """A difference of line parameters ``(y0, z0, theta, phi)`` with its angles wrapped to
    [-pi, pi) (a copy)."""
    out = np.array(d, dtype=np.float64)
    out[2:] = np.remainder(out[2:] + math.pi, 2 * math.pi) - math.pi
    return out
