"""The lockstep simulator: world, vehicle, sensors and autopilot on one simulated clock.

:class:`Simulator` advances physics in fixed steps. Each :meth:`Simulator.step` returns what the
hardware would have produced during the step: echo sounder bytes, camera frames with their
capture timestamps, and (through the autopilot's byte transport) MAVLink. It also keeps the
ground truth that evaluation needs. Nothing here knows about the companion.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import gc
import logging
import math
import mmap
import os
import signal
import socket
import time
import traceback
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from types import TracebackType

import cv2
import numpy as np
from numpy.typing import NDArray

from sitl.acoustics import beam_range_batch_m
from sitl.autopilot import ArduSubEmulator, ByteTransport, NavState
from sitl.camera import (
    Cylinder,
    CylinderArrays,
    FrameParts,
    RenderedFrame,
    SimCamera,
    SimCameraSpec,
)
from sitl.clock import SimClock
from sitl.echosounder import EchoSounderSpec, SimEchoSounder
from sitl.frames import R_body_forward
from sitl.imu import ImuTruth, SimVN100, VN100Spec, specific_force_body
from sitl.optics import Lamps, SeafloorPlane, SeafloorTexture, WaterOptics
from sitl.scenario import Scenario
from sitl.vehicle import Vehicle, VehicleParams, VehicleState
from sitl.world import Debris, Riser, RiserSpec, Seafloor, World, pipe_on_seafloor

Vec = NDArray[np.float64]

log = logging.getLogger(__name__)

#: How long the simulator waits for a camera worker's frame before it gives up, s (a frame
#: takes milliseconds; this only bounds a hang).
WORKER_TIMEOUT_S = 60.0


@dataclass(frozen=True, slots=True)
class EchoMount:
    """The echo sounder's position (body, m) and orientation (rpy_deg of its beam frame)."""

    position_m: tuple[float, float, float]
    rpy_deg: tuple[float, float, float]


#: The forward-looking echo sounder: at the front of the vehicle, beam straight ahead.
FORWARD_ECHO_MOUNT = EchoMount((0.05, 0.1, 0.05), (0.0, 0.0, 0.0))


@dataclass(frozen=True, slots=True)
class Truth:
    """Ground truth at one instant.

    :param pipe_point_level_m, pipe_direction_level: the nearest pipe segment's axis as a line
        in the vehicle's level frame (direction with x >= 0).
    :param cross_track_m: signed horizontal distance of the reference point from the pipe axis,
        positive when the vehicle is to starboard of the pipe's direction.
    :param height_above_top_m: height of the reference point above the pipe's top.
    :param clearance_m: the smallest distance from the hull to the pipe or the seafloor.
    """

    t_s: float
    position_ned_m: Vec
    rpy_rad: tuple[float, float, float]
    pipe_point_level_m: Vec
    pipe_direction_level: Vec
    cross_track_m: float
    height_above_top_m: float
    along_track_m: float
    clearance_m: float


@dataclass(slots=True)
class StepOutput:
    """What the simulated hardware emitted during one physics step.

    :param echo_bytes: serial bytes of the down-looking echo sounder.
    :param forward_echo_bytes: serial bytes of the forward-looking echo sounder (issue 3).
    :param imu_bytes: serial bytes of the IMU (VN-100 ``$VNYMR``, issue 3).
    :param frames: camera frames delivered at the end of the step, by camera name: captured
        ``scenario.sensors.camera_latency_s`` earlier (each frame's ``t_s`` is its capture time).
    :param frame_truth: the ground truth at those frames' capture time (None without frames).
    """

    t_s: float
    echo_bytes: bytes = b""
    forward_echo_bytes: bytes = b""
    imu_bytes: bytes = b""
    frames: dict[str, RenderedFrame] = field(default_factory=dict)
    frame_truth: Truth | None = None


@dataclass(slots=True)
class _Capture:
    """Frames captured at one step, on their way to the companion.

    :param frames: by camera name; None while the camera's worker still renders it.
    """

    deliver_t_s: float
    truth: Truth
    frames: dict[str, RenderedFrame | None]


def default_render_workers(n_cameras: int, *, pipelined: bool = False) -> int:
    """Camera worker processes to use by default (see :class:`Simulator`).

    On one CPU, or where processes cannot fork: 0 (render in this process). Otherwise, when
    frames are delivered with a latency (``pipelined``), one per camera: they render the next
    frames while this process runs the companion on the last ones. Without a latency, one per
    camera after the first, and no more than the CPUs less this process's own: this process
    renders the first camera meanwhile.
    """
    if not hasattr(os, "fork"):
        return 0
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    if cpus < 2:
        return 0
    return n_cameras if pipelined else max(0, min(n_cameras, cpus) - 1)


_Scene = tuple[float | SeafloorPlane, WaterOptics | None, Lamps | None]


class CameraWorker:
    """A child process that owns one camera and renders its frames on another CPU.

    The child is a fork of this process taken when the worker is created, so its camera is
    the given camera exactly as it is then (calibration, caches, the generator of its sensor
    noise). From then on only the child renders with it, frame after frame from the same
    inputs as in this process, so every frame is bit-identical to the one this process would
    have rendered. The parent's copy of the camera is kept for its calibration only (the truth
    polylines are computed from it when read); rendering with it after the fork would draw
    its noise out of step.

    Per frame the inputs travel through a socket pair (time, pose and, when they are not the
    same objects as the previous frame's, the cylinder arrays and the scene's seafloor, water
    and lamps: small), the image and the truth mask come back through anonymous shared
    memory (``mmap`` of ``MAP_SHARED | MAP_ANONYMOUS``, inherited by the fork: no name to
    unlink, no resource tracker), and the rest of the truth as a small :class:`FrameParts`.

    Fork hygiene, in the child: OpenCV's thread pool is shut down around the fork (its worker
    threads do not survive one and a child that reconfigures the pool they left can hang; the
    child then runs OpenCV on one thread, as it should beside the parent), every inherited
    file descriptor but the socket and stdio is closed (a parent's listening port or pty must
    not stay open in a child), SIGINT and SIGTERM are ignored (a terminal's Ctrl-C or a
    service manager's stop reaches the whole process group: the parent decides when the child
    stops, and a parent that dies closes the socket, which ends the child),
    the objects inherited from the parent are frozen out of the garbage collector, and the
    child ends with ``os._exit`` (no parent atexit handlers or buffered output run twice).

    The child stops when :meth:`close` asks it to, or on end of file when the parent's end of
    the socket closes (the parent exits, or drops the worker without closing it: then a
    ``weakref.finalize`` closes and reaps it). :meth:`close` waits for it (no zombie).

    :raises OSError: if the process or its memory cannot be created.
    """

    def __init__(self, camera: SimCamera) -> None:
        spec = camera.spec
        self.name = spec.name
        self._camera = camera
        H, W = int(spec.height), int(spec.width)
        self._mem = mmap.mmap(-1, H * W * 4)
        self._image = np.frombuffer(self._mem, np.uint8, H * W * 3).reshape(H, W, 3)
        self._mask = np.frombuffer(self._mem, np.uint8, H * W, offset=H * W * 3)
        ours, theirs = socket.socketpair()
        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            pid = os.fork()
        except BaseException:
            cv2.setNumThreads(threads)
            ours.close()
            theirs.close()
            raise
        if pid == 0:  # the child: never returns
            code = 1
            try:
                keep = theirs.fileno()
                os.closerange(3, keep)
                os.closerange(keep + 1, _max_fd())
                try:
                    signal.signal(signal.SIGINT, signal.SIG_IGN)
                    signal.signal(signal.SIGTERM, signal.SIG_IGN)
                except ValueError:  # pragma: no cover - a fork is its own main thread
                    pass
                # The parent's objects (some own the descriptors just closed) are never
                # collected here.
                gc.freeze()
                # Batch scheduling: waking this child for a frame must not preempt the
                # parent, which has its own camera to render and the service to run meanwhile
                # (with wake-up preemption, a child woken on the parent's core took the core
                # for its whole render, and the parent's submit() "took" as long).
                with contextlib.suppress(AttributeError, OSError):
                    os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
                _serve(camera, Connection(theirs.detach()), self._image, self._mask)
                code = 0
            finally:
                os._exit(code)
        cv2.setNumThreads(threads)
        theirs.close()
        self.pid = pid
        self._conn: Connection | None = Connection(ours.detach())
        self._finalizer = weakref.finalize(self, _stop_worker, self._conn, pid)
        self._sent_arrays: CylinderArrays | None = None
        self._sent_scene: _Scene | None = None
        self._pending: CylinderArrays | None = None

    def submit(
        self,
        t_s: float,
        R_world_body: NDArray[np.float64],
        p_world_body_m: NDArray[np.float64],
        cylinders: CylinderArrays,
        scene: _Scene,
    ) -> None:
        """Start rendering a frame (the arguments of :meth:`SimCamera.render_arrays`, the
        scene as (seafloor, water, lamps)); :meth:`collect` returns it.

        :raises RuntimeError: if the worker is closed or a frame is already pending.
        """
        if self._conn is None:
            raise RuntimeError(f"camera worker {self.name!r} is closed")
        if self._pending is not None:
            raise RuntimeError(f"camera worker {self.name!r} already has a frame pending")
        sent = self._sent_scene
        same_scene = sent is not None and all(a is b for a, b in zip(sent, scene, strict=True))
        self._conn.send((
            float(t_s),
            np.asarray(R_world_body, dtype=np.float64),
            np.asarray(p_world_body_m, dtype=np.float64),
            None if cylinders is self._sent_arrays else cylinders,
            None if same_scene else scene,
        ))
        self._sent_arrays, self._sent_scene, self._pending = cylinders, scene, cylinders

    def collect(self) -> RenderedFrame:
        """The frame :meth:`submit` started (its image a fresh array, as a serial render's).

        :raises RuntimeError: if no frame is pending, the worker failed to render it (the
            child's traceback is in the message), exited, or took longer than
            :data:`WORKER_TIMEOUT_S`.
        """
        cylinders, self._pending = self._pending, None
        if self._conn is None or cylinders is None:
            raise RuntimeError(f"camera worker {self.name!r} has no frame pending")
        try:
            if not self._conn.poll(WORKER_TIMEOUT_S):
                raise RuntimeError(
                    f"camera worker {self.name!r} sent no frame in {WORKER_TIMEOUT_S:g} s"
                )
            reply = self._conn.recv()
        except (EOFError, OSError) as err:
            raise RuntimeError(f"camera worker {self.name!r} exited") from err
        if not isinstance(reply, FrameParts):
            raise RuntimeError(f"camera worker {self.name!r} failed: {reply[0]}\n{reply[1]}")
        return self._camera.import_parts(reply, self._image.copy(), self._mask, cylinders)

    def close(self) -> None:
        """Stop the child and wait for it (idempotent)."""
        self._conn = None
        self._pending = None
        self._finalizer()

    @property
    def alive(self) -> bool:
        """Whether the child is still to be stopped (False after :meth:`close`)."""
        return self._finalizer.alive


def _max_fd() -> int:
    try:
        return int(os.sysconf("SC_OPEN_MAX"))
    except (ValueError, OSError):  # pragma: no cover - every Linux has it
        return 65536


def _serve(
    camera: SimCamera, conn: Connection, image_out: NDArray[np.uint8], mask_out: NDArray[np.uint8]
) -> None:
    """The child's loop: render each frame the parent asks for until told to stop (None) or
    the parent's end closes. A failure is sent back (message and traceback) instead of a
    frame."""
    arrays: CylinderArrays | None = None
    scene: _Scene | None = None
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        t_s, R_wb, p_wb, new_arrays, new_scene = msg
        arrays = new_arrays if new_arrays is not None else arrays
        scene = new_scene if new_scene is not None else scene
        reply: FrameParts | tuple[str, str]
        try:
            assert arrays is not None and scene is not None
            floor, water, lamps = scene
            frame = camera.render_arrays(t_s, R_wb, p_wb, arrays, floor, water, lamps,
                                         out=image_out)
            reply = camera.export_parts(frame, image_out, mask_out)
        except Exception as err:  # sent to the parent, which raises it there
            reply = (f"{type(err).__name__}: {err}", traceback.format_exc())
        try:
            conn.send(reply)
        except OSError:
            return


def _stop_worker(conn: Connection, pid: int) -> None:
    """Ask a worker to stop, close its socket and reap it: kill it if it has not exited
    within a second (it stops between frames, a few ms)."""
    try:
        conn.send(None)
    except OSError:
        pass
    conn.close()
    deadline = time.monotonic() + 1.0
    while True:
        try:
            done, _ = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:  # already reaped
            return
        if done:
            return
        if time.monotonic() > deadline:
            log.warning("camera worker %d did not stop; killing it", pid)
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return
        time.sleep(0.001)


def build_world(scenario: Scenario, rng: np.random.Generator | None = None) -> World:
    """The world a scenario describes (pipes, debris, riser on its seafloor)."""
    rng = rng if rng is not None else np.random.default_rng(scenario.seed)
    floor = Seafloor(scenario.seafloor.depth_m, scenario.seafloor.slope_deg)
    pipes = [
        pipe_on_seafloor(
            p.path_ne_m,
            p.diameter_m,
            floor,
            bend_radius_m=p.bend_radius_m,
            buried=p.buried,
            free_spans=p.free_spans,
            growth=p.growth,
            rng=rng,
        )
        for p in scenario.pipes
    ]
    debris = [
        Debris(d.position_ne_m, d.length_m, d.diameter_m, d.heading_deg) for d in scenario.debris
    ]
    riser = None
    if scenario.riser is not None:
        r = scenario.riser
        riser = Riser(
            RiserSpec(
                diameter_m=r.diameter_m,
                hangoff_ne_m=r.hangoff_ne_m,
                hangoff_depth_m=r.hangoff_depth_m,
                touchdown_ne_m=r.touchdown_ne_m,
                sag_depth_m=r.sag_depth_m,
                hog_depth_m=r.hog_depth_m,
                buoyancy_section=r.buoyancy_section,
                module_diameter_m=r.module_diameter_m,
                module_length_m=r.module_length_m,
                module_pitch_m=r.module_pitch_m,
                sway_amplitude_m=r.sway_amplitude_m,
                sway_period_s=r.sway_period_s,
            ),
            floor,
        )
    return World(floor, pipes, debris, riser)


class Simulator:
    """Everything on the far side of the wire.

    :param scenario: the mission.
    :param cameras: camera specs (intrinsics and mounts from the rig).
    :param echo_mount: where the echo sounder sits; None for no echo sounder.
    :param autopilot_transport: the byte transport the autopilot emulator speaks MAVLink on.
    :param physics_dt_s: fixed physics step; sensors and the autopilot run on multiples of it.
    :param render_workers: how many cameras render in worker processes
        (:class:`CameraWorker`, one each: the last ones of ``cameras``), beside the ones this
        process renders; 0 renders all here, serially. None (default):
        :func:`default_render_workers` (1 for two cameras on two or more CPUs). The frames,
        and so a whole lockstep run, are bit-identical for any value. Workers start with the
        first frame :meth:`step` renders; from then on those cameras' objects in
        :attr:`cameras` serve their calibration only (render with them directly only on a
        simulator that steps no frames). While they run, this process's OpenCV runs on one
        thread (``cv2.setNumThreads(1)``; restored by :meth:`close`, or ``with``, which stops
        them).
    :raises ValueError: if ``render_workers`` is negative.

    Frames reach the companion ``scenario.sensors.camera_latency_s`` after their capture, as
    a real camera's do (exposure, transfer, decode): :meth:`step` returns them, with the truth
    at their capture, at the first step at or after that time. That is also what lets the
    cameras' workers render frame k + 1 while the companion runs on frame k: with no latency,
    frame k + 1's pose depends on the control computed from frame k (10 Hz frames and control
    ticks fall on the same steps), so the cameras of one step can only render at the same time
    as each other and as this process's echo sounder and IMU output.
    """

    def __init__(
        self,
        scenario: Scenario,
        cameras: Sequence[SimCameraSpec],
        echo_mount: EchoMount | None,
        autopilot_transport: ByteTransport,
        *,
        seed: int | None = None,
        echo_spec: EchoSounderSpec | None = None,
        physics_dt_s: float = 0.02,
        render_workers: int | None = None,
    ) -> None:
        self.camera_latency_s = float(scenario.sensors.camera_latency_s)
        n_workers = (
            default_render_workers(len(cameras), pipelined=self.camera_latency_s > 0.0)
            if render_workers is None
            else int(render_workers)
        )
        if n_workers < 0:
            raise ValueError(f"render_workers must be >= 0, got {render_workers}")
        self.scenario = scenario
        self.seed = scenario.seed if seed is None else seed
        root = np.random.SeedSequence(self.seed)
        rngs = [np.random.default_rng(s) for s in root.spawn(5 + len(cameras))]
        rng_world, rng_vehicle, rng_echo = rngs[:3]
        rng_cams = rngs[3 : 3 + len(cameras)]
        rng_forward, rng_imu = rngs[-2:]
        self.clock = SimClock()
        self.dt_s = physics_dt_s
        self.world = build_world(scenario, rng_world)
        v = scenario.vehicle
        base = (
            VehicleParams.torpedo_auv()
            if v.profile == "torpedo_auv"
            else VehicleParams.bluerov2_heavy()
        )
        w = scenario.water
        params = dataclasses.replace(
            base,
            roll_pitch_amplitude_deg=v.roll_pitch_amplitude_deg,
            current_variation_mps=w.current_variation_mps,
            current_period_s=w.current_period_s,
        )
        state = VehicleState(
            position_ned_m=np.array([v.start_ne_m[0], v.start_ne_m[1], v.start_depth_m]),
            yaw_rad=math.radians(v.start_yaw_deg),
        )
        self.vehicle = Vehicle(params, state, rng_vehicle)
        self.cameras = {c.name: SimCamera(c, r) for c, r in zip(cameras, rng_cams, strict=True)}
        # The scene's optics, built once per run: the water (its marine snow and the floor
        # texture are world-fixed, seeded by the run's seed), the seafloor plane of
        # build_world's Seafloor, and the vehicle's lamps.
        self.water_optics = WaterOptics.from_turbidity(
            scenario.water.turbidity, ambient=scenario.water.ambient, seed=self.seed
        )
        self.seafloor_plane = SeafloorPlane.from_slope(
            scenario.seafloor.depth_m, scenario.seafloor.slope_deg, SeafloorTexture(seed=self.seed)
        )
        self.lamps = Lamps(intensity=v.lamps) if v.lamps > 0 else None
        # Frames at k / rate, k = 1, 2, ...: a run of D seconds holds D * rate of them.
        self._next_frame_s = {c.name: 1.0 / c.rate_hz for c in cameras}
        self.echo_mount = echo_mount
        sensors = scenario.sensors
        self.echo_spec = echo_spec or EchoSounderSpec(
            fmt=sensors.echosounder_format,
            rate_hz=sensors.echosounder_rate_hz,
            no_echo=sensors.echosounder_no_echo,
            noise_std_per_m=0.002,
        )
        self.echo = SimEchoSounder(self.echo_spec, rng_echo) if echo_mount else None
        self.forward_mount = FORWARD_ECHO_MOUNT if sensors.forward_echosounder else None
        self.forward_echo = (
            SimEchoSounder(dataclasses.replace(self.echo_spec, fmt="3P3"), rng_forward)
            if self.forward_mount
            else None
        )
        self.imu = SimVN100(VN100Spec(rate_hz=sensors.imu_rate_hz), rng_imu)
        self._last_velocity_ned = np.zeros(3)
        # Like ArduSub, GUIDED needs a position estimate: here only with a DVL (scenario).
        self.autopilot = ArduSubEmulator(autopilot_transport, has_position=scenario.vehicle.dvl)
        self._water = scenario.water
        self._demand = np.zeros(4)
        self._static_cylinders: tuple[Cylinder, ...] | None = None
        self._mounts: dict[EchoMount, tuple[Vec, Vec]] = {}
        self._truth_cache: tuple[tuple[object, ...], Truth] | None = None
        names = [c.name for c in cameras]
        self._remote = frozenset(names[len(names) - min(n_workers, len(names)) :])
        self._workers: dict[str, CameraWorker] = {}
        self._captures: list[_Capture] = []  # oldest first
        self._closed = False
        self._cv2_threads: int | None = None  # this process's OpenCV threads before workers

    @property
    def render_workers(self) -> int:
        """How many cameras render in worker processes (see the class docstring)."""
        return len(self._remote)

    def close(self) -> None:
        """Stop the camera workers and wait for them (idempotent). A closed simulator does not
        step."""
        self._closed = True
        self._captures = []
        workers, self._workers = self._workers, {}
        for worker in workers.values():
            worker.close()
        if self._cv2_threads is not None:
            cv2.setNumThreads(self._cv2_threads)
            self._cv2_threads = None

    def __enter__(self) -> Simulator:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _worker(self, name: str) -> CameraWorker:
        worker = self._workers.get(name)
        if worker is None:
            worker = self._workers[name] = CameraWorker(self.cameras[name])
            if self._cv2_threads is None:
                # OpenCV's pool threads spin for a while after each call: beside a worker that
                # renders on the other CPU they take its time. With workers, this process runs
                # OpenCV on one thread until close() (measured: docs/sitl.md, How fast).
                self._cv2_threads = cv2.getNumThreads()
                cv2.setNumThreads(1)
        return worker

    @property
    def t_s(self) -> float:
        return self.clock.t_s

    def nav_state(self) -> NavState:
        st = self.vehicle.state
        n, e, d = (float(x) for x in st.position_ned_m)
        return NavState(
            t_s=st.t_s,
            north_m=n,
            east_m=e,
            down_m=d,
            roll_rad=st.roll_rad,
            pitch_rad=st.pitch_rad,
            yaw_rad=st.yaw_rad,
            u_mps=float(st.nu[0]),
            v_mps=float(st.nu[1]),
            w_mps=float(st.nu[2]),
            p_radps=float(st.nu[3]),
            q_radps=float(st.nu[4]),
            r_radps=float(st.nu[5]),
        )

    def step(self) -> StepOutput:
        """Advance one physics step; return what the sensors emitted during it.

        :raises RuntimeError: if the simulator is closed, or a camera worker failed (the
            simulator is then closed).
        """
        if self._closed:
            raise RuntimeError("the simulator is closed")
        demand = self.autopilot.step(self.clock.t_s, self.nav_state())
        self._demand = np.array([demand.surge, demand.sway, demand.heave, demand.yaw])
        n, e = self._water.current_ne_mps  # the vehicle adds the seeded slow variation
        self.vehicle.step(self.dt_s, self._demand, np.array([n, e, 0.0]))
        t = self.clock.advance(self.dt_s)
        out = StepOutput(t)
        try:
            self._capture(out, t)
            self._deliver(out, t)
        except BaseException:
            if self._remote:  # a frame may be left pending: the workers are out of step
                self.close()
            raise
        return out

    def _capture(self, out: StepOutput, t: float) -> None:
        """Capture the frames due at ``t`` (the worker cameras' first, so that they render
        while this process works) and the step's echo sounder and IMU output."""
        due = self._frames_due(t)
        if not due:
            self._step_sensors(out, t)
            return
        st = self.vehicle.state
        R = st.R_world_body
        # The riser moves: cylinders are per frame time.
        cylinders = self._frame_cylinders(t)
        scene = (self.seafloor_plane, self.water_optics, self.lamps)
        remote = [name for name in due if name in self._remote]
        for name in remote:
            self._collect_pending(name)  # a worker holds one frame at a time
            arrays = self.cameras[name].cylinder_arrays(cylinders)
            self._worker(name).submit(t, R, st.position_ned_m, arrays, scene)
        capture = _Capture(t + self.camera_latency_s, self.truth(), {})
        self._step_sensors(out, t)
        for name in due:
            capture.frames[name] = (
                None
                if name in self._remote
                else self.cameras[name].render(t, R, st.position_ned_m, cylinders, *scene)
            )
        self._captures.append(capture)

    def _collect_pending(self, name: str) -> None:
        """Collect the frame ``name``'s worker renders, into the capture it belongs to."""
        for capture in self._captures:
            if name in capture.frames and capture.frames[name] is None:
                capture.frames[name] = self._workers[name].collect()

    def _deliver(self, out: StepOutput, t: float) -> None:
        """Hand over the oldest capture whose latency has passed (its frames in camera order)."""
        if not self._captures or self._captures[0].deliver_t_s > t + 1e-9:
            return
        out.frames, out.frame_truth = self._pop_capture()

    def _pop_capture(self) -> tuple[dict[str, RenderedFrame], Truth]:
        capture = self._captures.pop(0)
        for name, frame in capture.frames.items():
            if frame is None:
                capture.frames[name] = self._workers[name].collect()
        return {n: f for n, f in capture.frames.items() if f is not None}, capture.truth

    def flush_frames(self) -> list[tuple[dict[str, RenderedFrame], Truth]]:
        """The frames still on their way (captured less than the latency ago), oldest first,
        each with the truth at its capture: what a run that ends now has captured but not yet
        delivered.

        :raises RuntimeError: if a camera worker failed (the simulator is then closed).
        """
        out = []
        try:
            while self._captures:
                out.append(self._pop_capture())
        except BaseException:
            self.close()
            raise
        return out

    def _frames_due(self, t: float) -> list[str]:
        """The cameras that capture a frame at ``t`` (in camera order); their next capture
        time moves on."""
        due = []
        for name, cam in self.cameras.items():
            if t + 1e-9 >= self._next_frame_s[name]:
                # A fixed schedule (k / rate), not "a period after this step": frames then
                # keep their rate exactly and fall on the same steps as 10 Hz control ticks.
                period = 1.0 / cam.spec.rate_hz
                self._next_frame_s[name] = max(self._next_frame_s[name] + period, t - 1e-9)
                due.append(name)
        return due

    def _step_sensors(self, out: StepOutput, t: float) -> None:
        """The echo sounders' and the IMU's output of the step that ended at ``t``."""
        st = self.vehicle.state
        R = st.R_world_body
        if self.echo is not None and self.echo_mount is not None and self.echo.due(t):
            out.echo_bytes = self.echo.step(t, self._beam_range_m(self.echo_mount, t))
        if self.forward_echo is not None and self.forward_mount is not None:
            if self.forward_echo.due(t):
                out.forward_echo_bytes = self.forward_echo.step(
                    t, self._beam_range_m(self.forward_mount, t)
                )
        velocity_ned = R @ st.nu[:3]
        accel_ned = (velocity_ned - self._last_velocity_ned) / self.dt_s
        self._last_velocity_ned = velocity_ned
        if self.imu.due(t):
            out.imu_bytes = self.imu.step(
                t,
                ImuTruth(
                    st.roll_rad,
                    st.pitch_rad,
                    st.yaw_rad,
                    st.roll_rate_radps,
                    st.pitch_rate_radps,
                    float(st.nu[-1]),
                    tuple(specific_force_body(R, accel_ned)),
                ),
            )

    def _frame_cylinders(self, t_s: float) -> Sequence[Cylinder]:
        """The cylinders the cameras draw at ``t_s``: without a riser the world is static, and
        the same tuple is handed to every frame (the renderer then reuses its arrays)."""
        if self.world.riser is not None:
            return self.world.cylinders(t_s)
        if self._static_cylinders is None:
            self._static_cylinders = tuple(self.world.cylinders(t_s))
        return self._static_cylinders

    def _beam_range_m(self, mount: EchoMount, t_s: float) -> float | None:
        """Nearest return inside a sounder's beam cone (it sees the pipe when over it)."""
        st = self.vehicle.state
        R = st.R_world_body
        position_body, axis_body = self._mount_body(mount)
        origin = st.position_ned_m + R @ position_body
        axis = R @ axis_body
        return beam_range_batch_m(
            functools.partial(self.world.rays_range_m, t_s=t_s),
            origin,
            axis,
            self.echo_spec.beamwidth_deg,
            self.echo_spec.max_range_m,
        )

    def _mount_body(self, mount: EchoMount) -> tuple[Vec, Vec]:
        """A sounder's position and beam axis in body (constant: computed once per mount)."""
        hit = self._mounts.get(mount)
        if hit is None:
            hit = (np.array(mount.position_m, dtype=np.float64),
                   R_body_forward(np.array(mount.rpy_deg))[:, 0].copy())
            self._mounts[mount] = hit
        return hit

    def echo_range_m(self) -> float | None:
        """True range (nearest return in the beam) of the down-looking echo sounder, or None."""
        if self.echo_mount is None:
            return None
        return self._beam_range_m(self.echo_mount, self.clock.t_s)

    def truth(self) -> Truth:
        """Ground truth now (relative to the nearest pipe, the first one if several).

        Computed once per state: a frame's capture and a control tick on the same step share
        it (the vehicle's state changes only in :meth:`step`, which stores a new position
        array each time)."""
        st = self.vehicle.state
        key = (st.t_s, st.position_ned_m, st.roll_rad, st.pitch_rad, st.yaw_rad)
        cached = self._truth_cache
        if cached is not None and cached[0][1] is key[1] and cached[0] == key:
            return cached[1]
        truth = self._compute_truth()
        self._truth_cache = (key, truth)
        return truth

    def _compute_truth(self) -> Truth:
        st = self.vehicle.state
        pos = st.position_ned_m
        pipe = self.world.target(st.t_s)
        q, k, s = pipe.nearest(pos)
        # Level frame: heading rotation only.
        c, sn = math.cos(st.yaw_rad), math.sin(st.yaw_rad)
        R_level_world = np.array([[c, sn, 0.0], [-sn, c, 0.0], [0.0, 0.0, 1.0]])
        p_level = R_level_world @ (q - pos)
        k_level = R_level_world @ k
        if k_level[0] < 0:
            k_level = -k_level
        horiz = k[:2] / np.linalg.norm(k[:2])
        starboard = np.array([-horiz[1], horiz[0]])
        cross = float((pos[:2] - q[:2]) @ starboard)
        height = float(q[2] - pipe.radius_m - pos[2])
        return Truth(
            t_s=st.t_s,
            position_ned_m=pos.copy(),
            rpy_rad=(st.roll_rad, st.pitch_rad, st.yaw_rad),
            pipe_point_level_m=p_level,
            pipe_direction_level=k_level,
            cross_track_m=cross,
            height_above_top_m=height,
            along_track_m=s,
            clearance_m=self.clearance_m(),
        )

    def clearance_m(self) -> float:
        """Smallest distance from the hull's sample points to the seafloor or any solid."""
        return self.world.clearance_m(self.vehicle.hull_points_world(), self.clock.t_s)

    def current_ned_mps(self, t_s: float) -> Vec:
        """The water current at ``t_s``, NED m/s: the scenario's constant part plus the
        vehicle model's slow seeded variation (``water.current_variation_mps``)."""
        n, e = self._water.current_ne_mps
        return self.vehicle.current_at(t_s, np.array([n, e, 0.0]))[0]
