"""The pipe tracker: motion-carried prediction, gating, coasting and loss."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.geometry.lines import PipeLine
from companion.tracking import PipeTracker, TrackStatus, VehicleMotion

R_MEAS = np.diag([0.01**2, 0.01**2, math.radians(0.5) ** 2, math.radians(0.5) ** 2])
STILL = VehicleMotion(np.zeros(3), 0.0)


def _params(tracker: PipeTracker) -> tuple[float, float, float, float]:
    line = tracker.line
    assert line is not None
    return line.params()


def _started(tracker: PipeTracker, line: PipeLine, t0_s: float = 0.0) -> float:
    """Start ``tracker`` on ``line`` (a mission's first track starts on its first
    measurement); returns the time."""
    tracker.predict(t0_s, STILL)
    assert tracker.update(t0_s, line, R_MEAS)
    return t0_s


def test_prediction_carries_the_line_with_the_vehicle():
    tr = PipeTracker()
    tr.predict(0.0, STILL)
    assert tr.update(0.0, PipeLine.from_params(0.4, 1.6, 0.0, 0.0), R_MEAS)
    # 2 m forward along a parallel pipe: nothing changes.
    tr.predict(1.0, VehicleMotion(np.array([2.0, 0.0, 0.0]), 0.0))
    assert _params(tr) == pytest.approx((0.4, 1.6, 0.0, 0.0), abs=1e-9)
    # 0.1 m to starboard and 0.2 m down: the pipe is 0.1 m less to starboard, 0.2 m less deep.
    tr.predict(2.0, VehicleMotion(np.array([0.0, 0.1, 0.2]), 0.0))
    assert _params(tr) == pytest.approx((0.3, 1.4, 0.0, 0.0), abs=1e-9)
    # Turning 10 deg to starboard makes the pipe point 10 deg to port of the new heading, and
    # its crossing of x = 0 moves: y0' = y0 / cos(10 deg) for a pipe through (0, y0).
    dpsi = math.radians(10.0)
    tr.predict(3.0, VehicleMotion(np.zeros(3), dpsi))
    y0, z0, theta, phi = _params(tr)
    assert theta == pytest.approx(-dpsi, abs=1e-9)
    assert y0 == pytest.approx(0.3 / math.cos(dpsi), abs=1e-9)
    assert z0 == pytest.approx(1.4) and phi == pytest.approx(0.0, abs=1e-12)


def test_covariance_grows_while_predicting_and_shrinks_on_update():
    tr = PipeTracker(process_noise_pos_m=0.05)
    tr.predict(0.0, STILL)
    tr.update(0.0, PipeLine.from_params(0.0, 1.5, 0.0, 0.0), R_MEAS)
    p0 = tr.covariance[0, 0]
    tr.predict(1.0, STILL)
    p1 = tr.covariance[0, 0]
    assert p1 > p0
    tr.update(1.0, PipeLine.from_params(0.0, 1.5, 0.0, 0.0), R_MEAS)
    assert tr.covariance[0, 0] < p1


def test_gating_rejects_an_outlier_but_not_a_consistent_measurement():
    tr = PipeTracker(gate_sigma=3.5)
    tr.predict(0.0, STILL)
    tr.update(0.0, PipeLine.from_params(0.0, 1.5, 0.0, 0.0), R_MEAS)
    for k in range(1, 10):
        tr.predict(0.1 * k, STILL)
        assert tr.update(0.1 * k, PipeLine.from_params(0.003, 1.5, 0.0, 0.0), R_MEAS)
    tr.predict(1.0, STILL)
    assert not tr.update(1.0, PipeLine.from_params(0.8, 1.5, 0.0, 0.0), R_MEAS)
    assert tr.rejected == 1
    assert _params(tr)[0] == pytest.approx(0.003, abs=0.005)


def test_persistent_disagreement_restarts_the_track():
    tr = PipeTracker(gate_sigma=3.5)
    t = _started(tr, PipeLine.from_params(0.0, 1.5, 0.0, 0.0))
    for k in range(1, PipeTracker.RESTART_AFTER_REJECTS + 1):
        tr.predict(t + 0.1 * k, STILL)
        tr.update(t + 0.1 * k, PipeLine.from_params(1.0, 1.5, 0.0, 0.0), R_MEAS)
        restarted = _params(tr)[0] == pytest.approx(1.0, abs=1e-6)
        assert restarted == (k == PipeTracker.RESTART_AFTER_REJECTS)


def test_unrelated_outliers_do_not_restart_the_track():
    # Five rejected measurements in a row, each 1 m from the track and from each other (0.5 m
    # apart at least: > 3.5 sigma of two 1 cm measurements): none confirms another, so the
    # track stays where it was.
    tr = PipeTracker(gate_sigma=3.5)
    t = _started(tr, PipeLine.from_params(0.0, 1.5, 0.0, 0.0))
    for k, y in enumerate([1.0, -1.0, 1.5, -1.5, 2.0, -2.0, 2.5], start=1):
        tr.predict(t + 0.1 * k, STILL)
        assert not tr.update(t + 0.1 * k, PipeLine.from_params(y, 1.5, 0.0, 0.0), R_MEAS)
    assert _params(tr)[0] == pytest.approx(0.0, abs=1e-6)


def test_a_lost_track_restarts_only_on_agreeing_measurements():
    tr = PipeTracker(gate_sigma=3.5, lost_after_s=3.0, confirm_frames=3)
    t = _started(tr, PipeLine.from_params(0.0, 1.5, 0.0, 0.0)) + 5.0  # lost by then
    truth = PipeLine.from_params(1.3, 1.5, 0.0, 0.0)  # 1.3 m from the coasted track
    # A wild localization (2 m further aside, 30 deg off), then the pipe: the wild one is
    # never the track, and the third agreeing measurement restarts it.
    tr.predict(t, STILL)
    assert not tr.update(t, PipeLine.from_params(3.3, 1.2, math.radians(30.0), 0.0), R_MEAS)
    assert tr.status(t) is TrackStatus.LOST
    for k, started in [(1, False), (2, False), (3, True)]:
        tr.predict(t + 0.1 * k, STILL)
        assert tr.update(t + 0.1 * k, truth, R_MEAS) == started
    assert _params(tr) == pytest.approx((1.3, 1.5, 0.0, 0.0), abs=1e-9)
    assert tr.status(t + 0.3) is TrackStatus.TRACKING


def test_candidates_are_carried_with_the_vehicle():
    # The same pipe seen from a vehicle moving 0.5 m to starboard per frame: in the level
    # frame each measurement is 0.5 m less to starboard than the last. Carried with the
    # motion, they agree (y0 = 1.0 - 0.5 k) and restart the lost track on the third.
    def lost_tracker() -> tuple[PipeTracker, float]:
        tr = PipeTracker(gate_sigma=3.5, lost_after_s=3.0, confirm_frames=3)
        return tr, _started(tr, PipeLine.from_params(-3.0, 1.5, 0.0, 0.0)) + 5.0

    step = VehicleMotion(np.array([0.0, 0.5, 0.0]), 0.0)
    tr, t = lost_tracker()
    for k in range(3):
        tr.predict(t + 0.1 * k, step)
        line = PipeLine.from_params(1.0 - 0.5 * k, 1.5, 0.0, 0.0)
        assert tr.update(t + 0.1 * k, line, R_MEAS) == (k == 2)
    # Without the motion the same three numbers disagree by 0.5 m: no track.
    still, t = lost_tracker()
    for k in range(3):
        still.predict(t + 0.1 * k, STILL)
        line = PipeLine.from_params(1.0 - 0.5 * k, 1.5, 0.0, 0.0)
        assert not still.update(t + 0.1 * k, line, R_MEAS)


def test_confirm_frames_must_be_positive():
    with pytest.raises(ValueError, match="confirm_frames"):
        PipeTracker(confirm_frames=0)


def test_status_coasts_then_is_lost():
    tr = PipeTracker(lost_after_s=3.0)
    assert tr.status(0.0) is TrackStatus.NONE
    t = _started(tr, PipeLine.from_params(0.0, 1.5, 0.0, 0.0))
    assert tr.status(t + 0.1) is TrackStatus.TRACKING
    assert tr.status(t + 1.0) is TrackStatus.COASTING
    assert tr.status(t + 3.1) is TrackStatus.LOST
    # After the loss, a measurement where the coasted track says the pipe is restarts it at
    # once; one 2 m away waits for confirmation.
    tr.predict(t + 4.0, STILL)
    assert tr.update(t + 4.0, PipeLine.from_params(0.02, 1.5, 0.0, 0.0), R_MEAS)
    assert tr.status(t + 4.0) is TrackStatus.TRACKING
    assert _params(tr)[0] == pytest.approx(0.02)
    t2 = t + 8.0  # lost again
    assert tr.status(t2) is TrackStatus.LOST
    for k, started in [(0, False), (1, False), (2, True)]:
        tr.predict(t2 + 0.1 * k, STILL)
        assert tr.update(t2 + 0.1 * k, PipeLine.from_params(2.0, 1.5, 0.0, 0.0), R_MEAS) == started
    assert tr.status(t2 + 0.2) is TrackStatus.TRACKING
    assert _params(tr)[0] == pytest.approx(2.0)
