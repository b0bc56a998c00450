"""The behaviours around the MPC, as an explicit state machine (issue 7, item 3).

States and what each commands (the follower, :mod:`companion.follower`, carries them out):

``SEARCH``
    No pipe has been seen. A zigzag across the expected route (``[behaviour]
    search_route_ne_m``; by default the line ahead along the heading the vehicle had when
    it engaged): legs to alternate sides of the route, each ``search_leg_advance_m``
    further along it, their half-width growing by ``search_widen_m`` per leg up to
    ``search_half_width_m``; waypoint steering (yaw rate toward the next corner, surge at
    ``search_speed_mps``), the echo sounder's altitude held at the tracking height (the
    standoff plus the pipe's diameter above the seafloor).
``ACQUIRE``
    A pipe track exists: the MPC converges onto it at ``acquire_speed_mps`` along the pipe.
    Once cross-track, height and heading errors have stayed within ``acquire_*`` for
    ``acquire_confirm_s``: ``TRACK`` (or ``RISER-FOLLOW``).
``TRACK``
    The MPC follows the pipe at the mission standoff and speed.
``RISER-FOLLOW``
    ``TRACK`` for a riser in the water column: chosen when ``target = "riser"``, or with
    ``target = "auto"`` while the tracked axis is steeper than ``riser_slope_deg`` (back to
    ``TRACK`` below ``riser_slope_deg - 2``). The MPC then climbs and descends with the
    axis (its slope feed-forward) at the speed along the axis, and the clearance floor is
    raised so that the hull passes the buoyancy modules (``riser_module_clearance_m`` above
    the riser's top). From then on (also in ``TRACK`` over a riser's flatter stretches,
    ``ACQUIRE`` and ``REACQUIRE``) :attr:`Decision.riser` is set: the follower takes the
    standoff from the echo sounders as well as the cameras (:mod:`guidance.standoff`), so it
    holds it over the buoyancy modules, where the cameras lose the riser.
``REACQUIRE``
    The track was lost (no accepted localization for the tracker's ``lost_after_s``). The
    MPC coasts along the last estimate of the axis, carried with the vehicle's own motion,
    for ``reacquire_coast_m``; then the reference sweeps across it, ``reacquire_widen_m``
    per leg of ``reacquire_leg_m``. A track again: ``ACQUIRE``. After
    ``reacquire_max_m`` along the estimate without one: ``SEARCH``. After a riser has been
    followed (RISER-FOLLOW): no sweep, coasting at ``acquire_speed_mps`` with the modules'
    clearance floor.
``ABORT``
    On command (:meth:`BehaviourMachine.abort`) or on a fault (``abort_after_mpc_failures``
    consecutive MPC failures; ``search_timeout_s`` without finding a pipe): stop
    (``abort_action = "stop"``: zero setpoints, the autopilot holds depth and heading),
    hold (``"hold"``: ALT_HOLD) or surface (``"surface"``). Final until restart.

Every transition is returned with its cause (:attr:`Decision.transition`); the follower
logs it and appends it to its ``events``.

Pure logic: no I/O, no clock (times come in with the inputs); geometry in the autopilot's
local NED frame (north, east, down) and the vehicle's level frame (DESIGN.md).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from companion.config import BehaviourConfig

__all__ = [
    "Behaviour",
    "BehaviourInputs",
    "BehaviourMachine",
    "Decision",
    "Sweep",
]


class Behaviour(enum.Enum):
    """The engaged behaviours (module docstring)."""

    SEARCH = "search"
    ACQUIRE = "acquire"
    TRACK = "track"
    RISER_FOLLOW = "riser-follow"
    REACQUIRE = "reacquire"
    ABORT = "abort"


#: Behaviours that fly the MPC on the tracked (or coasted) pipe.
MPC_BEHAVIOURS = frozenset(
    {Behaviour.ACQUIRE, Behaviour.TRACK, Behaviour.RISER_FOLLOW, Behaviour.REACQUIRE}
)


@dataclass(frozen=True, slots=True)
class BehaviourInputs:
    """What the follower knows at one control tick.

    :param t_s: time (s).
    :param track: ``"tracking"``, ``"coasting"``, ``"lost"`` or ``"none"``
        (:class:`companion.tracking.TrackStatus` values).
    :param errors: pipe-relative ``(d_m, h_m, psi_e_rad)`` of the tracked (or, when lost,
        dead-reckoned) axis; None without one.
    :param tan_slope: the tracked axis' slope ``tan(phi)`` (0 without one).
    :param position_ne_m: vehicle position (north, east) in the autopilot's local frame;
        None without a position estimate.
    :param yaw_rad: vehicle heading; None if unknown.
    :param travelled_m: horizontal distance travelled since the machine was built (m), from
        the measured velocity; it measures progress while coasting.
    :param mpc_failed: the last MPC solve failed.
    :param standoff_m: the mission standoff (m).
    """

    t_s: float
    track: str
    errors: tuple[float, float, float] | None
    tan_slope: float
    position_ne_m: tuple[float, float] | None
    yaw_rad: float | None
    travelled_m: float
    mpc_failed: bool = False
    standoff_m: float = 1.5


@dataclass(frozen=True, slots=True)
class Decision:
    """What to fly this tick.

    :ivar behaviour: the state after this tick.
    :ivar transition: ``(from, to, cause)`` if the state changed this tick.
    :ivar speed_mps: MPC behaviours: the speed reference along the pipe.
    :ivar cross_track_offset_m: MPC behaviours: where to be relative to the axis (REACQUIRE
        sweeps); the MPC is given ``d - offset``.
    :ivar min_height_extra_m: MPC behaviours: raise the clearance floor by this (riser
        modules).
    :ivar waypoint_ne_m: SEARCH: the corner of the zigzag being flown to.
    :ivar riser: MPC behaviours: the target is a riser (RISER-FOLLOW, or ACQUIRE and
        REACQUIRE once a riser has been followed): the follower then takes the standoff from
        the range sensors as well (:mod:`guidance.standoff`).
    """

    behaviour: Behaviour
    transition: tuple[Behaviour | None, Behaviour, str] | None = None
    speed_mps: float = 0.0
    cross_track_offset_m: float = 0.0
    min_height_extra_m: float = 0.0
    waypoint_ne_m: tuple[float, float] | None = None
    riser: bool = False


@dataclass(slots=True)
class Sweep:
    """A zigzag about a line: corner ``i`` lies ``advance_m (i + 1)`` along the line from
    its start and ``(-1)^i min(max_half_width_m, widen_m (i + 1))`` to its right (starboard
    of its direction), so the legs alternate sides with a half-width that grows by
    ``widen_m`` per leg.

    :param origin_ne_m, direction_rad: the line's start (north, east) and heading.
    """

    origin_ne_m: tuple[float, float]
    direction_rad: float
    advance_m: float
    widen_m: float
    max_half_width_m: float
    index: int = 0

    def corner(self, i: int | None = None) -> tuple[float, float]:
        """Corner ``i`` (the current one by default), north and east."""
        k = self.index if i is None else i
        along = self.advance_m * (k + 1)
        side = (1.0 if k % 2 == 0 else -1.0) * min(self.max_half_width_m, self.widen_m * (k + 1))
        c, s = math.cos(self.direction_rad), math.sin(self.direction_rad)
        # Right of a heading psi (NED): (-sin psi, cos psi).
        return (
            self.origin_ne_m[0] + along * c - side * s,
            self.origin_ne_m[1] + along * s + side * c,
        )

    def offset_at(self, along_m: float) -> float:
        """The zigzag's signed offset (m, to the right) at ``along_m`` along the line:
        piecewise linear through 0 at the start and the corners."""
        if along_m <= 0.0:
            return 0.0
        k = int(along_m // self.advance_m)
        frac = along_m / self.advance_m - k

        def off(i: int) -> float:
            if i < 0:
                return 0.0
            w = min(self.max_half_width_m, self.widen_m * (i + 1))
            return w if i % 2 == 0 else -w

        return (1.0 - frac) * off(k - 1) + frac * off(k)


@dataclass(slots=True)
class _Memory:
    """What the machine remembers between ticks."""

    engaged_t_s: float | None = None
    acquire_ok_since_s: float | None = None
    reacquire_start_m: float = 0.0
    search_start_t_s: float | None = None
    mpc_failures_in_row: int = 0
    seen_pipe: bool = False
    tracked_once: bool = False
    riser_seen: bool = False
    route: Sweep | None = None
    abort_reason: str | None = None
    origin_ne_m: tuple[float, float] | None = None
    origin_yaw_rad: float | None = None
    last: list[tuple[float, str]] = field(default_factory=list)


class BehaviourMachine:
    """The state machine of the module docstring.

    :param config: behaviour parameters (the validated ``[behaviour]`` table).
    :param mission_speed_mps: the TRACK speed along the pipe.

    :ivar state: the current behaviour (None before :meth:`engage`).
    """

    def __init__(self, config: BehaviourConfig, mission_speed_mps: float) -> None:
        self.config = config
        self.mission_speed_mps = mission_speed_mps
        self.state: Behaviour | None = None
        self._m = _Memory()

    # -- commands -----------------------------------------------------------------------
    def abort(self, reason: str) -> None:
        """Request ABORT (operator command); takes effect at the next :meth:`step`."""
        self._m.abort_reason = reason

    @property
    def abort_reason(self) -> str | None:
        """Why the machine aborted (or was asked to)."""
        return self._m.abort_reason

    def engage(self, inp: BehaviourInputs) -> Decision:
        """The autopilot accepted control: start in ACQUIRE with a track, else SEARCH."""
        self._m.engaged_t_s = inp.t_s
        self._m.origin_ne_m = inp.position_ne_m
        self._m.origin_yaw_rad = inp.yaw_rad
        if inp.track in ("tracking", "coasting") and inp.errors is not None:
            return self._go(inp, Behaviour.ACQUIRE, "pipe track available")
        return self._go(inp, Behaviour.SEARCH, "no pipe seen yet")

    # -- the machine --------------------------------------------------------------------
    def step(self, inp: BehaviourInputs) -> Decision:
        """Advance one tick; returns what to fly (module docstring).

        :raises RuntimeError: if called before :meth:`engage`.
        """
        if self.state is None:
            raise RuntimeError("BehaviourMachine.step before engage")
        m, cfg = self._m, self.config
        m.mpc_failures_in_row = m.mpc_failures_in_row + 1 if inp.mpc_failed else 0
        have_track = inp.track in ("tracking", "coasting") and inp.errors is not None
        if inp.track in ("tracking", "coasting"):
            m.seen_pipe = True

        # Aborts first: an operator command or a fault, from any state.
        if self.state is not Behaviour.ABORT:
            cause = None
            if m.abort_reason is not None:
                cause = m.abort_reason
            elif m.mpc_failures_in_row >= cfg.abort_after_mpc_failures:
                cause = f"fault: {m.mpc_failures_in_row} MPC failures in a row"
            elif (
                self.state is Behaviour.SEARCH
                and m.search_start_t_s is not None
                and inp.t_s - m.search_start_t_s > cfg.search_timeout_s
            ):
                cause = f"fault: no pipe found in {cfg.search_timeout_s:.0f} s of search"
            if cause is not None:
                m.abort_reason = cause
                return self._go(inp, Behaviour.ABORT, cause)

        state = self.state
        if state is Behaviour.ABORT:
            return Decision(Behaviour.ABORT)
        if state is Behaviour.SEARCH:
            if have_track:
                return self._go(inp, Behaviour.ACQUIRE, "pipe detected")
            return self._search(inp)
        if state is Behaviour.ACQUIRE:
            if not have_track:
                # Lost before it was confirmed: a pipe that was followed before is coasted
                # for; a first sighting that vanished sends the search on.
                back = Behaviour.REACQUIRE if m.tracked_once else Behaviour.SEARCH
                return self._go(inp, back, f"track {inp.track} before it was confirmed")
            assert inp.errors is not None
            d, h, psi = inp.errors
            ok = (
                abs(d) <= cfg.acquire_cross_track_m
                and abs(h - inp.standoff_m) <= cfg.acquire_height_m
                and abs(psi) <= math.radians(cfg.acquire_heading_deg)
            )
            if not ok:
                m.acquire_ok_since_s = None
            elif m.acquire_ok_since_s is None:
                m.acquire_ok_since_s = inp.t_s
            elif inp.t_s - m.acquire_ok_since_s >= cfg.acquire_confirm_s:
                to = Behaviour.RISER_FOLLOW if self._riser(inp, entering=True) else Behaviour.TRACK
                return self._go(inp, to, f"on the pipe for {cfg.acquire_confirm_s:.1f} s")
            return Decision(Behaviour.ACQUIRE, speed_mps=cfg.acquire_speed_mps,
                            riser=self._riser_known())  # fmt: skip
        if state in (Behaviour.TRACK, Behaviour.RISER_FOLLOW):
            if inp.track == "lost":
                return self._go(inp, Behaviour.REACQUIRE, "track lost")
            if inp.errors is None:
                return self._go(inp, Behaviour.SEARCH, "no pipe estimate left")
            riser = self._riser(inp, entering=state is Behaviour.TRACK)
            if state is Behaviour.TRACK and riser:
                return self._go(inp, Behaviour.RISER_FOLLOW, self._riser_cause(inp))
            if state is Behaviour.RISER_FOLLOW and not riser:
                return self._go(inp, Behaviour.TRACK, self._riser_cause(inp))
            return self._follow(state)
        # REACQUIRE
        if have_track and inp.track == "tracking":
            return self._go(inp, Behaviour.ACQUIRE, "pipe detected again")
        if inp.errors is None:
            return self._go(inp, Behaviour.SEARCH, "no pipe estimate to coast along")
        coasted = inp.travelled_m - m.reacquire_start_m
        if coasted > cfg.reacquire_max_m:
            return self._go(inp, Behaviour.SEARCH, f"not found within {cfg.reacquire_max_m:.0f} m")
        if m.riser_seen or cfg.target == "riser":
            # Along a riser the cameras lose it over its buoyancy modules: coast on, slowly
            # (the dead-reckoned axis is straight, the riser curves and sways), but never
            # sweep across it in the water column next to the modules.
            return Decision(Behaviour.REACQUIRE, speed_mps=cfg.acquire_speed_mps,
                            min_height_extra_m=cfg.riser_module_clearance_m,
                            riser=True)  # fmt: skip
        offset = 0.0
        if coasted > cfg.reacquire_coast_m:
            sweep = Sweep((0.0, 0.0), 0.0, cfg.reacquire_leg_m, cfg.reacquire_widen_m,
                          cfg.search_half_width_m)  # fmt: skip
            offset = sweep.offset_at(coasted - cfg.reacquire_coast_m)
        return Decision(Behaviour.REACQUIRE, speed_mps=self.mission_speed_mps,
                        cross_track_offset_m=offset)  # fmt: skip

    # -- helpers ------------------------------------------------------------------------
    def _follow(self, state: Behaviour) -> Decision:
        extra = self.config.riser_module_clearance_m if state is Behaviour.RISER_FOLLOW else 0.0
        # A riser's flatter stretches (its hog bend) are followed in TRACK, still a riser.
        riser = state is Behaviour.RISER_FOLLOW or self._riser_known()
        return Decision(state, speed_mps=self.mission_speed_mps, min_height_extra_m=extra,
                        riser=riser)  # fmt: skip

    def _riser_known(self) -> bool:
        """The target is (or was last) a riser."""
        return self._m.riser_seen or self.config.target == "riser"

    def _riser(self, inp: BehaviourInputs, *, entering: bool) -> bool:
        target = self.config.target
        if target != "auto":
            return target == "riser"
        slope_deg = math.degrees(math.atan(abs(inp.tan_slope)))
        # Hysteresis: 2 deg, so a noisy slope near the threshold does not flap.
        return slope_deg > (self.config.riser_slope_deg - (0.0 if entering else 2.0))

    def _riser_cause(self, inp: BehaviourInputs) -> str:
        slope_deg = math.degrees(math.atan(abs(inp.tan_slope)))
        return f"axis slope {slope_deg:.1f} deg (riser threshold {self.config.riser_slope_deg:g})"

    def _search(self, inp: BehaviourInputs) -> Decision:
        m, cfg = self._m, self.config
        route = m.route
        if route is None:
            return Decision(Behaviour.SEARCH, speed_mps=0.0)
        if inp.position_ne_m is not None:
            # Next corner once this one is reached, or passed along the route.
            for _ in range(4):
                cn, ce = route.corner()
                dn, de = cn - inp.position_ne_m[0], ce - inp.position_ne_m[1]
                c, s = math.cos(route.direction_rad), math.sin(route.direction_rad)
                ahead = dn * c + de * s
                if math.hypot(dn, de) < 1.0 or ahead < -0.5:
                    route.index += 1
                    continue
                break
        return Decision(Behaviour.SEARCH, speed_mps=cfg.search_speed_mps,
                        waypoint_ne_m=route.corner())  # fmt: skip

    def _start_search(self, inp: BehaviourInputs) -> None:
        m, cfg = self._m, self.config
        m.search_start_t_s = inp.t_s
        pts = cfg.search_route_ne_m
        if len(pts) >= 2:
            (n0, e0), (n1, e1) = pts[0], pts[1]
            direction = math.atan2(e1 - e0, n1 - n0)
            origin = (n0, e0)
            if inp.position_ne_m is not None:
                # Start the zigzag at the vehicle's projection on the route.
                pn, pe = inp.position_ne_m
                along = (pn - n0) * math.cos(direction) + (pe - e0) * math.sin(direction)
                origin = (n0 + along * math.cos(direction), e0 + along * math.sin(direction))
        elif inp.position_ne_m is not None and inp.yaw_rad is not None:
            origin, direction = inp.position_ne_m, inp.yaw_rad
        else:
            m.route = None  # no position: hold (the search cannot be flown blind)
            return
        m.route = Sweep(origin, direction, cfg.search_leg_advance_m, cfg.search_widen_m,
                        cfg.search_half_width_m)  # fmt: skip

    def _go(self, inp: BehaviourInputs, to: Behaviour, cause: str) -> Decision:
        frm = self.state
        self.state = to
        m = self._m
        if to is Behaviour.SEARCH:
            self._start_search(inp)
        elif to is Behaviour.REACQUIRE:
            m.reacquire_start_m = inp.travelled_m
        elif to is Behaviour.ACQUIRE:
            m.acquire_ok_since_s = None
            m.route = None
            m.search_start_t_s = None
        elif to in (Behaviour.TRACK, Behaviour.RISER_FOLLOW):
            m.tracked_once = True
            m.riser_seen = m.riser_seen or to is Behaviour.RISER_FOLLOW
        transition = (frm, to, cause)
        if to is Behaviour.ABORT:
            return Decision(to, transition)
        if to is Behaviour.SEARCH:
            d = self._search(inp)
            return Decision(to, transition, d.speed_mps, waypoint_ne_m=d.waypoint_ne_m)
        if to is Behaviour.ACQUIRE:
            return Decision(to, transition, self.config.acquire_speed_mps,
                            riser=self._riser_known())  # fmt: skip
        if to is Behaviour.REACQUIRE:
            if self._riser_known():
                return Decision(to, transition, self.config.acquire_speed_mps,
                                min_height_extra_m=self.config.riser_module_clearance_m,
                                riser=True)  # fmt: skip
            return Decision(to, transition, self.mission_speed_mps)
        d = self._follow(to)
        return Decision(to, transition, d.speed_mps, min_height_extra_m=d.min_height_extra_m,
                        riser=d.riser)  # fmt: skip
