"""Cameras rendered in worker processes (sitl.simulator.CameraWorker) give the serial frames.

The truth here is the serial renderer itself, run in this process from the same seed: a
worker must change where a frame is computed, never what it is (every pixel, the mask, the
truth polylines, the simulator's ground truth). Also: workers stop and are reaped on close,
on an exception and when dropped; a failure in a worker is raised here.
"""

from __future__ import annotations

import dataclasses
import gc
import os
import signal

import cv2
import numpy as np
import pytest

from companion.autopilot.transport import BytePipe
from companion.geometry.rig import DEFAULT_RIG_PATH, load_rig
from companion.sim.lockstep import camera_specs
from sitl.camera import RenderedFrame, SimCamera
from sitl.scenario import load_scenario
from sitl.simulator import (
    CameraWorker,
    EchoMount,
    Simulator,
    StepOutput,
    Truth,
    default_render_workers,
)

RIG = load_rig(DEFAULT_RIG_PATH)
ECHO = EchoMount(RIG.echosounder.position_m, RIG.echosounder.rpy_deg) if RIG.echosounder else None


def make_sim(
    scenario: str, workers: int, seed: int = 5, latency_s: float | None = None
) -> Simulator:
    """The built-in ``scenario`` (with ``latency_s`` as its camera latency, if given)."""
    s = load_scenario(scenario)
    if latency_s is not None:
        s = dataclasses.replace(
            s, sensors=dataclasses.replace(s.sensors, camera_latency_s=latency_s)
        )
    return Simulator(s, camera_specs(RIG, 10.0), ECHO, BytePipe.pair()[0], seed=seed,
                     render_workers=workers)


def delivered_pairs(latency_s: float, duration_s: float) -> int:
    """Frame pairs captured at k / 10 s whose latency has passed by ``duration_s``."""
    return sum(1 for k in range(1, 1000) if k / 10 + latency_s <= duration_s + 1e-9)


def reaped(pid: int) -> bool:
    """True once ``pid`` is no child of ours any more (exited and waited for)."""
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return True
    return False


def fly(sim: Simulator, steps: int) -> list[tuple[StepOutput, Truth | None]]:
    out = []
    for _ in range(steps):
        step = sim.step()
        out.append((step, sim.truth() if step.frames else None))
    return out


def assert_same_frame(a: RenderedFrame, b: RenderedFrame) -> None:
    assert a.t_s == b.t_s
    assert np.array_equal(a.image, b.image)
    assert a.truth.visible_px == b.truth.visible_px
    assert np.array_equal(a.truth.mask, b.truth.mask)
    for la, lb in zip(a.truth.edges_px, b.truth.edges_px, strict=True):
        for ea, eb in zip(la, lb, strict=True):
            assert (ea is None) == (eb is None)
            if ea is not None:
                assert eb is not None and np.array_equal(ea, eb)
    assert len(a.truth.pipes) == len(b.truth.pipes)
    for pa, pb in zip(a.truth.pipes, b.truth.pipes, strict=True):
        assert pa.cylinders == pb.cylinders
        assert (pa.centre_px is None) == (pb.centre_px is None)
        if pa.centre_px is not None:
            assert pb.centre_px is not None and np.array_equal(pa.centre_px, pb.centre_px)


def assert_same_run(
    serial: list[tuple[StepOutput, Truth | None]], other: list[tuple[StepOutput, Truth | None]]
) -> int:
    frames = 0
    for (sa, ta), (sb, tb) in zip(serial, other, strict=True):
        assert sa.t_s == sb.t_s
        assert (sa.echo_bytes, sa.forward_echo_bytes, sa.imu_bytes) == (
            sb.echo_bytes, sb.forward_echo_bytes, sb.imu_bytes)
        assert list(sa.frames) == list(sb.frames)  # the same cameras, in camera order
        for name in sa.frames:
            assert_same_frame(sa.frames[name], sb.frames[name])
            frames += 1
        if ta is not None and tb is not None:
            assert np.array_equal(ta.position_ned_m, tb.position_ned_m)
            assert np.array_equal(ta.pipe_point_level_m, tb.pipe_point_level_m)
            assert (ta.cross_track_m, ta.clearance_m) == (tb.cross_track_m, tb.clearance_m)
    return frames


@pytest.mark.parametrize("workers", [1, 2])
def test_curved_frames_and_truth_are_bit_identical_to_the_serial_path(workers: int) -> None:
    steps = 150  # 3 s: 30 frames captured per camera
    with make_sim("curved", 0) as sim:
        latency_s = sim.camera_latency_s
        serial = fly(sim, steps)
    with make_sim("curved", workers) as sim:
        assert sim.render_workers == workers
        parallel = fly(sim, steps)
    # Captured at k / 10 s; the ones whose latency has not passed by 3 s are still in flight.
    delivered = delivered_pairs(latency_s, 3.0)
    assert delivered < 30  # the default latency holds frames back
    assert assert_same_run(serial, parallel) == 2 * delivered
    assert any(out.frames["left"].truth.visible_px > 0 for out, _ in serial if out.frames)


def test_a_swaying_riser_sends_its_moving_cylinders_every_frame() -> None:
    steps = 50  # 1 s
    with make_sim("riser", 0, seed=2) as sim:
        serial = fly(sim, steps)
    with make_sim("riser", 1, seed=2) as sim:
        parallel = fly(sim, steps)
    assert assert_same_run(serial, parallel) == 2 * delivered_pairs(sim.camera_latency_s, 1.0)


def test_workers_are_reaped_on_close_and_on_an_exception() -> None:
    with make_sim("straight", 2) as sim:
        assert not sim._workers  # started with the first frame, not before
        while not sim.step().frames:
            pass
        pids = [w.pid for w in sim._workers.values()]
        assert len(pids) == 2 and not any(reaped(p) for p in pids)
        # A stop signal to the process group is the parent's to handle: the workers go on.
        for pid in pids:
            os.kill(pid, signal.SIGTERM)
            os.kill(pid, signal.SIGINT)
        while not sim.step().frames:
            pass
    assert all(reaped(p) for p in pids)
    with pytest.raises(RuntimeError, match="closed"):
        sim.step()

    with pytest.raises(KeyError), make_sim("straight", 1) as sim:
        while not sim.step().frames:
            pass
        pids = [w.pid for w in sim._workers.values()]
        raise KeyError("the caller fails")
    assert len(pids) == 1 and all(reaped(p) for p in pids)


def test_opencv_runs_on_one_thread_here_while_workers_render() -> None:
    before = cv2.getNumThreads()
    cv2.setNumThreads(2)
    try:
        with make_sim("straight", 1) as sim:
            while not sim.step().frames:
                pass
            assert cv2.getNumThreads() == 1
        assert cv2.getNumThreads() == 2
        with make_sim("straight", 0) as sim:  # serial: left alone
            while not sim.step().frames:
                pass
            assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(before)


def test_a_dropped_worker_is_reaped() -> None:
    sim = make_sim("straight", 1)
    while not sim.step().frames:
        pass
    (pid,) = (w.pid for w in sim._workers.values())
    del sim
    gc.collect()
    assert reaped(pid)


def test_a_failure_in_a_worker_is_raised_here() -> None:
    # Without a latency no frame is left rendering after a step: the worker is free to test.
    with make_sim("straight", 1, latency_s=0.0) as sim:
        while not sim.step().frames:
            pass
        worker = sim._workers["right"]
        # Cylinder arrays of the wrong shape fail inside the child's renderer: the error comes
        # back with the child's traceback, and the worker goes on.
        bad = (np.zeros((2, 2)), np.zeros((2, 2)), np.zeros(3), np.zeros((3, 2)))
        state = sim.vehicle.state
        worker.submit(0.5, state.R_world_body, state.position_ned_m, bad,
                      (sim.seafloor_plane, sim.water_optics, sim.lamps))
        with pytest.raises(RuntimeError, match="failed: .*Error") as err:
            worker.collect()
        assert "Traceback" in str(err.value)
        while not sim.step().frames:
            pass
        # A worker that dies: the step that needed it raises, and the simulator is closed.
        os.kill(worker.pid, signal.SIGKILL)
        with pytest.raises(RuntimeError, match="exited"):
            while not sim.step().frames:
                pass
        with pytest.raises(RuntimeError, match="closed"):
            sim.step()
    assert reaped(worker.pid)


def test_a_camera_worker_renders_what_its_camera_would() -> None:
    sim = make_sim("curved", 0)
    specs = camera_specs(RIG, 10.0)
    state = sim.vehicle.state
    cyl = tuple(sim.world.cylinders(0.0))
    scene = (sim.seafloor_plane, sim.water_optics, sim.lamps)
    here = SimCamera(specs[0], np.random.default_rng(3))
    there = CameraWorker(SimCamera(specs[0], np.random.default_rng(3)))
    earlier: list[tuple[RenderedFrame, np.ndarray]] = []
    try:
        for k in range(3):
            t = 0.1 * (k + 1)
            expected = here.render(t, state.R_world_body, state.position_ned_m, cyl, *scene)
            there.submit(t, state.R_world_body, state.position_ned_m,
                         here.cylinder_arrays(cyl), scene)
            got = there.collect()
            assert_same_frame(expected, got)
            earlier.append((got, got.image.copy()))
        # Each image is this process's own array: later frames left the earlier ones alone.
        assert all(np.array_equal(frame.image, kept) for frame, kept in earlier)
        with pytest.raises(RuntimeError, match="no frame pending"):
            there.collect()
    finally:
        there.close()
    assert reaped(there.pid) and not there.alive
    there.close()  # idempotent


@pytest.mark.parametrize(("latency_s", "workers"), [(0.0, 0), (0.1, 0), (0.1, 2), (0.25, 2)])
def test_frames_arrive_their_latency_after_capture_with_the_truth_at_capture(
    latency_s: float, workers: int
) -> None:
    """The simulator's own truth, recorded every step, is the reference: a frame delivered at
    t carries the capture time t - latency and the vehicle's state then (0.25 s: more than a
    frame period, so two captures are in flight at once)."""
    truth_at: dict[float, Truth] = {}
    deliveries = []
    with make_sim("curved", workers, latency_s=latency_s) as sim:
        assert sim.camera_latency_s == latency_s
        for _ in range(60):  # 1.2 s
            out = sim.step()
            truth_at[round(out.t_s, 6)] = sim.truth()
            if out.frames:
                deliveries.append(out)
    captures = [round(0.1 * k, 6) for k in range(1, 13) if 0.1 * k + latency_s <= 1.2 + 1e-9]
    assert [round(next(iter(d.frames.values())).t_s, 6) for d in deliveries] == captures
    for d in deliveries:
        assert list(d.frames) == ["left", "right"]
        t_capture = round(d.frames["left"].t_s, 6)
        assert d.frames["right"].t_s == d.frames["left"].t_s
        assert d.t_s == pytest.approx(t_capture + latency_s, abs=0.011)
        assert d.frame_truth is not None and round(d.frame_truth.t_s, 6) == t_capture
        reference = truth_at[t_capture]
        assert np.array_equal(d.frame_truth.position_ned_m, reference.position_ned_m)
        assert d.frame_truth.cross_track_m == reference.cross_track_m


def test_worker_counts() -> None:
    assert default_render_workers(0) == 0
    assert default_render_workers(1) == 0  # one camera: nothing to overlap
    cpus = len(os.sched_getaffinity(0))
    assert default_render_workers(2) == (1 if cpus >= 2 else 0)
    # With a latency the cameras render the next frames while the companion runs: all remote.
    assert default_render_workers(2, pipelined=True) == (2 if cpus >= 2 else 0)
    assert default_render_workers(1, pipelined=True) == (1 if cpus >= 2 else 0)
    assert default_render_workers(8) <= max(0, cpus - 1)
    assert make_sim("straight", 0).render_workers == 0
    assert make_sim("straight", 5).render_workers == 2  # one per camera at most
    with pytest.raises(ValueError, match="render_workers"):
        make_sim("straight", -1)
