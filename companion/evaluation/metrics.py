"""The seeds' evaluation metrics, as pure functions (issue 5, item 6).

Seed 000 (Breivik, Fjerdingen, Skotheim: stereo + echo sounder pipeline localization):

- Table 1, :func:`mean_and_spread`: the errors of the localized axis against truth in the plane
  x = 1 m of the level frame, (y, z) in metres and (theta, phi) in degrees; "the mean value
  along each of the axis", "an average deviation mean ... as the length of the mean vectors",
  and the spread as "the square root of the eigenvalues of the data covariance matrices"
  (sample covariance, ``ddof = 1``; the paper does not say which, this is numpy's default).
- Table 2, :func:`classify_frame` and :func:`detection_table`: true / false positive and
  negative localizations, as fractions of all frames. Definitions used here (the paper judged
  them "by visual inspection of each image"; these make them measurable against truth):

  ``TP``  the pipe is visible and the localization is correct (within tolerances);
  ``FP``  a localization that is wrong, or one made when the pipe is not visible;
  ``TN``  the pipe is not visible and nothing is localized;
  ``FN``  the pipe is visible and nothing is localized.

  "Correct" is :func:`localization_correct`, the lockstep simulator's rule
  (:data:`companion.sim.lockstep.TP_POSITION_M`, :data:`~companion.sim.lockstep.TP_ANGLE_DEG`):
  position error at x = 1 m within the position tolerance and both angle errors within the
  angle tolerance.

Seed 001 (Ghasemi, Shiri: steel lazy wave riser tracking):

- Table 1, :func:`rasterize_polyline`, :func:`match_edge_pixels`, :func:`edge_scores`: edge
  pixels of the detected edge lines against the true silhouette edges, both rasterized one
  pixel wide; the paper counts them "using a small sliding window" without giving its size.
  Here a pixel is matched when a pixel of the other set lies in the ``(2 w + 1)`` x
  ``(2 w + 1)`` window centred on it (Chebyshev distance <= ``w``; ``w = 2`` px by default,
  :data:`DEFAULT_WINDOW_PX`). Precision = matched detected pixels / detected pixels, recall =
  matched true pixels / true pixels, F1 their harmonic mean, Dice = (matched detected +
  matched true) / (detected + true), IoU = Dice / (2 - Dice) (the same as matched / (matched
  + unmatched) with "matched" the mean of the two matched counts). With ``w = 0`` these are
  the exact pixel-set scores (Dice = F1).
- Figure 9, :func:`edge_midline_px` and :func:`centreline_deviation_px`: a centre line is the
  midline of two edges (per image row, or per column for a pipe that runs across the image):
  the true one of the two true silhouette edges (not the projected axis, which perspective
  moves off the silhouette's middle), the detected one of the two detected edge lines (for
  every detector here that is its own centre line). The deviation is the mean distance, in
  pixels, from the true centre line's samples to the detected line, over the rows (columns)
  that both span.

Not in the seeds: :func:`edge_step_snr`, how clearly each true edge pixel shows in the image
(the step between the pipe and what lies beside it, over the image noise). Seed 001's edges
were labelled by hand on real images, so only what a person could see was ever counted; the
simulator's truth has the whole silhouette, also where turbid water has washed it out. The
evaluation reports the recall over the pixels where the edge shows (:data:`VISIBLE_EDGE_SNR`)
beside the recall over all of them, to tell a detector's misses from the water's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "DEFAULT_WINDOW_PX",
    "VISIBLE_EDGE_SNR",
    "EdgeCounts",
    "EdgeScores",
    "MeanSpread",
    "Outcome",
    "centreline_deviation_px",
    "classify_frame",
    "detection_table",
    "edge_midline_px",
    "edge_scores",
    "edge_step_snr",
    "localization_correct",
    "match_edge_pixels",
    "mean_and_spread",
    "rasterize_polyline",
    "wrap_deg",
]

#: Half size of seed 001's "small sliding window", px (the paper gives no figure).
DEFAULT_WINDOW_PX = 2

#: A true edge pixel "shows" when its :func:`edge_step_snr` is at least this: the usual
#: three standard errors of a detection threshold.
VISIBLE_EDGE_SNR = 3.0

Outcome = Literal["tp", "fp", "tn", "fn"]
Pixels = NDArray[np.int64]


# --- seed 000, Table 1 -------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class MeanSpread:
    """Mean and spread of 2-D errors (seed 000 Table 1), in the errors' unit.

    :param n: number of error vectors.
    :param mean: the mean along each axis.
    :param mean_norm: the length of the mean vector ("average mean").
    :param spread: square roots of the eigenvalues of the sample covariance, ascending; None
        with fewer than two vectors.
    """

    n: int
    mean: tuple[float, float]
    mean_norm: float
    spread: tuple[float, float] | None


def mean_and_spread(errors: ArrayLike) -> MeanSpread | None:
    """Seed 000's mean and spread of an (n, 2) array of error vectors.

    :returns: None for no vectors.
    :raises ValueError: if ``errors`` is not (n, 2) or holds a non-finite value.
    """
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        return None
    if e.ndim != 2 or e.shape[1] != 2:
        raise ValueError(f"errors must have shape (n, 2), got {e.shape}")
    if not np.all(np.isfinite(e)):
        raise ValueError("errors must be finite")
    n = len(e)
    mean = e.mean(axis=0)
    spread: tuple[float, float] | None = None
    if n >= 2:
        # eigvalsh: ascending, real; clip the tiny negative values rounding can leave.
        ev = np.clip(np.linalg.eigvalsh(np.cov(e, rowvar=False, ddof=1)), 0.0, None)
        spread = (math.sqrt(float(ev[0])), math.sqrt(float(ev[1])))
    return MeanSpread(n, (float(mean[0]), float(mean[1])), float(np.hypot(*mean)), spread)


def wrap_deg(angle_deg: float) -> float:
    """An angle difference wrapped to (-180, 180] degrees."""
    a = math.remainder(angle_deg, 360.0)
    return 180.0 if a == -180.0 else a


# --- seed 000, Table 2 -------------------------------------------------------------------


def localization_correct(
    position_error_m: float,
    theta_error_deg: float,
    phi_error_deg: float,
    *,
    position_tol_m: float,
    angle_tol_deg: float,
) -> bool:
    """The lockstep simulator's "correct localization": position error (m, at x = 1 m) within
    ``position_tol_m`` and both angle errors (deg) within ``angle_tol_deg`` in magnitude."""
    return (
        position_error_m <= position_tol_m
        and abs(theta_error_deg) <= angle_tol_deg
        and abs(phi_error_deg) <= angle_tol_deg
    )


def classify_frame(visible: bool, localized: bool, correct: bool) -> Outcome:
    """One frame's seed 000 Table 2 category (module docstring); ``correct`` is ignored when
    nothing was localized."""
    if localized:
        return "tp" if visible and correct else "fp"
    return "fn" if visible else "tn"


def detection_table(outcomes: Sequence[Outcome], visible: Sequence[bool]) -> dict[str, float | int]:
    """Seed 000 Table 2 from per-frame outcomes.

    :param outcomes: one :data:`Outcome` per frame.
    :param visible: per frame, whether the pipe was visible (the TP rate is also given as a
        fraction of these frames: issue 5's "TP >= 95 % of those frames").
    :returns: ``{"frames", "tp", "fp", "tn", "fn"}`` (fractions of all frames, 0 for no
        frames), ``"visible_frames"`` and ``"tp_of_visible"`` (TP / visible frames, 0 when none).
    :raises ValueError: if the sequences differ in length or hold an unknown outcome.
    """
    if len(outcomes) != len(visible):
        raise ValueError(f"{len(outcomes)} outcomes for {len(visible)} visibility flags")
    counts = {"tp": 0, "fp": 0, "tn": 0, "fn": 0}
    for o in outcomes:
        if o not in counts:
            raise ValueError(f"unknown outcome {o!r}")
        counts[o] += 1
    n = len(outcomes)
    n_vis = sum(bool(v) for v in visible)
    out: dict[str, float | int] = {"frames": n}
    out.update({k: (c / n if n else 0.0) for k, c in counts.items()})
    out["visible_frames"] = n_vis
    out["tp_of_visible"] = counts["tp"] / n_vis if n_vis else 0.0
    return out


# --- seed 001, Table 1: edge pixels --------------------------------------------------------


def _clip_segments(
    p0: NDArray[np.float64], p1: NDArray[np.float64], width: int, height: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Liang-Barsky clip of segments (n, 2) -> (n, 2) to the image's pixel area [-0.5, W -
    0.5] x [-0.5, H - 0.5]: the clipped end points and which segments keep a part inside."""
    d = p1 - p0
    t0 = np.zeros(len(p0))
    t1 = np.ones(len(p0))
    keep = np.ones(len(p0), dtype=np.bool_)
    for p, q in (
        (-d[:, 0], p0[:, 0] + 0.5),
        (d[:, 0], width - 0.5 - p0[:, 0]),
        (-d[:, 1], p0[:, 1] + 0.5),
        (d[:, 1], height - 0.5 - p0[:, 1]),
    ):
        parallel = p == 0.0
        keep &= ~(parallel & (q < 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(parallel, 0.0, q / np.where(parallel, 1.0, p))
        t0 = np.where(~parallel & (p < 0.0), np.maximum(t0, r), t0)
        t1 = np.where(~parallel & (p > 0.0), np.minimum(t1, r), t1)
    keep &= t0 <= t1
    return p0 + t0[:, None] * d, p0 + t1[:, None] * d, keep


def _sample_segments(
    a: NDArray[np.float64], b: NDArray[np.float64], counts: NDArray[np.int64]
) -> NDArray[np.float64]:
    """``counts[i]`` points evenly from ``a[i]`` to ``b[i]`` inclusive (counts >= 2), stacked."""
    idx = np.repeat(np.arange(len(a)), counts)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    t = (np.arange(int(counts.sum())) - first) / np.repeat(counts - 1, counts)
    return np.asarray(a[idx] + t[:, None] * (b[idx] - a[idx]))


def rasterize_polyline(points_px: ArrayLike, width: int, height: int) -> Pixels:
    """The pixels a one-pixel-wide polyline covers, as unique (u, v) integer pairs (k, 2).

    Each segment is clipped to the image and sampled once per pixel step along its major axis
    (the DDA / Bresenham rule: one pixel per row of a steep line, per column of a flat one),
    each sample rounded to the nearest pixel centre (pixel centres at integer coordinates).

    :param points_px: (n, 2) vertices in pixels; one vertex gives one pixel.
    :param width, height: image size, px; pixels outside it are dropped.
    :raises ValueError: if ``points_px`` is not (n, 2) or the size is not positive.
    """
    if width < 1 or height < 1:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    pts = np.asarray(points_px, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points_px must have shape (n, 2), got {pts.shape}")
    if len(pts) == 1:
        samples = pts
    elif len(pts) > 1:
        c0, c1, keep = _clip_segments(pts[:-1], pts[1:], width, height)
        c0, c1 = c0[keep], c1[keep]
        counts = np.ceil(np.abs(c1 - c0).max(axis=1)).astype(np.int64) + 1
        samples = _sample_segments(c0, c1, np.maximum(counts, 2))
    else:
        samples = pts
    if len(samples) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    px = np.floor(samples + 0.5).astype(np.int64)
    inside = (px[:, 0] >= 0) & (px[:, 0] < width) & (px[:, 1] >= 0) & (px[:, 1] < height)
    px = px[inside]
    keys = np.unique(px[:, 1] * width + px[:, 0])
    return np.column_stack([keys % width, keys // width])


@dataclass(frozen=True, slots=True)
class EdgeCounts:
    """Edge pixel counts of one or more images (they add up over images).

    :param detected_px, truth_px: pixels of the detected and of the true edges.
    :param detected_matched_px: detected pixels with a true pixel in their window.
    :param truth_matched_px: true pixels with a detected pixel in their window.
    """

    detected_px: int = 0
    truth_px: int = 0
    detected_matched_px: int = 0
    truth_matched_px: int = 0

    def __add__(self, other: EdgeCounts) -> EdgeCounts:
        return EdgeCounts(
            self.detected_px + other.detected_px,
            self.truth_px + other.truth_px,
            self.detected_matched_px + other.detected_matched_px,
            self.truth_matched_px + other.truth_matched_px,
        )


def _near(points: Pixels, reference: Pixels, window_px: int) -> NDArray[np.bool_]:
    """For each pixel of ``points``, whether a pixel of ``reference`` lies within Chebyshev
    distance ``window_px`` (a sparse dilation of ``reference`` on a canvas over both sets)."""
    if len(points) == 0 or len(reference) == 0:
        return np.zeros(len(points), dtype=np.bool_)
    lo = np.minimum(points.min(axis=0), reference.min(axis=0)) - window_px
    hi = np.maximum(points.max(axis=0), reference.max(axis=0)) + window_px
    w, h = (hi - lo + 1).tolist()
    canvas = np.zeros((h, w), dtype=np.bool_)
    ref = reference - lo
    for du in range(-window_px, window_px + 1):
        for dv in range(-window_px, window_px + 1):
            canvas[ref[:, 1] + dv, ref[:, 0] + du] = True
    p = points - lo
    return np.asarray(canvas[p[:, 1], p[:, 0]])


def match_edge_pixels(
    detected: Pixels, truth: Pixels, window_px: int = DEFAULT_WINDOW_PX
) -> EdgeCounts:
    """Count seed 001's edge pixels with its sliding-window tolerance (module docstring).

    :param detected, truth: unique (u, v) integer pixels (:func:`rasterize_polyline`).
    :param window_px: half size ``w`` of the (2 w + 1) x (2 w + 1) window, px, >= 0.
    :raises ValueError: for a negative window.
    """
    if window_px < 0:
        raise ValueError(f"window_px must be >= 0, got {window_px}")
    d = np.asarray(detected, dtype=np.int64).reshape(-1, 2)
    t = np.asarray(truth, dtype=np.int64).reshape(-1, 2)
    return EdgeCounts(
        len(d), len(t), int(_near(d, t, window_px).sum()), int(_near(t, d, window_px).sum())
    )


@dataclass(frozen=True, slots=True)
class EdgeScores:
    """Seed 001 Table 1's scores as fractions in [0, 1]; None where a denominator is 0."""

    precision: float | None
    recall: float | None
    f1: float | None
    iou: float | None
    dice: float | None


def edge_scores(counts: EdgeCounts) -> EdgeScores:
    """Precision, recall, F1, IoU and Dice of edge pixel counts (module docstring)."""
    c = counts
    precision = c.detected_matched_px / c.detected_px if c.detected_px else None
    recall = c.truth_matched_px / c.truth_px if c.truth_px else None
    f1: float | None = None
    if precision is not None and recall is not None:
        f1 = 2.0 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    total = c.detected_px + c.truth_px
    dice = (c.detected_matched_px + c.truth_matched_px) / total if total else None
    iou = dice / (2.0 - dice) if dice is not None else None
    return EdgeScores(precision, recall, f1, iou, dice)


def edge_step_snr(
    image: NDArray[np.uint8],
    mask: NDArray[np.bool_],
    pixels: Pixels,
    *,
    band_px: tuple[float, float] = (2.0, 5.0),
    window_px: int = 7,
) -> NDArray[np.float64]:
    """How clearly the silhouette edge shows at each of ``pixels``: the step between the
    image's mean inside the silhouette and beside it, near the pixel, in standard errors of
    the image noise (the largest over the colour channels).

    Near each pixel means within the ``(2 window_px + 1)`` square around it, inside or
    outside the silhouette by ``band_px`` (from, to) px: the step is measured just off the
    edge (exact Euclidean distance to the silhouette), where blur and the edge's own
    anti-aliasing do not reach. The noise is the robust
    (median absolute deviation) spread of each channel's difference from its 3 x 3 mean over
    the whole image, scaled to a pixel's standard deviation for white noise; a textured floor
    adds to it, which only makes the figure conservative. A pixel with no image on one side
    (an edge along the image border) gets ``inf``: nothing says it does not show.

    :param image: (H, W, 3) BGR or (H, W) grey uint8 image, as the detectors see it.
    :param mask: (H, W) silhouette of the pipes (the renderer's).
    :param pixels: (n, 2) integer (u, v) pixels, inside the image.
    :returns: (n,) signal-to-noise ratios, >= 0.
    :raises ValueError: for mismatched shapes or pixels outside the image.
    """
    import cv2

    img = np.asarray(image)
    if img.ndim == 2:
        img = img[:, :, None]
    h, w = img.shape[:2]
    if np.shape(mask) != (h, w):
        raise ValueError(f"mask shape {np.shape(mask)} does not match the image's {(h, w)}")
    px = np.asarray(pixels, dtype=np.int64).reshape(-1, 2)
    if len(px) == 0:
        return np.zeros(0)
    if px.min() < 0 or np.any(px[:, 0] >= w) or np.any(px[:, 1] >= h):
        raise ValueError("pixels must lie inside the image")
    m = np.asarray(mask, dtype=np.uint8)
    d_in = cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d_out = cv2.distanceTransform(1 - m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    lo, hi = band_px
    inner = ((d_in >= lo) & (d_in <= hi)).astype(np.float32)
    outer = ((d_out >= lo) & (d_out <= hi)).astype(np.float32)
    k = (2 * window_px + 1, 2 * window_px + 1)

    def box(a: NDArray[np.float32]) -> NDArray[np.float64]:
        out = cv2.boxFilter(a, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
        return np.asarray(out, dtype=np.float64)

    u, v = px[:, 0], px[:, 1]
    n_in, n_out = box(inner)[v, u], box(outer)[v, u]
    best = np.zeros(len(px))
    for ch in range(img.shape[2]):
        g = np.ascontiguousarray(img[:, :, ch], dtype=np.float32)
        resid = g - cv2.blur(g, (3, 3), borderType=cv2.BORDER_REFLECT)
        med = float(np.median(resid))
        # A white-noise pixel minus its 3 x 3 mean (itself included) has 8/9 of its variance.
        sigma = 1.4826 * float(np.median(np.abs(resid - med))) / math.sqrt(8.0 / 9.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = box(g * inner)[v, u] / n_in - box(g * outer)[v, u] / n_out
            se = max(sigma, 1e-6) * np.sqrt(1.0 / n_in + 1.0 / n_out)
            best = np.maximum(best, np.abs(step) / se)
    best[(n_in == 0) | (n_out == 0)] = np.inf
    return best


# --- seed 001, Figure 9: centre line deviation ----------------------------------------------


def _densify(poly: NDArray[np.float64], step_px: float) -> NDArray[np.float64]:
    """Points every <= ``step_px`` along a polyline (n, 2), vertices included."""
    if len(poly) < 2:
        return poly.copy()
    a, b = poly[:-1], poly[1:]
    n = np.maximum(1, np.ceil(np.hypot(*(b - a).T) / step_px)).astype(np.int64)
    # Each segment without its first point (the previous segment's last), then the start.
    samples = _sample_segments(a, b, n + 1)
    first = np.cumsum(n + 1) - (n + 1)
    return np.vstack([poly[:1], np.delete(samples, first, axis=0)])


def _runs_along(points: NDArray[np.float64]) -> int:
    """1 (rows: v) when the points span at least as many rows as columns, else 0 (u)."""
    extent = points.max(axis=0) - points.min(axis=0)
    return 1 if extent[1] >= extent[0] else 0


def _crossings(
    poly: NDArray[np.float64], axis: int
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Where a polyline crosses each integer row (``axis`` 1) or column (``axis`` 0): the
    integer coordinates and the mean of the other coordinate over the crossings there (the
    polyline linearly interpolated; a vertex shared by two segments counts twice with one
    value, which leaves the mean as it is)."""
    other = 1 - axis
    if len(poly) < 2:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    a0, a1 = poly[:-1, axis], poly[1:, axis]
    o0, o1 = poly[:-1, other], poly[1:, other]
    lo, hi = np.ceil(np.minimum(a0, a1)), np.floor(np.maximum(a0, a1))
    n = np.maximum(hi - lo + 1.0, 0.0).astype(np.int64)
    idx = np.repeat(np.arange(len(a0)), n)
    c = lo[idx] + (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n))
    span = a1[idx] - a0[idx]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(span != 0.0, (c - a0[idx]) / span, 0.0)
    value = o0[idx] + t * (o1[idx] - o0[idx])
    bins, inverse = np.unique(c.astype(np.int64), return_inverse=True)
    return bins, np.bincount(inverse, weights=value) / np.bincount(inverse)


def edge_midline_px(edge_a: ArrayLike, edge_b: ArrayLike) -> NDArray[np.float64] | None:
    """A centre line: in every image row (column, for a pipe across the image) that both edges
    cross, the midpoint of the two edges' positions there.

    :param edge_a, edge_b: the two edges, (n, 2) pixel polylines (u, v).
    :returns: (k, 2) points (u, v) at integer rows (columns), in order; None when the edges
        share no row.
    """
    a = np.asarray(edge_a, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(edge_b, dtype=np.float64).reshape(-1, 2)
    if len(a) < 2 or len(b) < 2:
        return None
    axis = _runs_along(np.vstack([a, b]))
    bins_a, at_a = _crossings(a, axis)
    bins_b, at_b = _crossings(b, axis)
    common, ia, ib = np.intersect1d(bins_a, bins_b, return_indices=True)
    if len(common) == 0:
        return None
    mid = np.empty((len(common), 2))
    mid[:, axis] = common
    mid[:, 1 - axis] = 0.5 * (at_a[ia] + at_b[ib])
    return mid


def centreline_deviation_px(
    detected_centre_px: ArrayLike, truth_centre_px: ArrayLike, *, step_px: float = 0.5
) -> float | None:
    """Mean distance (px) from the true centre line to the detected one.

    :param detected_centre_px: the detected centre line, an (n, 2) polyline running along the
        rows (columns) it spans (a straight line: its two end points).
    :param truth_centre_px: the true centre line, an (m, 2) polyline (e.g.
        :func:`edge_midline_px`), sampled every ``step_px`` along its length.
    :returns: the mean, over the true samples whose row (column, when the true line runs
        across the image) lies within the detected line's rows (columns), of their
        perpendicular distance to the detected line: the offset across the rows at that row,
        times the cosine of the detected line's angle there; None when no sample is shared or
        the detected line spans no row (column).
    """
    det = np.asarray(detected_centre_px, dtype=np.float64).reshape(-1, 2)
    truth = np.asarray(truth_centre_px, dtype=np.float64).reshape(-1, 2)
    if len(det) < 2 or len(truth) == 0:
        return None
    samples = _densify(truth, step_px)
    axis = _runs_along(samples) if len(samples) > 1 else 1
    other = 1 - axis
    det = det[np.argsort(det[:, axis], kind="stable")]
    c, first = np.unique(det[:, axis], return_index=True)
    o = det[first, other]
    if len(c) < 2:
        return None
    # Half a pixel of slack: a detected line reported over rows 10..90 covers row 90's centre.
    sc = samples[:, axis]
    shared = samples[(sc >= c[0] - 0.5) & (sc <= c[-1] + 0.5)]
    if len(shared) == 0:
        return None
    slope = np.diff(o) / np.diff(c)
    i = np.clip(np.searchsorted(c, shared[:, axis]) - 1, 0, len(slope) - 1)
    at = o[i] + slope[i] * (shared[:, axis] - c[i])
    return float((np.abs(shared[:, other] - at) / np.sqrt(1.0 + slope[i] ** 2)).mean())
