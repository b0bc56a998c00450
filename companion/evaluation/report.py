"""Evaluate a recorded pass by the seeds' own metrics, and report it beside their numbers.

:func:`evaluate` runs every detector (``seed000``, ``seed001``, ``pipetrack``) on every frame
of a :class:`~companion.evaluation.scenes.Recording`, localizes each frame by every method,
with the IMU's roll and pitch ("IMU on") and with roll = pitch = 0 ("IMU off"), and scores it
all against the renderer's truth (:mod:`companion.evaluation.metrics`):

Methods (:data:`METHODS`), each a :meth:`companion.localization.Localizer.localize` call:

``stereo``            both cameras' bisector planes (``method="stereo"``);
``left+echo``         the left camera and the echo range (``"mono-echo"``, left detection only);
``right+echo``        likewise with the right camera;
``left+diameter``     the left camera's tangent planes and the pipe diameter
                      (``"mono-diameter"``, left detection only);
``right+diameter``    likewise with the right camera;
``fused``             every constraint of both cameras and the echo (``"fused"``);
``auto``              what the service runs by default (``"auto"``: fused when more
                      constraints are available than one method needs, else the first of
                      stereo, mono-echo, mono-diameter that works), derived from the above.

Detectors: the seeds' are stateless; ``pipetrack`` runs as the service runs it
(:class:`companion.follower.PipeFollower`): one :class:`~companion.perception.PipetrackDetector`
per camera over the whole pass (its frame-to-frame prior at work), given where the service's
track predicts the pipe in each image (:class:`_TrackHints`), detections under the
service's ``perception.min_confidence`` dropped. No tracker prior is given to the localizer:
every frame is localized on its own, as seed 000 did.

:func:`format_text` prints the result with the papers' published numbers beside ours
(:data:`PAPER`); :func:`write_report` writes the Figure 6-like scatter plots, the Figure 9-like
centre deviation plot and ``summary.json`` (the ``--json`` object; its keys are listed in
:mod:`companion.evaluation.cli`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from companion.evaluation.metrics import (
    DEFAULT_WINDOW_PX,
    VISIBLE_EDGE_SNR,
    EdgeCounts,
    Outcome,
    centreline_deviation_px,
    classify_frame,
    detection_table,
    edge_midline_px,
    edge_scores,
    edge_step_snr,
    localization_correct,
    match_edge_pixels,
    mean_and_spread,
    rasterize_polyline,
    wrap_deg,
)

if TYPE_CHECKING:  # numpy, OpenCV and the localizer load when an evaluation runs
    import numpy as np
    from numpy.typing import NDArray

    from companion.config import ServiceConfig, TrackingConfig
    from companion.evaluation.scenes import Recording, StereoSample
    from companion.geometry.camera import PinholeCamera
    from companion.localization import Localization, Localizer
    from companion.perception.base import Detection, Detector, EdgeLine, Expectation

__all__ = [
    "CAMERAS",
    "DETECTORS",
    "IMU_MODES",
    "METHODS",
    "PAPER",
    "Evaluation",
    "evaluate",
    "format_text",
    "write_report",
]

DETECTORS = ("seed000", "seed001", "pipetrack")
METHODS = ("stereo", "left+echo", "right+echo", "left+diameter", "right+diameter", "fused", "auto")
IMU_MODES = ("on", "off")
CAMERAS = ("left", "right")
#: The cameras whose view a method needs: seed 000's "True pos. (theoretically)" counts the
#: frames where they see the pipe (``None``: either camera).
METHOD_CAMERAS: dict[str, tuple[str, ...] | None] = {
    "stereo": ("left", "right"),
    "left+echo": ("left",),
    "right+echo": ("right",),
    "left+diameter": ("left",),
    "right+diameter": ("right",),
    "fused": None,
    "auto": None,
}

#: The papers' published figures, as printed (seed 000: Breivik et al., Tables 1 and 2; seed
#: 001: Ghasemi and Shiri 2025, Tables 1 and 2 and its conclusions). Lengths in cm, angles in
#: deg, rates in %.
PAPER: dict[str, Any] = {
    "seed000": {
        "table1": {
            "left+echo": {"mean_norm_cm": 7.8, "mean_cm": [7.3, -2.8], "spread_cm": [3.4, 14.9],
                          "angle_mean_norm_deg": 1.1, "angle_mean_deg": [1.1, 0.0],
                          "angle_spread_deg": [0.0, 4.8]},
            "right+echo": {"mean_norm_cm": 16.7, "mean_cm": [16.3, 3.6],
                           "spread_cm": [3.3, 26.3], "angle_mean_norm_deg": 2.9,
                           "angle_mean_deg": [1.9, 2.2], "angle_spread_deg": [0.0, 7.3]},
            "stereo": {"mean_norm_cm": 7.7, "mean_cm": [7.1, -2.9], "spread_cm": [12.6, 20.5],
                       "angle_mean_norm_deg": 3.3, "angle_mean_deg": [-0.83, -3.2],
                       "angle_spread_deg": [3.7, 9.1]},
        },
        "table2": {
            "left+echo": {"tp": 26, "fp": 11, "tn": 25, "fn": 37, "tp_left_or_right": 53,
                          "tp_theoretical": 71, "tp_theoretical_left_or_right": 97},
            "right+echo": {"tp": 40, "fp": 7, "tn": 5, "fn": 47, "tp_left_or_right": 53,
                           "tp_theoretical": 95, "tp_theoretical_left_or_right": 97},
            "stereo": {"tp": 13, "fp": 7, "tn": 30, "fn": 50, "tp_left_or_right": 13,
                       "tp_theoretical": 69, "tp_theoretical_left_or_right": 69},
        },
        "conditions": "pool, 14 cm pipe; Table 1: four AUV positions held still, a few seconds "
        "each; Table 2: 150 images per camera of a random search path, judged by eye",
    },
    "seed001": {
        # Table 1: one image (its confusion matrix, Figure 8: TP 583, FP 20, FN 15,
        # TN 118918). Precision, recall and F1 follow from those counts; IoU and Dice do not
        # (from the counts: IoU 94.34 %, Dice = F1 = 97.08 %), though they agree with each
        # other (IoU = Dice / (2 - Dice)).
        "table1": {"f1": 97.08, "precision": 96.68, "recall": 97.49, "iou": 96.49,
                   "dice": 98.22},
        # Table 2: 18 snapshots; these are the means of its columns, computed here.
        "table2_mean": {"precision": 93.84, "recall": 91.20, "f1": 92.21, "snapshots": 18},
        # Section 7 (Conclusions): "a high detection F1 score of 92.29%, with an average
        # deviation of only 5.27 pixels from the riser centerline". Neither figure is in a
        # table: 92.29 is not the mean of Table 2's F1 column (92.21); 5.27 px summarises
        # Figure 9 (18 snapshots, "values ranging from 0 to 23 pixels"), whose data the text
        # does not give.
        "conclusions": {"f1": 92.29, "centreline_mean_px": 5.27},
        "conditions": "UUV Simulator (Gazebo), riser seen from the side, 400x300 camera",
    },
}

#: Issue 5's done-when targets that ``pipetrack eval`` measures.
GOALS = {
    "position_mean_m": 0.015,
    "position_spread_m": 0.03,
    "angle_mean_deg": 0.3,
    "angle_spread_deg": 1.0,
    "tp_of_visible": 0.95,
    "fp": 0.01,
    "centreline_mean_px": 1.5,
    "edge_f1": 0.97,
}

#: Per frame: (dy_m, dz_m, dtheta_deg, dphi_deg) of the localized axis at x = 1 m against
#: truth, or None when nothing was localized (or the line never crosses x = 1 m).
Errors = tuple[float, float, float, float] | None


@dataclass(frozen=True, slots=True)
class Evaluation:
    """An evaluated recording.

    :param summary: the ``--json`` object (:mod:`companion.evaluation.cli` lists its keys).
    :param errors: detector -> IMU mode -> method -> per frame :data:`Errors`.
    :param centre_deviation_px: detector -> camera -> per frame centre line deviation (px),
        None where there was no detection or no true centre line.
    :param t_s: the frames' capture times, s.
    """

    summary: dict[str, Any]
    errors: dict[str, dict[str, dict[str, list[Errors]]]]
    centre_deviation_px: dict[str, dict[str, list[float | None]]]
    t_s: list[float]


def _detectors(recording: Recording) -> dict[str, dict[str, Detector]]:
    from companion.perception import PipetrackDetector
    from companion.perception.seed000 import Seed000Detector
    from companion.perception.seed001 import Seed001Detector

    names = [c for c in CAMERAS if c in recording.rig.cameras]
    return {
        "seed000": {n: Seed000Detector() for n in names},
        "seed001": {n: Seed001Detector() for n in names},
        # As PipeFollower builds them; it filters by the configured confidence afterwards.
        "pipetrack": {n: PipetrackDetector(recording.rig.cameras[n].camera) for n in names},
    }


def _localize_all(
    localizer: Localizer,
    dets: dict[str, Detection | None],
    range_m: float | None,
    roll_rad: float,
    pitch_rad: float,
) -> dict[str, Localization | None]:
    """Every method of :data:`METHODS` on one frame's detections."""
    left, right = dets.get("left"), dets.get("right")

    def loc(use: dict[str, Detection | None], r: float | None, method: str) -> Localization | None:
        return localizer.localize(
            use, range_m=r, roll_rad=roll_rad, pitch_rad=pitch_rad, method=method  # type: ignore[arg-type]
        )

    out: dict[str, Localization | None] = {m: None for m in METHODS}
    has_echo = range_m is not None and localizer.rig.echosounder is not None
    if left is not None and right is not None:
        out["stereo"] = loc({"left": left, "right": right}, None, "stereo")
    for name, det in (("left", left), ("right", right)):
        if det is None:
            continue
        if has_echo:
            out[f"{name}+echo"] = loc({name: det}, range_m, "mono-echo")
        out[f"{name}+diameter"] = loc({name: det}, None, "mono-diameter")
    seen = [n for n, d in (("left", left), ("right", right)) if d is not None]
    if seen:
        out["fused"] = loc({"left": left, "right": right}, range_m, "fused")
    # "auto" as Localizer.localize orders it, from the results above (the same calls).
    order = []
    if len(seen) == 2 or (seen and has_echo):
        order.append("fused")
    order.append("stereo")
    if seen:
        order += [f"{seen[0]}+echo", f"{seen[0]}+diameter"]
    out["auto"] = next((out[m] for m in order if out[m] is not None), None)
    return out


def _frame_errors(loc: Localization | None, truth: Any) -> Errors:
    from companion.geometry.lines import DegenerateGeometryError

    if loc is None:
        return None
    try:
        est = loc.line.summary_at(1.0)
    except DegenerateGeometryError:  # parallel to the x = 1 m plane: no crossing to compare
        return None
    return (
        est.y_m - truth.y_m,
        est.z_m - truth.z_m,
        wrap_deg(est.theta_deg - truth.theta_deg),
        wrap_deg(est.phi_deg - truth.phi_deg),
    )


def _edge_curve(edge: EdgeLine, camera: PinholeCamera) -> NDArray[np.float64]:
    """A detected edge line as a pixel polyline: the edge as the detector saw it when it
    reports that (``polyline_px``: its samples along the whole visible edge, following a bend
    or the lens), else the straight segment between its end points, or, for a detector that
    fitted it in undistorted coordinates (``points_norm`` given), that straight line's image
    through the lens distortion, sampled every ~2 px."""
    import numpy as np

    if edge.polyline_px is not None and len(edge.polyline_px) >= 2:
        return np.asarray(edge.polyline_px, dtype=np.float64)
    ends = np.array([edge.p0_px, edge.p1_px], dtype=np.float64)
    if edge.points_norm is None:
        return ends
    n0, n1 = camera.pixels_to_normalized(ends)
    n = max(2, int(math.ceil(float(np.hypot(*(n1 - n0))) * camera.fx / 2.0)) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    return np.asarray(camera.normalized_to_pixels(n0[None, :] * (1.0 - t) + n1[None, :] * t))


def _edge_pixels(
    lines: Sequence[NDArray[np.float64] | None], width: int, height: int
) -> NDArray[np.int64]:
    import numpy as np

    parts = [rasterize_polyline(p, width, height) for p in lines if p is not None and len(p)]
    if not parts:
        return np.zeros((0, 2), dtype=np.int64)
    px = np.vstack(parts)
    keys = np.unique(px[:, 1] * width + px[:, 0])
    return np.column_stack([keys % width, keys // width])


def _stats(values: Sequence[float]) -> dict[str, float | int | None]:
    import numpy as np

    if not values:
        return {"mean": None, "median": None, "max": None, "n": 0}
    a = np.asarray(values)
    return {"mean": float(a.mean()), "median": float(np.median(a)), "max": float(a.max()),
            "n": len(a)}


def _table1(errors: Sequence[Errors]) -> dict[str, Any]:
    """Seed 000 Table 1 of one method: position (m) and angle (deg) mean and spread."""
    kept = [e for e in errors if e is not None]
    pos = mean_and_spread([(e[0], e[1]) for e in kept])
    ang = mean_and_spread([(e[2], e[3]) for e in kept])

    def part(ms: Any, unit: str) -> dict[str, Any] | None:
        if ms is None:
            return None
        return {
            f"mean_{unit}": list(ms.mean),
            f"mean_norm_{unit}": ms.mean_norm,
            f"spread_{unit}": None if ms.spread is None else list(ms.spread),
        }

    return {"n": len(kept), "position": part(pos, "m"), "angle": part(ang, "deg")}


@dataclass(frozen=True, slots=True)
class _FrameTruth:
    """What every detector's evaluation of one frame needs, computed once."""

    truth: Any  # PipeSummary of the true axis at x = 1 m
    any_visible: bool
    truth_px: dict[str, NDArray[np.int64]]
    #: The true edge pixels where the edge shows (:func:`edge_step_snr`); None without the
    #: renderer's masks.
    truth_shown_px: dict[str, NDArray[np.int64]] | None
    midlines: dict[str, NDArray[np.float64] | None]
    roll_pitch_rad: tuple[float, float]


@dataclass(slots=True)
class _DetectorRun:
    """One detector's results over a recording (filled frame by frame)."""

    errors: dict[str, dict[str, list[Errors]]]
    outcomes: dict[str, dict[str, list[Outcome]]]
    either_echo_tp: dict[str, list[bool]]
    counts: dict[str, EdgeCounts]
    #: Against the true edge pixels that show only (for their recall).
    counts_shown: dict[str, EdgeCounts]
    f1_per_image: dict[str, list[float]]
    centre_dev: dict[str, list[float | None]]
    axis_dev: dict[str, list[float]]
    detected: dict[str, int]


@dataclass(frozen=True, slots=True)
class _Job:
    recording: Recording
    frames: tuple[_FrameTruth, ...]
    window_px: int
    min_confidence: float
    min_plane_angle_deg: float
    tracking: TrackingConfig


#: The job a forked worker evaluates: set by :func:`evaluate` before the pool forks, so the
#: workers inherit the recording instead of receiving a pickled copy of every image.
_JOB: _Job | None = None


def _run_detector_in_worker(name: str) -> tuple[str, _DetectorRun]:
    assert _JOB is not None
    return name, _run_detector(_JOB, name)


def _run_detector(job: _Job, name: str) -> _DetectorRun:
    """Detect, localize by every method (IMU on and off) and score one detector's frames."""
    from companion.localization import Localizer
    from companion.sim.lockstep import TP_ANGLE_DEG, TP_POSITION_M
    from companion.tracking.projection import confirmed

    recording = job.recording
    rig = recording.rig
    localizer = Localizer(rig, min_plane_angle_deg=job.min_plane_angle_deg)
    detectors = _detectors(recording)[name]
    cams = [c for c in CAMERAS if c in rig.cameras]
    camera = {c: rig.cameras[c].camera for c in cams}
    w, h = recording.width_px, recording.height_px
    run = _DetectorRun(
        errors={m: {k: [] for k in METHODS} for m in IMU_MODES},
        outcomes={m: {k: [] for k in METHODS} for m in IMU_MODES},
        either_echo_tp={m: [] for m in IMU_MODES},
        counts={c: EdgeCounts() for c in cams},
        counts_shown={c: EdgeCounts() for c in cams},
        f1_per_image={c: [] for c in cams},
        centre_dev={c: [] for c in cams},
        axis_dev={c: [] for c in cams},
        detected={c: 0 for c in cams},
    )
    hints = _TrackHints(job, cams) if name == "pipetrack" else None
    for s, ft in zip(recording.samples, job.frames, strict=True):
        dets: dict[str, Detection | None] = {}
        expected = hints.expected(s, ft) if hints is not None else {}
        for c in cams:
            det = detectors[c].detect(s.images[c], expected=expected.get(c))
            if name == "pipetrack" and det is not None and det.confidence < job.min_confidence:
                det = None  # as PipeFollower.on_frames filters them
            dets[c] = det
        if hints is not None:
            dets = confirmed(dets)  # as PipeFollower.on_frames keeps them
        for c in cams:
            det = dets[c]
            run.detected[c] += det is not None
            curves = [] if det is None else [_edge_curve(e, camera[c]) for e in det.edges]
            det_px = _edge_pixels(curves, w, h)
            truth_px = ft.truth_px[c]
            if len(det_px) or len(truth_px):
                cnt = match_edge_pixels(det_px, truth_px, job.window_px)
                run.counts[c] = run.counts[c] + cnt
                if ft.truth_shown_px is not None:
                    shown = match_edge_pixels(det_px, ft.truth_shown_px[c], job.window_px)
                    run.counts_shown[c] = run.counts_shown[c] + shown
                if len(truth_px):
                    run.f1_per_image[c].append(edge_scores(cnt).f1 or 0.0)
            dev = None
            mid = ft.midlines[c]
            det_mid = None if det is None else edge_midline_px(curves[0], curves[1])
            if det_mid is not None and len(det_mid) >= 2 and mid is not None:
                dev = centreline_deviation_px(det_mid, mid)
                axis_px = s.centre_px.get(c)
                if axis_px is not None and len(axis_px):
                    a = centreline_deviation_px(det_mid, axis_px)
                    if a is not None:
                        run.axis_dev[c].append(a)
            run.centre_dev[c].append(dev)
        for mode in IMU_MODES:
            roll, pitch = ft.roll_pitch_rad if mode == "on" else (0.0, 0.0)
            locs = _localize_all(localizer, dets, s.range_m, roll, pitch)
            good: dict[str, bool] = {}
            for m in METHODS:
                e = _frame_errors(locs[m], ft.truth)
                run.errors[mode][m].append(e)
                correct = e is not None and localization_correct(
                    math.hypot(e[0], e[1]), e[2], e[3],
                    position_tol_m=TP_POSITION_M, angle_tol_deg=TP_ANGLE_DEG,
                )
                outcome = classify_frame(ft.any_visible, locs[m] is not None, correct)
                run.outcomes[mode][m].append(outcome)
                good[m] = outcome == "tp"
            run.either_echo_tp[mode].append(good["left+echo"] or good["right+echo"])
            if mode == "on" and hints is not None:
                hints.update(s, locs["auto"])
    return run


class _TrackHints:
    """The service's track, run over the pass for the ``pipetrack`` detector: where it
    predicts the pipe in each image is given to the detectors, as
    :meth:`companion.follower.PipeFollower.on_frames` gives it. The track is updated with the
    frame's ``auto`` localization (IMU on) and carried between frames with the vehicle's
    recorded motion (the service takes it from the autopilot's velocity and the IMU's yaw)."""

    def __init__(self, job: _Job, cams: list[str]) -> None:
        from companion.tracking import PipeTracker

        self.rig = job.recording.rig
        self.sizes = {c: (job.recording.width_px, job.recording.height_px) for c in cams}
        self.tracker = PipeTracker.from_config(job.tracking)
        self._last: StereoSample | None = None

    def expected(self, s: StereoSample, ft: _FrameTruth) -> Mapping[str, Expectation]:
        """Carry the track to ``s`` and project it (nothing while there is no live track)."""
        import math

        import numpy as np

        from companion.geometry.frames import R_level_body, R_world_level
        from companion.tracking import VehicleMotion
        from companion.tracking.projection import track_expectations

        last = self._last
        if last is not None and last.position_ned_m is not None and s.position_ned_m is not None:
            moved = R_world_level(last.yaw_rad).T @ (s.position_ned_m - last.position_ned_m)
            turn = math.remainder(s.yaw_rad - last.yaw_rad, 2.0 * math.pi)
            self.tracker.predict(s.t_s, VehicleMotion(np.asarray(moved), turn))
        else:
            self.tracker.predict(s.t_s, VehicleMotion(np.zeros(3), 0.0))
        self._last = s
        R = R_level_body(*ft.roll_pitch_rad)
        return track_expectations(self.tracker, s.t_s, self.rig, R, self.sizes)

    def update(self, s: StereoSample, loc: Localization | None) -> None:
        if loc is not None:
            self.tracker.update(s.t_s, loc.line, loc.covariance)


def evaluate(
    recording: Recording,
    *,
    window_px: int = DEFAULT_WINDOW_PX,
    config: ServiceConfig | None = None,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Evaluation:
    """Run the detectors and methods over ``recording`` and score them (module docstring).

    :param window_px: half size of seed 001's sliding window, px.
    :param config: the service configuration (``perception.min_confidence``,
        ``localization.min_plane_angle_deg``); None takes the defaults.
    :param workers: processes evaluating the detectors side by side (forked, each on one
        OpenCV thread; the results do not depend on it); None: one per detector, at most
        one per CPU; 1 evaluates them in this process (on OpenCV's threads).
    :param progress: called with (detectors done, detectors).
    :raises ValueError: for a negative window or fewer than one worker.
    """
    import multiprocessing
    import os

    import numpy as np

    from companion.config import load_service_config
    from companion.geometry.lines import PipeLine
    from companion.sim.lockstep import TP_ANGLE_DEG, TP_POSITION_M

    global _JOB
    if window_px < 0:
        raise ValueError(f"window_px must be >= 0, got {window_px}")
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    cfg = config if config is not None else load_service_config(None)
    rig = recording.rig
    min_conf = cfg.perception.min_confidence
    cams = [c for c in CAMERAS if c in rig.cameras]
    w, h = recording.width_px, recording.height_px
    n = len(recording.samples)

    frames = []
    visible_flags: list[bool] = []
    vis_cam = {c: 0 for c in cams}
    both = 0
    att_err: list[tuple[float, float]] = []
    range_err: list[float] = []
    frames_without_imu = 0
    for s in recording.samples:
        vis = {c: recording.visible(s, c) for c in cams}
        visible_flags.append(any(vis.values()))
        both += all(vis.values())
        for c in cams:
            vis_cam[c] += vis[c]
        if s.imu_roll_rad is None or s.imu_pitch_rad is None:
            frames_without_imu += 1
            imu_rp = (0.0, 0.0)  # as PipeFollower does without an attitude
        else:
            imu_rp = (s.imu_roll_rad, s.imu_pitch_rad)
            att_err.append((wrap_deg(math.degrees(s.imu_roll_rad - s.roll_rad)),
                            wrap_deg(math.degrees(s.imu_pitch_rad - s.pitch_rad))))
        if s.range_m is not None and s.true_range_m is not None:
            range_err.append(s.range_m - s.true_range_m)
        truth_px, midlines = {}, {}
        shown: dict[str, NDArray[np.int64]] | None = {} if s.masks is not None else None
        for c in cams:
            pair = s.edges_px.get(c)
            truth_px[c] = _edge_pixels(pair if pair is not None else (), w, h)
            if shown is not None and s.masks is not None:
                snr = edge_step_snr(s.images[c], s.masks[c], truth_px[c])
                shown[c] = truth_px[c][snr >= VISIBLE_EDGE_SNR]
            midlines[c] = (
                edge_midline_px(pair[0], pair[1])
                if pair is not None and pair[0] is not None and pair[1] is not None
                else None
            )
        frames.append(_FrameTruth(
            PipeLine.make(s.truth_point_level_m, s.truth_direction_level).summary_at(1.0),
            any(vis.values()), truth_px, shown, midlines, imu_rp,
        ))
    job = _Job(recording, tuple(frames), window_px, min_conf,
               cfg.localization.min_plane_angle_deg, cfg.tracking)
    n_workers = workers if workers is not None else min(len(DETECTORS), os.cpu_count() or 1)
    runs: dict[str, _DetectorRun] = {}
    if n_workers > 1 and "fork" in multiprocessing.get_all_start_methods():
        import cv2

        # One OpenCV thread per worker, set before the fork: the workers are the parallelism,
        # and reconfiguring OpenCV's thread pool inside a forked child deadlocks.
        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        _JOB = job
        try:
            with multiprocessing.get_context("fork").Pool(min(n_workers, len(DETECTORS))) as pool:
                for name, run in pool.imap_unordered(_run_detector_in_worker, DETECTORS):
                    runs[name] = run
                    if progress is not None:
                        progress(len(runs), len(DETECTORS))
        finally:
            _JOB = None
            cv2.setNumThreads(threads)  # a process-global setting: leave it as found
    else:
        for name in DETECTORS:
            runs[name] = _run_detector(job, name)
            if progress is not None:
                progress(len(runs), len(DETECTORS))

    def pct(x: int) -> float:
        return x / n if n else 0.0

    possible = {}
    for m, need in METHOD_CAMERAS.items():
        ok = [
            (all if need else any)(recording.visible(s, c) for c in (need or cams) if c in cams)
            for s in recording.samples
        ]
        possible[m] = pct(sum(ok))

    det_out: dict[str, Any] = {}
    for d in DETECTORS:
        run = runs[d]
        edges = {}
        total = EdgeCounts()
        total_shown = EdgeCounts()
        for c in cams:
            total = total + run.counts[c]
            total_shown = total_shown + run.counts_shown[c]
        for c, cnt in [*((c, run.counts[c]) for c in cams), ("all", total)]:
            sc = edge_scores(cnt)
            cs = run.counts_shown[c] if c != "all" else total_shown
            # The detected side as scored against the whole silhouette, the true side only
            # where the edge shows: precision as above, recall over the shown pixels.
            sc_shown = edge_scores(EdgeCounts(cnt.detected_px, cs.truth_px,
                                              cnt.detected_matched_px, cs.truth_matched_px))
            per = run.f1_per_image[c] if c != "all" else [f for cc in cams
                                                          for f in run.f1_per_image[cc]]
            edges[c] = {
                "precision": sc.precision, "recall": sc.recall, "f1": sc.f1, "iou": sc.iou,
                "dice": sc.dice, "f1_mean_per_image": float(np.mean(per)) if per else None,
                "images": len(per), "detected_px": cnt.detected_px, "truth_px": cnt.truth_px,
                "detected_matched_px": cnt.detected_matched_px,
                "truth_matched_px": cnt.truth_matched_px,
                # Not a seed metric: the true edge pixels whose edge shows in the image
                # (edge_step_snr >= VISIBLE_EDGE_SNR), their share, the recall over them, and
                # the F1 of that recall with the precision above. None without masks.
                "shown": None if not recording.has_masks else {
                    "truth_px": cs.truth_px,
                    "share": cs.truth_px / cnt.truth_px if cnt.truth_px else None,
                    "recall": sc_shown.recall,
                    "f1": sc_shown.f1,
                },
            }
        centre = {}
        for c in [*cams, "all"]:
            group = cams if c == "all" else [c]
            vals = [v for cc in group for v in run.centre_dev[cc] if v is not None]
            ax = [v for cc in group for v in run.axis_dev[cc]]
            stats = _stats(vals)
            centre[c] = {
                "mean_px": stats["mean"], "median_px": stats["median"], "max_px": stats["max"],
                "frames": stats["n"], "visible_frames": sum(vis_cam[cc] for cc in group),
                "vs_projected_axis_mean_px": float(np.mean(ax)) if ax else None,
            }
        imu_out: dict[str, Any] = {}
        for mode in IMU_MODES:
            methods_out = {}
            for m in METHODS:
                tab2 = detection_table(run.outcomes[mode][m], visible_flags)
                tab2["possible"] = possible[m]
                inliers = [e for e, o in zip(run.errors[mode][m], run.outcomes[mode][m],
                                             strict=True) if o == "tp"]
                methods_out[m] = {"table1": _table1(run.errors[mode][m]),
                                  "table1_true_positives": _table1(inliers), "table2": tab2}
            imu_out[mode] = {
                "methods": methods_out,
                "tp_left_or_right_echo": pct(sum(run.either_echo_tp[mode])),
            }
        det_out[d] = {
            "detection_rate": {c: pct(run.detected[c]) for c in cams},
            "edges": edges,
            "centreline": centre,
            "imu": imu_out,
        }

    summary: dict[str, Any] = {
        "scenario": recording.scenario,
        "seed": recording.seed,
        "frames": n,
        "rate_hz": recording.rate_hz,
        "width": w,
        "height": h,
        "cameras": cams,
        "pipe_diameter_m": rig.pipe_diameter_m,
        "pass": None if recording.pass_spec is None else _pass_dict(recording),
        "time_offset_s": recording.time_offset_s,
        "camera_clock_offset_s": recording.camera_clock_offset_s,
        "tolerances": {
            "tp_position_m": TP_POSITION_M,
            "tp_angle_deg": TP_ANGLE_DEG,
            "edge_window_px": window_px,
            "visible_min_px": recording.visible_min_px,
            "min_confidence": min_conf,
        },
        "visible": {**{c: pct(vis_cam[c]) for c in cams}, "any": pct(sum(visible_flags)),
                    "both": pct(both)},
        "wire": {
            "imu": {**_health(recording.imu_health), "samples": len(recording.attitude),
                    "frames_without_attitude": frames_without_imu,
                    "roll_error_rms_deg": _rms([a[0] for a in att_err]),
                    "pitch_error_rms_deg": _rms([a[1] for a in att_err])},
            "echo": {**_health(recording.echo_health), "samples": len(recording.ranges),
                     "no_echo": sum(r.range_m is None for r in recording.ranges),
                     "frames_with_range": sum(s.range_m is not None for s in recording.samples),
                     "range_error_rms_m": _rms(range_err)},
        },
        "detectors": det_out,
        "paper": PAPER,
    }
    summary["done_when"] = _done_when(summary)
    return Evaluation(
        summary,
        {d: runs[d].errors for d in DETECTORS},
        {d: runs[d].centre_dev for d in DETECTORS},
        [s.t_s for s in recording.samples],
    )


def _rms(values: Sequence[float]) -> float | None:
    return math.sqrt(sum(v * v for v in values) / len(values)) if values else None


def _health(h: dict[str, object]) -> dict[str, object]:
    keys = ("bytes_in", "frames", "checksum_errors", "dropped_lines", "resyncs")
    return {k: h.get(k) for k in keys}


def _pass_dict(recording: Recording) -> dict[str, Any]:
    import dataclasses

    assert recording.pass_spec is not None
    return dataclasses.asdict(recording.pass_spec)


def _done_when(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """Issue 5's done-when figures that the evaluation measures: ``pipetrack`` detector, IMU
    on, ``fused`` method (the centre line and F1: ``pipetrack``, both cameras)."""
    ours = summary["detectors"]["pipetrack"]
    fused = ours["imu"]["on"]["methods"]["fused"]
    t1, t2 = fused["table1"], fused["table2"]
    pos, ang = t1["position"], t1["angle"]

    def spread_max(part: dict[str, Any] | None, key: str) -> float | None:
        if part is None or part[key] is None:
            return None
        return float(max(part[key]))

    condition = summary["scenario"] == "turbid" and (summary["width"], summary["height"]) == (
        400, 300)
    rows = [
        ("fused position mean <= 1.5 cm at x = 1 m", "position_mean_m",
         None if pos is None else pos["mean_norm_m"], "<=", True),
        ("fused position spread <= 3 cm", "position_spread_m", spread_max(pos, "spread_m"),
         "<=", True),
        ("fused angle mean <= 0.3 deg", "angle_mean_deg",
         None if ang is None else ang["mean_norm_deg"], "<=", True),
        ("fused angle spread <= 1 deg", "angle_spread_deg", spread_max(ang, "spread_deg"),
         "<=", True),
        ("TP >= 95 % of the frames with the pipe visible in a camera", "tp_of_visible",
         t2["tp_of_visible"] if t2["visible_frames"] else None, ">=", True),
        ("FP <= 1 % of the frames", "fp", t2["fp"], "<=", True),
        ("centreline deviation <= 1.5 px mean (turbid water, 400x300)", "centreline_mean_px",
         ours["centreline"]["all"]["mean_px"], "<=", condition),
        ("edge F1 >= 0.97", "edge_f1", ours["edges"]["all"]["f1"], ">=", True),
    ]
    centre = ours["centreline"]["all"]
    notes = {
        "centreline_mean_px": f"over the {centre['frames']} of {centre['visible_frames']} images "
        f"with the pipe in view that had a detection",
        "tp_of_visible": f"{t2['visible_frames']} frames with the pipe visible",
        "position_mean_m": f"{t1['n']} localized frames",
    }
    shown = ours["edges"]["all"]["shown"]
    if shown is not None and shown["share"] is not None:
        notes["edge_f1"] = (
            f"{100 * shown['share']:.1f} % of the true edge pixels show in the image; over "
            f"those, recall {_f(shown['recall'], '.4f')} and F1 {_f(shown['f1'], '.4f')}"
        )
    out = []
    for goal, key, measured, op, applies in rows:
        target = GOALS[key]
        holds = None if measured is None else (
            measured <= target if op == "<=" else measured >= target)
        out.append({"goal": goal, "key": key, "target": target, "measured": measured,
                    "holds": holds, "applies": applies, "note": notes.get(key, "")})
    return out


# --- text ---------------------------------------------------------------------------------


def _f(x: float | None, spec: str, scale: float = 1.0) -> str:
    """``x * scale`` formatted by ``spec``; a missing value is "-", as wide as ``spec``."""
    if x is None:
        width = "".join(ch for ch in spec.split(".")[0] if ch.isdigit())
        return "-".rjust(int(width) if width else 1)
    return format(scale * x, spec)


def _pair(v: Sequence[float] | None, spec: str, scale: float = 1.0) -> str:
    if v is None:
        return "-"
    return f"({format(scale * v[0], spec)}, {format(scale * v[1], spec)})"


def format_text(summary: dict[str, Any]) -> str:
    """The report as text: our figures with the papers' beside them."""
    lines: list[str] = []
    w = lines.append
    s = summary
    w(f"pipetrack eval: scenario {s['scenario']}, seed {s['seed']}, {s['frames']} frames at "
      f"{s['rate_hz']:g} Hz ({s['frames'] / s['rate_hz']:.1f} s), {s['width']}x{s['height']}, "
      f"pipe {100 * s['pipe_diameter_m']:.0f} cm")
    p = s["pass"]
    if p is not None:
        w(f"pass: along the pipe at {_f(p['speed_mps'], '.2f')} m/s, standoff "
          f"{_f(p['standoff_m'], '.2f')} m above its top, sway +-{p['sway_m']:g} m about "
          f"{p['offset_m']:g} m to starboard, heave +-{p['heave_m']:g} m, yaw "
          f"+-{p['yaw_deg']:g} deg, roll +-{p['roll_deg']:g} deg, pitch +-{p['pitch_deg']:g} deg")
    v = s["visible"]
    cams = s["cameras"]
    w("pipe visible (>= {} px and an edge in view): {}, either {:.0%}, both {:.0%}".format(
        s["tolerances"]["visible_min_px"], ", ".join(f"{c} {v[c]:.0%}" for c in cams),
        v["any"], v["both"]))
    imu, echo = s["wire"]["imu"], s["wire"]["echo"]
    w(f"wire: IMU {imu['samples']} $VNYMR samples ({imu['checksum_errors']} checksum errors), "
      f"roll/pitch at the frames vs truth rms {_f(imu['roll_error_rms_deg'], '.3f')}/"
      f"{_f(imu['pitch_error_rms_deg'], '.3f')} deg; echo {echo['samples']} readings "
      f"({echo['no_echo']} no echo), range vs truth rms "
      f"{_f(echo['range_error_rms_m'], '.1f', 100.0)} cm; camera clock "
      f"{s['camera_clock_offset_s']:+.3f} s ahead of the IMU, compensated "
      f"{s['time_offset_s']:+.3f} s")
    tol = s["tolerances"]
    paper0 = s["paper"]["seed000"]

    w("")
    w("Seed 000 Table 1: error of the localized axis at x = 1 m (level frame) against truth, all "
      "localized frames; mean (y, z) and its length |mu|, spread = sqrt(eig(cov)) ascending")
    head = (f"{'detector':<10} {'method':<15} {'IMU':<4} {'n':>4} {'|mu| cm':>8} "
            f"{'mu (y, z) cm':>18} {'sigma cm':>16} {'|mu| deg':>8} {'mu (th, ph) deg':>18} "
            f"{'sigma deg':>14}")
    w(head)
    for m, r in paper0["table1"].items():
        w(f"{'paper':<10} {m:<15} {'':<4} {'':>4} {r['mean_norm_cm']:8.1f} "
          f"{_pair(r['mean_cm'], '+6.1f'):>18} {_pair(r['spread_cm'], '5.1f'):>16} "
          f"{r['angle_mean_norm_deg']:8.2f} {_pair(r['angle_mean_deg'], '+6.2f'):>18} "
          f"{_pair(r['angle_spread_deg'], '4.1f'):>14}")
    for d, dr in s["detectors"].items():
        for m in METHODS:
            for mode in IMU_MODES:
                t1 = dr["imu"][mode]["methods"][m]["table1"]
                pos, ang = t1["position"], t1["angle"]
                label_d = d if (m == METHODS[0] and mode == "on") else ""
                label_m = m if mode == "on" else ""
                w(f"{label_d:<10} {label_m:<15} {mode:<4} {t1['n']:4d} "
                  f"{_f(pos and pos['mean_norm_m'], '8.1f', 100.0)} "
                  f"{_pair(pos and pos['mean_m'], '+6.1f', 100.0):>18} "
                  f"{_pair(pos and pos['spread_m'], '5.1f', 100.0):>16} "
                  f"{_f(ang and ang['mean_norm_deg'], '8.2f')} "
                  f"{_pair(ang and ang['mean_deg'], '+6.2f'):>18} "
                  f"{_pair(ang and ang['spread_deg'], '4.1f'):>14}")

    w("")
    w(f"Seed 000 Table 2, % of all frames: TP = pipe visible in a camera and localized within "
      f"{100 * tol['tp_position_m']:.0f} cm and {tol['tp_angle_deg']:g} deg at x = 1 m; FP = "
      f"localized but wrong, or not visible; TN = not visible, nothing; FN = visible, nothing. "
      f"TP/vis = TP over the visible frames; possible = frames where the method's cameras see "
      f"the pipe (the paper's 'theoretically')")
    w(f"{'detector':<10} {'method':<15} {'IMU':<4} {'TP':>6} {'FP':>6} {'TN':>6} {'FN':>6} "
      f"{'TP/vis':>7} {'possible':>8}")
    for m, r in paper0["table2"].items():
        w(f"{'paper':<10} {m:<15} {'':<4} {r['tp']:6.1f} {r['fp']:6.1f} {r['tn']:6.1f} "
          f"{r['fn']:6.1f} {'-':>7} {r['tp_theoretical']:8.1f}")
    w(f"{'paper':<10} {'left|right+echo':<15} {'':<4} {53.0:6.1f}")
    for d, dr in s["detectors"].items():
        for m in METHODS:
            for mode in IMU_MODES:
                t2 = dr["imu"][mode]["methods"][m]["table2"]
                label_d = d if (m == METHODS[0] and mode == "on") else ""
                label_m = m if mode == "on" else ""
                w(f"{label_d:<10} {label_m:<15} {mode:<4} {100 * t2['tp']:6.1f} "
                  f"{100 * t2['fp']:6.1f} {100 * t2['tn']:6.1f} {100 * t2['fn']:6.1f} "
                  f"{100 * t2['tp_of_visible']:7.1f} {100 * t2['possible']:8.1f}")
        for mode in IMU_MODES:
            w(f"{'':<10} {'left|right+echo' if mode == 'on' else '':<15} {mode:<4} "
              f"{100 * dr['imu'][mode]['tp_left_or_right_echo']:6.1f}")

    paper1 = s["paper"]["seed001"]
    w("")
    w(f"Seed 001 Table 1 and Figure 9: edge pixels of the detected lines against the true "
      f"silhouette edges, matched within a +-{tol['edge_window_px']} px window (%, all images "
      f"pooled; F1/img: mean over images); centre line deviation from the true edges' midline, "
      f"px, over the frames with a detection")
    w(f"{'detector':<10} {'camera':<24} {'prec':>6} {'recall':>6} {'F1':>6} {'IoU':>6} "
      f"{'Dice':>6} {'F1/img':>6} {'dev mean':>8} {'median':>6} {'max':>6} {'frames':>7} "
      f"{'vs axis':>7}")
    t = paper1["table1"]
    w(f"{'paper':<10} {'Table 1 (one image)':<24} {t['precision']:6.2f} {t['recall']:6.2f} "
      f"{t['f1']:6.2f} {t['iou']:6.2f} {t['dice']:6.2f}")
    t = paper1["table2_mean"]
    w(f"{'paper':<10} {'Table 2 (18 snap, means)':<24} {t['precision']:6.2f} "
      f"{t['recall']:6.2f} {t['f1']:6.2f} {'':>6} {'':>6} {t['f1']:6.2f}")
    t = paper1["conclusions"]
    w(f"{'paper':<10} {'conclusions':<24} {'':>6} {'':>6} {t['f1']:6.2f} {'':>6} {'':>6} "
      f"{'':>6} {t['centreline_mean_px']:8.2f} {'':>6} {'23':>6} {'18':>7}")
    for d, dr in s["detectors"].items():
        for c in [*cams, "all"]:
            e, cl = dr["edges"][c], dr["centreline"][c]
            w(f"{d if c == cams[0] else '':<10} {c:<24} {_f(e['precision'], '6.2f', 100.0)} "
              f"{_f(e['recall'], '6.2f', 100.0)} {_f(e['f1'], '6.2f', 100.0)} "
              f"{_f(e['iou'], '6.2f', 100.0)} {_f(e['dice'], '6.2f', 100.0)} "
              f"{_f(e['f1_mean_per_image'], '6.2f', 100.0)} {_f(cl['mean_px'], '8.2f')} "
              f"{_f(cl['median_px'], '6.2f')} {_f(cl['max_px'], '6.1f')} "
              f"{cl['frames']:3d}/{cl['visible_frames']:<3d} "
              f"{_f(cl['vs_projected_axis_mean_px'], '7.2f')}")
    if any(dr["edges"]["all"]["shown"] for dr in s["detectors"].values()):
        w("")
        w(f"Not a seed metric: the true edge pixels where the edge shows in the image (the step "
          f"beside the silhouette >= {VISIBLE_EDGE_SNR:g} standard errors of the image noise), "
          f"their share of all true edge pixels, the recall over them, and its F1 with the "
          f"precision above (%)")
        w(f"{'detector':<10} {'camera':<24} {'shown':>6} {'recall':>6} {'F1':>6}")
        for d, dr in s["detectors"].items():
            for c in [*cams, "all"]:
                sh = dr["edges"][c]["shown"]
                if sh is None:
                    continue
                w(f"{d if c == cams[0] else '':<10} {c:<24} {_f(sh['share'], '6.2f', 100.0)} "
                  f"{_f(sh['recall'], '6.2f', 100.0)} {_f(sh['f1'], '6.2f', 100.0)}")

    w("")
    w("Issue 5 done-when, as measured here (pipetrack detector, IMU on, fused; the timing goal "
      "is `pipetrack bench perception`'s):")
    for row in s["done_when"]:
        verdict = "n/a" if row["holds"] is None else ("holds" if row["holds"] else "MISSED")
        if not row["applies"]:
            verdict += " (its condition is turbid water at 400x300; this run is not)"
        note = f"; {row['note']}" if row["note"] else ""
        w(f"  {row['goal']:<62} target {row['target']:<6g} measured "
          f"{_f(row['measured'], '.4g'):<8} {verdict}{note}")
    return "\n".join(lines) + "\n"


# --- plots ----------------------------------------------------------------------------------

#: One colour per method in the plots.
_COLOURS = {
    "stereo": "tab:red", "left+echo": "tab:blue", "right+echo": "tab:green",
    "left+diameter": "tab:purple", "right+diameter": "tab:olive", "fused": "black",
    "auto": "tab:orange",
}


def write_report(evaluation: Evaluation, out_dir: Path) -> list[Path]:
    """Write ``fig6_<detector>.png`` (seed 000 Figure 6: (y, z) and (theta, phi) errors per
    method, IMU on and off), ``fig9_centre_deviation.png`` (seed 001 Figure 9: centre line
    deviation per frame and detector) and ``summary.json`` into ``out_dir``.

    :returns: the files written.
    :raises OSError: when the directory or a file cannot be written.
    """
    import matplotlib

    matplotlib.use("Agg")  # headless: no display on the vehicle or in CI
    import matplotlib.pyplot as plt
    import numpy as np

    from companion.sim.report import write_json_atomic

    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    summary = evaluation.summary

    def limit(values: NDArray[np.float64], floor: float) -> float:
        # Robust limits: the seeds' outliers are metres off and would hide the rest.
        return max(floor, 1.3 * float(np.percentile(np.abs(values), 95))) if len(values) else 1.0

    for d in DETECTORS:
        fig, axes = plt.subplots(2, 2, figsize=(11, 9))
        for row, mode in enumerate(IMU_MODES):
            ax_p, ax_a = axes[row]
            all_p, all_a = [], []
            # "auto" mostly equals "fused": drawn first, so that fused (black, last) shows.
            for m in ("auto", *(k for k in METHODS if k not in ("auto", "fused")), "fused"):
                e = np.array([x for x in evaluation.errors[d][mode][m] if x is not None])
                if not len(e):
                    continue
                ax_p.plot(100 * e[:, 0], 100 * e[:, 1], ".", ms=3, color=_COLOURS[m], label=m)
                ax_a.plot(e[:, 2], e[:, 3], ".", ms=3, color=_COLOURS[m], label=m)
                all_p.append(100 * e[:, :2])
                all_a.append(e[:, 2:])
            for ax, vals, unit, name in ((ax_p, all_p, "cm", ("y", "z")),
                                         (ax_a, all_a, "deg", ("theta", "phi"))):
                lim = limit(np.vstack(vals) if vals else np.zeros((0, 2)),
                            2.0 if unit == "cm" else 0.5)
                ax.plot([0], [0], "o", mfc="none", mec="black", ms=10)  # truth
                ax.set_xlim(-lim, lim)
                ax.set_ylim(lim, -lim)  # z (phi) down is positive: plot it downwards
                ax.set_xlabel(f"{name[0]} error ({unit})")
                ax.set_ylabel(f"{name[1]} error ({unit}, down)")
                ax.set_title(f"IMU {mode}: {'position' if unit == 'cm' else 'angle'} at x = 1 m "
                             f"(truth: circle)")
                ax.grid(True, alpha=0.3)
                ax.set_aspect("equal")
            ax_p.legend(loc="upper right", fontsize=7, markerscale=3)
        fig.suptitle(f"{summary['scenario']}: {d} detector, errors against truth "
                     f"(seed 000 Figure 6)")
        written.append(_save(fig, out_dir / f"fig6_{d}.png", plt))

    cams = summary["cameras"]
    fig, axes = plt.subplots(len(cams), 1, figsize=(10, 3.2 * len(cams)), sharex=True,
                             squeeze=False)
    t = np.array(evaluation.t_s)
    for ax, c in zip(axes[:, 0], cams, strict=True):
        for d, colour in zip(DETECTORS, ("tab:red", "tab:blue", "black"), strict=True):
            series = evaluation.centre_deviation_px[d][c]
            dev = np.array([np.nan if x is None else x for x in series])
            ax.plot(t, dev, ".-", ms=3, lw=0.8, color=colour, label=d)
        ax.axhline(5.27, color="gray", ls="--", lw=1, label="seed 001 mean (5.27 px)")
        ax.set_ylabel(f"{c}: deviation (px)")
        ax.set_yscale("symlog", linthresh=2.0)  # linear to 2 px, logarithmic beyond
        ax.set_ylim(bottom=0.0)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(f"{summary['scenario']} ({summary['width']}x{summary['height']}): centre line "
                 f"deviation from the true midline per frame (seed 001 Figure 9)")
    written.append(_save(fig, out_dir / "fig9_centre_deviation.png", plt))

    path = out_dir / "summary.json"
    write_json_atomic(path, summary)
    written.append(path)
    return written


def _save(fig: Any, path: Path, plt: Any) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
