"""The pipe detector of seed 000 (SINTEF: stereo + echo sounder), section 2.1, faithfully.

The paper, section 2.1 ("Pipe detection in images"): "The pipe is segmented out in the camera
images by thresholding using Otsu's method. The thresholded image is then eroded using a disk
of size 21 pixels in order to remove noise objects in the image, before edges are found using a
Sobel filter. The Hough transform is used for detecting lines in the image, and line segments
with a minimum length of 100 pixels, containing no gaps bigger than 40 pixels, are extracted.
In the presence of two detected lines, the pipe is detected as the center line in the middle of
these."

Implemented as:

1. grey (OpenCV's BGR -> grey weights);
2. Otsu threshold (``cv2.THRESH_OTSU``) with the **pipe as the bright class** by default. The
   paper does not say which side is the pipe, and its Figure 1 survives in our copy only as
   its caption; what the caption and the text fix is the order "segmentation, then erosion to
   remove noise objects", and erosion removes small *foreground* (white) objects only, so the
   pipe must be the white class of the thresholded image. The pool pipes were orange (grey
   about 150 for pure orange with OpenCV's weights) over a pool floor, and the SITL's coated
   pipe is a bright yellow over a darker seafloor: both bright. ``pipe_polarity="dark"``
   inverts the threshold for a dark pipe on a bright floor (a riser against open water);
3. erosion with a 21 px disk (``cv2.getStructuringElement(MORPH_ELLIPSE, (21, 21))``);
4. Sobel (3 x 3, both directions) of the eroded binary image; every pixel with a non-zero
   gradient is an edge pixel (the image is binary, so there is no threshold to choose);
5. probabilistic Hough (``cv2.HoughLinesP``): minLineLength = 100 px, maxLineGap = 40 px from
   the paper; rho = 1 px, theta = 1 deg and an accumulator threshold of 50 votes are not given
   in the paper and are OpenCV-typical values;
6. the two lines: the paper assumes exactly two. The Sobel band along each boundary is two
   pixels wide, so Hough returns several near-duplicate segments per boundary; the rule used
   here is "the two longest roughly parallel lines": the longest segment, then the longest
   segment within ``max_angle_deg`` (10 deg) of it whose midpoint lies at least
   ``min_separation_px`` (6 px, three Sobel bands) from its line, i.e. on another boundary.
   Fewer than two such lines: no pipe;
7. the centre line: the line midway between the two (the bisector of two nearly parallel
   lines), over the union of their extents.

Consequences of being faithful (the baseline to beat): the erosion moves each boundary ~10 px
(the disk's radius) into the pipe, so both edges lie ~10 px *inside* the true silhouette (the
centre line is unbiased by symmetry, but the pipe's apparent width is 20 px short, and a pipe
narrower than ~21 px vanishes). A single global grey threshold splits lamp-lit floor from dark
floor as readily as pipe from floor. Edge positions are whole Hough pixels (no subpixel
refinement), in raw (distorted) pixels.

Confidence: ``min(1, L_short / (0.5 * diagonal))``, where ``L_short`` is the length of the
shorter of the two lines and ``diagonal`` the image diagonal, px: two lines each spanning half
the image or more are full confidence; the threshold the seed applies is only "two lines".
"""

from __future__ import annotations

import math
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.perception.base import Detection, Detector, EdgeLine, Expectation

__all__ = ["Seed000Detector", "midline", "ordered_edges", "segment_edge_line"]

Points = NDArray[np.float64]


class Seed000Detector(Detector):
    """Seed 000's detector: Otsu, 21 px disk erosion, Sobel, Hough, two lines, centre line.

    :param pipe_polarity: ``"bright"`` (default: the pipe is Otsu's brighter class) or
        ``"dark"``.
    :param erosion_px: diameter of the erosion disk, px (the paper: 21).
    :param min_line_length_px: Hough's minimum segment length, px (the paper: 100).
    :param max_line_gap_px: Hough's largest gap inside a segment, px (the paper: 40).
    :param hough_threshold: accumulator votes for a line (not in the paper; 50).
    :param max_angle_deg: two lines more than this apart in direction are not a pipe's edges.
    :param min_separation_px: a second line closer than this to the first is the same
        boundary (a duplicate from the two-pixel Sobel band), not the other edge.
    :param sample_step_px: spacing of the samples along each line in ``EdgeLine.points_px``.
    :raises ValueError: on a non-positive size or an unknown polarity.
    """

    def __init__(
        self,
        *,
        pipe_polarity: Literal["bright", "dark"] = "bright",
        erosion_px: int = 21,
        min_line_length_px: float = 100.0,
        max_line_gap_px: float = 40.0,
        hough_threshold: int = 50,
        max_angle_deg: float = 10.0,
        min_separation_px: float = 6.0,
        sample_step_px: float = 2.0,
    ) -> None:
        if pipe_polarity not in ("bright", "dark"):
            raise ValueError(f"pipe_polarity must be 'bright' or 'dark', got {pipe_polarity!r}")
        if erosion_px < 1 or min_line_length_px <= 0 or sample_step_px <= 0:
            raise ValueError("erosion_px, min_line_length_px and sample_step_px must be > 0")
        self.pipe_polarity = pipe_polarity
        self.min_line_length_px = min_line_length_px
        self.max_line_gap_px = max_line_gap_px
        self.hough_threshold = hough_threshold
        self.max_angle_deg = max_angle_deg
        self.min_separation_px = min_separation_px
        self.sample_step_px = sample_step_px
        self._disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (erosion_px, erosion_px))

    def detect(
        self, image: NDArray[np.uint8], *, expected: Expectation | None = None
    ) -> Detection | None:
        """Detect the pipe in a BGR or grey ``image``; None without two suitable lines."""
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        mode = cv2.THRESH_BINARY if self.pipe_polarity == "bright" else cv2.THRESH_BINARY_INV
        _, binary = cv2.threshold(grey, 0, 255, mode + cv2.THRESH_OTSU)
        eroded = cv2.erode(binary, self._disk)
        gx = cv2.Sobel(eroded, cv2.CV_16S, 1, 0, ksize=3)
        gy = cv2.Sobel(eroded, cv2.CV_16S, 0, 1, ksize=3)
        edges = cv2.bitwise_or(cv2.convertScaleAbs(gx), cv2.convertScaleAbs(gy))
        segments = cv2.HoughLinesP(
            edges,
            1.0,
            math.pi / 180.0,
            self.hough_threshold,
            minLineLength=self.min_line_length_px,
            maxLineGap=self.max_line_gap_px,
        )
        if segments is None or len(segments) < 2:
            return None
        pair = self._two_lines(segments.reshape(-1, 4).astype(np.float64))
        if pair is None:
            return None
        a, b = pair
        diag = math.hypot(grey.shape[0], grey.shape[1])
        short = min(float(np.hypot(*(a[2:] - a[:2]))), float(np.hypot(*(b[2:] - b[:2]))))
        confidence = min(1.0, short / (0.5 * diag))
        ea = segment_edge_line(a[:2], a[2:], self.sample_step_px)
        eb = segment_edge_line(b[:2], b[2:], self.sample_step_px)
        return Detection(ordered_edges(ea, eb), midline(ea, eb, self.sample_step_px), confidence)

    def _two_lines(self, seg: Points) -> tuple[Points, Points] | None:
        """The longest segment and the longest one roughly parallel to it on another boundary.

        ``seg`` is (n, 4) of (x0, y0, x1, y1). Ties in length keep Hough's order (stable sort),
        so the choice is deterministic.
        """
        d = seg[:, 2:] - seg[:, :2]
        length = np.hypot(d[:, 0], d[:, 1])
        order = np.argsort(-length, kind="stable")
        first = seg[order[0]]
        u = d[order[0]] / length[order[0]]
        normal = np.array([-u[1], u[0]])
        cos_max = math.cos(math.radians(self.max_angle_deg))
        for j in order[1:]:
            if length[j] <= 0.0:
                continue
            parallel = abs(float(d[j] @ u)) / length[j] >= cos_max
            mid = 0.5 * (seg[j, :2] + seg[j, 2:])
            apart = abs(float((mid - first[:2]) @ normal)) >= self.min_separation_px
            if parallel and apart:
                return first, seg[j]
        return None


def segment_edge_line(p0: Points, p1: Points, step_px: float = 2.0) -> EdgeLine:
    """An :class:`EdgeLine` for the segment p0 -> p1 (pixels), sampled every ~``step_px``
    from end to end (the localizer fits its plane to the samples)."""
    n = max(2, int(math.ceil(float(np.hypot(*(p1 - p0))) / step_px)) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    pts = np.asarray(p0[None, :] * (1.0 - t) + p1[None, :] * t, dtype=np.float64)
    return EdgeLine(pts, (float(p0[0]), float(p0[1])), (float(p1[0]), float(p1[1])))


def midline(a: EdgeLine, b: EdgeLine, step_px: float = 2.0) -> EdgeLine:
    """The line midway between two roughly parallel lines, over the union of their extents.

    Along the mean direction ``d`` of the two (oriented alike), the union of the segments'
    projections is [s0, s1]; at s0 and s1 each (infinite) line is cut by the perpendicular to
    ``d``, and the centre line joins the midpoints of the two cuts.
    """
    pa0, pa1 = np.array(a.p0_px), np.array(a.p1_px)
    pb0, pb1 = np.array(b.p0_px), np.array(b.p1_px)
    da, db = pa1 - pa0, pb1 - pb0
    if da @ db < 0.0:
        pb0, pb1, db = pb1, pb0, -db
    d = da / np.linalg.norm(da) + db / np.linalg.norm(db)
    d /= np.linalg.norm(d)
    s = np.array([pa0 @ d, pa1 @ d, pb0 @ d, pb1 @ d])
    ends = []
    for s_end in (float(s.min()), float(s.max())):
        # The point p + t * dp of each line whose projection on d is s_end.
        qa = pa0 + (s_end - pa0 @ d) / (da @ d) * da
        qb = pb0 + (s_end - pb0 @ d) / (db @ d) * db
        ends.append(0.5 * (qa + qb))
    return segment_edge_line(ends[0], ends[1], step_px)


def ordered_edges(a: EdgeLine, b: EdgeLine) -> tuple[EdgeLine, EdgeLine]:
    """The two edges in a fixed order: for a pipe running up and down the image (judged by
    ``a``'s direction), the one with the smaller mean u first (left, right); for a pipe
    running across it, the one with the smaller mean v first (top, bottom)."""
    ma, mb = a.points_px.mean(axis=0), b.points_px.mean(axis=0)
    d = np.array(a.p1_px) - np.array(a.p0_px)
    axis = 0 if abs(d[1]) >= abs(d[0]) else 1
    return (a, b) if ma[axis] <= mb[axis] else (b, a)
