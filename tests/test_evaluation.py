"""``pipetrack eval`` (issue 5, items 3 and 6): the seeds' metrics, the recorded pass, the CLI.

Truth is independent of the code under test:

- metrics: hand-made cases whose answers follow from the definitions (the eigenvalues of a
  covariance built from symmetric points, pixel counts of lines drawn by hand, distances
  between lines worked out on paper), and seed 001's own confusion matrix;
- the pass and the recording: the scripted pose itself (closed-form sines), the pinhole
  scaling relation of pixel coordinates, a straight pipe's crossing of x = 1 m by hand;
- the end-to-end run: the renderer's exact truth, with loose bounds, and run-to-run identity.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.evaluation.cli import add_eval_parser
from companion.evaluation.metrics import (
    VISIBLE_EDGE_SNR,
    EdgeCounts,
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
from companion.evaluation.scenes import (
    PassSpec,
    ScenarioPass,
    attitude_at,
    axis_at_x1_level,
    parse_resolution,
    pass_pose,
    record_pass,
    scaled_rig,
)
from companion.geometry.rig import DEFAULT_RIG_PATH, load_rig
from drivers.imu import AttitudeSample

# ----------------------------------------------------------------------------- seed 000


def test_mean_and_spread_of_symmetric_points() -> None:
    """Points (+-a, 0) and (0, +-b) about an offset: the mean is the offset, and the sample
    covariance is diag(2 a^2 / 3, 2 b^2 / 3), so the spread is sqrt(2/3) (a, b)."""
    a, b, off = 3.0, 1.0, np.array([0.3, -0.4])
    pts = np.array([[a, 0.0], [-a, 0.0], [0.0, b], [0.0, -b]]) + off
    ms = mean_and_spread(pts)
    assert ms is not None and ms.n == 4
    assert ms.mean == pytest.approx((0.3, -0.4))
    assert ms.mean_norm == pytest.approx(0.5)
    assert ms.spread == pytest.approx((math.sqrt(2 / 3) * b, math.sqrt(2 / 3) * a))
    # The spread is "regardless of data set orientation": rotate the cloud about its mean.
    c, s = math.cos(0.7), math.sin(0.7)
    rotated = (pts - off) @ np.array([[c, -s], [s, c]]).T + off
    spread = mean_and_spread(rotated).spread  # type: ignore[union-attr]
    assert spread == pytest.approx(ms.spread)


def test_mean_and_spread_edge_cases() -> None:
    assert mean_and_spread([]) is None
    one = mean_and_spread([[1.0, 2.0]])
    assert one is not None and one.spread is None and one.mean_norm == pytest.approx(math.sqrt(5))
    # All errors along one line: one spread is zero (seed 000's mono-echo phi: "(0, 4.8)").
    flat = mean_and_spread([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    assert flat is not None and flat.spread == pytest.approx((0.0, 1.0))
    with pytest.raises(ValueError):
        mean_and_spread([[1.0, 2.0, 3.0]])
    with pytest.raises(ValueError):
        mean_and_spread([[1.0, math.nan]])


def test_wrap_deg() -> None:
    assert wrap_deg(350.0) == pytest.approx(-10.0)
    assert wrap_deg(-190.0) == pytest.approx(170.0)
    assert wrap_deg(180.0) == 180.0 and wrap_deg(-180.0) == 180.0
    assert wrap_deg(0.25) == 0.25


def test_table2_definitions() -> None:
    tol = {"position_tol_m": 0.10, "angle_tol_deg": 3.0}
    assert localization_correct(0.10, -3.0, 3.0, **tol)
    assert not localization_correct(0.1001, 0.0, 0.0, **tol)
    assert not localization_correct(0.0, 0.0, -3.01, **tol)
    assert classify_frame(True, True, True) == "tp"
    assert classify_frame(True, True, False) == "fp"  # visible but wrong
    assert classify_frame(False, True, True) == "fp"  # nothing to see, something localized
    assert classify_frame(False, False, False) == "tn"
    assert classify_frame(True, False, True) == "fn"
    outcomes = ["tp", "tp", "tp", "fp", "fn", "tn", "tn", "fn"]
    visible = [True, True, True, True, True, False, False, True]
    t = detection_table(outcomes, visible)  # type: ignore[arg-type]
    assert (t["tp"], t["fp"], t["tn"], t["fn"]) == (3 / 8, 1 / 8, 2 / 8, 2 / 8)
    assert t["visible_frames"] == 6 and t["tp_of_visible"] == pytest.approx(0.5)
    assert detection_table([], [])["tp"] == 0.0
    with pytest.raises(ValueError):
        detection_table(["tp"], [True, False])
    with pytest.raises(ValueError):
        detection_table(["xx"], [True])  # type: ignore[list-item]


# ----------------------------------------------------------------------------- seed 001


def test_rasterize_polyline_one_pixel_per_major_step() -> None:
    row = rasterize_polyline([[0.0, 0.0], [9.0, 0.0]], 20, 20)
    assert row.tolist() == [[u, 0] for u in range(10)]
    assert len(rasterize_polyline([[0.0, 0.0], [9.0, 9.0]], 20, 20)) == 10  # diagonal
    steep = rasterize_polyline([[2.0, 0.0], [5.0, 19.0]], 20, 20)
    assert len(steep) == 20 and sorted(steep[:, 1].tolist()) == list(range(20))
    # A line across the image and beyond: only the image's 20 columns.
    across = rasterize_polyline([[-50.0, 3.2], [70.0, 3.2]], 20, 20)
    assert across.tolist() == [[u, 3] for u in range(20)]
    assert rasterize_polyline([[-5.0, -5.0], [-1.0, -1.0]], 20, 20).shape == (0, 2)
    assert rasterize_polyline([[4.4, 5.6]], 20, 20).tolist() == [[4, 6]]
    # A polyline: two segments sharing a vertex count it once.
    assert len(rasterize_polyline([[0.0, 0.0], [5.0, 0.0], [5.0, 5.0]], 20, 20)) == 11
    with pytest.raises(ValueError):
        rasterize_polyline([[0.0, 0.0]], 0, 10)


def _column(u: int, v0: int, v1: int) -> np.ndarray:
    return np.array([[u, v] for v in range(v0, v1 + 1)], dtype=np.int64)


def test_edge_window_counts_by_hand() -> None:
    """Truth: column u = 10, rows 0..99. Detected: column 11, rows 0..49. Within +-2 px every
    detected pixel is matched, and the true pixels of rows 0..51 (row 51 is 2 rows from the
    detection's last); exactly (w = 0), nothing matches."""
    truth, det = _column(10, 0, 99), _column(11, 0, 49)
    c = match_edge_pixels(det, truth, 2)
    assert c == EdgeCounts(50, 100, 50, 52)
    s = edge_scores(c)
    assert s.precision == 1.0 and s.recall == pytest.approx(0.52)
    assert s.f1 == pytest.approx(2 * 0.52 / 1.52)
    assert s.dice == pytest.approx(102 / 150)
    assert s.iou == pytest.approx((102 / 150) / (2 - 102 / 150))
    exact = edge_scores(match_edge_pixels(det, truth, 0))
    assert exact.precision == 0.0 and exact.recall == 0.0 and exact.f1 == 0.0
    assert edge_scores(match_edge_pixels(det, truth, 1)).recall == pytest.approx(0.51)
    nothing = edge_scores(match_edge_pixels(np.zeros((0, 2), np.int64), truth, 2))
    assert nothing.precision is None and nothing.recall == 0.0 and nothing.f1 is None
    assert EdgeCounts(1, 2, 3, 4) + EdgeCounts(10, 20, 30, 40) == EdgeCounts(11, 22, 33, 44)
    with pytest.raises(ValueError):
        match_edge_pixels(det, truth, -1)


def test_a_detected_edge_is_scored_as_the_detector_reports_it() -> None:
    """An edge with its seen polyline is rasterised along that polyline (a bend the straight
    segment cannot follow scores as the bend); without one, along its straight segment."""
    from companion.evaluation.report import _edge_curve, _edge_pixels
    from companion.perception.base import EdgeLine

    camera = load_rig(DEFAULT_RIG_PATH).cameras["left"].camera
    # A bend: u = 100 for v in 0..50, then u = 100 + (v - 50) for v in 50..100.
    bend = np.array([[100.0, 0.0], [100.0, 50.0], [150.0, 100.0]])
    edge = EdgeLine(bend[:2], (100.0, 0.0), (100.0, 50.0), None, bend)
    px = _edge_pixels([_edge_curve(edge, camera)], 640, 480)
    assert len(px) == 51 + 50  # one pixel per row of each segment, the corner shared
    assert {(150, 100), (125, 75), (100, 0)} <= {tuple(p) for p in px.tolist()}
    straight = EdgeLine(bend[:2], (100.0, 0.0), (100.0, 50.0))
    px = _edge_pixels([_edge_curve(straight, camera)], 640, 480)
    assert {tuple(p) for p in px.tolist()} == {(100, v) for v in range(51)}


def test_seed001_table1_from_its_confusion_matrix() -> None:
    """Seed 001's Figure 8 counts (TP 583, FP 20, FN 15) as exact pixel sets give its Table 1
    precision, recall and F1; its IoU (96.49) and Dice (98.22) do not follow from them (for
    exact sets Dice equals F1, and IoU is 583 / 618)."""
    truth = np.vstack([_column(100, 0, 298), _column(160, 0, 298)])  # 598 true edge pixels
    det = np.vstack([truth[:583], _column(300, 0, 19)])  # 583 on the truth, 20 elsewhere
    s = edge_scores(match_edge_pixels(det, truth, 0))
    assert round(100 * s.precision, 2) == 96.68  # type: ignore[operator]
    assert round(100 * s.recall, 2) == 97.49  # type: ignore[operator]
    # 97.086: the paper's 97.08 is the harmonic mean of its rounded precision and recall.
    assert 100 * s.f1 == pytest.approx(97.08, abs=0.01)  # type: ignore[operator]
    assert s.dice == pytest.approx(s.f1)
    assert round(100 * s.iou, 2) == 94.34  # type: ignore[operator]


def test_edge_midline_of_two_edges() -> None:
    a = np.array([[100.0, 0.0], [100.0, 50.0]])
    b = np.array([[140.0, 10.0], [140.0, 60.0]])
    mid = edge_midline_px(a, b)
    assert mid is not None
    assert mid[:, 1].tolist() == list(range(10, 51))
    assert np.allclose(mid[:, 0], 120.0)
    # A pipe across the image: per column.
    across = edge_midline_px(np.array([[0.0, 20.0], [200.0, 40.0]]),
                             np.array([[0.0, 60.0], [200.0, 80.0]]))
    assert across is not None and np.allclose(across[:, 1], 40.0 + 0.1 * across[:, 0])
    assert edge_midline_px(a, np.array([[140.0, 70.0], [140.0, 90.0]])) is None
    assert edge_midline_px(np.zeros((0, 2)), b) is None


def test_centreline_deviation_by_hand() -> None:
    truth = np.array([[120.0, 0.0], [120.0, 100.0]])
    # A parallel line 3 px away over rows 50..150: the shared rows are 50..100.
    assert centreline_deviation_px([[123.0, 50.0], [123.0, 150.0]], truth) == pytest.approx(3.0)
    # Tilted by atan(0.1) and crossing the truth at row 50: rows 0..100 are at horizontal
    # offsets 0.1 |v - 50|, perpendicular offsets that over sqrt(1.01); mean 2.5 / sqrt(1.01).
    tilted = [[115.0, 0.0], [125.0, 100.0]]
    assert centreline_deviation_px(tilted, truth) == pytest.approx(
        2.5 / math.sqrt(1.01), rel=1e-2
    )
    # Slanted truth, detected parallel at a perpendicular distance d.
    d, u = 2.0, np.array([1.0, 2.0]) / math.sqrt(5.0)
    n = np.array([u[1], -u[0]])
    slanted = np.array([[10.0, 10.0], [10.0, 10.0] + 100.0 * u])
    shifted = slanted + d * n
    assert centreline_deviation_px(shifted, slanted) == pytest.approx(d)
    assert centreline_deviation_px([[123.0, 200.0], [123.0, 300.0]], truth) is None
    assert centreline_deviation_px([[123.0, 50.0], [123.0, 50.0]], truth) is None


# ----------------------------------------------------------------------------- the pass


def test_straight_scenario_pass_is_the_bench_pass() -> None:
    from sitl.scenario import load_scenario
    from sitl.simulator import build_world

    scenario = load_scenario("straight")
    scripted = ScenarioPass(build_world(scenario), scenario, PassSpec())
    for t in (0.0, 0.1, 1.7, 4.4, 12.9):
        pos, rpy = scripted.pose(t)
        ref_pos, ref_rpy = pass_pose(t)
        assert pos == pytest.approx(ref_pos, abs=1e-9)
        assert rpy == pytest.approx(ref_rpy, abs=1e-12)


def test_riser_pass_walks_toward_the_hangoff_above_the_riser() -> None:
    from sitl.scenario import load_scenario
    from sitl.simulator import build_world

    scenario = load_scenario("riser")  # starts at north 146 m heading south (180 deg)
    world = build_world(scenario)
    scripted = ScenarioPass(world, scenario, PassSpec(sway_m=0.0, heave_m=0.0, offset_m=0.0))
    (n0, e0, d0), _ = scripted.pose(0.0)
    (n1, e1, d1), (_, _, yaw1) = scripted.pose(10.0)
    # 3 m along the riser at 0.3 m/s (its gentle bend: chord = arc to a centimetre), south.
    assert math.dist((n0, e0, d0), (n1, e1, d1)) == pytest.approx(3.0, abs=0.02)
    assert n1 < n0 - 2.5
    assert abs(abs(math.degrees(yaw1)) - 180.0) <= 8.0 + 1.0
    q, _, _ = world.target(10.0).nearest(np.array([n1, e1, d1]))
    assert q[1] == pytest.approx(e1, abs=1e-6)
    assert q[2] - 0.125 - d1 == pytest.approx(1.5, abs=0.02)  # the standoff above its top


def test_axis_at_x1_level_by_hand() -> None:
    from sitl.world import Pipe

    # A pipe along north, 0.5 m east, 10 m deep; the vehicle at the origin, 8 m deep.
    axis = np.array([[-10.0, 0.5, 10.0], [0.0, 0.5, 10.0], [10.0, 0.5, 10.0]])
    pipe = Pipe(axis, 0.2, np.ones(2, bool), np.full((2, 3), 0.5), np.array([0.0, 10.0, 20.0]))
    point, direction = axis_at_x1_level(pipe, np.array([0.0, 0.0, 8.0]), 0.0)
    assert point == pytest.approx([1.0, 0.5, 2.0])
    assert direction == pytest.approx([1.0, 0.0, 0.0])
    # Heading 30 deg east of north: the pipe runs at theta = -30 deg in level and crosses
    # x = 1 m at y = 0.5 / cos(30) - tan(30).
    yaw = math.radians(30.0)
    point, direction = axis_at_x1_level(pipe, np.array([0.0, 0.0, 8.0]), yaw)
    assert point[0] == pytest.approx(1.0)
    assert point[1] == pytest.approx(0.5 / math.cos(yaw) - math.tan(yaw))
    assert direction == pytest.approx([math.cos(yaw), -math.sin(yaw), 0.0])
    # Heading across the pipe (east): it never crosses x = 1 m ahead, it lies at x = -0.5...
    point, direction = axis_at_x1_level(pipe, np.array([0.0, 0.0, 8.0]), math.pi / 2)
    # ... so the truth falls back to the nearest point (0, 0.5, 10) and the pipe's direction.
    assert point == pytest.approx([0.5, 0.0, 2.0])
    assert abs(direction[1]) == pytest.approx(1.0)


def test_attitude_interpolation() -> None:
    samples = [AttitudeSample(t, 0.1 * t, -0.2 * t, 0.0) for t in (1.0, 1.025, 1.05)]
    assert attitude_at(samples, 1.0125) == pytest.approx((0.10125, -0.2025))
    assert attitude_at(samples, 1.05) == pytest.approx((0.105, -0.21))
    assert attitude_at(samples, 0.99) is None and attitude_at(samples, 1.06) is None
    assert attitude_at([], 1.0) is None


def test_resolution_scaling_is_the_pinhole_relation() -> None:
    """Scaling the image by s maps every pixel u to (u + 0.5) s - 0.5 (pixel centres at
    integer coordinates), distortion included."""
    assert parse_resolution("400x300") == (400, 300)
    for bad in ("400", "400x", "0x300", "axb", "400x300x2", "-4x3"):
        with pytest.raises(ValueError):
            parse_resolution(bad)
    rig = load_rig(DEFAULT_RIG_PATH)
    small = scaled_rig(rig, 400, 300)
    p_body = np.array([[2.0, 0.1, 1.4], [2.5, -0.4, 1.2], [1.6, 0.5, 1.5]])
    for name in ("left", "right"):
        a = rig.cameras[name].project_body(p_body)
        b = small.cameras[name].project_body(p_body)
        assert small.cameras[name].camera.width_px == 400
        assert b == pytest.approx((a + 0.5) * 0.625 - 0.5, abs=1e-9)


@pytest.fixture(scope="module")
def short_recording():  # type: ignore[no-untyped-def]
    return record_pass("straight", 6, seed=5)


def test_recording_wire_attitude_and_range_against_truth(short_recording) -> None:  # type: ignore[no-untyped-def]
    r = short_recording
    assert r.imu_health["frames"] == len(r.attitude) > 40  # 40 Hz over ~1.6 s
    assert r.imu_health["checksum_errors"] == 0 and r.echo_health["checksum_errors"] == 0
    for s in r.samples:
        # The scripted pose is the truth: roll and pitch at the capture time.
        (_, _, _), (roll, pitch, _) = pass_pose(s.t_s)
        assert s.roll_rad == pytest.approx(roll) and s.pitch_rad == pytest.approx(pitch)
        # The VN-100's 0.05 deg noise, interpolated between 40 Hz samples.
        assert abs(math.degrees(s.imu_roll_rad - roll)) < 0.3  # type: ignore[operator]
        assert abs(math.degrees(s.imu_pitch_rad - pitch)) < 0.3  # type: ignore[operator]
        # The Tritech's millimetre output of a centimetre-noise range ~1.6 m down.
        assert s.range_m is not None and s.true_range_m is not None
        assert abs(s.range_m - s.true_range_m) < 0.04
        assert 1.3 < s.true_range_m < 2.0
        for cam in ("left", "right"):
            assert r.visible(s, cam)
            assert s.images[cam].shape == (480, 640, 3)


def test_camera_clock_offset_and_its_compensation() -> None:
    """A camera clock 0.2 s ahead pairs each frame with the attitude 0.2 s later (the roll
    and pitch move up to 17 deg/s); compensating the same offset pairs it right again."""
    late = record_pass("straight", 4, seed=5, camera_clock_offset_s=0.2)
    fixed = record_pass("straight", 4, seed=5, camera_clock_offset_s=0.2, time_offset_s=0.2)
    for s_late, s_fixed in zip(late.samples, fixed.samples, strict=True):
        (_, _, _), (roll_later, pitch_later, _) = pass_pose(s_late.t_s + 0.2)
        assert s_late.stamp_t_s == pytest.approx(s_late.t_s + 0.2)
        assert abs(math.degrees(s_late.imu_roll_rad - roll_later)) < 0.3  # type: ignore[operator]
        assert abs(math.degrees(s_late.imu_pitch_rad - pitch_later)) < 0.3  # type: ignore[operator]
        assert abs(math.degrees(s_fixed.imu_roll_rad - s_fixed.roll_rad)) < 0.3  # type: ignore[operator]
    # Uncompensated, the roll (17 deg/s through zero, at t = 0) is off by about 3 deg.
    worst = max(abs(s.imu_roll_rad - s.roll_rad) for s in late.samples)  # type: ignore[operator]
    assert math.degrees(worst) > 2.0


def test_recording_is_deterministic(short_recording) -> None:  # type: ignore[no-untyped-def]
    again = record_pass("straight", 6, seed=5)
    other = record_pass("straight", 2, seed=6)
    for a, b in zip(short_recording.samples, again.samples, strict=True):
        for cam in ("left", "right"):
            assert np.array_equal(a.images[cam], b.images[cam])
        assert (a.range_m, a.imu_roll_rad, a.imu_pitch_rad) == (
            b.range_m, b.imu_roll_rad, b.imu_pitch_rad)
    assert not np.array_equal(other.samples[0].images["left"],
                              short_recording.samples[0].images["left"])


def test_recording_masks_and_truth_edges() -> None:
    r = record_pass("curved", 2, seed=2, keep_masks=True, sensors=False, resolution=(400, 300))
    for s in r.samples:
        assert s.range_m is None and s.imu_roll_rad is None
        for cam in ("left", "right"):
            mask = s.masks[cam]  # type: ignore[index]
            assert mask.shape == (300, 400) and int(mask.sum()) == s.visible_px[cam]
            edges = s.edges_px[cam]
            assert edges is not None
            for e in edges:
                assert e is not None
                # The true silhouette edges lie on the mask's boundary (within a pixel), but
                # at the far end, in the top rows, where the pipe is under a pixel wide and
                # the mask's pixel centres miss it.
                near_end = e[:, 1] < 12.0
                u = np.clip(np.rint(e[~near_end, 0]).astype(int), 0, 399)
                v = np.clip(np.rint(e[~near_end, 1]).astype(int), 0, 299)
                near = np.zeros_like(mask)
                for du in (-1, 0, 1):
                    for dv in (-1, 0, 1):
                        near |= np.roll(np.roll(mask, du, axis=1), dv, axis=0)
                assert len(u) > 50 and near[v, u].all()


def test_derived_auto_is_the_localizers_auto(short_recording) -> None:  # type: ignore[no-untyped-def]
    """The report derives "auto" from the other methods' results instead of localizing a
    seventh time: it must be what ``Localizer.localize(method="auto")`` returns, also when a
    camera's detection is missing or there is no echo."""
    from companion.evaluation.report import _localize_all
    from companion.localization import Localizer
    from companion.perception import PipetrackDetector

    rig = short_recording.rig
    localizer = Localizer(rig)
    detectors = {c: PipetrackDetector(rig.cameras[c].camera) for c in ("left", "right")}
    checked = 0
    for s in short_recording.samples:
        dets = {c: detectors[c].detect(s.images[c]) for c in ("left", "right")}
        for use, range_m in ((dets, s.range_m), ({**dets, "left": None}, s.range_m),
                             ({**dets, "right": None}, None)):
            ours = _localize_all(localizer, use, range_m, s.imu_roll_rad, s.imu_pitch_rad)["auto"]
            ref = localizer.localize(use, range_m=range_m, roll_rad=s.imu_roll_rad,
                                     pitch_rad=s.imu_pitch_rad, method="auto")
            assert (ours is None) == (ref is None)
            if ref is not None:
                assert ours.method == ref.method  # type: ignore[union-attr]
                assert np.allclose(ours.line.point_m, ref.line.point_m)  # type: ignore[union-attr]
                checked += 1
    assert checked >= 12


# ----------------------------------------------------------------------------- the CLI


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    parser = argparse.ArgumentParser(prog="pipetrack")
    sub = parser.add_subparsers(dest="command")
    add_eval_parser(sub)
    try:
        args = parser.parse_args(argv)
        code = int(args.func(args))
    except SystemExit as exc:  # argparse's usage errors
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def eval_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path, str]:
    """A small run, end to end through the CLI module, with a report directory."""
    import contextlib
    import io

    report = tmp_path_factory.mktemp("eval") / "report"
    parser = argparse.ArgumentParser(prog="pipetrack")
    add_eval_parser(parser.add_subparsers())
    args = parser.parse_args(
        ["eval", "--scenario", "straight", "--frames", "10", "--json", "--report", str(report)]
    )
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        assert args.func(args) == 0
    lines = out.getvalue().splitlines()
    assert len(lines) == 1
    return json.loads(lines[0]), report, err.getvalue()


def test_eval_json_keys_and_report_files(eval_run) -> None:  # type: ignore[no-untyped-def]
    summary, report, err = eval_run
    for key in ("scenario", "seed", "frames", "width", "height", "pass", "tolerances", "visible",
                "wire", "detectors", "paper", "done_when", "wall_time_s"):
        assert key in summary
    assert summary["frames"] == 10 and (summary["width"], summary["height"]) == (640, 480)
    assert summary["pass"]["speed_mps"] == 0.3 and summary["pass"]["standoff_m"] == 1.5
    assert set(summary["detectors"]) == {"seed000", "seed001", "pipetrack"}
    methods = summary["detectors"]["pipetrack"]["imu"]["on"]["methods"]
    assert set(methods) == {"stereo", "left+echo", "right+echo", "left+diameter",
                            "right+diameter", "fused", "auto"}
    for d in summary["detectors"].values():
        for mode in ("on", "off"):
            for m in d["imu"][mode]["methods"].values():
                t2 = m["table2"]
                assert t2["tp"] + t2["fp"] + t2["tn"] + t2["fn"] == pytest.approx(1.0)
    assert summary["paper"]["seed001"]["conclusions"] == {"f1": 92.29, "centreline_mean_px": 5.27}
    assert {r["key"] for r in summary["done_when"]} >= {"position_mean_m", "edge_f1"}
    names = sorted(p.name for p in report.iterdir())
    assert names == ["fig6_pipetrack.png", "fig6_seed000.png", "fig6_seed001.png",
                     "fig9_centre_deviation.png", "summary.json"]
    written = json.loads((report / "summary.json").read_text())
    assert written == {k: v for k, v in summary.items() if k != "wall_time_s"} | {
        "wall_time_s": written["wall_time_s"]}
    assert "eval: rendered frame 10/10" in err


def test_eval_figures_against_truth(eval_run) -> None:  # type: ignore[no-untyped-def]
    """Loose bounds from the renderer's truth: the pipe is in view of both cameras all along,
    pipetrack with the IMU localizes it to centimetres and finds its edges; without the IMU
    the +-10 deg roll and pitch move the fused axis by decimetres."""
    s, _, _ = eval_run
    assert s["visible"] == {"left": 1.0, "right": 1.0, "any": 1.0, "both": 1.0}
    assert s["wire"]["imu"]["roll_error_rms_deg"] < 0.2
    assert s["wire"]["echo"]["range_error_rms_m"] < 0.03
    ours = s["detectors"]["pipetrack"]
    on = ours["imu"]["on"]["methods"]["fused"]["table1"]
    off = ours["imu"]["off"]["methods"]["fused"]["table1"]
    assert on["n"] >= 8
    assert on["position"]["mean_norm_m"] < 0.03 and max(on["position"]["spread_m"]) < 0.05
    assert on["angle"]["mean_norm_deg"] < 1.0
    assert max(off["position"]["spread_m"]) > 3 * max(on["position"]["spread_m"])
    assert ours["imu"]["on"]["methods"]["fused"]["table2"]["tp_of_visible"] >= 0.8
    assert ours["edges"]["all"]["precision"] > 0.95
    assert ours["edges"]["all"]["f1"] > s["detectors"]["seed001"]["edges"]["all"]["f1"]
    assert ours["centreline"]["all"]["mean_px"] < 2.0
    # Seed 000's Table 2 columns are fractions of all frames; TP over the visible frames too.
    t2 = ours["imu"]["on"]["methods"]["stereo"]["table2"]
    assert t2["tp_of_visible"] == pytest.approx(t2["tp"])  # every frame is visible here


def test_eval_is_deterministic_and_independent_of_workers(eval_run, capsys) -> None:  # type: ignore[no-untyped-def]
    summary, _, _ = eval_run
    code, out, _ = _run(["eval", "--scenario", "straight", "--frames", "10", "--json",
                         "--workers", "1"], capsys)
    assert code == 0
    again = json.loads(out)
    drop = {"wall_time_s"}
    assert {k: v for k, v in again.items() if k not in drop} == {
        k: v for k, v in summary.items() if k not in drop}


def test_eval_text_report_and_resolution(capsys) -> None:  # type: ignore[no-untyped-def]
    code, out, _ = _run(["eval", "--scenario", "turbid", "--frames", "2", "--resolution",
                         "400x300"], capsys)
    assert code == 0
    assert "turbid" in out and "400x300" in out
    assert "Seed 000 Table 1" in out and "Seed 000 Table 2" in out and "Seed 001 Table 1" in out
    assert "97.08" in out and "5.27" in out and "92.29" in out
    paper_rows = [line.split() for line in out.splitlines() if line.startswith("paper")]
    assert ["paper", "left+echo", "7.8"] == paper_rows[0][:3]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--frames", "0"], "--frames must be >= 1"),
        (["--window-px", "-1"], "--window-px must be >= 0"),
        (["--workers", "0"], "--workers must be >= 1"),
        (["--time-offset-s", "9"], "within +-5 s"),
    ],
)
def test_eval_bad_numbers(argv: list[str], message: str, capsys) -> None:  # type: ignore[no-untyped-def]
    code, out, err = _run(["eval", "--scenario", "straight", *argv], capsys)
    assert code == 2 and out == ""
    assert err.startswith("pipetrack: error: ") and message in err
    assert len(err.strip().splitlines()) == 1


def test_eval_bad_inputs(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    code, _, err = _run(["eval", "--scenario", "no-such-scenario"], capsys)
    assert code == 2 and err.startswith("pipetrack: error: eval:") and "no such scenario" in err
    bad_rig = tmp_path / "rig.toml"
    bad_rig.write_text("[pipe]\ndiameter_m = -1\n")
    code, _, err = _run(["eval", "--scenario", "straight", "--rig", str(bad_rig)], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1
    code, _, err = _run(["eval", "--scenario", "straight", "--resolution", "big"], capsys)
    assert code == 2 and "WIDTHxHEIGHT" in err


# ------------------------------------------------------------------ edge step SNR


def _stripe(contrast: float, noise_std: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A 200 x 120 grey image, a vertical pipe stripe over columns 40..79 ``contrast`` grey
    levels above a level-100 floor, white Gaussian noise; and the stripe's mask."""
    rng = np.random.default_rng(seed)
    clean = np.full((200, 120), 100.0)
    clean[:, 40:80] += contrast
    img = np.clip(np.rint(clean + rng.normal(0.0, noise_std, clean.shape)), 0, 255)
    mask = np.zeros((200, 120), dtype=bool)
    mask[:, 40:80] = True
    return img.astype(np.uint8), mask


def _left_edge_pixels() -> np.ndarray:
    v = np.arange(20, 180)
    return np.column_stack([np.full_like(v, 40), v])


def test_edge_step_snr_is_the_step_over_its_standard_error():
    # Inside and outside the silhouette by 2..5 px (the distance transform's 1-px steps:
    # columns 41..44 inside, 35..38 outside, 4 columns each) over a 15-row window: 60 pixels a
    # side, so the step's standard error is noise * sqrt(2 / 60), and a 3-level step in noise
    # of std 6 reads 3 / (6 sqrt(1 / 30)) = 2.74 on average along the edge.
    img, mask = _stripe(3.0, 6.0, seed=1)
    snr = edge_step_snr(img, mask, _left_edge_pixels())
    expected = 3.0 / (6.0 * math.sqrt(2.0 / 60.0))
    assert float(np.mean(snr)) == pytest.approx(expected, rel=0.12)
    # A clear edge shows everywhere; no edge (zero contrast) shows almost nowhere, its
    # ratio being |N(0, 1)| on average (sqrt(2 / pi)).
    strong, _ = _stripe(20.0, 6.0, seed=2)
    assert np.all(edge_step_snr(strong, mask, _left_edge_pixels()) >= VISIBLE_EDGE_SNR)
    flat, _ = _stripe(0.0, 6.0, seed=3)
    null = edge_step_snr(flat, mask, _left_edge_pixels())
    assert float(np.mean(null)) == pytest.approx(math.sqrt(2.0 / math.pi), abs=0.25)
    assert float(np.mean(null >= VISIBLE_EDGE_SNR)) < 0.05


def test_edge_step_snr_takes_the_clearest_colour_channel_and_checks_its_inputs():
    grey, mask = _stripe(20.0, 4.0, seed=4)
    # The step only in the red channel: it still shows.
    bgr = np.dstack([np.full_like(grey, 100), np.full_like(grey, 100), grey])
    rng = np.random.default_rng(5)
    bgr[:, :, :2] = np.clip(100 + rng.normal(0, 4.0, (200, 120, 2)), 0, 255).astype(np.uint8)
    assert np.all(edge_step_snr(bgr, mask, _left_edge_pixels()) >= VISIBLE_EDGE_SNR)
    # An edge along the image border has nothing beside it to compare: it is not ruled out.
    edge_mask = np.zeros_like(mask)
    edge_mask[:, :30] = True
    border = np.column_stack([np.zeros(10, dtype=np.int64), np.arange(50, 60)])
    assert np.all(np.isinf(edge_step_snr(grey, edge_mask, border)))
    with pytest.raises(ValueError, match="mask shape"):
        edge_step_snr(grey, mask[:-1], _left_edge_pixels())
    with pytest.raises(ValueError, match="inside the image"):
        edge_step_snr(grey, mask, np.array([[120, 5]]))
