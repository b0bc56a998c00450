"""The behaviour state machine (companion.behaviour) on hand-made inputs.

The truth is the specification in the module docstring: the zigzag's corners worked out by
hand, the transition conditions, and that every transition carries a cause. The closed-loop
behaviour against the SITL is in tests/test_mission.py.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from companion.behaviour import Behaviour, BehaviourInputs, BehaviourMachine, Sweep
from companion.config import BehaviourConfig

CFG = BehaviourConfig()
SPEED = 0.4


def inp(t: float, track: str = "none", errors=None, **kw) -> BehaviourInputs:
    base = dict(
        t_s=t,
        track=track,
        errors=errors,
        tan_slope=0.0,
        position_ne_m=(0.0, 0.0),
        yaw_rad=0.0,
        travelled_m=0.0,
        standoff_m=1.5,
    )
    base.update(kw)
    return BehaviourInputs(**base)


ON_PIPE = (0.05, 1.52, math.radians(2.0))
OFF_PIPE = (0.8, 1.5, 0.2)


def machine(cfg: BehaviourConfig = CFG) -> BehaviourMachine:
    return BehaviourMachine(cfg, SPEED)


def test_sweep_corners_by_hand() -> None:
    # From the origin heading north (0 rad): corner i is 4 (i + 1) m north and alternately
    # 3, 6, 9, 12, 12 m east (right) and west of the route.
    s = Sweep((0.0, 0.0), 0.0, advance_m=4.0, widen_m=3.0, max_half_width_m=12.0)
    expected = [(4.0, 3.0), (8.0, -6.0), (12.0, 9.0), (16.0, -12.0), (20.0, 12.0)]
    for i, (n, e) in enumerate(expected):
        assert s.corner(i) == pytest.approx((n, e), abs=1e-12)
    # Heading east (pi/2): "right" is south.
    s = Sweep((10.0, 5.0), math.pi / 2, 4.0, 3.0, 12.0)
    assert s.corner(0) == pytest.approx((10.0 - 3.0, 5.0 + 4.0), abs=1e-12)
    # The offset profile goes through 0 at the start and through each corner.
    s = Sweep((0.0, 0.0), 0.0, 4.0, 1.0, 5.0)
    assert s.offset_at(0.0) == 0.0
    assert s.offset_at(4.0) == pytest.approx(1.0)
    assert s.offset_at(8.0) == pytest.approx(-2.0)
    assert s.offset_at(6.0) == pytest.approx(-0.5)  # halfway between +1 and -2


def test_engage_chooses_acquire_with_a_track_and_search_without() -> None:
    m = machine()
    d = m.engage(inp(0.0, "tracking", ON_PIPE))
    assert d.behaviour is Behaviour.ACQUIRE
    assert d.transition == (None, Behaviour.ACQUIRE, "pipe track available")
    m = machine()
    d = m.engage(inp(0.0))
    assert d.behaviour is Behaviour.SEARCH
    assert d.transition is not None and d.transition[2] == "no pipe seen yet"
    # The default route runs ahead along the heading at engagement: north, from (0, 0).
    assert d.waypoint_ne_m == pytest.approx((4.0, 3.0))
    assert d.speed_mps == CFG.search_speed_mps


def test_search_follows_the_zigzag_and_uses_a_given_route() -> None:
    m = machine()
    m.engage(inp(0.0))
    d = m.step(inp(1.0, position_ne_m=(3.6, 2.8)))  # within 1 m of corner 0
    assert d.waypoint_ne_m == pytest.approx((8.0, -6.0))
    d = m.step(inp(2.0, position_ne_m=(9.0, 0.0)))  # corner 1 passed along the route
    assert d.waypoint_ne_m == pytest.approx((12.0, 9.0))
    # An expected route heading east from (0, 10): the zigzag starts at the vehicle's
    # projection onto it and alternates south/north of it.
    cfg = dataclasses.replace(CFG, search_route_ne_m=((0.0, 10.0), (0.0, 50.0)))
    m = machine(cfg)
    d = m.engage(inp(0.0, position_ne_m=(5.0, 20.0)))
    assert d.waypoint_ne_m == pytest.approx((0.0 - 3.0, 20.0 + 4.0))


def test_acquire_confirms_before_tracking() -> None:
    m = machine()
    m.engage(inp(0.0))
    d = m.step(inp(1.0, "tracking", OFF_PIPE))
    assert d.behaviour is Behaviour.ACQUIRE and d.transition[2] == "pipe detected"
    assert d.speed_mps == CFG.acquire_speed_mps
    d = m.step(inp(2.0, "tracking", OFF_PIPE))
    assert d.behaviour is Behaviour.ACQUIRE
    d = m.step(inp(3.0, "tracking", ON_PIPE))  # within bounds from now on
    assert d.behaviour is Behaviour.ACQUIRE
    d = m.step(inp(3.5, "tracking", ON_PIPE))
    assert d.behaviour is Behaviour.ACQUIRE  # 0.5 s < acquire_confirm_s
    d = m.step(inp(4.0, "tracking", ON_PIPE))
    assert d.behaviour is Behaviour.TRACK
    assert d.transition[2] == "on the pipe for 1.0 s"
    assert d.speed_mps == SPEED


def test_a_first_sighting_that_vanishes_returns_to_search() -> None:
    m = machine()
    m.engage(inp(0.0))
    m.step(inp(1.0, "tracking", OFF_PIPE))
    d = m.step(inp(5.0, "lost", OFF_PIPE))
    assert d.behaviour is Behaviour.SEARCH and "before it was confirmed" in d.transition[2]


def _tracking(m: BehaviourMachine) -> None:
    m.engage(inp(0.0, "tracking", ON_PIPE))
    m.step(inp(0.1, "tracking", ON_PIPE))
    m.step(inp(1.2, "tracking", ON_PIPE))
    assert m.state is Behaviour.TRACK


def test_reacquire_coasts_then_widens_then_searches() -> None:
    m = machine()
    _tracking(m)
    d = m.step(inp(10.0, "lost", ON_PIPE, travelled_m=100.0))
    assert d.behaviour is Behaviour.REACQUIRE and d.transition[2] == "track lost"
    # Coasting: along the estimate, no offset, for reacquire_coast_m (10 m).
    d = m.step(inp(20.0, "lost", ON_PIPE, travelled_m=109.0))
    assert d.cross_track_offset_m == 0.0 and d.speed_mps == SPEED
    # Then the sweep: 1 m to the right after 4 m more, -2 m after 8 m more.
    d = m.step(inp(30.0, "lost", ON_PIPE, travelled_m=114.0))
    assert d.cross_track_offset_m == pytest.approx(1.0)
    d = m.step(inp(31.0, "lost", ON_PIPE, travelled_m=118.0))
    assert d.cross_track_offset_m == pytest.approx(-2.0)
    # Past reacquire_max_m (30 m) of coasting: SEARCH.
    d = m.step(inp(40.0, "lost", ON_PIPE, travelled_m=130.5))
    assert d.behaviour is Behaviour.SEARCH and "not found within 30 m" in d.transition[2]


def test_reacquire_finds_the_pipe_again_without_searching() -> None:
    m = machine()
    _tracking(m)
    m.step(inp(10.0, "lost", ON_PIPE, travelled_m=50.0))
    d = m.step(inp(12.0, "tracking", ON_PIPE, travelled_m=57.0))  # after a 7 m gap
    assert d.behaviour is Behaviour.ACQUIRE and d.transition[2] == "pipe detected again"
    m.step(inp(12.1, "tracking", ON_PIPE))
    d = m.step(inp(13.2, "tracking", ON_PIPE))
    assert d.behaviour is Behaviour.TRACK


def test_auto_target_switches_to_riser_follow_on_a_steep_axis_with_hysteresis() -> None:
    m = machine()
    _tracking(m)
    steep = math.tan(math.radians(20.0))
    d = m.step(inp(5.0, "tracking", ON_PIPE, tan_slope=steep))
    assert d.behaviour is Behaviour.RISER_FOLLOW
    assert "axis slope 20.0 deg" in d.transition[2]
    assert d.min_height_extra_m == CFG.riser_module_clearance_m
    # 11 deg: below the 12 deg threshold but within the 2 deg hysteresis: stays.
    d = m.step(inp(6.0, "tracking", ON_PIPE, tan_slope=math.tan(math.radians(11.0))))
    assert d.behaviour is Behaviour.RISER_FOLLOW
    d = m.step(inp(7.0, "tracking", ON_PIPE, tan_slope=math.tan(math.radians(9.0))))
    assert d.behaviour is Behaviour.TRACK
    # target = "pipe" never follows as a riser; target = "riser" always does.
    m = machine(dataclasses.replace(CFG, target="pipe"))
    _tracking(m)
    assert m.step(inp(5.0, "tracking", ON_PIPE, tan_slope=steep)).behaviour is Behaviour.TRACK
    m = machine(dataclasses.replace(CFG, target="riser"))
    m.engage(inp(0.0, "tracking", ON_PIPE))
    m.step(inp(0.1, "tracking", ON_PIPE))
    assert m.step(inp(1.2, "tracking", ON_PIPE)).behaviour is Behaviour.RISER_FOLLOW


@pytest.mark.parametrize("state", ["search", "track", "reacquire"])
def test_abort_on_command_from_any_state_is_final(state: str) -> None:
    m = machine()
    if state == "search":
        m.engage(inp(0.0))
    else:
        _tracking(m)
        if state == "reacquire":
            m.step(inp(9.0, "lost", ON_PIPE))
    m.abort("command: operator")
    d = m.step(inp(10.0, "tracking", ON_PIPE))
    assert d.behaviour is Behaviour.ABORT and d.transition[2] == "command: operator"
    assert d.transition[0] is Behaviour(state)
    for t in (11.0, 12.0):
        d = m.step(inp(t, "tracking", ON_PIPE))
        assert d.behaviour is Behaviour.ABORT and d.transition is None


def test_abort_on_faults() -> None:
    m = machine(dataclasses.replace(CFG, abort_after_mpc_failures=3))
    _tracking(m)
    for t in (2.0, 2.1):
        assert m.step(inp(t, "tracking", ON_PIPE, mpc_failed=True)).behaviour is Behaviour.TRACK
    d = m.step(inp(2.2, "tracking", ON_PIPE, mpc_failed=True))
    assert d.behaviour is Behaviour.ABORT and d.transition[2] == "fault: 3 MPC failures in a row"
    m = machine(dataclasses.replace(CFG, search_timeout_s=60.0))
    m.engage(inp(0.0))
    assert m.step(inp(59.0)).behaviour is Behaviour.SEARCH
    d = m.step(inp(61.0))
    assert d.behaviour is Behaviour.ABORT and "no pipe found in 60 s" in d.transition[2]


def test_every_transition_has_a_cause() -> None:
    m = machine()
    seq = [inp(0.0)]
    seq += [inp(1.0 + 0.1 * k, "tracking", ON_PIPE) for k in range(15)]
    seq += [inp(5.0, "lost", ON_PIPE, travelled_m=1.0), inp(6.0, "tracking", ON_PIPE)]
    transitions = [m.engage(seq[0]).transition]
    transitions += [m.step(s).transition for s in seq[1:]]
    seen = [t for t in transitions if t is not None]
    assert [t[1] for t in seen] == [
        Behaviour.SEARCH, Behaviour.ACQUIRE, Behaviour.TRACK, Behaviour.REACQUIRE,
        Behaviour.ACQUIRE,
    ]  # fmt: skip
    assert all(isinstance(t[2], str) and t[2] for t in seen)


def test_step_before_engage_is_an_error() -> None:
    with pytest.raises(RuntimeError):
        machine().step(inp(0.0))


def test_reacquire_after_a_riser_coasts_slowly_without_sweeping() -> None:
    m = machine()
    _tracking(m)
    m.step(inp(5.0, "tracking", ON_PIPE, tan_slope=math.tan(math.radians(25.0))))
    assert m.state is Behaviour.RISER_FOLLOW
    m.step(inp(9.0, "lost", ON_PIPE, travelled_m=10.0))
    assert m.state is Behaviour.REACQUIRE
    # Far past reacquire_coast_m: still no lateral sweep next to the riser's modules.
    d = m.step(inp(40.0, "lost", ON_PIPE, travelled_m=26.0))
    assert d.behaviour is Behaviour.REACQUIRE
    assert d.cross_track_offset_m == 0.0
    assert d.speed_mps == CFG.acquire_speed_mps
    assert d.min_height_extra_m == CFG.riser_module_clearance_m


def test_riser_flag_marks_every_behaviour_once_a_riser_is_followed() -> None:
    """Decision.riser: the follower takes the standoff from the echo sounders too."""
    m = machine()
    _tracking(m)
    assert not m.step(inp(4.0, "tracking", ON_PIPE)).riser  # a seafloor pipe: cameras only
    steep = math.tan(math.radians(20.0))
    d = m.step(inp(5.0, "tracking", ON_PIPE, tan_slope=steep))
    assert d.behaviour is Behaviour.RISER_FOLLOW and d.riser
    # The riser's hog bend is flat: TRACK, but still the riser.
    d = m.step(inp(6.0, "tracking", ON_PIPE, tan_slope=0.0))
    assert d.behaviour is Behaviour.TRACK and d.riser
    d = m.step(inp(9.0, "lost", ON_PIPE, travelled_m=3.0))
    assert d.behaviour is Behaviour.REACQUIRE and d.riser
    assert d.speed_mps == CFG.acquire_speed_mps
    assert d.min_height_extra_m == CFG.riser_module_clearance_m
    d = m.step(inp(10.0, "tracking", ON_PIPE, travelled_m=3.5))
    assert d.behaviour is Behaviour.ACQUIRE and d.riser
