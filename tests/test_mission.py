"""A short closed-loop mission in lockstep: every component on the wire, against SITL truth."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.config import load_service_config
from companion.geometry.rig import DEFAULT_RIG_PATH, load_rig
from companion.sim.lockstep import run_lockstep, summarize
from sitl.scenario import load_scenario


@pytest.fixture(scope="module")
def straight_run():
    scenario = load_scenario("straight")
    run = run_lockstep(
        scenario, load_rig(DEFAULT_RIG_PATH), load_service_config(None), duration_s=25.0, seed=3
    )
    return run, summarize(run)


def test_closed_loop_converges_onto_the_pipe(straight_run):
    run, summary = straight_run
    late = [t for t in run.ticks if t.t_s > 15.0]
    # Starts 0.5 m to the side (SITL truth); within 15 s it holds the centreline and standoff.
    assert run.ticks[0].cross_track_m == pytest.approx(0.5, abs=0.02)
    assert max(abs(t.cross_track_m) for t in late) < 0.05
    assert max(abs(t.standoff_error_m) for t in late) < 0.05
    assert summary["collisions"] == 0
    # It flies along the pipe at the mission speed.
    speed = (late[-1].along_track_m - late[0].along_track_m) / (late[-1].t_s - late[0].t_s)
    assert speed == pytest.approx(0.3, abs=0.05)


def test_every_wire_carried_data(straight_run):
    run, summary = straight_run
    # Tritech 3P3 lines at 10 Hz went through the real parser, none dropped.
    assert summary["echo_lines"] >= 240 and summary["echo_dropped"] == 0
    # MAVLink: the follower saw the heartbeat, armed, engaged GUIDED and tracked.
    events = " | ".join(e for _, e in run.events)
    for step in ("autopilot heartbeat seen", "armed", "GUIDED engaged", "pipe track available"):
        assert step in events
    assert any(t.mpc_success for t in run.ticks)


def test_behaviours_acquire_then_track_with_every_transition_logged(straight_run):
    run, summary = straight_run
    events = [e for _, e in run.events]
    assert events[2] == "engaging-guided -> acquire: GUIDED engaged; pipe track available"
    assert events[3] == "acquire -> track: on the pipe for 1.0 s"
    assert summary["mpc_failures"] == 0
    # The phase of every tick is the state of the last transition before it.
    phases = [t.phase for t in run.ticks if t.t_s > run.events[3][0] + 0.05]
    assert phases and set(phases) == {"track"}


def test_localization_against_truth(straight_run):
    _, summary = straight_run
    assert summary["pipe_visible_frames"] == summary["frames"] == 250
    assert summary["true_positive_rate"] >= 0.95
    assert summary["false_positive_rate"] <= 0.05


def test_deterministic_for_a_seed():
    scenario = load_scenario("straight")
    rig = load_rig(DEFAULT_RIG_PATH)
    config = load_service_config(None)
    a = summarize(run_lockstep(scenario, rig, config, duration_s=3.0, seed=11))
    b = summarize(run_lockstep(scenario, rig, config, duration_s=3.0, seed=11))
    c = summarize(run_lockstep(scenario, rig, config, duration_s=3.0, seed=12))
    drop = {"wall_time_s", "realtime_factor", "mpc_solve_ms"}
    strip = lambda s: {k: v for k, v in s.items() if k not in drop}  # noqa: E731
    assert strip(a) == strip(b)
    assert strip(a) != strip(c)


def test_camera_workers_do_not_change_a_run():
    """The cameras rendered in worker processes (sitl.simulator.CameraWorker) or all in this
    one: the same mission, frame for frame and tick for tick (only the timings differ)."""
    scenario = load_scenario("curved")
    rig = load_rig(DEFAULT_RIG_PATH)
    config = load_service_config(None)
    runs = [
        run_lockstep(scenario, rig, config, duration_s=4.0, seed=7, render_workers=w)
        for w in (0, 1, 2)
    ]
    untimed = [[dataclasses.replace(t, mpc_solve_ms=None) for t in r.ticks] for r in runs]
    for run, ticks in zip(runs[1:], untimed[1:], strict=True):
        assert run.frames == runs[0].frames
        assert ticks == untimed[0]
        assert run.events == runs[0].events
    assert sum(f.method != "none" for f in runs[0].frames) > 20


@pytest.mark.parametrize("method", ["auto", "mono-echo"])
def test_one_camera_and_the_echo_sounder_when_the_right_camera_is_missing(method):
    scenario = load_scenario("straight")
    rig = load_rig(DEFAULT_RIG_PATH)
    mono = dataclasses.replace(rig, cameras={"left": rig.cameras["left"]})
    config = load_service_config(None)
    config = dataclasses.replace(
        config, localization=dataclasses.replace(config.localization, method=method)
    )
    summary = summarize(run_lockstep(scenario, mono, config, duration_s=15.0, seed=5))
    # auto: one camera, the echo and the diameter are more than one method needs: fused.
    expected = "fused" if method == "auto" else method
    assert summary["methods"].get(expected, 0) >= 0.9 * summary["frames"]
    assert summary["true_positive_rate"] >= 0.9
    assert summary["collisions"] == 0


def test_without_a_position_estimate_guided_is_refused_and_the_reason_reported():
    scenario = load_scenario("straight")
    no_dvl = dataclasses.replace(scenario, vehicle=dataclasses.replace(scenario.vehicle, dvl=False))
    run = run_lockstep(
        no_dvl, load_rig(DEFAULT_RIG_PATH), load_service_config(None), duration_s=6.0, seed=2
    )
    events = [e for _, e in run.events]
    # The GUIDED path refuses before arming, with the reason (EKF flags 167: no position).
    assert any("GUIDED needs a position estimate" in e and "0x00a7" in e for e in events)
    assert not any(t.phase == "track" for t in run.ticks)
    # Nothing commanded motion: the vehicle stayed where it started (0.5 m off the pipe). It
    # rocks in the scenario's wave-like roll and pitch, which moves the reference point (the
    # left camera, off the centre of rotation) by about 1.5 cm; 0.1 m/s for one second would
    # move it 10 cm.
    assert all(t.setpoint == (0.0, 0.0, 0.0, 0.0) for t in run.ticks)
    assert max(math.hypot(t.north_m - 1.0, t.east_m - 0.5) for t in run.ticks) < 0.05


def _gcs_bytes(build):
    """Bytes a ground station (QGroundControl's ids: 255/190) would put on the network."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    gcs = mav.MAVLink(None, srcSystem=255, srcComponent=mav.MAV_COMP_ID_MISSIONPLANNER)
    return build(gcs, mav).pack(gcs)


@pytest.mark.parametrize(
    ("build", "cause"),
    [
        (
            lambda g, m: g.command_long_encode(
                1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0
            ),
            "autopilot disarmed",
        ),
        (
            lambda g, m: g.set_mode_encode(1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 19),
            "autopilot left GUIDED (MANUAL)",
        ),
    ],
)
def test_operator_takeover_puts_the_follower_in_standby(build, cause):
    """An operator disarms, or switches to MANUAL, while the follower tracks: it stands by,
    sends only neutral setpoints, never re-engages, and the vehicle coasts to a stop."""
    scenario = load_scenario("straight")
    run = run_lockstep(
        scenario,
        load_rig(DEFAULT_RIG_PATH),
        load_service_config(None),
        duration_s=16.0,
        seed=1,
        operator=[(8.0, _gcs_bytes(build))],
    )
    events = [e for _, e in run.events]
    assert events[-1] == f"track -> standby: {cause}"
    t_standby = run.events[-1][0]
    assert 8.0 < t_standby <= 8.5
    after = [t for t in run.ticks if t.t_s > t_standby]
    assert after and all(t.phase == "standby" for t in after)
    assert all(t.setpoint == (0.0, 0.0, 0.0, 0.0) for t in after)
    # It was making 0.3 m/s along the pipe; in the last 4 s it moves less than 5 cm.
    last = [t for t in after if t.t_s >= 12.0]
    assert last[-1].along_track_m - last[0].along_track_m < 0.05


def test_alt_hold_path_follows_the_pipe_without_a_dvl():
    """control_path = alt_hold: ALT_HOLD with MANUAL_CONTROL, attitude and depth targets; no
    position estimate, so the along-track speed is open loop and cross-track closes on the pipe."""
    scenario = load_scenario("straight")
    no_dvl = dataclasses.replace(scenario, vehicle=dataclasses.replace(scenario.vehicle, dvl=False))
    config = load_service_config(None)
    config = dataclasses.replace(
        config, autopilot=dataclasses.replace(config.autopilot, control_path="alt_hold")
    )
    summary = summarize(
        run_lockstep(no_dvl, load_rig(DEFAULT_RIG_PATH), config, duration_s=40.0, seed=3)
    )
    assert "ALT_HOLD engaged; pipe track available" in " ".join(summary["events"])
    assert summary["collisions"] == 0
    assert summary["tracked_length_m"] >= 3.0  # open-loop surge: slower than 0.3 m/s
    assert summary["cross_track_rms_m"] < 0.25


def _scenario_file(tmp_path, text: str):
    path = tmp_path / "scenario.toml"
    path.write_text(text, encoding="utf-8")
    return load_scenario(str(path))


def test_burial_gap_is_reacquired_by_coasting_without_search(tmp_path):
    """A straight pipe buried over 8-15 m (a 7 m gap, like the `burial` scenario's): the
    track is lost over the gap, the follower coasts along the last estimate and finds the
    pipe again where it comes out, without searching."""
    scenario = _scenario_file(
        tmp_path,
        """
        seed = 5
        [seafloor]
        depth_m = 15.0
        [[pipes]]
        diameter_m = 0.3
        path_ne_m = [[0, 0], [60, 0]]
        buried = [[8.0, 15.0]]
        [vehicle]
        start_ne_m = [1.0, 0.2]
        start_depth_m = 13.2
        dvl = true
        [mission]
        standoff_m = 1.5
        speed_mps = 0.4
        """,
    )
    config = load_service_config(None)
    config = dataclasses.replace(
        config, guidance=dataclasses.replace(config.guidance, speed_mps=0.4)
    )
    run = run_lockstep(scenario, load_rig(DEFAULT_RIG_PATH).with_pipe_diameter(0.3), config,
                       duration_s=50.0, seed=5)  # fmt: skip
    events = [e for _, e in run.events]
    assert any(e == "track -> reacquire: track lost" for e in events), events
    assert any(e == "reacquire -> acquire: pipe detected again" for e in events), events
    assert not any("search" in e for e in events), events
    # Reacquired on the far side of the gap and tracking it again.
    t_back = next(t for t, e in run.events if e.endswith("pipe detected again"))
    back = [k for k in run.ticks if k.t_s > t_back + 3.0]
    assert back and back[-1].phase == "track" and back[-1].along_track_m > 20.0
    # Coasting 7 m on dead reckoning drifts a little; once back it converges onto the pipe.
    # (Where the pipe comes out of the sediment one camera sees its end, and a false
    # localization there can pull the vehicle ~0.26 m aside for a second: a known weakness.)
    assert max(abs(k.cross_track_m) for k in back) < 0.3
    assert max(abs(k.cross_track_m) for k in run.ticks if k.t_s > run.ticks[-1].t_s - 5.0) < 0.05
    assert summarize(run)["collisions"] == 0


def test_search_finds_a_pipe_off_the_route_and_tracks_it(tmp_path):
    """The pipe runs 8 m to the east of the vehicle's heading line (as in the `search`
    scenario): SEARCH zigzags across the route, detects it, and ACQUIRE brings the vehicle
    onto it."""
    scenario = _scenario_file(
        tmp_path,
        """
        seed = 6
        [seafloor]
        depth_m = 12.0
        [[pipes]]
        diameter_m = 0.3
        path_ne_m = [[0, 8], [80, 8]]
        [vehicle]
        start_ne_m = [2.0, 0.0]
        start_depth_m = 10.2
        dvl = true
        [mission]
        standoff_m = 1.5
        speed_mps = 0.4
        """,
    )
    run = run_lockstep(scenario, load_rig(DEFAULT_RIG_PATH).with_pipe_diameter(0.3),
                       load_service_config(None), duration_s=40.0, seed=6)  # fmt: skip
    events = [e for _, e in run.events]
    assert events[2] == "engaging-guided -> search: GUIDED engaged; no pipe seen yet"
    assert "search -> acquire: pipe detected" in events
    assert "acquire -> track: on the pipe for 1.0 s" in events
    t_track = next(t for t, e in run.events if e.startswith("acquire -> track"))
    late = [k for k in run.ticks if k.t_s > t_track + 5.0]
    assert late and max(abs(k.cross_track_m) for k in late) < 0.1
    assert max(abs(k.standoff_error_m) for k in late) < 0.1
    # While searching it held the tracking altitude over the seafloor (standoff + diameter).
    searching = [k for k in run.ticks if k.phase == "search" and k.t_s > 2.0]
    assert searching
    altitude = [k.seafloor_depth_m - k.down_m for k in searching]
    assert max(abs(a - 1.8) for a in altitude) < 0.15


@pytest.mark.parametrize("action", ["stop", "surface"])
def test_abort_on_a_search_timeout(tmp_path, action):
    """No pipe in reach: SEARCH times out, which is a fault: ABORT, then stop (zero
    setpoints, the vehicle comes to rest) or surface (the autopilot switched to SURFACE)."""
    scenario = _scenario_file(
        tmp_path,
        """
        seed = 7
        [seafloor]
        depth_m = 12.0
        [[pipes]]
        diameter_m = 0.3
        path_ne_m = [[0, 60], [80, 60]]
        [vehicle]
        start_ne_m = [2.0, 0.0]
        start_depth_m = 10.2
        dvl = true
        """,
    )
    config = load_service_config(None)
    config = dataclasses.replace(
        config,
        behaviour=dataclasses.replace(config.behaviour, search_timeout_s=5.0, abort_action=action),
    )
    run = run_lockstep(scenario, load_rig(DEFAULT_RIG_PATH).with_pipe_diameter(0.3), config,
                       duration_s=16.0, seed=7)  # fmt: skip
    events = [e for _, e in run.events]
    assert events[-1] == "search -> abort: fault: no pipe found in 5 s of search"
    t_abort = run.events[-1][0]
    after = [k for k in run.ticks if k.t_s > t_abort]
    assert after and all(k.phase == "abort" for k in after)
    assert all(k.setpoint == (0.0, 0.0, 0.0, 0.0) for k in after)
    if action == "stop":
        last = [k for k in after if k.t_s > t_abort + 5.0]
        assert (
            math.hypot(last[-1].north_m - last[0].north_m, last[-1].east_m - last[0].east_m) < 0.1
        )
    else:
        assert after[-1].down_m < after[0].down_m - 0.5  # rising toward the surface


def test_identified_model_reproduces_the_step_responses():
    """Model identification (companion.guidance_id): the SITL's step responses through the
    autopilot emulator, fitted; the fitted first-order-plus-quadratic-damping model must
    reproduce every recorded response, and the defaults guidance ships must be the ones this
    procedure gives (they were produced by it)."""
    from companion.guidance_id import identify_from_sitl, simulate_axis
    from guidance.model import DEFAULT_HEAVE, DEFAULT_SURGE, DEFAULT_SWAY, DEFAULT_YAW

    result = identify_from_sitl()
    axes = dict(zip(("surge", "sway", "heave", "yaw"), result.model.axes, strict=True))
    assert len(result.records) == 12
    for rec in result.records:
        window = rec.t_s <= 2.0
        predicted = simulate_axis(axes[rec.axis], rec.amplitude, rec.t_s[window])
        error = (predicted - rec.y[window]) / rec.amplitude
        # Truth: the recorded response (not the fit's own residual), over the MPC's 2 s
        # horizon: within 15 % of the step at worst (the first 0.1 s: the link's latency,
        # which the model has none of), 6 % RMS (measured 1.8-4.6 %); the yaw loop overshoots
        # ~15 % on small steps, which a first-order model cannot show: 9 % RMS there.
        assert float(np.max(np.abs(error))) < 0.15, rec
        assert float(np.sqrt(np.mean(error**2))) < (0.09 if rec.axis == "yaw" else 0.06), rec
    for name, shipped in zip(axes, (DEFAULT_SURGE, DEFAULT_SWAY, DEFAULT_HEAVE, DEFAULT_YAW),
                             strict=True):  # fmt: skip
        fitted = axes[name]
        assert fitted.tau_s == pytest.approx(shipped.tau_s, rel=0.05), name
        assert fitted.gain == pytest.approx(shipped.gain, rel=0.05), name
        assert fitted.quadratic == pytest.approx(shipped.quadratic, rel=0.1), name


def _riser_run(start_ne_m, start_depth_m, duration_s):
    """The `riser` scenario from another start, followed as a riser from the start."""
    scenario = load_scenario("riser")
    scenario = dataclasses.replace(
        scenario,
        vehicle=dataclasses.replace(
            scenario.vehicle, start_ne_m=start_ne_m, start_depth_m=start_depth_m
        ),
    )
    config = load_service_config(None)
    config = dataclasses.replace(
        config,
        guidance=dataclasses.replace(config.guidance, speed_mps=scenario.mission.speed_mps),
        behaviour=dataclasses.replace(config.behaviour, target="riser"),
    )
    rig = load_rig(DEFAULT_RIG_PATH).with_pipe_diameter(scenario.riser.diameter_m)
    run = run_lockstep(scenario, rig, config, duration_s=duration_s, seed=scenario.seed)
    return run, summarize(run)


def test_forward_echo_of_a_riser_rising_ahead_does_not_hold_the_climb_back():
    """On the riser's steepest stretch (about 37 deg) the forward sounder's beam meets the
    riser ~2 m ahead, closer than min_forward_clearance_m + the horizon's advance. It is the
    followed riser, not an obstacle: the climb keeps the mission speed along its axis (with
    the return taken as an obstacle it drops to about half)."""
    # 1.5 m above the riser's top at north 120.7 m (its axis at 35.3 m depth there).
    run, summary = _riser_run((120.7, 0.0), 33.65, 25.0)
    assert summary["forward_echo_lines"] >= 240  # 10 Hz through the real Tritech parser
    late = [t for t in run.ticks if t.t_s >= 10.0]
    # Up the riser is toward decreasing arc length (SITL truth).
    speed = (late[0].along_track_m - late[-1].along_track_m) / (late[-1].t_s - late[0].t_s)
    assert speed == pytest.approx(0.3, abs=0.04)
    assert summary["tracked_length_m"] >= 6.0
    assert summary["collisions"] == 0
    assert max(abs(t.standoff_error_m) for t in late) < 0.05


def test_riser_standoff_is_held_over_the_buoyancy_modules_by_the_echo_sounders():
    """From the hog bend over the buoyancy modules (arc 78-107 m): the modules fill the
    cameras' view and the track is lost for most of the way; the standoff comes from the down
    echo sounder (module tops gated out) and the lateral hold keeps the vehicle over the
    swaying riser. Against SITL truth: no contact, standoff held within 10 cm RMS while the
    cameras are blind."""
    # Over the riser just before the modules, 1.5 m above its top (axis at ~22.5 m).
    run, summary = _riser_run((97.0, 0.0), 20.8, 50.0)
    blind = [t for t in run.ticks if t.phase == "reacquire"]
    assert len(blind) >= 100  # the cameras did lose the riser over the modules
    assert summary["collisions"] == 0 and summary["min_clearance_m"] > 0.4
    rms = math.sqrt(sum(t.standoff_error_m**2 for t in blind) / len(blind))
    assert rms < 0.10
    assert summary["standoff_rms_m"] < 0.10
    # It went on along the riser (down from the hog) rather than stopping over the modules.
    assert summary["tracked_length_m"] >= 5.0


def test_only_a_realtime_service_bounds_the_mpc_by_wall_time():
    # On the vehicle a late setpoint is worse than a less converged one: a solve stops at
    # [guidance] max_solve_ms. In simulated time that bound would make a run depend on how
    # loaded the computer is (a solve cut short steers differently), so there only max_iter
    # stops it.
    from companion.follower import build_mpc

    g = load_service_config(None).guidance
    assert build_mpc(g).config.max_wall_time_s == pytest.approx(g.max_solve_ms / 1e3)
    assert build_mpc(g, realtime=False).config.max_wall_time_s is None
    assert build_mpc(g, realtime=False).config.max_iter == g.max_iter
