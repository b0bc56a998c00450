"""The detector against the SITL renderer's exact per-frame ground truth."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from companion.geometry.rig import DEFAULT_RIG_PATH, load_rig
from companion.perception import PipetrackDetector
from companion.perception.pipetrack import _edge_snr, _trim_caps, _windows
from companion.sim.lockstep import camera_specs
from sitl.camera import Cylinder, SimCamera
from sitl.frames import R_from_rpy

RIG = load_rig(DEFAULT_RIG_PATH)
SPECS = {s.name: s for s in camera_specs(RIG, 10.0)}
PIPE = [Cylinder(np.array([0.0, 0.0, 9.93]), np.array([100.0, 0.0, 9.93]), 0.07)]


def _segment_distance(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(((points[:, None, :] - a[None]) * ab[None]).sum(2) / (ab * ab).sum(1)[None], 0, 1)
    q = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - q, axis=2).min(axis=1)


@pytest.mark.parametrize("camera", ["left", "right"])
@pytest.mark.parametrize(
    ("east_m", "yaw_deg", "roll_deg"), [(0.5, 0.0, 0.0), (0.0, 8.0, 3.0), (-0.3, -12.0, -5.0)]
)
def test_edges_lie_on_the_true_silhouette(camera, east_m, yaw_deg, roll_deg):
    cam = SimCamera(SPECS[camera], np.random.default_rng(7))
    R = R_from_rpy(math.radians(roll_deg), math.radians(-2.0), math.radians(yaw_deg))
    frame = cam.render(0.0, R, np.array([10.0, east_m, 8.36]), PIPE, 10.0)
    det = PipetrackDetector(RIG.cameras[camera].camera).detect(frame.image)
    assert det is not None
    truth = [np.asarray(e) for e in frame.truth.edges_px[0] if e is not None]
    assert len(truth) == 2
    for edge in det.edges:
        d = np.min([_segment_distance(edge.points_px, t) for t in truth], axis=0)
        assert len(edge.points_px) >= 30
        assert np.median(d) < 1.0  # subpixel on the sharp edge, < 1 px on the shaded one
        assert np.percentile(d, 95) < 2.0
    # The two edges are the two different silhouette lines, not one line found twice.
    which = [
        int(np.argmin([np.median(_segment_distance(e.points_px, t)) for t in truth]))
        for e in det.edges
    ]
    assert sorted(which) == [0, 1]


def test_no_pipe_gives_none():
    cam = SimCamera(SPECS["left"], np.random.default_rng(3))
    away = [Cylinder(np.array([0.0, 40.0, 9.93]), np.array([100.0, 40.0, 9.93]), 0.07)]
    frame = cam.render(0.0, np.eye(3), np.array([10.0, 0.0, 8.36]), away, 10.0)
    assert frame.truth.visible_px == 0
    assert PipetrackDetector(RIG.cameras["left"].camera).detect(frame.image) is None


def test_flat_grey_image_gives_none():
    img = np.full((480, 640, 3), 90, dtype=np.uint8)
    assert PipetrackDetector().detect(img) is None


def test_a_pipe_of_the_floors_brightness_but_another_colour_is_found():
    """Grey level alone cannot see this pipe: its luminance equals the floor's. The detector
    segments by colour distance from the floor's own texture statistics, so it still finds
    both edges (analytic lines, no camera model: raw pixels)."""
    rng = np.random.default_rng(11)
    h, w = 480, 640
    floor = np.array([110.0, 140.0, 120.0])  # BGR
    pipe = np.array([60.0, 140.0, 180.0])
    weights = np.array([0.114, 0.587, 0.299])  # OpenCV's BGR -> grey
    pipe *= (weights @ floor) / (weights @ pipe)  # equal grey level
    texture = 1.0 + 0.06 * cv2.GaussianBlur(rng.standard_normal((h, w)), (0, 0), 3.0) * 3.0
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    left_u, right_u = 250.0 + 0.2 * vv, 330.0 + 0.25 * vv  # the two edges, u(v)
    inside = (uu > left_u) & (uu < right_u)
    img = np.where(inside[..., None], pipe, floor) * texture[..., None]
    img = np.clip(img + rng.normal(0.0, 3.0, img.shape), 0, 255).astype(np.uint8)
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(float)
    assert abs(grey[inside].mean() - grey[~inside].mean()) < 2.0
    det = PipetrackDetector().detect(img)
    assert det is not None
    for edge, true_u in zip(sorted(det.edges, key=lambda e: e.p0_px[0] + e.p1_px[0]),
                            (left_u, right_u), strict=True):
        u, v = edge.points_px[:, 0], edge.points_px[:, 1]
        truth = true_u[np.clip(np.round(v).astype(int), 0, h - 1), 0]
        assert len(u) >= 30
        assert np.median(np.abs(u - truth)) < 1.0


class _CountingDetector(PipetrackDetector):
    """Counts the whole-image segmentation passes (a spy, the detector itself is real)."""

    full_passes = 0

    def _detect_full(self, bgr):
        self.full_passes += 1
        return super()._detect_full(bgr)


def test_frame_to_frame_edges_match_a_fresh_detection_and_let_go_when_the_pipe_leaves():
    """One detector over a moving sequence (wave-like roll, 3 deg/s of yaw, sway, surge):
    frames after the first start from the previous edges. Each result must match what a
    fresh detector (whole-image segmentation) finds and stay on the true silhouette; a frame
    without the pipe must give none rather than the remembered edges."""
    cam = SimCamera(SPECS["left"], np.random.default_rng(5))
    det_seq = _CountingDetector(RIG.cameras["left"].camera, full_every=10)
    for i in range(12):
        t = 0.1 * i
        roll = math.radians(3.0 * math.sin(2.0 * math.pi * t / 7.3))
        R = R_from_rpy(roll, math.radians(-2.0), math.radians(3.0 * t))
        frame = cam.render(t, R, np.array([10.0 + 0.3 * t, 0.2 * t, 8.36]), PIPE, 10.0)
        det = det_seq.detect(frame.image)
        fresh = PipetrackDetector(RIG.cameras["left"].camera).detect(frame.image)
        assert det is not None and fresh is not None
        truth = [np.asarray(e) for e in frame.truth.edges_px[0] if e is not None]
        for edge, ref in zip(det.edges, fresh.edges, strict=True):
            assert np.median(np.min([_segment_distance(edge.points_px, t) for t in truth],
                                    axis=0)) < 1.0
            # The same line as the fresh detection: its end points within half a pixel of it.
            for p in (edge.p0_px, edge.p1_px):
                assert _segment_distance(np.array([p]), np.array([ref.p0_px, ref.p1_px]))[0] < 0.5
    assert det_seq.full_passes <= 3  # the first frame, the periodic one, and slack for one
    away = [Cylinder(np.array([0.0, 40.0, 9.93]), np.array([100.0, 40.0, 9.93]), 0.07)]
    empty = cam.render(1.3, np.eye(3), np.array([10.4, 0.2, 8.36]), away, 10.0)
    assert det_seq.detect(empty.image) is None


def test_a_far_pipe_end_is_found_past_a_larger_dark_corner():
    """The `curved` start: 5 m before the pipe, only its end shows at the top of the wide
    camera, and the vignetted top-left corner segments as a larger (but compact) blob. The
    detector must pick the elongated one and put its edges on the true silhouette."""
    from companion.autopilot.transport import BytePipe
    from sitl.scenario import load_scenario
    from sitl.simulator import Simulator

    scenario = load_scenario("curved")
    sim = Simulator(scenario, camera_specs(RIG, 10.0), None, BytePipe.pair()[0], seed=7)
    out = sim.step()
    while not out.frames:
        out = sim.step()
    frame = out.frames["right"]
    assert 0 < frame.truth.visible_px < 5000  # a far stub
    det = PipetrackDetector(RIG.cameras["right"].camera).detect(frame.image)
    assert det is not None
    truth = [np.asarray(e) for p in frame.truth.pipes for e in p.edges_px if e is not None]
    for edge in det.edges:
        d = np.min([_segment_distance(edge.points_px, t) for t in truth], axis=0)
        assert np.median(d) < 1.0


def test_a_pipe_across_the_image_is_found_and_columns_scan_like_transposed_rows():
    """A pipe across the image is scanned along columns: its edges must lie on the true
    silhouette, frame to frame too, in the image and in its transpose (scanned along rows);
    and the column scan must read exactly the pixels the row scan reads in the transposed
    image (the two share no pixel addressing)."""
    from companion.perception.pipetrack import _refine

    cam = SimCamera(SPECS["left"], np.random.default_rng(11))
    # Heading east, 2 m west of the pipe (which runs north): it crosses the image.
    R = R_from_rpy(0.0, math.radians(-2.0), math.radians(80.0))
    frames = [cam.render(0.1 * i, R, np.array([10.0 + 0.03 * i, -2.0 + 0.02 * i, 8.36]), PIPE,
                         10.0) for i in range(3)]
    across, along = PipetrackDetector(None), PipetrackDetector(None)
    for frame in frames:
        img_t = np.ascontiguousarray(frame.image.transpose(1, 0, 2))
        truth = [np.asarray(e) for e in frame.truth.edges_px[0] if e is not None]
        for det, swap in ((across.detect(frame.image), False), (along.detect(img_t), True)):
            assert det is not None
            for edge in det.edges:
                pts = edge.points_px[:, ::-1] if swap else edge.points_px
                d = np.min([_segment_distance(pts, t) for t in truth], axis=0)
                assert np.median(d) < 1.0
    rng = np.random.default_rng(0)
    weights = np.array([0.2, -0.5, 0.3])
    cols = np.arange(5.0, 635.0, 4.0)  # scan lines: image columns
    coarse = rng.uniform(-5.0, 485.0, size=len(cols))  # rows, some outside the image
    for rising in (1.0, -1.0):
        by_column = _refine(frames[0].image, False, weights, cols, coarse, rising, 12)
        by_row = _refine(np.ascontiguousarray(frames[0].image.transpose(1, 0, 2)), True,
                         weights, cols, coarse, rising, 12)
        np.testing.assert_array_equal(by_column, by_row)
        assert np.isfinite(by_column).sum() > 10


def test_total_least_squares_line_is_the_principal_axis():
    """The closed-form line fit against the singular vector of the centred samples (the
    textbook total least squares), on noisy points at several angles, with outliers."""
    from companion.perception.pipetrack import _robust_line

    rng = np.random.default_rng(2)
    for angle in np.radians([0.0, 17.0, 45.0, 90.0, 133.0, 179.0]):
        direction = np.array([math.cos(angle), math.sin(angle)])
        s = np.linspace(-60.0, 60.0, 50)
        pts = np.array([300.0, 200.0]) + s[:, None] * direction
        pts += rng.normal(0.0, 0.3, size=pts.shape) * direction[::-1] * [-1.0, 1.0]
        pts[::10] += 8.0 * direction[::-1] * [-1.0, 1.0]  # outliers off the line
        fit = _robust_line(pts)
        assert fit is not None
        inliers, p, d, rms = fit
        assert not inliers[::10].any() and inliers.sum() >= 40
        sel = pts[inliers]
        _, _, vt = np.linalg.svd(sel - sel.mean(axis=0))
        assert abs(float(d @ vt[0])) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(p, sel.mean(axis=0), atol=1e-9)
        normal = np.array([-vt[0][1], vt[0][0]])
        assert rms == pytest.approx(float(np.sqrt(np.mean(((sel - p) @ normal) ** 2))), rel=1e-9)


def _truth_rows_covered(poly: np.ndarray, truth: np.ndarray, tol_px: float) -> float:
    """Share of a true edge's samples (every image row it crosses) within ``tol_px`` of the
    detected polyline."""
    return float(np.mean(_segment_distance(truth, poly) <= tol_px))


@pytest.mark.parametrize("camera", ["left", "right"])
def test_the_reported_edge_runs_along_the_whole_visible_silhouette(camera):
    """The edge polyline (what pixel metrics rasterise) lies on the true silhouette and covers
    it from image border to image border, including the thin far end on the wide camera
    (seen by following the edge past the segmented blob)."""
    cam = SimCamera(SPECS[camera], np.random.default_rng(7))
    R = R_from_rpy(0.0, math.radians(-2.0), math.radians(4.0))
    frame = cam.render(0.0, R, np.array([10.0, 0.1, 8.36]), PIPE, 10.0)
    det = PipetrackDetector(RIG.cameras[camera].camera).detect(frame.image)
    assert det is not None
    truth = [np.asarray(e) for e in frame.truth.edges_px[0] if e is not None]
    for edge in det.edges:
        poly = edge.polyline_px
        assert poly is not None and len(poly) >= 30
        d = np.min([_segment_distance(poly, t) for t in truth], axis=0)
        assert np.percentile(d, 95) < 1.5
        # Every true edge row within the metric's 2 px of one of the detected edges.
        cover = max(_truth_rows_covered(poly, t, 2.0) for t in truth)
        assert cover > 0.95


def test_a_pipe_cut_by_the_image_border_has_no_edge_on_the_border():
    """The left camera sees the pipe's far silhouette run out through the image's left border
    part way down: the blob boundary along the border is not an edge, so each reported edge
    lies on a true silhouette, none along the border."""
    cam = SimCamera(SPECS["left"], np.random.default_rng(9))
    R = R_from_rpy(0.0, math.radians(-2.0), 0.0)
    frame = cam.render(0.0, R, np.array([10.0, 0.6, 8.36]), PIPE, 10.0)
    truth = [np.asarray(e) for e in frame.truth.edges_px[0] if e is not None]
    assert len(truth) == 2 and min(float(t[:, 0].min()) for t in truth) < 1.0  # cut
    det = PipetrackDetector(RIG.cameras["left"].camera).detect(frame.image)
    assert det is not None
    for edge in det.edges:
        assert edge.points_px[:, 0].min() > 1.0
        d = np.min([_segment_distance(edge.points_px, t) for t in truth], axis=0)
        assert np.median(d) < 1.0
        assert np.percentile(d, 95) < 2.0


def _analytic_pipe(left_u0: float, rng: np.random.Generator) -> tuple[np.ndarray, tuple]:
    """A textured floor with a brighter band between u = left_u0 + 0.1 v and that + 90 px
    (raw pixels, no camera model); returns the image and the two edges' u(v)."""
    h, w = 480, 640
    texture = 1.0 + 0.18 * cv2.GaussianBlur(rng.standard_normal((h, w)), (0, 0), 3.0)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    left_u, right_u = left_u0 + 0.1 * vv, left_u0 + 90.0 + 0.1 * vv
    inside = (uu > left_u) & (uu < right_u)
    img = np.where(inside[..., None], np.array([60.0, 170.0, 150.0]),
                   np.array([90.0, 110.0, 100.0])) * texture[..., None]
    img = np.clip(img + rng.normal(0.0, 3.0, img.shape), 0, 255).astype(np.uint8)
    return img, (left_u[:, 0], right_u[:, 0])


def test_with_one_edge_out_of_view_the_image_is_none_without_segmenting_each_frame():
    """Only one silhouette edge in view (the band's left edge beyond the image border): no
    two-edge detection. The detector follows the visible edge (a one-edge prior) and reports
    none frame after frame without re-running the whole-image segmentation, and finds both
    edges again once the band is back in view."""
    rng = np.random.default_rng(21)
    det = _CountingDetector(full_every=10)
    results = []
    for i in range(6):
        img, _ = _analytic_pipe(-70.0 + 2.0 * i, rng)  # left edge at u < -10: out of view
        results.append(det.detect(img))
    assert all(r is None for r in results)
    assert det.full_passes <= 2  # the first frame (and slack for one re-check)
    img, (left_u, right_u) = _analytic_pipe(200.0, rng)
    found = det.detect(img)
    assert found is not None
    for edge, true_u in zip(sorted(found.edges, key=lambda e: e.p0_px[0] + e.p1_px[0]),
                            (left_u, right_u), strict=True):
        u, v = edge.points_px[:, 0], edge.points_px[:, 1]
        assert np.median(np.abs(u - true_u[np.clip(np.round(v).astype(int), 0, 479)])) < 1.0


@pytest.mark.parametrize("scale", [1, 4])
def test_other_segmentation_scales_find_the_same_silhouette(scale):
    """The segmentation's resolution only seeds the full-resolution refine: at full and at
    quarter resolution the edges still lie on the true silhouette."""
    cam = SimCamera(SPECS["left"], np.random.default_rng(7))
    R = R_from_rpy(0.0, math.radians(-2.0), math.radians(5.0))
    frame = cam.render(0.0, R, np.array([10.0, 0.2, 8.36]), PIPE, 10.0)
    det = PipetrackDetector(RIG.cameras["left"].camera, segment_scale=scale).detect(frame.image)
    assert det is not None
    truth = [np.asarray(e) for e in frame.truth.edges_px[0] if e is not None]
    for edge in det.edges:
        d = np.min([_segment_distance(edge.points_px, t) for t in truth], axis=0)
        assert np.median(d) < 1.0
    with pytest.raises(ValueError):
        PipetrackDetector(segment_scale=3)


def _faint_band(
    rng: np.random.Generator, far_contrast: float, bend_v: float | None = None
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """A band brighter in green, darker in blue than a textured floor, clear below row 240 and
    at ``far_contrast`` of that above it (a far end fading into the water), noise 6 levels;
    above ``bend_v`` it bends right (0.5 px per row). Returns the image and the two edges'
    u(v) (raw pixels, no camera model)."""
    h, w = 480, 640
    texture = 1.0 + 0.05 * cv2.GaussianBlur(rng.standard_normal((h, w)), (0, 0), 3.0)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    left_u, right_u = 250.0 + 0.1 * vv, 290.0 + 0.15 * vv
    if bend_v is not None:
        shift = np.where(vv < bend_v, 0.5 * (bend_v - vv), 0.0)
        left_u, right_u = left_u + shift, right_u + shift
    inside = (uu > left_u) & (uu < right_u)
    k = np.where(vv > 240, 1.0, far_contrast)
    floor = np.array([100.0, 120.0, 90.0])
    pipe = floor + k[..., None] * np.array([-25.0, 25.0, 10.0])
    img = np.where(inside[..., None], pipe, floor) * texture[..., None]
    img = np.clip(img + rng.normal(0.0, 6.0, img.shape), 0, 255).astype(np.uint8)
    return img, (left_u[:, 0], right_u[:, 0])


def _polyline_errors(det, truth_u: tuple[np.ndarray, np.ndarray]) -> list[tuple[float, np.ndarray]]:
    """Per edge (left to right): the polyline's top row and its samples' |u - true u(v)|."""
    out = []
    edges = sorted(det.edges, key=lambda e: e.p0_px[0] + e.p1_px[0])
    for edge, true_u in zip(edges, truth_u, strict=True):
        p = edge.polyline_px
        err = np.abs(p[:, 0] - np.interp(p[:, 1], np.arange(len(true_u)), true_u))
        out.append((float(p[:, 1].min()), err))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_faint_far_end_is_followed_along_the_straight_edge_and_not_past_a_bend(seed):
    """Above row 240 the band keeps 15 % of its contrast: too faint for any few scan lines,
    clear over a few dozen. Straight, both edges are reported up to near the top (above row
    120) and on the true edges; bent at row 200, no edge runs past the bend along the straight
    line (the reported samples stay on the true, bent edges and end near the bend)."""
    img, truth = _faint_band(np.random.default_rng(seed), 0.15)
    det = PipetrackDetector().detect(img)
    assert det is not None
    for top_v, err in _polyline_errors(det, truth):
        assert top_v < 120.0
        assert np.percentile(err, 95) < 1.5 and err.max() < 2.5
    img, truth = _faint_band(np.random.default_rng(seed), 0.15, bend_v=200.0)
    det = PipetrackDetector().detect(img)
    assert det is not None
    for top_v, err in _polyline_errors(det, truth):
        assert top_v > 150.0
        assert np.percentile(err, 95) < 1.5 and err.max() < 3.0


def _wedge(rng: np.random.Generator, disc: bool = False) -> tuple[np.ndarray, tuple]:
    """A wide wedge (60 px wide at the top, 170 at the bottom, a near pipe on a narrow lens)
    clear only in its bottom 150 rows, 15 % of that above (turbid water); or, with ``disc``,
    a half disc of radius 110 px on the bottom border with the wedge's clear colour (a rock)."""
    h, w = 480, 640
    texture = 1.0 + 0.05 * cv2.GaussianBlur(rng.standard_normal((h, w)), (0, 0), 3.0)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    left_u, right_u = 300.0 - 0.1 * vv, 360.0 + 0.12 * vv
    if disc:
        inside = (uu - 330.0) ** 2 + (vv - 479.0) ** 2 < 110.0**2
    else:
        inside = (uu > left_u) & (uu < right_u)
    k = np.where(vv > 330, 1.0, 0.15)
    floor = np.array([100.0, 120.0, 90.0])
    pipe = floor + k[..., None] * np.array([-25.0, 25.0, 10.0])
    img = np.where(inside[..., None], pipe, floor) * texture[..., None]
    img = np.clip(img + rng.normal(0.0, 6.0, img.shape), 0, 255).astype(np.uint8)
    return img, (left_u[:, 0], right_u[:, 0])


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_wide_pipe_seen_only_near_the_border_is_found_but_a_rock_there_is_not(seed):
    """Only the wedge's lit near stretch segments (a blob about as wide as it is long, on the
    bottom border): it is tried as a pipe stub, and its edges, followed up the faint rest,
    lie on the true edges well past it. A half disc on the border is as compact but its
    flanks do not go on: none."""
    img, truth = _wedge(np.random.default_rng(seed))
    det = PipetrackDetector().detect(img)
    assert det is not None
    for top_v, err in _polyline_errors(det, truth):
        assert top_v < 200.0  # the stub ends at row 330
        assert np.percentile(err, 95) < 1.5 and err.max() < 2.5
    img, _ = _wedge(np.random.default_rng(seed), disc=True)
    assert PipetrackDetector().detect(img) is None


def test_blob_end_caps_are_trimmed_but_not_where_the_blob_meets_the_border():
    """Scan samples of a blob 30 to 40 px wide whose top end (inside the image) rounds off
    over four scan lines (each at least half as narrow again as the 30 % the trim allows) and
    whose bottom runs into the last scan line: the four narrowing samples go, the rest stay."""
    rows = np.arange(20.0, 121.0, 2.0)
    lo, hi = 50.0 - 0.05 * rows, 80.0 + 0.05 * rows
    cap = np.array([14.0, 12.0, 10.0, 8.0])  # how far in each side the cap is
    lo[:4] += cap
    hi[:4] -= cap
    lo_t, hi_t, rows_t = _trim_caps(lo, hi, rows, 640.0, last_row=120.0)
    assert rows_t[0] == rows[4] and rows_t[-1] == rows[-1]
    np.testing.assert_array_equal(lo_t, lo[4:])
    np.testing.assert_array_equal(hi_t, hi[4:])
    # The same cap at the bottom end is trimmed only when asked to (``last_row``).
    flip = rows[-1] + rows[0] - rows[::-1]
    _, _, rows_f = _trim_caps(lo[::-1], hi[::-1], flip, 640.0)
    assert len(rows_f) == len(rows)
    _, _, rows_f = _trim_caps(lo[::-1], hi[::-1], flip, 640.0, last_row=200.0)
    assert rows_f[-1] == flip[-5]
    # Where the blob is cut by a side border (its first column, -0.5 as _scan reports it) it
    # is narrow, but that is not a cap.
    cut_lo, cut_hi = lo.copy(), hi.copy()
    cut_lo[:4], cut_hi[:4] = -0.5, 10.0
    _, _, rows_s = _trim_caps(cut_lo, cut_hi, rows, 640.0, last_row=120.0)
    assert rows_s[0] == rows[0]
    _, _, rows_s = _trim_caps(cut_lo + 1.0, cut_hi, rows, 640.0, last_row=120.0)  # off it
    assert rows_s[0] == rows[4]
    # With the blob's top on the first scan line (the image border), nothing is trimmed there.
    lo_b, _, rows_b = _trim_caps(lo, hi, rows - 20.0, 640.0, last_row=100.0)
    assert len(rows_b) == len(rows)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_edge_snr_is_the_step_over_the_floors_gradient_noise(seed):
    """A grey band (step ``A`` levels between pixel columns, so both edges sit at x.5) on a
    floor of white noise ``sigma``. Worked by hand for the gradient kernel [-1 -2 0 2 1] / 4
    summed over four rows and read half-way between two pixel centres: the step gives
    4 * 0.75 A = 3 A, the noise 2 * sqrt(28) / 8 sigma = 1.3229 sigma (the weights sum to
    one on equal channels), so the SNR is 2.268 A / sigma."""
    rng = np.random.default_rng(seed)
    h, w = 480, 640
    a, sigma = 12.0, 4.0
    img = np.full((h, w), 100.0)
    img[:, 300:340] += a  # low-side edge between columns 299 and 300, high side 339 / 340
    img = np.clip(np.round(img + rng.normal(0.0, sigma, img.shape)), 0, 255).astype(np.uint8)
    bgr = np.repeat(img[..., None], 3, axis=2)
    rows = np.arange(8.0, 472.0, 4.0)
    lo, hi = (rows, np.full(len(rows), 299.5)), (rows, np.full(len(rows), 339.5))
    weights = np.full(3, 1.0 / 3.0)
    expected = 3.0 * a / (2.0 * math.sqrt(28.0) / 8.0 * math.hypot(sigma, 1.0 / math.sqrt(12)))
    assert _edge_snr(bgr, True, weights, lo, hi) == pytest.approx(expected, rel=0.25)
    # Half the step, half the SNR (the noise is the same); no step, none.
    img2 = np.where(bgr > 0, bgr, 0).astype(np.int16)
    img2[:, 300:340] -= int(a / 2)
    half = _edge_snr(np.clip(img2, 0, 255).astype(np.uint8), True, weights, lo, hi)
    assert half == pytest.approx(expected / 2.0, rel=0.3)
    flat = np.clip(np.round(100.0 + rng.normal(0.0, sigma, (h, w, 1))), 0, 255)
    assert abs(_edge_snr(np.repeat(flat, 3, axis=2).astype(np.uint8), True, weights, lo, hi)) < 1.0


def _rippled_floor(
    rng: np.random.Generator, ripple: float, pipe: bool = True
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Sand ripples (crests 40 px apart, slightly oblique, ``ripple`` of the floor's level)
    and fine texture, with (``pipe``) a plain band 70 px wide of the floor's colour 1.7 times
    brighter, sharp edges at u = 250 + 0.1 v and that + 70 (raw pixels, no camera model).
    Returns the image and the two edges' u(v)."""
    h, w = 480, 640
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    tex = (1.0 + ripple * np.sin(2.0 * np.pi * (vv + 0.15 * uu) / 40.0)
           + 0.08 * cv2.GaussianBlur(rng.standard_normal((h, w)), (0, 0), 2.0))
    floor = np.array([120.0, 150.0, 110.0])
    left_u, right_u = 250.0 + 0.1 * vv, 320.0 + 0.1 * vv
    inside = (uu > left_u) & (uu < right_u) & pipe
    img = np.where(inside[..., None], 1.7 * floor, floor * tex[..., None])
    img = np.clip(img + rng.normal(0.0, 3.0, img.shape), 0, 255).astype(np.uint8)
    return img, (left_u[:, 0], right_u[:, 0])


def _edges_on(det, truth_u: tuple[np.ndarray, np.ndarray]) -> None:
    for _, err in _polyline_errors(det, truth_u):
        assert np.median(err) < 0.7 and np.percentile(err, 95) < 1.5


def test_a_plain_pipe_on_a_strongly_rippled_floor_is_confident_and_ripples_alone_are_none():
    """The ripples spread the whole floor's colour so wide that the pipe's mean colour is
    only a few of its standard deviations out (the segmentation's contrast is low), but its
    edges stand far out of the gradient noise of the floor beside them: the detection clears
    the service's 0.4 gate, on the true edges. The same floor without the pipe gives none."""
    gate = 0.4  # [perception] min_confidence's default
    for seed in (0, 1, 2):
        img, truth = _rippled_floor(np.random.default_rng(seed), 0.2)
        det = PipetrackDetector().detect(img)
        assert det is not None and det.confidence >= gate
        _edges_on(det, truth)
        empty, _ = _rippled_floor(np.random.default_rng(seed), 0.2, pipe=False)
        assert PipetrackDetector().detect(empty) is None


def test_a_followed_pipe_is_kept_when_the_periodic_segmentation_misses_it():
    """Ripples grow stronger than the segmentation can see through (a fresh detector finds
    nothing), while the pipe stays plain: the detector that has been following it still
    reports it, on the true edges, although every frame is a periodic re-segmentation
    (``full_every=0``); once the pipe is gone, none."""
    det_seq = _CountingDetector(full_every=0)
    img, truth = _rippled_floor(np.random.default_rng(4), 0.05)
    first = det_seq.detect(img)
    assert first is not None
    _edges_on(first, truth)
    for seed in (5, 6, 7):
        img, truth = _rippled_floor(np.random.default_rng(seed), 0.3)
        assert PipetrackDetector().detect(img) is None
        det = det_seq.detect(img)
        assert det is not None
        _edges_on(det, truth)
    assert det_seq.full_passes == 4  # the segmentation still ran on every frame
    empty, _ = _rippled_floor(np.random.default_rng(8), 0.3, pipe=False)
    assert det_seq.detect(empty) is None


class _SegmentCountingDetector(PipetrackDetector):
    """Counts the segmentation passes inside the whole-image ones (a spy)."""

    segment_passes = 0

    def _segment(self, *args):
        self.segment_passes += 1
        return super()._segment(*args)


def _wide_band(rng: np.random.Generator, band: bool = True) -> tuple[np.ndarray, tuple]:
    """A floor with fine texture and (``band``) a band 170 px wide of its colour, 1.5 times
    brighter, slanting 0.15 px per row (raw pixels, no camera model): the image and the
    band's two edges' u(v)."""
    h, w = 480, 640
    texture = 1.0 + 0.06 * cv2.GaussianBlur(rng.standard_normal((h, w)), (0, 0), 3.0)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    left_u = 120.0 + 0.15 * vv
    right_u = left_u + 170.0
    floor = np.array([90.0, 120.0, 80.0])
    inside = ((uu > left_u) & (uu < right_u) & band)[..., None]
    img = np.where(inside, 1.5 * floor, floor) * texture[..., None]
    img = np.clip(img + rng.normal(0.0, 3.0, img.shape), 0, 255).astype(np.uint8)
    return img, (left_u[:, 0], right_u[:, 0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_band_a_quarter_of_the_frame_wide_is_not_taken_for_the_background(seed):
    """A band 170 px wide (over a quarter of the 640 px frame: a riser close to the narrow
    camera) of the floor's own colour, 1.5 times brighter, slanting 0.15 px per row: wider
    than the default background median can see past (the fit follows it and nothing
    segments), so the segmentation is run again with the wider one; both edges are found
    on the true edges (raw pixels, no camera model)."""
    img, truth = _wide_band(np.random.default_rng(seed))
    det = _SegmentCountingDetector()
    found = det.detect(img)
    assert found is not None
    _edges_on(found, truth)
    assert det.segment_passes == 2  # the default median, then the wider one


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_floor_without_a_pipe_is_segmented_once(seed):
    """The same floor without the band: nothing to find, and the wider median's fit ends on
    the same blocks as the default one's (both exclude nothing a plain floor has), so the
    segmentation, which would be the same, is not run a second time."""
    img, _ = _wide_band(np.random.default_rng(seed), band=False)
    det = _SegmentCountingDetector()
    assert det.detect(img) is None
    assert det.segment_passes == 1


def _pipe_beside_a_bright_border_strip(
    rng: np.random.Generator, strip: bool = True
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """A band 60 px wide, 1.6 times the floor's brightness, with edges at u = 300 + 0.1 v and
    that + 60, and (``strip``) a strip 150 px wide along the left border 2.5 times as bright
    (raw pixels, no camera model): the image and the band's two edges' u(v)."""
    h, w = 480, 640
    texture = 1.0 + 0.06 * cv2.GaussianBlur(rng.standard_normal((h, w)), (0, 0), 3.0)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    left_u, right_u = 300.0 + 0.1 * vv, 360.0 + 0.1 * vv
    floor = np.array([90.0, 120.0, 80.0])
    pipe = ((uu > left_u) & (uu < right_u))[..., None]
    side = ((uu < 150.0) & strip)[..., None]
    img = np.where(pipe, 1.6 * floor, np.where(side, 2.5 * floor, floor)) * texture[..., None]
    img = np.clip(img + rng.normal(0.0, 3.0, img.shape), 0, 255).astype(np.uint8)
    return img, (left_u[:, 0], right_u[:, 0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_followed_pipe_is_kept_when_the_segmentation_finds_one_edge_along_the_border(seed):
    """A brighter strip along the border, larger than the pipe, takes the segmentation: it
    has one edge in view (its other side is the border), so a fresh detector reports none.
    A detector that was following the pipe still reports it, on the true edges, although the
    frame is a periodic re-segmentation (``full_every=0``)."""
    det = PipetrackDetector(full_every=0)
    first_img, truth = _pipe_beside_a_bright_border_strip(np.random.default_rng(seed), False)
    first = det.detect(first_img)
    assert first is not None
    _edges_on(first, truth)
    img, truth = _pipe_beside_a_bright_border_strip(np.random.default_rng(seed + 10))
    assert PipetrackDetector().detect(img) is None
    found = det.detect(img)
    assert found is not None
    _edges_on(found, truth)


@pytest.mark.parametrize("vertical", [True, False])
def test_scan_line_windows_are_the_pixels_along_the_line_clamped_to_the_border(vertical):
    """Each window holds the m pixels from its start on along its scan line (a row when
    ``vertical``, else a column), a pixel off the image replaced by the nearest one on the
    border, whatever the window's position: checked pixel by pixel against the image, for
    windows inside, over either border, and with a start per line."""
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    h, w = (48, 64) if vertical else (64, 48)  # scan lines, positions along them
    m = 9
    line = np.array([[0, 5, 20, h - 1], [1, 6, 21, h - 1]])  # (lines, n)
    start = np.array([[-12, -3, 10, w - 4], [-2, w - m, w + 5, 0]])
    got = _windows(img, vertical, line, start, m)
    assert got.shape == (2, 4, m, 3) and got.dtype == np.float32
    for i in range(2):
        for j in range(4):
            for k in range(m):
                at = min(max(int(start[i, j]) + k, 0), w - 1)
                pixel = img[line[i, j], at] if vertical else img[at, line[i, j]]
                assert np.array_equal(got[i, j, k], pixel.astype(np.float32))
    # One start per scan line broadcast over the lines.
    shared = _windows(img, vertical, line, start[0], m)
    assert np.array_equal(shared[0], got[0])


def test_a_detector_gives_each_image_the_same_result_as_a_fresh_one():
    """The segmentation keeps its whole-image work arrays from frame to frame: what it finds
    in an image must not depend on the images it saw before (here: a pipe, a floor without
    one, another pipe, each on a whole-image segmentation)."""
    rng = np.random.default_rng(8)
    images = [_analytic_pipe(150.0, rng)[0], _rippled_floor(rng, 0.25, pipe=False)[0],
              _analytic_pipe(330.0, rng)[0]]
    det = PipetrackDetector(full_every=0)
    for i, img in enumerate(images):
        got, fresh = det.detect(img), PipetrackDetector(full_every=0).detect(img)
        assert (got is None) == (fresh is None) == (i == 1)
        if got is not None and fresh is not None:
            for a, b in zip(got.edges, fresh.edges, strict=True):
                assert a.p0_px == b.p0_px and a.p1_px == b.p1_px
            assert got.confidence == fresh.confidence


def _small_stub(
    rng: np.random.Generator, top_v: float, width_px: float, contrast: float = 1.0
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """A textured floor with a band ``width_px`` wide from row ``top_v`` to the bottom border
    (u = 300 + 0.2 v at its left edge); returns the image and the two edges' u(v) per row."""
    h, w = 480, 640
    texture = 1.0 + 0.05 * cv2.GaussianBlur(rng.standard_normal((h, w)), (0, 0), 3.0)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    left_u = 300.0 + 0.2 * vv
    right_u = left_u + width_px
    inside = (uu > left_u) & (uu < right_u) & (vv >= top_v)
    floor = np.array([100.0, 120.0, 90.0])
    img = np.where(inside[..., None], floor + contrast * np.array([-25.0, 25.0, 10.0]), floor)
    img = np.clip(img * texture[..., None] + rng.normal(0.0, 6.0, (h, w, 3)), 0, 255)
    return img.astype(np.uint8), (left_u[:, 0], right_u[:, 0])


def test_the_tracks_expected_edges_find_a_pipe_the_segmentation_cannot():
    """A pipe stub 10 px wide and 50 rows long at the bottom border is smaller than the
    smallest blob the segmentation takes for a pipe: alone, the detector reports none. Given
    where the track expects the edges (2 px off), it finds both on the true silhouette. The
    same expectation on a floor without the pipe, or turned 10 deg, finds nothing."""
    rng = np.random.default_rng(31)
    det = PipetrackDetector()
    clear, _ = _small_stub(rng, 0.0, 40.0)
    floor, _ = _small_stub(rng, 480.0, 40.0)
    assert det.detect(clear) is not None  # learns the pipe's colour
    assert det.detect(floor) is None  # and loses it
    img, (left_u, right_u) = _small_stub(rng, 430.0, 10.0)
    rows = np.arange(430.0, 480.0)
    expected = tuple(np.column_stack([u[430:] + 2.0, rows]) for u in (left_u, right_u))
    assert PipetrackDetector().detect(img) is None
    assert det.detect(img) is None
    found = det.detect(img, expected=expected)
    assert found is not None and found.confidence > 0.5
    for edge, true_u in zip(sorted(found.edges, key=lambda e: e.p0_px[0]), (left_u, right_u),
                            strict=True):
        u, v = edge.points_px[:, 0], edge.points_px[:, 1]
        assert v.min() > 420.0
        assert np.median(np.abs(u - np.interp(v, np.arange(480.0), true_u))) < 0.5
    det.reset()
    assert det.detect(floor, expected=expected) is None
    # Turned 10 deg about the stub's middle: it crosses the true edges instead of following.
    c, s = math.cos(math.radians(10.0)), math.sin(math.radians(10.0))
    mid = np.array([left_u[455] + 5.0, 455.0])
    turned = tuple((e - mid) @ np.array([[c, s], [-s, c]]) + mid for e in expected)
    det.reset()
    assert det.detect(img, expected=turned) is None


def test_without_a_learned_colour_the_expected_edges_are_not_searched():
    """The expected edges are searched in the channel mix of the detector's last detection:
    a detector that has seen none yet reports none, even given them."""
    rng = np.random.default_rng(32)
    img, (left_u, right_u) = _small_stub(rng, 430.0, 10.0)
    rows = np.arange(430.0, 480.0)
    expected = tuple(np.column_stack([u[430:], rows]) for u in (left_u, right_u))
    assert PipetrackDetector().detect(img, expected=expected) is None


def test_expected_edges_given_as_a_function_are_computed_only_when_needed():
    """The follower passes the projection as a function: a detector that finds the pipe by
    itself, confidently, never calls it; one that finds nothing does, once."""
    rng = np.random.default_rng(33)
    calls = []
    clear, (left_u, right_u) = _small_stub(rng, 0.0, 40.0)
    floor, _ = _small_stub(rng, 480.0, 40.0)

    def expected():
        calls.append(1)
        rows = np.arange(0.0, 480.0)
        return tuple(np.column_stack([u, rows]) for u in (left_u, right_u))

    det = PipetrackDetector()
    assert det.detect(clear, expected=expected) is not None
    assert det.detect(clear, expected=expected) is not None
    assert calls == []
    assert det.detect(floor, expected=expected) is None
    assert calls == [1]
