"""The riser detector of seed 001 (steel lazy wave riser tracking), faithfully.

The paper (sections 3.2 and 6.1): bilateral denoising of the grey image, Canny edges, the
Hough transform for straight features, then "a K-means clustering algorithm ... based on the
horizontal (x-axis) positions of detected edge pixels ... true riser edges tend to form two
dominant vertical edge clusters ... By identifying the two clusters with the highest number of
members, we effectively filtered out noise and isolated the strongest edge responses derived
from the Hough transform output. The mean positions of these two dominant clusters were then
computed and considered as the estimated left and right edges of the riser. The approximate
centerline of the riser was calculated as the midpoint between these two means."

Implemented as:

1. grey (the paper's Figures 4 and 5 are grey-level profiles);
2. ``cv2.bilateralFilter(grey, d=9, sigmaColor=75, sigmaSpace=75)``: the paper gives no
   parameters; these are OpenCV's documented typical values;
3. ``cv2.Canny(10, 30)``: the paper gives no thresholds. The tutorial pair 50/150 finds no
   edge at the paper's own contrast: its riser is a step of about 12 grey levels after
   filtering (Figures 4 and 5: 21-23 against 32-37), which a 3 x 3 Sobel turns into a
   response of about 4 x 12 = 48, far under the upper threshold of 150 that an edge must
   reach; nor at the SITL's, whose soft shaded pipe edges give responses of about 20-40.
   10/30 keeps the usual 1:3 ratio at a level that passes both. The price: the edges of a
   strongly textured floor pass too (see the tests);
4. ``cv2.HoughLinesP(rho=1 px, theta=1 deg, threshold=50, minLineLength=50, maxLineGap=10)``:
   not in the paper (its images are 400 x 300); OpenCV-tutorial values;
5. the edge points: every Hough segment rasterized at 1 px spacing along its length (so a long
   segment weighs more than a short one), and their x coordinates;
6. K-means (``cv2.kmeans``) on those x values with K = 3 clusters: the paper keeps "the two
   clusters with the highest number of members", which needs K > 2, and does not give K; 3 is
   the smallest that leaves one cluster for the noise. Initialisation is deterministic without
   touching OpenCV's global RNG: initial labels split the sorted values into K equal-count runs
   (``KMEANS_USE_INITIAL_LABELS``, one attempt);
7. the two largest clusters; their mean x are the left and right edges, each reported as a
   vertical image line at that x over the rows its points span; the centre line is the
   vertical line at the midpoint of the two means.

How that limits it here: the paper's riser is seen from the side and runs up the image, so its
edges are vertical lines and x alone separates them. A down-looking pipeline camera sees the
pipe at any angle and in perspective: a slanted edge spreads its points over a wide range of x,
the left and right edges overlap in x, and K-means on x then cuts the points into bands of x
that are neither edge. The detector returns such a detection anyway (that is the seed's
behaviour), with vertical edge lines that do not follow the pipe. ``axis="auto"`` (not in the
paper, a separate option) clusters instead on the coordinate *across* the dominant direction of
the Hough segments (their length-weighted mean direction, averaged on doubled angles so that
opposite orientations agree) and fits each kept cluster's points with a total-least-squares
line, which works at any pipe angle; with ``axis="x"`` (the default) the detector is the
paper's.

A weakness of the rule itself, in either mode: when one edge is much stronger than the other
(a lit flank against a shaded one), K-means spends two clusters on the strong edge and one on
the weak edge, and "the two largest clusters" are then both halves of the strong edge: one
edge exact, the other missed, the centre off by half the pipe's width (the SITL's narrow left
camera, in most frames; see the tests).

Confidence: the share of all Hough edge points that fall in the two kept clusters, in [0, 1]
(the paper's rationale: the edges are the dominant clusters, noise is scattered).
"""

from __future__ import annotations

import math
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.perception.base import Detection, Detector, EdgeLine, Expectation
from companion.perception.seed000 import midline, ordered_edges, segment_edge_line

__all__ = ["Seed001Detector"]

Points = NDArray[np.float64]


class Seed001Detector(Detector):
    """Seed 001's detector: bilateral filter, Canny, Hough, K-means on edge x, two clusters.

    :param axis: ``"x"`` (default, the paper: cluster on the image x of the edge points) or
        ``"auto"`` (cluster across the dominant Hough direction; see the module docstring).
    :param k: number of K-means clusters (> 2; the two largest are kept).
    :param bilateral: (d, sigmaColor, sigmaSpace) of ``cv2.bilateralFilter``.
    :param canny: (low, high) hysteresis thresholds of ``cv2.Canny``.
    :param hough_threshold, min_line_length_px, max_line_gap_px: ``cv2.HoughLinesP``.
    :param sample_step_px: spacing of the samples in the reported ``EdgeLine.points_px``.
    :raises ValueError: on ``k < 3`` or an unknown ``axis``.
    """

    def __init__(
        self,
        *,
        axis: Literal["x", "auto"] = "x",
        k: int = 3,
        bilateral: tuple[int, float, float] = (9, 75.0, 75.0),
        canny: tuple[float, float] = (10.0, 30.0),
        hough_threshold: int = 50,
        min_line_length_px: float = 50.0,
        max_line_gap_px: float = 10.0,
        sample_step_px: float = 2.0,
    ) -> None:
        if axis not in ("x", "auto"):
            raise ValueError(f"axis must be 'x' or 'auto', got {axis!r}")
        if k < 3:
            raise ValueError(f"k must be >= 3 (the two largest clusters are kept), got {k}")
        self.axis = axis
        self.k = k
        self.bilateral = bilateral
        self.canny = canny
        self.hough_threshold = hough_threshold
        self.min_line_length_px = min_line_length_px
        self.max_line_gap_px = max_line_gap_px
        self.sample_step_px = sample_step_px

    def detect(
        self, image: NDArray[np.uint8], *, expected: Expectation | None = None
    ) -> Detection | None:
        """Detect the riser/pipe in a BGR or grey ``image``.

        None when Hough finds fewer than two segments (one segment cannot give two edges)
        or K-means leaves fewer than two non-empty clusters.
        """
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        d, sigma_colour, sigma_space = self.bilateral
        smooth = cv2.bilateralFilter(grey, d, sigma_colour, sigma_space)
        edges = cv2.Canny(smooth, self.canny[0], self.canny[1])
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
        seg = segments.reshape(-1, 4).astype(np.float64)
        points = _rasterize(seg)
        if self.axis == "x":
            coord = points[:, 0]
            direction = np.array([0.0, 1.0])
        else:
            direction = _dominant_direction(seg)
            coord = points @ np.array([-direction[1], direction[0]])  # across the pipe
        labels = _kmeans_1d(coord, self.k)
        counts = np.bincount(labels, minlength=self.k)
        order = np.argsort(-counts, kind="stable")
        if counts[order[1]] == 0:
            return None
        kept = [points[labels == c] for c in order[:2]]
        confidence = float(counts[order[0]] + counts[order[1]]) / float(len(points))
        if self.axis == "x":
            lines = [self._vertical(p) for p in kept]
            centre_x = 0.5 * float(kept[0][:, 0].mean() + kept[1][:, 0].mean())
            v = np.concatenate([kept[0][:, 1], kept[1][:, 1]])
            centre = segment_edge_line(
                np.array([centre_x, v.min()]), np.array([centre_x, v.max()]), self.sample_step_px
            )
        else:
            lines = [self._fitted(p, direction) for p in kept]
            centre = midline(lines[0], lines[1], self.sample_step_px)
        edges_pair = ordered_edges(lines[0], lines[1])
        return Detection(edges_pair, centre, min(1.0, confidence))

    def _vertical(self, pts: Points) -> EdgeLine:
        """The paper's edge: the vertical line at the cluster's mean x, over its rows."""
        x = float(pts[:, 0].mean())
        return segment_edge_line(
            np.array([x, float(pts[:, 1].min())]),
            np.array([x, float(pts[:, 1].max())]),
            self.sample_step_px,
        )

    def _fitted(self, pts: Points, direction: Points) -> EdgeLine:
        """``axis="auto"``: the total-least-squares line of the cluster, over its extent."""
        mean = pts.mean(axis=0)
        c = pts - mean
        _, _, vt = np.linalg.svd(c, full_matrices=False)
        u = vt[0] if vt[0] @ direction >= 0.0 else -vt[0]
        s = c @ u
        return segment_edge_line(mean + s.min() * u, mean + s.max() * u, self.sample_step_px)


def _rasterize(seg: Points) -> Points:
    """Points every ~1 px along each segment (x0, y0, x1, y1), both ends included: (n, 2)."""
    out = []
    for x0, y0, x1, y1 in seg:
        n = int(math.ceil(math.hypot(x1 - x0, y1 - y0))) + 1
        t = np.linspace(0.0, 1.0, n)
        out.append(np.column_stack([x0 + t * (x1 - x0), y0 + t * (y1 - y0)]))
    return np.vstack(out)


def _dominant_direction(seg: Points) -> Points:
    """Length-weighted mean direction of the segments, on doubled angles (a segment and its
    reverse agree), as a unit vector with a non-negative v component."""
    d = seg[:, 2:] - seg[:, :2]
    length = np.hypot(d[:, 0], d[:, 1])
    ang2 = 2.0 * np.arctan2(d[:, 1], d[:, 0])
    half = 0.5 * math.atan2(
        float((length * np.sin(ang2)).sum()), float((length * np.cos(ang2)).sum())
    )
    u = np.array([math.cos(half), math.sin(half)])
    return u if u[1] >= 0.0 else -u


def _kmeans_1d(values: Points, k: int) -> NDArray[np.intp]:
    """``cv2.kmeans`` labels of 1-D ``values`` into ``k`` clusters, deterministically: the
    initial labels cut the sorted values into k runs of equal count."""
    n = len(values)
    k = min(k, n)
    data = values.astype(np.float32).reshape(-1, 1)
    init = np.empty(n, dtype=np.int32)
    init[np.argsort(values, kind="stable")] = (np.arange(n) * k) // n
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 0.01)
    _, labels, _ = cv2.kmeans(
        data, k, init.reshape(-1, 1), criteria, 1, cv2.KMEANS_USE_INITIAL_LABELS
    )
    return np.asarray(labels.ravel(), dtype=np.intp)
