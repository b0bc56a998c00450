"""``pipetrack eval``: reproduce the seeds' tables on SITL recordings (issue 5, items 3 and 6).

::

    pipetrack eval --scenario S [--json] [--report DIR] [--frames N] [--seed N]
        [--resolution WxH] [--window-px W] [--time-offset-s S] [--camera-clock-offset-s S]
        [--workers N] [--rig FILE] [--config FILE]

Records a scripted pass over the scenario (:func:`companion.evaluation.scenes.record_pass`:
roll and pitch oscillating +-10 deg, every camera at the scenario's optics, the echo sounder
and the IMU through their wire formats and parsers), then evaluates every detector, method
and IMU mode on it (:func:`companion.evaluation.report.evaluate`) and prints the text report
with the papers' numbers beside ours, or, with ``--json``, one JSON object. ``--report DIR``
also writes the plots and ``summary.json`` (that same object). Progress goes to stderr.
Bad input (an unknown scenario, a bad rig, a bad option) is one line on stderr and exit 2.

The ``--json`` object (lengths in m, angles in deg, rates as fractions in [0, 1]):

``scenario``, ``seed``, ``frames``, ``rate_hz``, ``width``, ``height``, ``cameras``,
``pipe_diameter_m``
    what was recorded.
``pass``
    the :class:`~companion.evaluation.scenes.PassSpec` flown (its ``speed_mps`` and
    ``standoff_m`` the scenario mission's).
``time_offset_s``, ``camera_clock_offset_s``
    the camera-IMU offset compensated, and the one simulated.
``tolerances``
    ``tp_position_m``, ``tp_angle_deg`` (Table 2's "correct"), ``edge_window_px`` (seed 001's
    window half size), ``visible_min_px``, ``min_confidence``.
``visible``
    share of frames where the pipe is visible: per camera, ``any``, ``both``.
``wire``
    ``imu``: the VN-100 framer's counters, ``samples``, ``frames_without_attitude``,
    ``roll_error_rms_deg``/``pitch_error_rms_deg`` (interpolated attitude vs truth);
    ``echo``: the Tritech framer's counters, ``samples``, ``no_echo``, ``frames_with_range``,
    ``range_error_rms_m``.
``detectors``
    per detector (``seed000``, ``seed001``, ``pipetrack``):

    - ``detection_rate``: per camera, frames with a detection;
    - ``edges``: per camera and ``all``: ``precision``, ``recall``, ``f1``, ``iou``, ``dice``
      (pooled edge pixels), ``f1_mean_per_image``, ``images``, ``detected_px``, ``truth_px``,
      ``detected_matched_px``, ``truth_matched_px``, and ``shown`` (not a seed metric: the
      true edge pixels whose edge shows in the image, ``edge_step_snr >= VISIBLE_EDGE_SNR``:
      ``truth_px``, ``share``, ``recall`` over them, ``f1`` of that recall with the precision);
    - ``centreline``: per camera and ``all``: ``mean_px``, ``median_px``, ``max_px``,
      ``frames`` (with a deviation), ``visible_frames``, ``vs_projected_axis_mean_px``;
    - ``imu``: ``on`` / ``off``: ``methods``: per method (``stereo``, ``left+echo``,
      ``right+echo``, ``left+diameter``, ``right+diameter``, ``fused``, ``auto``):
      ``table1`` and ``table1_true_positives`` (``n``, ``position``: ``mean_m`` [y, z],
      ``mean_norm_m``, ``spread_m`` [ascending]; ``angle``: ``mean_deg`` [theta, phi],
      ``mean_norm_deg``, ``spread_deg``; null without localizations), ``table2``
      (``frames``, ``tp``, ``fp``, ``tn``, ``fn``, ``visible_frames``, ``tp_of_visible``,
      ``possible``); and ``tp_left_or_right_echo``.
``paper``
    the seeds' published figures (:data:`companion.evaluation.report.PAPER`).
``done_when``
    issue 5's measured goals: a list of ``goal``, ``key``, ``target``, ``measured``,
    ``holds`` (null when not measured), ``applies`` (false when the run is not the goal's
    condition), ``note`` (what the figure is over).
``wall_time_s``
    seconds the command took (record and evaluate).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["DEFAULT_FRAMES", "add_eval_parser", "run_eval"]

log = logging.getLogger(__name__)

EXIT_USAGE = 2
#: Frames recorded by default: 15 s of the pass at 10 Hz, four periods of the roll and two of
#: the yaw; the whole ``pipetrack eval --scenario straight`` then takes about 30 s on the
#: project's 2-core machine (rendering about a third, the localizations most of the rest).
DEFAULT_FRAMES = 150


def _error(message: str) -> int:
    """One line on stderr in the CLI's format, exit code 2 (as ``companion.cli._error``)."""
    sys.stderr.write(f"pipetrack: error: {' '.join(str(message).split())}\n")
    return EXIT_USAGE


def _progress(label: str) -> Any:
    """A callback (done, total) that writes a line to stderr at every tenth of the way."""
    state = {"step": -1}

    def update(done: int, total: int) -> None:
        step = (10 * done) // total
        if step != state["step"]:
            state["step"] = step
            sys.stderr.write(f"eval: {label} {done}/{total}\n")
            sys.stderr.flush()

    return update


def run_eval(
    scenario: str,
    *,
    frames: int = DEFAULT_FRAMES,
    seed: int | None = None,
    resolution: tuple[int, int] | None = None,
    window_px: int = 2,
    time_offset_s: float = 0.0,
    camera_clock_offset_s: float = 0.0,
    rig_path: str | None = None,
    config_path: str | None = None,
    report_dir: Path | None = None,
    workers: int | None = None,
    quiet: bool = False,
) -> tuple[dict[str, Any], str]:
    """Record, evaluate and report; returns the summary object and the text report.

    :raises sitl.scenario.ScenarioError: for a bad scenario.
    :raises companion.errors.PipetrackError: for a bad rig or configuration.
    :raises ValueError: for a bad number of frames, size or window.
    :raises OSError: when the report directory cannot be written.
    """
    from companion.config import load_service_config
    from companion.evaluation.report import evaluate, format_text, write_report
    from companion.evaluation.scenes import record_pass

    t0 = time.perf_counter()
    config = load_service_config(config_path)
    recording = record_pass(
        scenario,
        frames,
        seed=seed,
        resolution=resolution,
        rig_path=rig_path,
        time_offset_s=time_offset_s,
        camera_clock_offset_s=camera_clock_offset_s,
        keep_masks=True,  # for how clearly each true edge shows (edges.*.shown)
        progress=None if quiet else _progress("rendered frame"),
    )
    evaluation = evaluate(
        recording,
        window_px=window_px,
        config=config,
        workers=workers,
        progress=None if quiet else _progress("evaluated detector"),
    )
    summary = evaluation.summary
    summary["wall_time_s"] = round(time.perf_counter() - t0, 2)
    if report_dir is not None:
        files = write_report(evaluation, report_dir)
        log.info("report written: %s", ", ".join(str(f) for f in files))
    return summary, format_text(summary)


def _size(text: str) -> tuple[int, int]:
    """``WxH`` -> (W, H) (an argparse type: its errors become usage errors)."""
    from companion.evaluation.scenes import parse_resolution

    try:
        return parse_resolution(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _cmd_eval(args: argparse.Namespace) -> int:
    """``pipetrack eval``: run :func:`run_eval`, print JSON or the text report."""
    from companion.errors import PipetrackError
    from sitl.scenario import ScenarioError

    if args.frames < 1:
        return _error(f"--frames must be >= 1, got {args.frames}")
    if args.window_px < 0:
        return _error(f"--window-px must be >= 0, got {args.window_px}")
    if args.workers is not None and args.workers < 1:
        return _error(f"--workers must be >= 1, got {args.workers}")
    for name in ("time_offset_s", "camera_clock_offset_s"):
        value = getattr(args, name)
        if not -5.0 <= value <= 5.0:
            return _error(f"--{name.replace('_', '-')} must be within +-5 s, got {value}")
    try:
        summary, text = run_eval(
            args.scenario,
            frames=args.frames,
            seed=args.seed,
            resolution=args.resolution,
            window_px=args.window_px,
            time_offset_s=args.time_offset_s,
            camera_clock_offset_s=args.camera_clock_offset_s,
            rig_path=args.rig,
            config_path=args.config,
            report_dir=Path(args.report) if args.report else None,
            workers=args.workers,
        )
    except (ScenarioError, PipetrackError, ValueError) as err:
        return _error(f"eval: {err}")
    except OSError as err:
        return _error(f"eval: cannot write the report: {err}")
    if args.json:
        sys.stdout.write(json.dumps(summary) + "\n")
    else:
        sys.stdout.write(text)
    if args.report:
        sys.stderr.write(f"report: {Path(args.report).resolve()}\n")
    return 0


def add_eval_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``eval`` to the ``pipetrack`` subcommands (the lead registers it in companion.cli)."""
    p = sub.add_parser(
        "eval",
        help="reproduce the seed papers' tables on a SITL recording, ours beside theirs",
        description="Record a scripted pass over a scenario (roll and pitch oscillating "
        "+-10 deg; the echo sounder and IMU through their wire formats), run the seed 000, "
        "seed 001 and pipetrack detectors and every localization method with the IMU's "
        "roll/pitch and without, and report seed 000's Tables 1 and 2 and seed 001's edge "
        "metrics and centre line deviation beside the papers' numbers.",
    )
    p.add_argument(
        "--scenario",
        required=True,
        metavar="NAME|PATH",
        help="built-in scenario name (e.g. straight) or a scenario TOML file",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--report", metavar="DIR", help="write plots and summary.json to DIR")
    p.add_argument(
        "--frames",
        type=int,
        default=DEFAULT_FRAMES,
        metavar="N",
        help=f"frames at 10 Hz (default {DEFAULT_FRAMES})",
    )
    p.add_argument("--seed", type=int, metavar="N", help="random seed (default: the scenario's)")
    p.add_argument(
        "--resolution",
        type=_size,
        metavar="WxH",
        help="scale every camera's intrinsics to this image size (e.g. 400x300, seed 001's)",
    )
    p.add_argument(
        "--window-px",
        type=int,
        default=2,
        metavar="W",
        help="seed 001's sliding window: edge pixels match within +-W px (default 2)",
    )
    p.add_argument(
        "--time-offset-s",
        type=float,
        default=0.0,
        metavar="S",
        help="camera-IMU offset to compensate, camera clock minus IMU clock (as the service's "
        "[cameras] time_offset_s; default 0)",
    )
    p.add_argument(
        "--camera-clock-offset-s",
        type=float,
        default=0.0,
        metavar="S",
        help="simulate a camera clock this far ahead of the IMU's (default 0)",
    )
    p.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="processes evaluating the detectors side by side (default: one per detector, at "
        "most one per CPU; the figures do not depend on it)",
    )
    p.add_argument("--rig", metavar="FILE", help="rig TOML (default: the scenario's, else shipped)")
    p.add_argument("--config", metavar="FILE", help="service configuration TOML")
    p.set_defaults(func=_cmd_eval)
