"""The ``pipetrack`` command line. argparse lives here and nowhere else.

Every subcommand turns bad input into one line on stderr (``pipetrack: error: ...``) and exit
code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from companion.errors import PipetrackError

log = logging.getLogger(__name__)

EXIT_USAGE = 2


def _error(message: str) -> int:
    sys.stderr.write(f"pipetrack: error: {' '.join(str(message).split())}\n")
    return EXIT_USAGE


def _cmd_sim(args: argparse.Namespace) -> int:
    # Imported here so that `pipetrack --help` stays fast and never loads casadi or OpenCV.
    from companion.config import load_service_config
    from companion.geometry.rig import load_rig
    from companion.sim.lockstep import run_lockstep, summarize
    from sitl.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(args.scenario)
        config = load_service_config(args.config)
        rig_path = args.rig or scenario.rig or config.rig_path
        rig = load_rig(rig_path)
    except (PipetrackError, ScenarioError) as err:
        return _error(str(err))
    if args.duration is not None and args.duration <= 0:
        return _error(f"--duration must be positive, got {args.duration}")
    # The pipe's diameter: the service config's [pipe] override, else the mission's pipe (the
    # as-built data a survey plan carries), else the rig's.
    if config.pipe.diameter_m is not None:
        rig = rig.with_pipe_diameter(config.pipe.diameter_m)
    elif scenario.pipes:
        rig = rig.with_pipe_diameter(scenario.pipes[0].diameter_m)
    elif scenario.riser is not None:
        rig = rig.with_pipe_diameter(scenario.riser.diameter_m)
    duration = scenario.duration_s if args.duration is None else args.duration
    seed = scenario.seed if args.seed is None else args.seed
    # The scenario's mission sets the guidance references.
    config = dataclasses.replace(
        config,
        guidance=dataclasses.replace(
            config.guidance,
            standoff_m=scenario.mission.standoff_m,
            speed_mps=scenario.mission.speed_mps,
        ),
    )
    progress, finish = _progress(duration, f"sim {scenario.name}", args.json)
    try:
        run = run_lockstep(
            scenario,
            rig,
            config,
            duration_s=duration,
            seed=seed,
            progress=progress,
            truth_path=Path(args.report) / "truth.jsonl" if args.report else None,
        )
    finally:
        finish()
    summary = summarize(run)
    if args.report:
        from companion.sim.report import write_report

        files = write_report(run, summary, Path(args.report))
        log.info("report written: %s", ", ".join(str(f) for f in files))
        if not args.json:
            sys.stderr.write(f"report: {Path(args.report).resolve()}\n")
    if args.json:
        sys.stdout.write(json.dumps(summary) + "\n")
    else:
        _print_summary(summary)
    return 0


def _cmd_sitl(args: argparse.Namespace) -> int:
    """The simulator alone, in real time, behind hardware-like endpoints (HIL rehearsal)."""
    import signal
    import threading

    from companion.config import load_service_config
    from companion.geometry.rig import load_rig
    from companion.sim.lockstep import camera_specs
    from sitl.hil import EndpointsConfig, run_hil
    from sitl.scenario import ScenarioError, load_scenario
    from sitl.simulator import EchoMount, Simulator

    try:
        scenario = load_scenario(args.scenario)
        config = load_service_config(args.config)
        rig = load_rig(args.rig or scenario.rig or config.rig_path)
    except (PipetrackError, ScenarioError) as err:
        return _error(str(err))
    if args.realtime_factor <= 0:
        return _error(f"--realtime-factor must be positive, got {args.realtime_factor}")
    seed = scenario.seed if args.seed is None else args.seed
    echo = (
        EchoMount(rig.echosounder.position_m, rig.echosounder.rpy_deg) if rig.echosounder else None
    )
    cameras = camera_specs(rig, config.cameras.rate_hz)
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)

    def on_ready(endpoints: dict[str, object]) -> None:
        if args.json:
            sys.stdout.write(json.dumps(endpoints) + "\n")
        else:
            for name, value in endpoints.items():
                sys.stdout.write(f"{name:<20} {value}\n")
        sys.stdout.flush()

    try:
        endpoints = EndpointsConfig(
            host=args.host, mavlink_port=args.mavlink_port, camera_base_port=args.camera_port
        )
    except ValueError as err:
        return _error(str(err))
    try:
        stats = run_hil(
            # The HIL loop runs in a process with socket and pty threads: no forked render
            # workers there (a fork can inherit a lock another thread holds).
            lambda transport: Simulator(
                scenario, cameras, echo, transport, seed=seed, render_workers=0
            ),
            stop_event=stop,
            on_ready=on_ready,
            endpoints_config=endpoints,
            realtime_factor=args.realtime_factor,
            duration_s=args.duration,
        )
    except OSError as err:
        return _error(f"cannot open the HIL endpoints: {err}")
    log.info("sitl stopped: %s", stats)
    return 0


def _pair(text: str) -> tuple[float, float]:
    """``"ROLL,PITCH"`` -> two floats (an argparse type)."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 2 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected two numbers ROLL,PITCH, got {text!r}")
    return values[0], values[1]


def _cmd_localize(args: argparse.Namespace) -> int:
    """Localize the pipe in still images (``companion.localization.offline``)."""
    from companion.geometry.rig import load_rig
    from companion.localization.offline import (
        FrameError,
        FrameInput,
        OfflineLocalizer,
        frame_record,
        localize_batch,
    )

    if args.batch is not None and (args.left or args.right or args.range_m is not None):
        return _error(
            "localize: --batch takes the images and ranges from its file; "
            "do not also give --left, --right or --range-m"
        )
    if args.batch is None and not (args.left or args.right):
        return _error("localize: give --left and/or --right images, or --batch FILE")
    try:
        rig = load_rig(args.rig)
        offline = OfflineLocalizer(rig, args.method)
    except PipetrackError as err:
        return _error(str(err))
    if args.batch is None:
        roll, pitch = args.attitude_deg
        frame = FrameInput(
            {
                "left": Path(args.left) if args.left else None,
                "right": Path(args.right) if args.right else None,
            },
            args.range_m,
            roll,
            pitch,
        )
        try:
            record = frame_record(*offline.localize(frame))
        except FrameError as err:
            return _error(f"localize: {err}")
        if args.json:
            sys.stdout.write(json.dumps(record) + "\n")
        else:
            _print_localization(record)
        return 0
    batch = Path(args.batch)
    frames = failed = localized = 0
    t0 = time.perf_counter()
    try:
        for record in localize_batch(offline, batch):
            frames += 1
            failed += "error" in record
            localized += record.get("method", "none") != "none"
            sys.stdout.write(json.dumps(record) + "\n")
    except FrameError as err:
        return _error(f"localize: {err}")
    elapsed_s = time.perf_counter() - t0
    rate = f", {frames / elapsed_s:.1f} frames/s" if frames and elapsed_s > 0 else ""
    sys.stderr.write(
        f"localize: {frames} frames from {batch}: {localized} localized, {failed} errors "
        f"in {elapsed_s:.2f} s{rate}\n"
    )
    return 0


def _print_localization(record: dict[str, object]) -> None:
    detected = record["detected"]
    assert isinstance(detected, dict)
    seen = ", ".join(n for n, v in detected.items() if v) or "none"
    sys.stdout.write(f"method    {record['method']}\ndetected  {seen}\n")
    at = record["at_x1"]
    if isinstance(at, dict):
        sys.stdout.write(
            f"at x=1 m  y {at['y_m']:+.4f} m  z {at['z_m']:+.4f} m  "
            f"theta {at['theta_deg']:+.2f} deg  phi {at['phi_deg']:+.2f} deg  (level frame)\n"
        )
        cov = record["covariance"]
        assert isinstance(cov, list)
        sd = [math.sqrt(max(cov[k][k], 0.0)) for k in range(4)]
        sys.stdout.write(
            f"1 sigma   y {sd[0]:.4f} m  z {sd[1]:.4f} m  theta {sd[2]:.2f} deg  "
            f"phi {sd[3]:.2f} deg\n"
        )


def _triple(text: str) -> tuple[float, float, float]:
    """``"R,P,Y"`` -> three floats (an argparse type: its errors become usage errors)."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected three numbers R,P,Y, got {text!r}")
    return values[0], values[1], values[2]


def _cmd_probe(args: argparse.Namespace) -> int:
    """Open one device and print its samples (``companion.probe``)."""
    from companion.probe import ProbeError, open_device, run_probe

    try:
        opened = open_device(
            args.kind,
            args.url,
            args.format,
            baudrate=args.baud,
            no_echo=args.no_echo,
            max_range_m=args.max_range,
            sniff_timeout_s=min(args.timeout, 5.0),
            mount_rpy_deg=args.mount_rpy,
        )
        result = run_probe(
            opened, count=args.count, timeout_s=args.timeout, out=sys.stdout, as_json=args.json
        )
    except ProbeError as err:
        return _error(f"probe {args.kind}: {err}")
    health = result.health
    sys.stderr.write(
        f"probe {args.kind} ({opened.fmt}) on {args.url}: {result.samples} samples in "
        f"{result.elapsed_s:.1f} s; frames {health.frames}, checksum errors "
        f"{health.checksum_errors}, dropped {health.dropped_lines}, timeouts {health.timeouts}, "
        f"reconnects {health.reconnects}\n"
    )
    if result.samples == 0:
        sys.stderr.write(f"pipetrack: no samples from {args.url} within {args.timeout:g} s\n")
        return 1
    return 0


def _cmd_bench_missing(args: argparse.Namespace) -> int:
    return _error(f"bench: choose a benchmark ({', '.join(sorted(BENCHES))})")


def _cmd_bench_sitl(args: argparse.Namespace) -> int:
    """Time the SITL camera renderer on fixed scenes (``sitl.bench.bench_render``)."""
    if args.frames < 1:
        return _error(f"--frames must be >= 1, got {args.frames}")
    if args.threads is not None and args.threads < 1:
        return _error(f"--threads must be >= 1, got {args.threads}")
    import cv2  # imported here: `pipetrack --help` never loads OpenCV

    from sitl.bench import bench_render

    threads = cv2.getNumThreads()
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    try:
        result = bench_render(args.frames, seed=args.seed)
    finally:  # a process-global setting: leave it as found (main() may run in-process)
        cv2.setNumThreads(threads)
    if args.json:
        sys.stdout.write(json.dumps(result) + "\n")
        return 0
    baseline = result["baseline"]
    scenes = result["scenes"]
    assert isinstance(baseline, dict) and isinstance(scenes, dict)
    sys.stdout.write(
        f"SITL renderer, {result['width']}x{result['height']}, {result['frames']} frames per "
        f"scene, OpenCV threads {result['opencv_threads']}\n"
    )
    width = max(len(n) for n in scenes)
    sys.stdout.write(
        f"{'scene':<{width}}  {'ms/frame':>8}  {'median':>8}  {'p90':>8}  {'frames/s':>8}  "
        f"{'x base':>6}  {'lines ms':>8}\n"
    )
    for name, r in scenes.items():
        sys.stdout.write(
            f"{name:<{width}}  {r['ms_per_frame']:8.2f}  {r['ms_median']:8.2f}  "
            f"{r['ms_p90']:8.2f}  {r['frames_per_s']:8.1f}  {r['x_baseline']:6.1f}  "
            f"{r['truth_lines_ms']:8.2f}\n"
        )
    sys.stdout.write(
        f"x base: median ms per frame over the baseline, {baseline['what']}: "
        f"{baseline['ms']:.3f} ms\n"
    )
    return 0


def _add_bench_sitl(bench_sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = bench_sub.add_parser(
        "sitl",
        help="SITL camera renderer: ms per frame on fixed 640x480 scenes",
        description="Render fixed scenes (flat floor, textured floor with lamps in turbid "
        "water, 40 pipe segments in view, a riser in open water) and report ms per frame, "
        "frames per second and the ratio to a baseline measured in the same run.",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument(
        "--frames", type=int, default=100, metavar="N", help="frames per scene (default 100)"
    )
    p.add_argument("--seed", type=int, default=0, metavar="N", help="scene and noise seed")
    p.add_argument(
        "--threads",
        type=int,
        metavar="N",
        help="OpenCV threads (default: OpenCV's choice; 1 measures one core)",
    )
    p.set_defaults(func=_cmd_bench_sitl)


def _cmd_bench_parsers(args: argparse.Namespace) -> int:
    """Throughput and fuzz survival of every wire parser (``companion.bench.parsers``)."""
    if args.inputs < 1:
        return _error(f"--inputs must be >= 1, got {args.inputs}")
    from companion.bench.parsers import PARSERS, bench_parsers

    def progress(message: str) -> None:
        if not args.json:
            sys.stderr.write(f"  {message}\n")

    try:
        result = bench_parsers(
            args.only, fuzz_inputs=args.inputs, seed=args.seed, progress=progress
        )
    except KeyError as err:
        return _error(str(err.args[0]))
    parsers = result["parsers"]
    if args.json:
        sys.stdout.write(json.dumps(result) + "\n")
    else:
        width = max(len(n) for n in PARSERS)
        sys.stdout.write(
            f"{'parser':<{width}}  {'MB/s':>7}  {'x base':>6}  {'frames/s':>9}  "
            f"{'fuzz inputs':>11}  {'exceptions':>10}  {'recovered':>9}\n"
        )
        for name, r in parsers.items():
            sys.stdout.write(
                f"{name:<{width}}  {r['bytes_per_s'] / 1e6:7.2f}  {r['x_baseline']:6.3f}  "
                f"{r['frames_per_s']:9d}  {r['inputs']:11d}  {r['exceptions']:10d}  "
                f"{r['samples_recovered']:9d}\n"
            )
            for failure in r["failures"]:
                sys.stdout.write(f"  {failure}\n")
        base = result["baseline"]
        sys.stdout.write(
            f"x base: throughput over the baseline, {base['what']}: "
            f"{base['bytes_per_s'] / 1e6:.1f} MB/s\n"
        )
    return 1 if any(r["exceptions"] for r in parsers.values()) else 0


def _add_bench_parsers(bench_sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = bench_sub.add_parser(
        "parsers",
        help="wire parsers: bytes/s, and survival of random and mutated inputs",
        description="Feed each wire parser (echo sounder, IMU, ...) a stream of valid frames "
        "(throughput, and its ratio to a baseline measured in the same run), then fuzz it "
        "with random and mutated inputs. Exits 1 if any input raised.",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument(
        "--inputs",
        type=int,
        default=100_000,
        metavar="N",
        help="fuzz inputs per parser (default 100000)",
    )
    p.add_argument("--seed", type=int, default=0, metavar="N", help="fuzz and stream seed")
    p.add_argument("--only", nargs="+", metavar="NAME", help="only these parsers")
    p.set_defaults(func=_cmd_bench_parsers)


#: ``pipetrack bench NAME``: each entry adds its subcommand to the ``bench`` group.
def _add_bench_perception(bench_sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from companion.bench.perception import add_bench_perception

    add_bench_perception(bench_sub)


def _add_bench_mpc(bench_sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from companion.bench.mpc import add_bench_mpc

    add_bench_mpc(bench_sub)


BENCHES: dict[str, Callable[[argparse._SubParsersAction[argparse.ArgumentParser]], None]] = {
    "sitl": _add_bench_sitl,
    "parsers": _add_bench_parsers,
    "perception": _add_bench_perception,
    "mpc": _add_bench_mpc,
}


def _print_summary(summary: dict[str, object]) -> None:
    from companion.sim.lockstep import SUMMARY_KEYS

    keys = list(SUMMARY_KEYS)
    width = max(len(k) for k in keys)
    for k in keys:
        sys.stdout.write(f"{k:<{width}}  {summary.get(k)}\n")


def _progress(
    total_s: float, label: str, quiet: bool
) -> tuple[Callable[[float], None], Callable[[], None]]:
    """A rich progress bar on an interactive stderr; nothing otherwise."""
    if not sys.stderr.isatty():
        return (lambda _t: None), (lambda: None)
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:.0f}/{task.total:.0f} s sim"),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=True,
    )
    task = bar.add_task(label, total=total_s)
    bar.start()
    state = {"last": 0.0}

    def update(t_s: float) -> None:
        if t_s - state["last"] >= 1.0:
            state["last"] = t_s
            bar.update(task, completed=t_s)

    return update, bar.stop


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pipetrack",
        description="Follow subsea pipelines with an ArduSub vehicle; simulate missions.",
    )
    parser.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="more log output on stderr (-v info, -vv debug)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sim = sub.add_parser(
        "sim",
        help="run a mission in lockstep simulation, faster than real time",
        description="Run the whole service against the SITL on a simulated clock. "
        "Deterministic for a given seed.",
    )
    sim.add_argument(
        "--scenario",
        required=True,
        metavar="NAME|PATH",
        help="built-in scenario name (e.g. straight) or a scenario TOML file",
    )
    sim.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="simulated seconds (default: the scenario's duration_s)",
    )
    sim.add_argument(
        "--seed", type=int, metavar="N", help="random seed (default: the scenario's seed)"
    )
    sim.add_argument("--report", metavar="DIR", help="write plots and summary.json to DIR")
    sim.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    sim.add_argument("--config", metavar="FILE", help="service configuration TOML")
    sim.add_argument("--rig", metavar="FILE", help="rig TOML (default: scenario's, else config's)")
    sim.set_defaults(func=_cmd_sim)

    sitl = sub.add_parser(
        "sitl",
        help="run the simulator alone in real time behind hardware-like endpoints",
        description="HIL rehearsal: serial devices as ptys, MAVLink on TCP (5760) and UDP like "
        "ArduSub SITL, camera frames over TCP with capture timestamps (docs/hil.md). Stops "
        "cleanly on SIGINT and SIGTERM.",
    )
    sitl.add_argument(
        "--scenario",
        required=True,
        metavar="NAME|PATH",
        help="built-in scenario name or a scenario TOML file",
    )
    sitl.add_argument(
        "--json", action="store_true", help="first print one JSON line with every endpoint"
    )
    sitl.add_argument("--seed", type=int, metavar="N", help="random seed")
    sitl.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop after S simulated seconds (default: run until stopped)",
    )
    sitl.add_argument(
        "--realtime-factor",
        type=float,
        default=1.0,
        metavar="X",
        help="simulated seconds per wall-clock second (default 1)",
    )
    sitl.add_argument("--host", default="127.0.0.1", help="address to listen on")
    sitl.add_argument(
        "--mavlink-port",
        type=int,
        default=5760,
        metavar="PORT",
        help="MAVLink TCP port (default 5760, as ArduSub SITL)",
    )
    sitl.add_argument(
        "--camera-port",
        type=int,
        default=5800,
        metavar="PORT",
        help="TCP port of the first camera's frames; the next camera +1 (0: any)",
    )
    sitl.add_argument("--config", metavar="FILE", help="service configuration TOML")
    sitl.add_argument("--rig", metavar="FILE", help="rig TOML")
    sitl.set_defaults(func=_cmd_sitl)

    loc = sub.add_parser(
        "localize",
        help="localize the pipe in still images (one frame, or a batch file)",
        description="Detect the pipe in the left and/or right image and localize its axis "
        "in the level frame (DESIGN.md) by stereo, one camera plus the echo sounder range, "
        "one camera plus the pipe diameter, or all of them fused. With --batch, read frames "
        "from a JSON Lines file (objects with left, right, range_m, attitude_deg; image paths "
        "relative to the file) and print one JSON object per frame.",
    )
    loc.add_argument("--rig", required=True, metavar="RIG.toml", help="the rig TOML")
    loc.add_argument("--left", metavar="IMG", help="left camera image")
    loc.add_argument("--right", metavar="IMG", help="right camera image")
    loc.add_argument(
        "--range-m", type=float, metavar="R", help="echo sounder raw range along its beam, m"
    )
    loc.add_argument(
        "--attitude-deg",
        type=_pair,
        default=(0.0, 0.0),
        metavar="ROLL,PITCH",
        help="vehicle roll and pitch, deg (default 0,0)",
    )
    loc.add_argument(
        "--method",
        default="auto",
        choices=("auto", "stereo", "mono-echo", "mono-diameter", "fused"),
        help="localization method (default auto: the best available, fused included)",
    )
    loc.add_argument("--batch", metavar="FRAMES.jsonl", help="localize every frame of a file")
    loc.add_argument("--json", action="store_true", help="print one JSON object")
    loc.set_defaults(func=_cmd_localize)

    from companion.evaluation.cli import add_eval_parser  # imports nothing heavy
    from companion.service.cli import add_replay_parser, add_run_parser, add_survey_parser
    from companion.telemetry.watch import add_watch_parser

    add_eval_parser(sub)
    add_watch_parser(sub)
    add_run_parser(sub)
    add_replay_parser(sub)
    add_survey_parser(sub)

    probe = sub.add_parser(
        "probe",
        help="open one device and print its samples as they arrive (bring-up tool)",
        description="Open an echo sounder, IMU or camera from a URL (a device path, a pty, "
        "socket://, loop://, can://INTERFACE/CHANNEL, a camera index, file or tcp:// frame "
        "stream) and print each sample with the link health. Stops after --count samples or "
        "--timeout seconds; exits 1 if there were none.",
    )
    probe.add_argument("kind", choices=("echosounder", "imu", "camera"), help="device kind")
    probe.add_argument("--url", required=True, help="device URL or path")
    probe.add_argument(
        "--format",
        metavar="F",
        help="echo sounder: 3p2 3p3 2p3 mm nmea seanet; IMU: vn100 xsens can (case-insensitive; "
        "default: detect from the bytes)",
    )
    probe.add_argument("--count", type=int, metavar="N", help="stop after N samples")
    probe.add_argument(
        "--timeout", type=float, default=10.0, metavar="S", help="stop after S seconds (10)"
    )
    probe.add_argument("--json", action="store_true", help="one JSON object per sample")
    probe.add_argument("--baud", type=int, metavar="BPS", help="serial line speed")
    probe.add_argument(
        "--no-echo",
        choices=("zero", "max"),
        default="zero",
        help="how the echo sounder reports no echo (its DIP switch; default zero)",
    )
    probe.add_argument(
        "--max-range",
        type=float,
        default=50.0,
        metavar="M",
        help="echo sounder maximum range, for --no-echo max (50)",
    )
    probe.add_argument(
        "--mount-rpy",
        type=_triple,
        default=(0.0, 0.0, 0.0),
        metavar="R,P,Y",
        help="IMU mount: roll,pitch,yaw of the sensor in the body frame, deg (0,0,0)",
    )
    probe.set_defaults(func=_cmd_probe)

    bench = sub.add_parser(
        "bench",
        help="measure the speed of parts of the system",
        description="Benchmarks. Figures depend on the machine; each reports a ratio to a "
        "baseline measured in the same run.",
    )
    bench_sub = bench.add_subparsers(dest="bench", metavar="BENCH")
    for add in BENCHES.values():
        add(bench_sub)
    bench.set_defaults(func=_cmd_bench_missing)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed its usage message
        return int(exc.code or 0)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if args.command is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        code: int = args.func(args)
    except KeyboardInterrupt:
        return _error("interrupted")
    return code


if __name__ == "__main__":
    sys.exit(main())
