"""pipetrack's own detector (issue 5, 1c).

1. Flat-field at half resolution (``segment_scale``): divide out a robust smooth background
   per channel (water attenuation, lamps and vignetting make the seafloor a ramp that a global
   threshold would split instead of pipe against floor).
2. Learn the floor's colour statistics (its texture's 3 x 3 covariance, with the pipe trimmed
   out) and segment what lies more than a few floor standard deviations from it (Mahalanobis
   distance: a pipe that differs from the floor in colour but not in brightness is found), with
   Otsu's split of that distance when it is higher; keep the largest elongated blob, else a
   compact blob on the image border as a pipe stub (the lit near stretch of a wide pipe whose
   far end fades into turbid water), kept only if its edges go on well past it.
3. Scan the blob's two boundaries across the pipe's image direction (rows when the pipe runs up
   and down the image, columns otherwise). Where the blob runs into the image border, its
   boundary is the border, not an edge: those samples are dropped. A pipe with one side beyond
   the border has no two-edge detection; its visible edge is followed frame to frame (a
   one-edge prior) so that the image is reported as none without segmenting it again. The
   blob's far-end cap inside the image (where the segmentation fades) is not an edge either.
4. Refine every boundary sample to subpixel accuracy at full resolution at the gradient peak of
   Fisher's discriminant between blob and floor (the channel mix that separates them best),
   then follow each edge past the blob's ends (the far end of a pipe, a few pixels wide, is
   lost by the segmentation), averaging along the edge, up to the image border or to where
   the edge fades. The samples, cleaned of isolated outliers, are the edge as seen
   (:attr:`~companion.perception.base.EdgeLine.polyline_px`), bend and lens distortion
   included.
5. Fit each edge as a straight line in *undistorted* coordinates when the camera model is
   known (a straight pipe is a straight line only after undistortion), with outlier rejection;
   a pipe that bends in view is fitted on its nearest samples (the localizer uses the line).
   Each edge's polyline is then continued along its fitted line as far as the colour gradient
   there, summed over long chunks, stands out of the noise (a far end too faint for any few
   scan lines).

Frame to frame, the previous frame's edges, moved as they moved the frame before, are searched
for on a few scan lines, shifted by the offset found there, and refined (steps 4 and 5 only);
the whole-image segmentation runs when that fails its checks and every ``full_every`` frames
(when that periodic segmentation finds nothing, or only one edge of something cut by the
border, the followed pipe is still looked for).

The confidence is the line fits' quality times a contrast in [0, 1]: the segmentation's (the
blob's colour against the whole floor's texture), or the edges' own when higher (their step
over the gradient noise of the floor next to them, :func:`_edge_snr`: a rippled, lamp-lit
floor spreads the whole image's colour statistics, not a plain pipe's edges).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.geometry.camera import PinholeCamera
from companion.perception.base import Detection, Detector, EdgeLine, Expectation, ExpectedEdges

log = logging.getLogger(__name__)

Points = NDArray[np.float64]

#: In the frame-to-frame pass, each edge needs this share of its samples on a clear step.
_MIN_VALID = 0.7
#: Half widths of the edge search window, full-resolution px: around the blob boundary (within
#: a pixel or two of the edge), and around the previous frame's edge (off by the image motion
#: since: 16 px is ~1 deg of yaw at 10 Hz on the narrow camera).
_HALF_WINDOW_FULL_PX = 10
_HALF_WINDOW_NEAR_PX = 6
#: Frame to frame, the previous edge, moved as it moved the frame before, is first searched
#: this far either side (px) on every fifth scan line (at least eight per edge), for the
#: change of image motion since (roll at up to 17 deg/s, the pass's peak, moves the narrow
#: camera's image ~29 px between 10 Hz frames; right after a whole-image segmentation the
#: motion is not known); the edge is then refined within :data:`_HALF_WINDOW_NEAR_PX` of the
#: previous edge moved by it.
_HALF_WINDOW_SEARCH_PX = 40
#: Where the track predicts the pipe (:meth:`PipetrackDetector._expected`): each edge is
#: searched this far either side of its predicted course (px; the track's prediction is
#: good to a few pixels while it is updated), and needs a clear step on this share of its
#: scan lines (the far end of a faint pipe fades: the fit and confidence checks decide).
_HINT_HALF_WINDOW_PX = 10
_HINT_MIN_VALID = 0.25
#: ... and each fitted edge must run within this angle of its predicted course (the track's
#: direction is good to a fraction of a degree; its projection to a pixel or two).
_HINT_MIN_COS = math.cos(math.radians(4.0))
_SEARCH_EVERY = 5
#: ... and this far (px) when the edges' motion since the frame before is known and already
#: applied: the motion changes by a few pixels per frame (roll accelerating at 29 deg/s^2,
#: the pass's peak, changes the narrow camera's image motion by ~5 px from frame to frame).
_HALF_WINDOW_MOVING_PX = 20
#: Frame to frame, a detection whose line-fit quality fell more than this below the previous
#: frame's is taken as lost (the whole-image segmentation runs instead).
_WARM_FIT_SLACK = 0.15
#: ... and without the search (the edges refined right where last frame's motion puts them),
#: this share of valid samples and this slack.
_PREDICTED_MIN_VALID = 0.9
_PREDICTED_FIT_SLACK = 0.05
#: Following an edge past its known samples (:func:`_extend`): scan lines predicted per step,
#: the search half window (px) around the prediction, the largest offset from it accepted
#: (px, plus a share of the distance predicted ahead), and the samples the prediction is
#: extrapolated from.
_EXTEND_CHUNK = 10
_EXTEND_HALF_WINDOW_PX = 5
_EXTEND_TOL_PX = 1.0
_EXTEND_TOL_PER_PX = 0.025
_EXTEND_FIT_SAMPLES = 6
#: ... and the step it needs there, in multiples of the edge's gradient noise (lower than the
#: first refine's 3: a step where the edge is predicted to within a pixel or two is much less
#: likely to be texture than the strongest step anywhere in a wide window).
_EXTEND_CLEAR = 1.5
#: ... averaged over this many scan lines either side along the edge's course (the far end of
#: a pipe fades into the water: the longer sum lifts it out of the noise, the step growing
#: with the lines summed and the noise with their square root), whose noise is the first
#: refine's (three lines) times sqrt(lines / 3).
_EXTEND_HALF_LINES = 6
_EXTEND_NOISE_SCALE = math.sqrt((2 * _EXTEND_HALF_LINES + 1) / 3.0)
#: Continuing an edge along its straight fit (:meth:`PipetrackDetector._continued`): scan
#: lines per chunk, and the chi-square of the colour gradient summed over a chunk that keeps
#: the chunk (three degrees of freedom, the 99.9 % point: noise alone passes once in 1000
#: chunks).
_CONTINUE_CHUNK = 12
#: ... the scan lines summed at each (relative to it: the step between scan lines, 4 px)
_CONTINUE_LINES = np.arange(-1, 3)
_CONTINUE_CHI2 = 16.27
#: ... where the noise is measured: this far outside the line (px), beyond the pipe.
_CONTINUE_OFF_PX = (6.0, 10.0, 14.0, 18.0)
#: A sample further than this from the running median of its neighbours is dropped from the
#: edge's polyline (an isolated speck of marine snow on the edge), px.
_POLYLINE_TOL_PX = 1.5

Track = tuple[Points, Points]  # (scan-line coordinates, positions across them), sorted


@dataclass(frozen=True, slots=True)
class _Prior:
    """What one frame's detection tells the next: where the edges were and how to see them.

    :param vertical: the pipe runs up and down the image (scan rows), else across (columns).
    :param weights: the BGR channel mix in which the pipe is brighter than the floor.
    :param contrast: the segmentation's contrast score in [0, 1], carried to the confidence.
    :param tracks: the low-side and high-side edges' samples as seen (scan-line coordinate,
        position across it), full-resolution px; None for the high side when that edge was
        out of view (the pipe cut by the image border: a one-edge prior).
    :param motion: per edge, how it moved in the image since the frame before, as the offset
        across the scan lines ``a + b * row`` (px; ``(a, b)``), or None when unknown: the
        next frame is predicted to move alike (roll and yaw change smoothly at 10 Hz).
    :param fit_quality: the detection's line-fit quality in [0, 1] (see :meth:`_edges`).
    """

    vertical: bool
    weights: NDArray[np.float64]
    contrast: float
    tracks: tuple[Track, Track | None] | tuple[Track | None, Track] | None = None
    motion: tuple[tuple[float, float], tuple[float, float]] | None = None
    fit_quality: float = 0.0

    def predict(self, step_px: int) -> tuple[Track | None, Track | None]:
        """Scan lines every ``step_px`` over each edge's previous extent, with the edge's
        previous position on them (interpolated between its samples, so a bend or the lens
        distortion carries over), or None for an edge that was not in view."""
        assert self.tracks is not None
        out: list[Track | None] = []
        for track in self.tracks:
            if track is None:
                out.append(None)
                continue
            r, p = track
            rows = np.arange(float(r[0]), float(r[-1]) + 0.5, float(step_px))
            if rows[-1] != r[-1]:  # the edge's last sample, often on the image border
                rows = np.append(rows, r[-1])
            pos = np.interp(rows, r, p)
            if self.motion is not None:
                a, b = self.motion[len(out)]
                pos = pos + a + b * rows
            out.append((rows, pos))
        return out[0], out[1]


class PipetrackDetector(Detector):
    """Segment, pick the pipe blob, scan and refine its two boundaries, fit lines.

    :param camera: intrinsics of the camera whose images this detector sees; with them, the
        line fit and its residuals are computed after undistortion. None fits in raw pixels.
    :param min_area_frac: the smallest blob, as a fraction of the image, that can be a pipe.
    :param min_elongation: the smallest ratio of the blob's long to short principal axis.
    :param step_px: spacing of the scan lines across the pipe, in full-resolution pixels.
    :param straight_tol_px: an edge whose RMS residual exceeds this is taken as bent, and
        refitted on its nearest samples.
    :param min_confidence: detections less confident than this (see :meth:`detect`) are
        reported as none.
    :param full_every: while a pipe is in view, the whole-image segmentation still runs
        after at most this many frame-to-frame detections (0: on every frame; when it finds
        nothing, the pipe followed up to then is still looked for frame to frame). It costs
        about four frame-to-frame detections; 20 (2 s at 10 Hz) rather than 10 cut the
        detector's CPU time in ``curved`` by about a tenth with the same or better edge F1 in
        every ``pipetrack eval`` scenario and the same TP/FP (a followed edge keeps the
        extent found over the frames before, a fresh segmentation's far end is often shorter).
    :param segment_scale: the whole-image segmentation runs at 1 / this of the resolution (1,
        2 or 4); the edges are always refined at full resolution.
    :raises ValueError: for another ``segment_scale``.
    """

    def __init__(
        self,
        camera: PinholeCamera | None = None,
        *,
        min_area_frac: float = 0.004,
        min_elongation: float = 2.5,
        step_px: int = 4,
        straight_tol_px: float = 0.8,
        min_confidence: float = 0.2,
        full_every: int = 20,
        segment_scale: int = 2,
    ) -> None:
        if segment_scale not in (1, 2, 4):
            raise ValueError(f"segment_scale must be 1, 2 or 4, got {segment_scale}")
        self.segment_scale = segment_scale
        self.min_confidence = min_confidence
        self.full_every = full_every
        self._prior: _Prior | None = None
        self._since_full = 0
        # The last whole-image detection was weak (see :meth:`detect`): not followed.
        self._weak = False
        # The channel mix of the last detection: where the track's prediction is searched.
        self._weights: NDArray[np.float64] | None = None
        self._designs: dict[tuple[int, int], NDArray[np.float64]] = {}
        # The segmentation's whole-image work arrays, kept from frame to frame (see
        # :meth:`_buffer`).
        self._buffers: dict[str, NDArray[Any]] = {}
        self.camera = camera
        self.straight_tol_px = straight_tol_px
        self.min_area_frac = min_area_frac
        self.min_elongation = min_elongation
        self.step_px = step_px
        self._kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))

    def detect(
        self,
        image: NDArray[np.uint8],
        *,
        expected: Expectation | None = None,
    ) -> Detection | None:
        """Find the pipe in a BGR (or grey) image; None when there is none.

        :param expected: where the track predicts the pipe's two edges in this image ((n, 2)
            raw pixels each, :func:`companion.tracking.projection.expected_edges_px`), or a
            function returning them (or None) when asked, or None. When the detector finds
            nothing by itself, or only a weak detection (confidence under 0.5), it also
            looks for the edges there (:meth:`_expected`), held to the same fit and
            confidence checks, and keeps the more confident of the two: a faint or
            border-cut pipe that one camera loses while the track (the other camera, the
            echo) still has it.

        While the previous frame had a detection, its edges are refined in the new image
        first (a 10 Hz camera moves a few pixels per frame); the whole-image segmentation
        runs when that fails its checks, and at least every ``full_every`` frames so that
        a better candidate can take over. A pipe with one edge beyond the image border has
        no two-edge detection: the visible edge is followed frame to frame (a one-edge
        prior) and the image reported as none without segmenting it again, until the other
        edge comes into view.
        """
        bgr: NDArray[np.uint8] = (
            image if image.ndim == 3 else np.asarray(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
        )
        det = self._detect(bgr)
        weights = self._weights
        weak = det is None or det.confidence < _RESEGMENT_BELOW
        hint = None
        if weak and expected is not None and weights is not None:
            hint = expected() if callable(expected) else expected
        if hint is not None and weights is not None:
            own = self._prior
            hinted = self._expected(bgr, hint, weights)
            if hinted is not None and (det is None or hinted.confidence > det.confidence):
                det = hinted
                # Without a segmentation's contrast behind it, the next frame is segmented
                # afresh rather than followed from it (as after a weak segmentation).
                self._weak = True
                self._since_full = self.full_every
            else:
                self._prior = own  # what this frame's own detection left
        if det is not None and self._prior is not None:
            self._weights = self._prior.weights
        return det

    def _detect(self, bgr: NDArray[np.uint8]) -> Detection | None:
        """:meth:`detect` by the detector's own means: the frame-to-frame prior, else the
        whole-image segmentation."""
        prior = self._prior
        if prior is not None and self._since_full < self.full_every:
            self._since_full += 1
            det, one_edge = self._follow(bgr, prior)
            if det is not None:
                return det
            if one_edge:
                return None
            prior = None  # followed and lost: not to be followed again below
        det = self._detect_full(bgr)
        if det is None and not _two_edged(self._prior) and _two_edged(prior) and not self._weak:
            # The periodic segmentation found nothing (a pipe whose colour sits inside the
            # whole floor's texture spread: a rippled, lamp-lit floor), or only one edge of
            # something cut by the border (a riser so wide that the background fit follows
            # it, leaving a strip along the border), but the pipe followed up to now may
            # still be there: its edges are held to the frame-to-frame checks (failing them,
            # the segmentation's one-edge prior, if any, stays).
            assert prior is not None
            det, _ = self._follow(bgr, prior)
            if det is not None:
                self._since_full = 0
                return det
        # A weak segmentation (a blob diluted by a dark corner, a faint pipe) carries its low
        # contrast into every frame-to-frame detection that follows it: segment the next
        # frame again instead, until the contrast is clear.
        self._weak = det is not None and det.confidence < _RESEGMENT_BELOW
        self._since_full = self.full_every if self._weak else 0
        return det

    def _follow(self, bgr: NDArray[np.uint8], prior: _Prior) -> tuple[Detection | None, bool]:
        """The previous frame's edges (``prior``) refined in this image: the detection, or
        None with whether a one-edge prior's visible edge is still there (the other still
        out of view: the image has no two-edge detection and needs no segmentation)."""
        lo, hi = prior.predict(self.step_px)
        if lo is not None and hi is not None and prior.motion is not None:
            # Moved as they moved the frame before: usually right there. Held to stricter
            # checks than after the search (the narrow window would otherwise settle on
            # whatever step lies in it when the motion changed).
            det = self._edges(
                bgr, prior, lo, hi, previous=prior, min_valid=_PREDICTED_MIN_VALID,
                min_fit_quality=prior.fit_quality - _PREDICTED_FIT_SLACK,
            )
            if det is not None:
                return det, False
        if lo is not None and hi is not None:
            lo, hi = self._moved(bgr, prior, lo, hi)
            if lo is not None and hi is not None:
                det = self._edges(
                    bgr, prior, lo, hi, previous=prior,
                    min_fit_quality=prior.fit_quality - _WARM_FIT_SLACK,
                )
                return det, False
            return None, False
        return None, self._one_edge_still(bgr, prior, lo if lo is not None else hi)

    def _expected(
        self, bgr: NDArray[np.uint8], expected: ExpectedEdges, weights: NDArray[np.float64]
    ) -> Detection | None:
        """The pipe where the track predicts its edges (``expected``, raw pixels): each edge
        refined within :data:`_HINT_HALF_WINDOW_PX` of its predicted course on every scan
        line, in the channel mix of the last detection (``weights``), then followed, fitted
        and scored like a segmentation's (:meth:`_edges`, which also sets the prior: the
        caller restores it when it does not keep the result). None when either edge shows a
        clear step on fewer than :data:`_HINT_MIN_VALID` of its scan lines, or the checks
        fail."""
        a, b = (np.asarray(e, dtype=np.float64) for e in expected)
        both = np.concatenate([a, b])
        extent = both.max(axis=0) - both.min(axis=0)
        vertical = bool(extent[1] >= extent[0])
        scan, across = (1, 0) if vertical else (0, 1)
        tracks = []
        for e in (a, b):
            order = np.argsort(e[:, scan], kind="stable")
            r, p = e[order, scan], e[order, across]
            rows = np.arange(math.ceil(float(r[0])), float(r[-1]) + 1e-9, float(self.step_px))
            tracks.append((rows, np.interp(rows, r, p)))
        (lo, lo_px), (hi, hi_px) = sorted(
            zip(tracks, (a, b), strict=True), key=lambda t: float(np.median(t[0][1]))
        )
        prior = _Prior(vertical, weights, 0.0)
        det = self._edges(
            bgr, prior, lo, hi, min_valid=_HINT_MIN_VALID, half_window_px=_HINT_HALF_WINDOW_PX
        )
        if det is None:
            return None
        # Each edge must run the way the track says: a short stub by the border, refined near
        # the prediction, can fit a line that crosses it (its direction off by 10 deg or more).
        for edge, want in zip(det.edges, (lo_px, hi_px), strict=True):
            got = np.subtract(edge.p1_px, edge.p0_px)
            ref = want[-1] - want[0]
            cos = abs(float(got @ ref)) / max(float(np.hypot(*got) * np.hypot(*ref)), 1e-12)
            if cos < _HINT_MIN_COS:
                return None
        return dataclasses.replace(det, expected=True)

    def reset(self) -> None:
        """Forget the previous frame (the next frame gets the whole-image segmentation)."""
        self._prior = None
        self._weak = False

    def _detect_full(self, bgr: NDArray[np.uint8]) -> Detection | None:
        """The whole-image segmentation (module docstring, steps 1 to 5); when it finds no
        two-edge detection (nothing, or one edge along the border), once more with a wider
        background median (a band too wide for the default one, which the background fit
        then follows), unless that would fit the same background."""
        previous = self._prior
        h, w = bgr.shape[:2]
        f = self.segment_scale
        shape = (h // f, w // f, 3)
        small8 = cv2.resize(bgr, shape[1::-1], dst=self._buffer("small8", shape, np.uint8),
                            interpolation=cv2.INTER_AREA)
        small = self._buffer("small", shape, np.float32)
        small[...] = small8  # (uint8 to float32: exact)
        design = self._design(w, h)
        fit = _background_fit(small, design, _GRID, _BG_MEDIAN_CELLS)
        det = self._segment(bgr, small, fit, previous)
        if det is None:
            # Nothing, or only one edge of something along the border (with a band too wide
            # for the default median, what the fit leaves is often a strip along the border).
            wide = _background_fit(small, design, _GRID, _WIDE_MEDIAN_CELLS)
            # The wider median only seeds the fit: when the fit ends on the same blocks, the
            # background, and so the whole segmentation, is the same (most frames without a
            # pipe): not run again.
            if not np.array_equal(wide.used, fit.used):
                one_edge = self._prior
                det = self._segment(bgr, small, wide, previous)
                if det is None and self._prior is None:
                    self._prior = one_edge  # the first pass's one-edge prior, if any
        return det

    def _segment(
        self,
        bgr: NDArray[np.uint8],
        small: NDArray[np.float32],
        fit: _BackgroundFit,
        previous: _Prior | None,
    ) -> Detection | None:
        """Steps 1 to 5 on ``bgr`` given ``small`` (it at 1 / ``segment_scale``, float32)
        and the background fitted to it (:func:`_background_fit`)."""
        self._prior = None
        f = self.segment_scale
        # Flat-field: divide out the smooth illumination (attenuation, lamps, vignetting) per
        # channel, so a seafloor texture becomes multiplicative noise around zero.
        shape, grey = small.shape, small.shape[:2]
        buf = self._buffer
        bg = fit.evaluate(buf("bg", shape, np.float32))
        # (I - bg) / (bg + floor): relative contrast, damped where the image is dark (vignetted
        # corners, far water), where sensor noise would otherwise dominate the ratio.
        # (cv2 arithmetic into the kept work arrays: the same float32 operations as numpy's.)
        x = cv2.subtract(small, bg, dst=buf("x_raw", shape, np.float32))
        x = cv2.divide(x, cv2.add(bg, _DARK_FLOOR_BGR, dst=buf("tmp", shape, np.float32)), dst=x)
        # Average over a few pixels: a pipe is tens of pixels wide, sensor noise is per pixel,
        # so this lifts a faint pipe (turbid water) out of the noise. Edges are refined on the
        # full-resolution image, not on this.
        smooth = max(3, (2 * _SMOOTH_PX) // f | 1)  # _SMOOTH_PX at half resolution, odd
        x = cv2.blur(x, (smooth, smooth), dst=buf("x", shape, np.float32))
        # The floor's texture statistics, robustly (the pipe is the outlier), and every
        # pixel's Mahalanobis distance from them: colour-aware, contrast-adaptive.
        every = max(1, 16 // f)  # ~1200 samples of a 640 x 480 image at any scale
        whiten = _floor_whitener(x[::every, ::every].reshape(-1, 3))
        if whiten is None:
            return None
        # (into the arrays the flat-fielding is done with: fewer of them stay in the cache)
        y = cv2.transform(x, whiten, dst=buf("tmp", shape, np.float32))
        d = cv2.transform(cv2.multiply(y, y, dst=buf("x_raw", shape, np.float32)), _SUM3,
                          dst=buf("d", grey, np.float32))
        d = cv2.sqrt(d, dst=d)
        # Pixels more than _MIN_SIGMA floor standard deviations out, or above Otsu's split of
        # the distance if that is higher (a strong pipe), are candidates.
        d8 = cv2.convertScaleAbs(d, dst=buf("d8", grey, np.uint8), alpha=255.0 / _D_CLIP)
        otsu, _ = cv2.threshold(d8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU,
                                dst=buf("mask", grey, np.uint8))
        level8 = max(float(otsu), _MIN_SIGMA * 255.0 / _D_CLIP)
        _, mask = cv2.threshold(d8, level8, 255, cv2.THRESH_BINARY, dst=buf("mask", grey, np.uint8))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._kernel, dst=buf("open", grey, np.uint8))
        # (Grana's block-based labelling: the same labels as the default algorithm, which
        # costs twice as much here.)
        n, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(
            mask, 8, cv2.CV_32S, cv2.CCL_GRANA, labels=buf("labels", grey, np.int32)
        )
        if n < 2:
            return None
        # The largest elongated blob is the pipe. Compact blobs (a rock, a dark vignetted
        # corner) can be larger: look at the few largest.
        found = None
        stub = None
        mh, mw = mask.shape
        for best in 1 + np.argsort(-stats[1:, cv2.CC_STAT_AREA], kind="stable")[:_BLOBS_TRIED]:
            if stats[best, cv2.CC_STAT_AREA] < self.min_area_frac * mask.size:
                break
            blob = labels == best
            blob8 = blob.view(np.uint8)
            m = cv2.moments(blob8, binaryImage=True)
            cov = np.array([[m["mu20"], m["mu11"]], [m["mu11"], m["mu02"]]]) / m["m00"]
            evals, evecs = np.linalg.eigh(cov)
            if evals[0] <= 0:
                continue
            elongation = float(np.sqrt(evals[1] / evals[0]))
            if elongation >= self.min_elongation:
                found = blob, blob8, evecs, int(best)
                break
            # A wide pipe whose far end fades into turbid water segments as only its lit near
            # stretch, cut by the image border: a stub too short to look elongated (the narrow
            # camera's wedge, 1.2 to 2.4). It is tried when no elongated blob is found; its
            # edges must then be followed well past it (see _STUB_MIN_EXTENT).
            x0, y0, bw, bh = (int(v) for v in stats[best, :4])
            # The near end of a pipe ahead of a down-looking camera enters at the bottom.
            # (Stubs on the top border too found the riser's buoyancy modules, a string of
            # wider cylinders, as pipes: 14 % false positives over them in the lockstep run.)
            on_rows = y0 + bh == mh
            # A stub is a short stretch of a pipe, not something wide and long that is
            # merely not elongated (a riser's buoyancy modules filling the view).
            short = bw <= _STUB_MAX_WIDTH * mw and bh <= _STUB_MAX_HEIGHT * mh
            if stub is None and on_rows and short and elongation >= _STUB_MIN_ELONGATION:
                # Its principal axes say little about its direction; the border it enters
                # by does (it runs up the image from there), unless a corner.
                vert = None if x0 == 0 or x0 + bw == mw else True
                stub = blob, blob8, evecs, int(best), vert
        is_stub = found is None and stub is not None
        stub_vertical = None
        if found is None:
            if stub is None:
                return None
            found = stub[:4]
            stub_vertical = stub[4]
        blob, blob8, evecs, label = found
        # Fisher's discriminant between the blob and the floor: the channel weights that
        # separate them best, used to find the edges at full resolution.
        mu = np.array(cv2.mean(x, mask=blob8)[:3])
        lda = whiten.T @ (whiten @ mu)
        mean_bg = np.array(cv2.mean(bg, mask=blob8)[:3]) + _DARK_FLOOR
        weights = lda / mean_bg
        weights *= 1.0 / max(float(np.abs(weights).sum()), 1e-12)
        separation = float(np.sqrt(mu @ lda))
        # A blob that ran into something else on its way (a dark vignetted corner next to the
        # pipe's near end) has a mean diluted by it: its typical pixel along the mean's
        # colour direction (the pipe's majority) measures the pipe's contrast then.
        if separation > 0.0:
            along = (whiten @ mu) / separation
            # (within the blob's bounding box: the same pixels in the same order, fewer to
            # look at)
            x0, y0, bw, bh = (int(v) for v in stats[label, :4])
            box = (slice(y0, y0 + bh), slice(x0, x0 + bw))
            typical = float(_median(y[box][blob[box]] @ along))
            separation = max(separation, typical)
        long_axis = evecs[:, 1]
        step = max(1, self.step_px // f)
        vertical = abs(long_axis[1]) >= abs(long_axis[0])
        if stub_vertical is not None:
            vertical = stub_vertical
        b = blob if vertical else blob.T
        lo, hi, rows = _scan(b, step)
        # The far end's cap only: the start of the scan (the top, where a pipe ahead fades);
        # trimming the other end as well cost the curved lockstep run 0.7 % TP (the near end
        # is lit and clear, or cut by a border).
        lo, hi, rows = _trim_caps(lo, hi, rows, float(b.shape[1]))
        # Where the blob runs into the image border, its boundary there is the border, not a
        # pipe edge: those samples are dropped before refining (refined, they would settle on
        # whatever step lies near the border).
        lo_in = lo > 0.0
        hi_in = hi < b.shape[1] - 1.0
        # Segmented pixel i covers full-size pixels f i .. f i + f - 1 (a boundary at i - 0.5
        # there is at f i - 0.5 in full size); scan the full-size row f i + f // 2 (for f = 2
        # the 3-row window of _refine then covers 2i .. 2i + 2).
        rows_full = f * rows + float(f // 2)
        lo_track = (rows_full[lo_in], f * (lo[lo_in] + 0.5) - 0.5)
        hi_track = (rows_full[hi_in], f * (hi[hi_in] + 0.5) - 0.5)
        contrast = min(max((separation - _MIN_SIGMA) / _CONTRAST_SPAN_SIGMA, 0.0), 1.0)
        prior = _Prior(vertical, weights, contrast)
        n_min = 5
        if len(lo_track[0]) < n_min or len(hi_track[0]) < n_min:
            # One side of the pipe lies beyond the border: follow the visible one.
            self._keep_one_edge(bgr, prior, lo_track, hi_track, n_min)
            return None
        return self._edges(
            bgr, prior, lo_track, hi_track, min_valid=0.0, half_window_px=_HALF_WINDOW_FULL_PX,
            previous=previous, min_extent=_STUB_MIN_EXTENT if is_stub else 0.0,
            half_lines=_STUB_HALF_LINES if is_stub else 1,
        )

    def _keep_one_edge(
        self, bgr: NDArray[np.uint8], prior: _Prior, lo: Track, hi: Track, n_min: int
    ) -> None:
        """Remember the one visible edge of a pipe cut by the border (a one-edge prior)."""
        sign, track = (1.0, lo) if len(lo[0]) >= len(hi[0]) else (-1.0, hi)
        if len(track[0]) < n_min:
            return
        got = self._track_edge(bgr, prior, track, sign, 0.0, _HALF_WINDOW_FULL_PX)
        if got is None:
            return
        tracks = (got, None) if sign > 0 else (None, got)
        self._prior = dataclasses.replace(prior, tracks=tracks)

    def _one_edge_still(self, bgr: NDArray[np.uint8], prior: _Prior, track: Track | None) -> bool:
        """With a one-edge prior: whether the visible edge is still there and the other still
        out of view (then the image has no two-edge detection, and the whole-image
        segmentation is not run); updates the prior. False sends the image to the
        segmentation.

        The other edge would show as a step of the opposite sign between the visible edge
        and the border where the blob was cut, on a line; every fourth scan line is searched
        for it.
        """
        if track is None or prior.tracks is None:
            return False
        sign = 1.0 if prior.tracks[0] is not None else -1.0
        track = self._moved(bgr, prior, track, track)[0 if sign > 0 else 1]
        if track is None:
            self._prior = None
            return False
        got = self._track_edge(bgr, prior, track, sign, _MIN_VALID, _HALF_WINDOW_NEAR_PX)
        if got is None:
            self._prior = None
            return False
        rows, pos = got[0][::4], got[1][::4]
        h, w = bgr.shape[:2]
        across = w if prior.vertical else h
        # The cut side: beyond the visible low-side edge lies the high side, and vice versa.
        border = across - 1.0 if sign > 0 else 0.0
        mid = 0.5 * (pos + border)
        half = int(min(max(float(np.max(np.abs(border - pos))) / 2.0, 4.0), 160.0))
        other = _refine(bgr, prior.vertical, prior.weights, rows, mid, -sign, half)
        # Only steps clear of the visible edge, on the cut side of it, can be the other edge.
        ok = np.isfinite(other) & (sign * (other - pos) > 3.0)
        if np.count_nonzero(ok) >= max(5, 0.3 * len(rows)):
            # Texture alone gives steps scattered across the window; an edge lines them up.
            fit = _robust_line(np.column_stack([rows[ok], other[ok]]))
            if (
                fit is not None
                and fit[3] <= 2.0 * self.straight_tol_px
                and np.count_nonzero(fit[0]) >= max(5, 0.3 * len(rows))
            ):
                return False
        self._prior = dataclasses.replace(
            prior, tracks=(got, None) if sign > 0 else (None, got)
        )
        return True

    def _moved(
        self, bgr: NDArray[np.uint8], prior: _Prior, lo: Track, hi: Track
    ) -> tuple[Track | None, Track | None]:
        """The previous frame's edges ``lo`` and ``hi`` moved to where they are in this
        image: each searched widely on every :data:`_SEARCH_EVERY`-th scan line (both in one
        refine), the offsets fitted as a linear function of the scan-line coordinate (image
        motion moves a line by a shift and a small turn), robustly. None for an edge that too
        few scan lines show."""
        # Every few scan lines, but at least about eight per edge.
        e_lo = max(1, min(_SEARCH_EVERY, len(lo[0]) // 8))
        e_hi = max(1, min(_SEARCH_EVERY, len(hi[0]) // 8))
        sub_lo = (lo[0][::e_lo], lo[1][::e_lo])
        sub_hi = (hi[0][::e_hi], hi[1][::e_hi])
        n_lo = len(sub_lo[0])
        rising = np.concatenate([np.ones(n_lo), -np.ones(len(sub_hi[0]))])
        found = _refine(bgr, prior.vertical, prior.weights,
                        np.concatenate([sub_lo[0], sub_hi[0]]),
                        np.concatenate([sub_lo[1], sub_hi[1]]), rising,
                        _HALF_WINDOW_SEARCH_PX if prior.motion is None else _HALF_WINDOW_MOVING_PX)
        return (_shifted(lo, sub_lo, found[:n_lo]), _shifted(hi, sub_hi, found[n_lo:]))

    def _track_edge(
        self,
        bgr: NDArray[np.uint8],
        prior: _Prior,
        track: Track,
        sign: float,
        min_valid: float,
        half_window_px: int,
    ) -> Track | None:
        """Refine one boundary near coarse positions ``track`` (scan-line coordinates and
        positions across them, full-resolution px), follow it past its ends, clean it.

        ``sign`` is +1 for the pipe's low-side edge (the intensity rises across it), -1 for
        the high side. None when fewer than ``min_valid`` of the samples (or fewer than five)
        show a clear step.
        """
        rows, coarse = track
        if len(rows) < 5:
            return None
        ref, noise = _refine_core(
            bgr, prior.vertical, prior.weights, rows, coarse, sign, half_window_px
        )
        return self._finish_edge(bgr, prior, rows, ref, noise, sign, min_valid)

    def _finish_edge(
        self,
        bgr: NDArray[np.uint8],
        prior: _Prior,
        rows: Points,
        ref: Points,
        noise: float,
        sign: float,
        min_valid: float,
    ) -> Track | None:
        """:meth:`_track_edge` after the refine: ``ref`` the refined positions on ``rows``
        (NaN: no clear step), ``noise`` the refine's gradient noise."""
        found = _valid(rows, ref, min_valid)
        if found is None:
            return None
        return self._finish_edges(bgr, prior, [(found[0], found[1], sign)], noise)[0]

    def _finish_edges(
        self,
        bgr: NDArray[np.uint8],
        prior: _Prior,
        edges: list[tuple[Points, Points, float]],
        noise: float,
    ) -> list[Track | None]:
        """Edges' valid samples (rows sorted, positions, rising) followed past their ends
        (:func:`_extend`, all in the same refines) and cleaned; None for an edge left with
        fewer than five samples."""
        h, w = bgr.shape[:2]
        span, across = (h, w) if prior.vertical else (w, h)
        out: list[Track | None] = []
        for r, p in _extend(bgr, prior, edges, noise, self.step_px, span):
            # A sample next to the border along the scan line is where the pipe leaves the
            # image.
            keep = (p > 1.5) & (p < across - 2.5)
            r, p = _clean(r[keep], p[keep])
            out.append((r, p) if len(r) >= 5 else None)
        return out

    def _edges(
        self,
        bgr: NDArray[np.uint8],
        prior: _Prior,
        lo_track: Track,
        hi_track: Track,
        min_valid: float = _MIN_VALID,
        half_window_px: int = _HALF_WINDOW_NEAR_PX,
        previous: _Prior | None = None,
        min_fit_quality: float = 0.0,
        min_extent: float = 0.0,
        half_lines: int = 1,
    ) -> Detection | None:
        """Refine both boundaries near coarse positions, fit them, score the detection.

        ``lo_track``/``hi_track`` are scan-line coordinates and the coarse boundary positions
        across them (columns when ``prior.vertical``, else rows), full resolution, searched
        within ``half_window_px`` of them. A detection where either boundary has fewer than
        ``min_valid`` of its samples on a clear step is none, and so is one whose line-fit
        quality (1 - the sum of both edges' RMS residuals / 4 px) is below
        ``min_fit_quality`` (frame to frame: edges that came out much more ragged than the
        last frame's were followed onto something else), and one whose edges, followed past
        the blob, span fewer than ``min_extent`` times their mean separation along the pipe
        (a compact blob on the bottom border tried as a pipe stub: a rock's flanks do not
        go on).
        On success, it becomes the next frame's prior, with the edges' motion since ``previous``.
        """
        n_lo, n_hi = len(lo_track[0]), len(hi_track[0])
        if min(n_lo, n_hi) < 5:
            return None
        # Both edges in one refine (its fixed cost is most of its cost at these sizes).
        slope: float | Points = 0.0
        if half_lines > 1:
            # Summed along each edge's coarse course (a faint edge, averaged along itself).
            slope = np.concatenate([
                np.full(n_lo, _line_fit(*lo_track)[2]), np.full(n_hi, _line_fit(*hi_track)[2])
            ])
        ref, noise = _refine_core(
            bgr, prior.vertical, prior.weights,
            np.concatenate([lo_track[0], hi_track[0]]),
            np.concatenate([lo_track[1], hi_track[1]]),
            np.concatenate([np.ones(n_lo), -np.ones(n_hi)]), half_window_px,
            half_lines=half_lines, slope=slope,
        )
        # The noise of a three-line sum, as the later refines (:func:`_extend`) scale it.
        noise *= math.sqrt(3.0 / (2 * half_lines + 1))
        lo_found = _valid(lo_track[0], ref[:n_lo], min_valid)
        if lo_found is None:
            return None
        hi_found = _valid(hi_track[0], ref[n_lo:], min_valid)
        if hi_found is None:
            return None
        lo, hi = self._finish_edges(
            bgr, prior, [(*lo_found, 1.0), (*hi_found, -1.0)], noise
        )
        if lo is None or hi is None:
            return None
        left, right = _image_xy(prior.vertical, lo), _image_xy(prior.vertical, hi)
        # Both edges' samples undistorted in one call, their end points distorted in one.
        work = self._to_work(np.concatenate([left, right]))
        f0 = self._fit(left, work[: len(left)])
        f1 = self._fit(right, work[len(left) :])
        if f0 is None or f1 is None:
            return None
        # The edges as seen, continued along their straight fits where the image bears them
        # out over whole stretches (the far end of a pipe in turbid water).
        lo_seen, hi_seen = self._continued(bgr, prior, (lo, hi), (f0[1], f1[1]))
        if min_extent > 0.0 and not _long_enough(lo_seen, hi_seen, min_extent):
            return None
        left, right = _image_xy(prior.vertical, lo_seen), _image_xy(prior.vertical, hi_seen)
        ends = np.concatenate([f0[1], f1[1]])
        if self.camera is not None:
            ends = self.camera.normalized_to_pixels(ends / self.camera.fx)
        e0 = _edge_line(f0[0], ends[0:2], f0[3], left)
        e1 = _edge_line(f1[0], ends[2:4], f1[3], right)
        r0, r1 = f0[2], f1[2]
        centre = _centre(e0, e1)
        # Confidence: straight, well-sampled edges of a blob far outside the floor's texture.
        fit_quality = min(max(1.0 - (r0 + r1) / 4.0, 0.0), 1.0)
        # The contrast: the segmentation's (the blob's colour against the whole floor's
        # texture), or the edges' own against the floor beside them when that is higher (a
        # rippled, lamp-lit floor has a large texture spread over the image, but a plain pipe's
        # edges still stand far out of the gradient noise next to them).
        contrast = prior.contrast
        if contrast < 1.0:  # (at 1 already, the edges cannot add to it)
            snr = _edge_snr(bgr, prior.vertical, prior.weights, lo, hi)
            contrast = max(contrast, min(max((snr - _SNR_ZERO) / _SNR_SPAN, 0.0), 1.0))
        confidence = fit_quality * contrast
        if confidence < self.min_confidence or fit_quality < min_fit_quality:
            return None
        motion = None
        if previous is not None and previous.tracks is not None:
            old_lo, old_hi = previous.tracks
            if old_lo is not None and old_hi is not None:
                motion = (_motion(old_lo, lo), _motion(old_hi, hi))
        self._prior = dataclasses.replace(
            prior, tracks=(lo, hi), motion=motion, fit_quality=fit_quality
        )
        return Detection((e0, e1), centre, confidence)

    def _continued(
        self,
        bgr: NDArray[np.uint8],
        prior: _Prior,
        tracks: tuple[Track, Track],
        fits: tuple[Points, Points],
    ) -> tuple[Track, Track]:
        """Both edges' samples (``tracks``: scan-line coordinate, position across) continued
        past both ends along their straight fits (``fits``: each fit's end points in working
        coordinates, :meth:`_to_work`), as far as the image bears each continuation out.

        Beyond where :func:`_extend` loses an edge (a faint far end, a step below the noise
        on any few scan lines), a straight pipe's edge still lies on its fitted line: the
        colour gradient across the line is summed over chunks of :data:`_CONTINUE_CHUNK`
        scan lines at the line's position, and a chunk bears the line out when that sum's
        chi-square in the noise of the same sums just outside the lines exceeds
        :data:`_CONTINUE_CHI2` (and its part along the near end's colour mix is not of the
        wrong sign). Two failing chunks in a row end the continuation, and so do the image
        border and the point where the two fitted lines meet (the vanishing point). A bend,
        a pipe end or a wrong fit puts the line off the edge, where the sum is noise.
        """
        h, w = bgr.shape[:2]
        span, across = (h, w) if prior.vertical else (w, h)
        reach = _CONTINUE_CHUNK * self.step_px
        if all(float(r[0]) < 1.0 + reach and float(r[-1]) > span - 2.0 - reach
               for r, _ in tracks):
            return tracks  # every edge already runs to the border, or nearly
        (a0, a1), (b0, b1) = fits
        # Where the two fitted lines meet (working coordinates), if they do.
        da, db = a1 - a0, b1 - b0
        cross = float(da[0] * db[1] - da[1] * db[0])
        meet = None
        if abs(cross) > 1e-9 * float(np.hypot(*da) * np.hypot(*db)):
            t_meet = float((b0 - a0)[0] * db[1] - (b0 - a0)[1] * db[0]) / cross
            meet = a0 + t_meet * da
        step = float(self.step_px)
        out: list[Track] = []
        batch: list[tuple[int, Points, Points, float]] = []
        for i, ((r, p), (e0, e1), rising) in enumerate(zip(tracks, fits, (1.0, -1.0), strict=True)):
            # The fitted line sampled over the whole image, in image pixels.
            d = (e1 - e0) / max(float(np.hypot(*(e1 - e0))), 1e-12)
            t_max = float(np.hypot(w, h)) * 2.0 + 10.0
            t = np.arange(-t_max, t_max, 3.0)  # (interpolated between: the lens is smooth)
            pts = e0[None, :] + t[:, None] * d[None, :]
            if meet is not None:
                # Only the side of the meeting point the samples are on, short of it by a few
                # pixels (there the two edges are closer than the refine can tell apart).
                s_meet = float((meet - e0) @ d)
                s_mid = 0.5 * (float((e1 - e0) @ d))
                keep = (t < s_meet - 4.0) if s_meet > s_mid else (t > s_meet + 4.0)
                pts = pts[keep]
            if self.camera is not None:
                pts = self.camera.normalized_to_pixels(pts / self.camera.fx)
            if len(pts) < 2:
                out.append((r, p))
                continue
            sc, ac = (pts[:, 1], pts[:, 0]) if prior.vertical else (pts[:, 0], pts[:, 1])
            inside = (sc >= 1.0) & (sc <= span - 2.0) & (ac >= 2.0) & (ac <= across - 3.0)
            sc, ac = sc[inside], ac[inside]
            if len(sc) < 2:
                out.append((r, p))
                continue
            order = np.argsort(sc, kind="stable")
            sc, ac = sc[order], ac[order]
            for direction in (-1.0, 1.0):
                start = float(r[0]) if direction < 0 else float(r[-1])
                limit = float(sc[0]) if direction < 0 else float(sc[-1])
                n = int((start - limit) * -direction // step)
                if n < _CONTINUE_CHUNK:
                    continue
                rows = start + direction * step * np.arange(1.0, n + 1.0)
                batch.append((i, rows, np.interp(rows, sc, ac), rising))
            out.append((r, p))
        if not batch:
            return out[0], out[1]
        g = _steps_at(
            bgr, prior.vertical,
            np.concatenate([b[1] for b in batch]), np.concatenate([b[2] for b in batch]),
            np.concatenate([np.full(len(b[1]), b[3]) for b in batch]),
        )
        # Chunk sums of the colour gradient on the line and beside it, per continuation.
        sums_at, sums_off = [], []
        k = 0
        for _, rows, _, _ in batch:
            n_chunks = len(rows) // _CONTINUE_CHUNK
            part = g[:, k : k + n_chunks * _CONTINUE_CHUNK]
            k += len(rows)
            chunk = part.reshape(part.shape[0], n_chunks, _CONTINUE_CHUNK, -1).sum(axis=2)
            sums_at.append(chunk[0])
            sums_off.append(chunk[1:].reshape(-1, chunk.shape[-1]))
        # The chunk sums' noise covariance from those beside the lines (floor and water
        # only): the far end's contrast is in whatever colour the water leaves it, not the
        # near end's, so the test is on the colour step's length in that noise (chi-square,
        # three degrees of freedom), with its brightness part along the near end's mix
        # required not to point the wrong way.
        off = np.concatenate(sums_off).astype(np.float64)
        if len(off) < 12:
            return out[0], out[1]
        off_c = off - off.mean(axis=0)
        cov = (off_c.T @ off_c) / (len(off) - 1) + 1e-6 * np.eye(off.shape[1])
        inv = np.linalg.inv(cov)
        for (i, rows, pos, _), at in zip(batch, sums_at, strict=True):
            chi2 = ((at @ inv) * at).sum(axis=1)
            along = at @ prior.weights
            bad = (chi2 < _CONTINUE_CHI2) | (along < 0.0)
            # One chunk without the evidence between two with it is kept (a fish, a speck
            # of marine snow on the edge); two in a row end the continuation.
            two = np.flatnonzero(bad[:-1] & bad[1:])
            n_ok = int(two[0]) if len(two) else len(bad)
            while n_ok > 0 and bad[n_ok - 1]:
                n_ok -= 1
            n_ok *= _CONTINUE_CHUNK
            if n_ok == 0:
                continue
            r, p = out[i]
            new_r, new_p = rows[:n_ok], pos[:n_ok]
            if new_r[0] < r[0]:
                out[i] = (np.concatenate([new_r[::-1], r]), np.concatenate([new_p[::-1], p]))
            else:
                out[i] = (np.concatenate([r, new_r]), np.concatenate([p, new_p]))
        return out[0], out[1]

    def _buffer(self, name: str, shape: tuple[int, ...], dtype: type) -> NDArray[Any]:
        """A work array kept for the next frame (its contents are whatever it last held).

        The segmentation's whole-image arrays are about 1 MB each: allocated afresh on every
        frame, each can be new memory that the kernel maps in page by page (replaying
        recorded images, a thousand page faults per segmentation, 13 % of the detector's CPU
        time in ``curved`` and 20 % in ``turbid``; less in a mission, whose larger heap is
        reused). A detector is therefore not to be shared between threads (nor is its prior).
        """
        out = self._buffers.get(name)
        if out is None or out.shape != shape or out.dtype != dtype:
            out = self._buffers[name] = np.empty(shape, dtype)
        return out

    def _design(self, width_px: int, height_px: int) -> NDArray[np.float64]:
        key = (width_px, height_px)
        if key not in self._designs:
            self._designs[key] = _poly_design(*_GRID, width_px, height_px, self.camera)
        return self._designs[key]

    def _to_work(self, points: Points) -> Points:
        """The coordinates edges are fitted in: undistorted and scaled by fx with the camera
        model (so residuals stay in pixels), else raw pixels."""
        if self.camera is None:
            return points
        out: Points = self.camera.pixels_to_normalized(points) * self.camera.fx
        return out

    def _fit(
        self, points: Points, work: Points
    ) -> tuple[Points, Points, float, Points | None] | None:
        """Fit a straight edge to ``points`` (px), given in working coordinates ``work``
        (:meth:`_to_work`); returns its inliers (px), the fitted segment's end points in
        working coordinates (2, 2), their RMS residual (px) and the inliers' normalized
        coordinates (None without a camera); None when no line fits.

        A pipe that bends in view is not one line: the fit then falls back to the samples
        nearest the bottom of the image, which for a down-looking camera are the nearest to
        the vehicle, so the edge is the pipe's local tangent there.
        """
        order = np.argsort(-points[:, 1], kind="stable")
        points, work = points[order], work[order]
        best: tuple[NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64], float] | None
        best = None
        tried = []
        for fraction in _NEAR_FRACTIONS:
            n = max(5, int(round(fraction * len(points))))
            fit = _robust_line(work[:n])
            if fit is None:
                break
            inliers, p, d, rms = fit
            best = (np.concatenate([inliers, np.zeros(len(points) - n, dtype=bool)]), p, d, rms)
            if rms <= self.straight_tol_px and np.count_nonzero(inliers) >= 0.8 * len(inliers):
                break
            tried.append(best)
        else:
            # No fraction is straight enough: not a bend but a ragged edge (a faint far stub,
            # a pipe end's cap among the nearest samples): the fit with the most inliers of
            # those nearly straight, else the nearest.
            near_straight = [f for f in tried if f[3] <= 2.0 * self.straight_tol_px]
            if near_straight:
                best = max(near_straight, key=lambda f: int(np.count_nonzero(f[0])))
        if best is None:
            return None
        inliers, p, d, rms = best
        kept_work = work[inliers]
        kept_norm = None if self.camera is None else kept_work / self.camera.fx
        s = (kept_work - p) @ d
        ends = p + np.array([[float(s.min())], [float(s.max())]]) * d
        return points[inliers], ends, rms, kept_norm


def _two_edged(prior: _Prior | None) -> bool:
    """Whether ``prior`` holds both edges of a pipe (not None, not a one-edge prior)."""
    return prior is not None and prior.tracks is not None and None not in prior.tracks


def _edge_line(
    kept: Points, ends_px: Points, kept_norm: Points | None, seen_px: Points
) -> EdgeLine:
    a, b = ends_px
    return EdgeLine(
        kept, (float(a[0]), float(a[1])), (float(b[0]), float(b[1])), kept_norm, seen_px
    )


def _line_fit(x: Points, y: Points) -> tuple[float, float, float]:
    """Least-squares line y = y_mean + slope (x - x_mean) through points (n >= 1):
    (x_mean, y_mean, slope), slope 0 when all x are equal."""
    n = len(x)
    x_mean, y_mean = float(x.sum()) / n, float(y.sum()) / n
    dx = x - x_mean
    var = float(dx @ dx)
    return x_mean, y_mean, (float(dx @ (y - y_mean)) / var if var > 0.0 else 0.0)


def _motion(old: Track, new: Track) -> tuple[float, float]:
    """How an edge moved between two frames: the offset of ``new`` from ``old`` across the
    scan lines as ``a + b * row`` (px), fitted robustly over the scan lines both cover;
    (0, 0) when they share too few."""
    r, p = new
    inside = (r >= old[0][0]) & (r <= old[0][-1])
    if np.count_nonzero(inside) < 5:
        return 0.0, 0.0
    r = r[inside]
    off = p[inside] - np.interp(r, old[0], old[1])
    near = np.abs(off - float(_median(off))) <= 3.0
    if np.count_nonzero(near) < 5:
        return 0.0, 0.0
    r_mean, off_mean, b = _line_fit(r[near], off[near])
    return off_mean - b * r_mean, b


def _shifted(track: Track, sub: Track, found: Points) -> Track | None:
    """``track`` (scan-line coordinates, predicted positions) moved by the offsets between
    ``found`` and the predictions ``sub`` on a subset of its scan lines: a robust linear fit
    of the offset along the edge. None when too few scan lines found the edge."""
    rows, pred = track
    sub_r, sub_p = sub
    off = found - sub_p
    ok = np.isfinite(off)
    if np.count_nonzero(ok) < max(4, 0.5 * len(sub_r)):
        return None
    r_ok, off_ok = sub_r[ok], off[ok]
    med = float(_median(off_ok))
    near = np.abs(off_ok - med) <= 3.0
    if np.count_nonzero(near) < max(4, 0.4 * len(sub_r)):
        return None
    r_mean, o_mean, slope = _line_fit(r_ok[near], off_ok[near])
    return rows, pred + o_mean + slope * (rows - r_mean)


#: Fractions of the edge samples, nearest first, tried in turn when a pipe bends in view.
_NEAR_FRACTIONS = (1.0, 0.6, 0.4)


def _robust_line(
    work: Points,
) -> tuple[NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64], float] | None:
    """Total-least-squares line with iterative outlier rejection.

    Returns (inlier mask, point on the line, unit direction, inlier RMS residual), or None
    with fewer than five inliers.
    """
    inliers = np.ones(len(work), dtype=bool)
    resid = np.zeros(len(work))
    px = py = cos_t = sin_t = 0.0
    x, y = work[:, 0], work[:, 1]
    for _ in range(4):
        m = np.count_nonzero(inliers)
        if m < 5:
            return None
        xs, ys = x[inliers], y[inliers]
        px, py = float(xs.sum()) / m, float(ys.sum()) / m
        dx, dy = xs - px, ys - py
        # Total least squares: the principal axis of the scatter matrix, in closed form
        # (the right singular vector an SVD of the centred points gives, up to sign).
        sxx, syy, sxy = float(dx @ dx), float(dy @ dy), float(dx @ dy)
        theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
        cos_t, sin_t = math.cos(theta), math.sin(theta)
        resid = (y - py) * cos_t - (x - px) * sin_t
        r_in = resid[inliers]
        sigma = max(0.3, 2.5 * math.sqrt(float(r_in @ r_in) / m))
        new = np.abs(resid) < max(1.0, sigma)
        if bool((new == inliers).all()):
            break
        inliers = new
    m = np.count_nonzero(inliers)
    if m < 5:
        return None
    r_in = resid[inliers]
    return inliers, np.array([px, py]), np.array([cos_t, sin_t]), math.sqrt(float(r_in @ r_in) / m)


@dataclass(frozen=True, slots=True)
class _BackgroundFit:
    """A background fit (:func:`_background_fit`): the coefficients of its design matrix's
    columns per channel, that design matrix, the shape of the grid of block means it was
    fitted to ((gh, gw, 3)), and which blocks the final solve used (for one image, the
    coefficients are a function of these blocks alone)."""

    coef: NDArray[np.float64]
    design: NDArray[np.float64]
    cells_shape: tuple[int, ...]
    used: NDArray[np.bool_]

    def evaluate(self, out: NDArray[np.float32]) -> NDArray[np.float32]:
        """The fit on the image grid of ``out`` (height, width, 3), written into it (bilinear
        between the block centres), at least 1.0 (a level to divide by); returns ``out``."""
        fitted = np.maximum(self.design @ self.coef, 1.0).reshape(self.cells_shape)
        cv2.resize(fitted.astype(np.float32), (out.shape[1], out.shape[0]), dst=out,
                   interpolation=cv2.INTER_LINEAR)
        return out


def _background_fit(
    img: NDArray[np.float32],
    A: NDArray[np.float64],
    grid: tuple[int, int],
    median_cells: int = 11,  # _BG_MEDIAN_CELLS
) -> _BackgroundFit:
    """A robust smooth fit of the image's background per channel.

    The fit (design ``A``, see :func:`_poly_design`) runs on a coarse grid of block means.
    Blocks far from a running median of the blocks, or far from the median chromaticity,
    start out excluded, then blocks far from the fit in any channel (the pipe, rocks) are
    dropped over up to three reweighting passes, so a wide pipe does not lift the estimate
    under it. ``median_cells`` (odd) is the size of the first guess's median, in blocks.
    """
    gw, gh = grid
    cells = cv2.resize(img, (gw, gh), interpolation=cv2.INTER_AREA).astype(np.float64)
    z = cells.reshape(-1, 3)
    # First guess of the background: a median over ``median_cells`` blocks square, which a
    # pipe band narrower than about half that cannot move; blocks far from it start out
    # excluded.
    med = cv2.medianBlur(np.clip(cells, 0, 255).astype(np.uint8), median_cells).reshape(-1, 3)
    dev = (np.abs(z - med) / np.maximum(med, 1.0)).max(axis=1)
    keep = dev <= 3.0 * 1.4826 * _median(dev) + 1e-3
    # A pipe as wide as the median window differs from the floor in colour, though.
    chroma = z / np.maximum(z.sum(axis=1, keepdims=True), 1.0)
    cdev = np.abs(chroma - _median(chroma)).sum(axis=1)
    keep &= cdev <= 3.0 * 1.4826 * _median(cdev) + 1e-3
    coef = np.zeros((A.shape[1], 3))
    used = keep
    for _ in range(3):
        if keep.sum() < 2 * A.shape[1]:
            keep = np.ones(len(z), dtype=bool)
        used = keep
        Ak = A[keep]
        coef = np.linalg.solve(Ak.T @ Ak + 1e-6 * np.eye(A.shape[1]), Ak.T @ z[keep])
        fit = A @ coef
        resid = (np.abs(z - fit) / np.maximum(np.abs(fit), 1.0)).max(axis=1)
        scale = 1.4826 * _median(resid[keep]) + 1e-3
        new = resid < 3.5 * scale
        if np.array_equal(new, keep):
            break
        keep = new
    return _BackgroundFit(coef, A, cells.shape, used)


def _poly_design(
    gw: int, gh: int, width_px: int, height_px: int, camera: PinholeCamera | None
) -> NDArray[np.float64]:
    """Design matrix of the background model at the centres of a gw x gh grid of blocks.

    A bivariate cubic in image coordinates (the lighting of a floor seen at an angle), plus
    r^4 and r^6 in the normalized radius off the principal point when the camera is known
    (vignetting, about cos^4 of the off-axis angle = 1 / (1 + r^2)^2, is steep in the corners
    of a wide lens where a cubic cannot follow it).
    """
    yy, xx = np.mgrid[0:gh, 0:gw]
    u = (xx.ravel() + 0.5) * (width_px / gw) - 0.5
    v = (yy.ravel() + 0.5) * (height_px / gh) - 0.5
    if camera is not None:
        x, y = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
    else:
        x, y = u / width_px - 0.5, v / height_px - 0.5
    cols = [x**i * y**j for i in range(4) for j in range(4 - i)]
    if camera is not None:
        r2 = x * x + y * y
        cols += [r2 * r2, r2 * r2 * r2]
    return np.column_stack(cols)


def _floor_whitener(samples: NDArray[Any]) -> NDArray[np.float64] | None:
    """A 3 x 3 matrix W with W x ~ N(0, I) for the floor's flat-fielded colour x.

    The covariance is estimated with the pipe trimmed out: samples beyond the chi-square 99 %
    point of the current estimate are dropped, over three passes. None if the floor has no
    texture at all (a synthetic flat image): nothing can then be told apart reliably.
    """
    s = samples.astype(np.float64)
    # Start from the samples inside a per-channel median +- 3 MAD box: a pipe covering a fifth
    # of the image would otherwise inflate the first covariance enough to hide itself.
    med = _median(s)
    mad = 1.4826 * _median(np.abs(s - med)) + 1e-6
    keep = (np.abs(s - med) < 3.0 * mad).all(axis=1)
    cov = np.eye(3)
    for _ in range(3):
        sel = s[keep]
        if len(sel) < 30:
            return None
        c = sel - sel.mean(axis=0)
        cov = (c.T @ c) / (len(sel) - 1) + 1e-8 * np.eye(3)
        if np.trace(cov) < 1e-6:
            return None
        inv = np.linalg.inv(cov)
        d2 = ((s @ inv) * s).sum(axis=1)
        keep = d2 < _CHI2_3_99
    evals, evecs = np.linalg.eigh(cov)
    # Texture lies mostly along one colour axis (brightness); keep every direction's variance
    # at least 1 % of the largest so a chromatic axis with no texture does not blow up.
    evals = np.maximum(evals, 0.01 * float(evals.max()))
    return np.asarray((evecs / np.sqrt(evals)).T, dtype=np.float64)


#: Edge samples (per edge, at most about) whose steps measure the edge SNR (:func:`_edge_snr`).
_SNR_SAMPLES = 16
#: The edge contrast rises from 0 at this edge SNR (a "clear" step of :func:`_refine_core`)
#: to 1 this much above it. Turbid water's pipe edges measure 1.5 to 4 (at 400 x 300), so the
#: edge contrast never lifts them past the service's 0.4 gate: their confidence stays the
#: segmentation's; the rippled floor of ``current`` measures 5.5 to 20.
_SNR_ZERO = 3.0
_SNR_SPAN = 4.0
#: Added to the background level when forming the relative contrast, 8-bit levels.
_DARK_FLOOR = 16.0
#: The same as a cv2 scalar for three channels (a bare float would add to the first only).
_DARK_FLOOR_BGR = (_DARK_FLOOR, _DARK_FLOOR, _DARK_FLOOR, 0.0)
#: Box filter over the half-resolution contrast before segmentation, px.
_SMOOTH_PX = 5
#: Blocks of the background fit (across, down).
_GRID = (32, 24)
#: Size of the median (blocks) that seeds the background fit (:func:`_background`) ...
_BG_MEDIAN_CELLS = 11
#: ... and its size when the segmentation with :data:`_BG_MEDIAN_CELLS` found nothing: a
#: band up to about half of it wide cannot move it (with 11, a riser a quarter of the frame
#: wide on the narrow camera became the background: the fit followed it and nothing
#: segmented). Not the default: as the first try, 23 cost ``clutter`` 0.3 % edge F1 and
#: ``slope`` a false positive.
_WIDE_MEDIAN_CELLS = 23
#: How many of the largest blobs are tried for the pipe, largest first.
_BLOBS_TRIED = 3
#: A whole-image detection less confident than this is segmented again on the next frame.
_RESEGMENT_BELOW = 0.5
#: A compact blob on the image's bottom border is tried as a pipe stub (the lit near stretch
#: of a pipe fading into turbid water) when its principal axes' ratio is at least this ...
_STUB_MIN_ELONGATION = 1.0
#: ... and no wider and taller than these shares of the image (the turbid pass's stubs are
#: at most 0.27 and 0.53; the riser's buoyancy modules, up to 0.63 and 0.93, found as stubs
#: gave 14 % false positives over them in the lockstep run) ...
_STUB_MAX_WIDTH = 0.3
_STUB_MAX_HEIGHT = 0.55
#: ... and its edges, followed past it, span at least this many times their separation.
_STUB_MIN_EXTENT = 2.0
#: A stub's edges are refined on this many pixel rows either side of each scan line (summed
#: along the edge: a pipe that fades into the water is faint near its lit stretch too).
_STUB_HALF_LINES = 6
#: A blob's end is a cap while it is this share narrower than its straight width trend.
_CAP_WIDTH_SHARE = 0.3
#: Chi-square 99 % point with 3 degrees of freedom.
_CHI2_3_99 = 11.34
#: Row vector summing three channels (cv2.transform).
_SUM3 = np.ones((1, 3), dtype=np.float64)
#: A pipe pixel is at least this many floor standard deviations from the floor.
_MIN_SIGMA = 4.0
#: The contrast score rises from 0 at the segmentation level to 1 this many floor standard
#: deviations above it (the separation of the blob's mean colour from the floor's; turbid
#: water's pipe sits at ~6, scoring ~0.4: a 2 sigma span lets its detections through, but at
#: 400 x 300 in turbid water also wrong ones, 6.7 % FP).
_CONTRAST_SPAN_SIGMA = 4.0
#: Distances are scaled to 8 bits up to this many standard deviations for Otsu.
_D_CLIP = 32.0


def _scan(blob: NDArray[np.bool_], step: int) -> tuple[Points, Points, Points]:
    """First and last foreground column of every ``step``-th row that has any."""
    rows = np.arange(0, blob.shape[0], step)
    sub = blob[rows]
    has = sub.any(axis=1)
    rows, sub = rows[has], sub[has]
    first = np.argmax(sub, axis=1).astype(np.float64) - 0.5
    last = (sub.shape[1] - 1 - np.argmax(sub[:, ::-1], axis=1)).astype(np.float64) + 0.5
    return first, last, rows.astype(np.float64)


def _refine(
    img: NDArray[np.uint8],
    vertical: bool,
    weights: NDArray[np.float64],
    rows: Points,
    coarse: Points,
    rising: float | NDArray[np.float64],
    half_window: int = _HALF_WINDOW_FULL_PX,
) -> Points:
    """Subpixel boundary near each coarse one: the strongest step of the right sign.

    ``img`` is the full-resolution BGR image. Scan lines are image rows when ``vertical``
    (``rows`` are v, ``coarse`` u), else image columns (``rows`` are u, ``coarse`` v). The
    intensity is the channel combination ``weights`` (the pipe is brighter in it), averaged
    over three neighbouring scan lines and smoothed along the line, sampled only in a window
    around each coarse boundary.
    A cylinder is shaded, so its darker flank may fall below a global threshold; the silhouette
    is where the intensity *steps*, so the gradient peak is used, not a level crossing.
    ``rising`` is +1 where the intensity increases along the scan line across the boundary
    (the pipe's left edge), -1 where it decreases. The peak is refined with a parabola through
    the three gradient samples around it. Samples without a clear step are NaN.
    """
    return _refine_core(img, vertical, weights, rows, coarse, rising, half_window)[0]


def _refine_core(
    img: NDArray[np.uint8],
    vertical: bool,
    weights: NDArray[np.float64],
    rows: Points,
    coarse: Points,
    rising: float | NDArray[np.float64],
    half_window: int,
    noise: float | None = None,
    clear: float = 3.0,
    half_lines: int = 1,
    slope: float | NDArray[np.float64] = 0.0,
) -> tuple[Points, float]:
    """:func:`_refine`, and the gradient noise level it judged "clear" against (the median
    over the scan lines of each window's median absolute gradient). A step is clear when it
    exceeds ``clear`` times the window's noise, or with ``noise`` given, ``clear`` times that:
    a window only a few pixels wide around a known edge has no floor of its own to measure
    the noise on. The profile is the sum over ``2 half_lines + 1`` neighbouring scan lines,
    the window on scan line ``j`` lines away shifted by ``slope * j`` (the edge's course, so
    that a faint edge is averaged along itself). ``rising`` and ``slope`` may differ per scan
    line (both edges of a pipe refined in one call: the fixed cost of the call is most of its
    cost)."""
    H, W = img.shape[:2]
    h, w = (H, W) if vertical else (W, H)  # scan lines x positions along them
    # (np.minimum/np.maximum: np.clip's dispatch costs several times more at these sizes.)
    r = np.minimum(np.maximum(np.round(rows).astype(np.intp), half_lines), h - 1 - half_lines)
    c0 = np.round(coarse).astype(np.intp)
    lines = np.arange(-half_lines, half_lines + 1)
    line = r[None, :] + lines[:, None]  # (lines, n)
    start = c0 - (half_window + 2)  # the window's first position on each line
    if np.ndim(slope) != 0 or float(slope) != 0.0:
        # The window on scan line j lines away shifted by slope * j.
        slopes = np.broadcast_to(np.asarray(slope, dtype=np.float64), (len(c0),))
        start = start[None, :] + np.round(lines[:, None] * slopes[None, :]).astype(np.intp)
    m = 2 * half_window + 5
    patch = _windows(img, vertical, line, start, m)  # (lines, n, m, channels)
    prof = (patch.reshape(-1, patch.shape[-1]) @ weights.astype(np.float32)).reshape(
        patch.shape[:-1]).sum(axis=0)  # (n, m)
    # [1 2 1] / 4 along the row, then the central difference g[u] = I[u + 1] - I[u - 1]: in
    # one, the kernel [-1 -2 0 2 1] / 4.
    g = (prof[:, 4:] - prof[:, :-4]) + 2.0 * (prof[:, 3:-1] - prof[:, 1:-3])
    g *= np.asarray(rising, dtype=np.float32).reshape(-1, 1) * 0.25
    k = np.arange(len(rows))
    idx_max = np.minimum(np.maximum(np.argmax(g, axis=1), 1), g.shape[1] - 2)
    g0, gm, gp = g[k, idx_max], g[k, idx_max - 1], g[k, idx_max + 1]
    denom = gm - 2.0 * g0 + gp
    # A peak (denom < 0) gets the parabola's vertex, anything else no offset.
    offset = 0.5 * (gm - gp) / np.minimum(denom, -1e-12)
    offset[denom >= 0.0] = 0.0
    # OpenCV/ROS convention: the centre of pixel u has coordinate u.
    # g[:, i] is centred on position c0 - half_window + i (on the image: clipped to it).
    at = np.minimum(np.maximum(c0 + (idx_max - half_window), 0), w - 1)
    out = at + np.minimum(np.maximum(offset, -0.5), 0.5).astype(np.float64)
    if noise is None:
        # (each window's median, partitioned along the window: the same value as along the
        # transposed axis, without its copy)
        half = (g.shape[1]) // 2
        row_noise = np.partition(np.abs(g), half, axis=1)[:, half] + 1e-6
        level = float(_median(row_noise)) if len(rows) else 0.0
        out[g0 < clear * row_noise] = np.nan
    else:
        level = noise
        out[g0 < clear * noise] = np.nan
    out[(c0 < 0) | (c0 >= w)] = np.nan
    return out, level


def _windows(
    img: NDArray[np.uint8],
    vertical: bool,
    line: NDArray[np.intp],
    start: NDArray[np.intp],
    m: int,
) -> NDArray[np.float32]:
    """The ``m`` pixels from ``start`` on along each scan line ``line`` (image rows when
    ``vertical``, else columns; ``line`` and ``start`` broadcast together to a shape S), as
    float32 of shape S + (m, channels); positions off the image take the nearest pixel on
    its border (the scan line's first or last).

    A window along a row is ``m`` x channels contiguous bytes, one slice of a strided view
    of the image: gathering those slices costs a third to a half less than gathering every
    pixel by its own index (numpy copies one 3-byte pixel at a time there). ``line`` must
    lie on the image.
    """
    img = np.ascontiguousarray(img)
    H, W, C = img.shape
    h, w = (H, W) if vertical else (W, H)
    if m > w:  # (no window that long in this detector)
        raise ValueError(f"window of {m} px on scan lines of {w} px")
    if not vertical:
        # Down a column a window is not contiguous: its pixels are gathered one by one.
        rows_along = np.minimum(np.maximum(start[..., None] + np.arange(m), 0), w - 1)
        idx = rows_along * W + line[..., None]
        patch: NDArray[np.float32] = img.reshape(-1, C).take(idx.reshape(-1), axis=0)
        return patch.astype(np.float32).reshape(*idx.shape, C)
    # view[l, s] = the m pixels from s on along row l.
    view = np.ndarray((h, w - m + 1, m, C), np.uint8, img, 0, (C * W, C, C, 1))
    s = np.minimum(np.maximum(start, 0), w - m)
    out: NDArray[np.float32] = view[line, s].astype(np.float32)
    if bool((start != s).any()):  # windows over the border: re-picked from the one inside
        first = np.broadcast_to(start, out.shape[:-2]).reshape(-1)
        inside = np.minimum(np.maximum(first, 0), w - m)
        cut = np.flatnonzero(first != inside)
        first, inside = first[cut], inside[cut]
        flat = out.reshape(-1, m, C)
        pick = np.minimum(np.maximum(first[:, None] + np.arange(m), 0), w - 1) - inside[:, None]
        flat[cut] = np.take_along_axis(flat[cut], pick[:, :, None], axis=1)
    return out


def _steps_at(
    img: NDArray[np.uint8],
    vertical: bool,
    rows: Points,
    pos: Points,
    rising: NDArray[np.float64],
) -> NDArray[np.float32]:
    """Per-channel gradients across each scan line, summed over the scan line and its
    neighbours :data:`_CONTINUE_LINES` (the gap to the next scan line: every row counts),
    with :func:`_refine_core`'s kernel ([-1 -2 0 2 1] / 4), at ``pos`` (linearly interpolated
    between pixels) and at :data:`_CONTINUE_OFF_PX` px outside it (beyond the edge, away from
    the pipe: ``rising`` +1 for a low-side edge): shape (1 + offsets, n, 3), signed so that
    the pipe side minus the outside is positive."""
    h = img.shape[0] if vertical else img.shape[1]  # scan lines
    r = np.minimum(np.maximum(np.round(rows).astype(np.intp), 1), h - 3)
    at = np.concatenate([[0.0], -np.asarray(_CONTINUE_OFF_PX, dtype=np.float64)])
    centres = pos[None, :] + at[:, None] * rising[None, :]  # (1 + offsets, n)
    base = np.floor(centres).astype(np.intp)
    frac = (centres - base).astype(np.float32)[..., None]
    line = r[None, :] + _CONTINUE_LINES[:, None]  # (lines, n)
    # Six pixels from base - 2 on, on every line: (k, lines, n, 6, c) summed over the lines.
    prof = _windows(img, vertical, line[None], (base - 2)[:, None, :], 6).sum(axis=1)
    g0 = (prof[:, :, 4] - prof[:, :, 0]) + 2.0 * (prof[:, :, 3] - prof[:, :, 1])
    g1 = (prof[:, :, 5] - prof[:, :, 1]) + 2.0 * (prof[:, :, 4] - prof[:, :, 2])
    sign = (0.25 * rising.astype(np.float32))[None, :, None]
    out: NDArray[np.float32] = ((1.0 - frac) * g0 + frac * g1) * sign
    return out


def _edge_snr(
    img: NDArray[np.uint8],
    vertical: bool,
    weights: NDArray[np.float64],
    lo: Track,
    hi: Track,
) -> float:
    """The weaker edge's typical step in its own floor's gradient noise (dimensionless).

    At up to about :data:`_SNR_SAMPLES` of each edge's samples (``lo`` the low-side edge,
    ``hi`` the high side: scan-line coordinate, position across; full-resolution px), the
    colour gradient across the edge and at :data:`_CONTINUE_OFF_PX` beyond it (the floor next
    to the pipe: its ripples, lamp light and marine snow) are taken as in :func:`_steps_at`
    (four rows summed) and projected on ``weights`` (the channel mix in which the pipe is
    brighter). An edge's SNR is the median of its steps over the robust spread (1.4826 MAD)
    of the steps beside it, so a pipe on a rippled floor scores by how its edges stand out
    of the floor next to them, not by the whole image's texture. Returns the smaller of the
    two edges' SNR; 0.0 for an edge with fewer than five samples.
    """
    parts = []
    for rising, (rows, pos) in ((1.0, lo), (-1.0, hi)):
        every = max(1, len(rows) // _SNR_SAMPLES)
        parts.append((rows[::every], pos[::every], rising))
    n_lo = len(parts[0][0])
    if min(n_lo, len(parts[1][0])) < 5:
        return 0.0
    g = _steps_at(
        img, vertical, np.concatenate([parts[0][0], parts[1][0]]),
        np.concatenate([parts[0][1], parts[1][1]]),
        np.concatenate([np.full(len(p[0]), p[2]) for p in parts]),
    ) @ weights.astype(np.float32)  # (1 + offsets, samples)
    snr = []
    for sl in (slice(0, n_lo), slice(n_lo, None)):
        off = g[1:, sl].ravel()
        centre = float(_median(off))
        spread = 1.4826 * float(_median(np.abs(off - centre))) + 1e-6
        snr.append(float(_median(g[0, sl] - centre)) / spread)
    return min(snr)


def _extend(
    img: NDArray[np.uint8],
    prior: _Prior,
    edges: list[tuple[Points, Points, float]],
    noise: float,
    step_px: int,
    span_px: int,
) -> list[Track]:
    """Follow edges past both ends of their samples: ``edges`` are (rows sorted, positions,
    rising), full-resolution px; returns each edge's samples with the extensions.

    The segmentation loses a pipe's far end where it is only a few pixels wide, and the
    previous frame's edges cover only their own extent: from each end, the next
    :data:`_EXTEND_CHUNK` scan lines (every ``step_px``, up to the image border) are searched
    near the line through the last few samples, and the leading samples within tolerance of
    it are kept (a single miss is skipped, two in a row end the edge), until the edge ends or
    the border is reached. Local extrapolation follows a bend. All ends still being followed
    are searched in one refine per step. ``noise`` is the gradient noise of the edges' first
    refine (:func:`_refine_core`).
    """
    h, w = img.shape[:2]
    across = w if prior.vertical else h
    lo_row, hi_row = 1.0, float(span_px - 2)
    # One state per end: [edge, direction, fit rows, fit positions, found rows, found pos].
    ends: list[list[Any]] = []
    for i, (rows, pos, _) in enumerate(edges):
        if len(rows) < 2:
            continue
        for direction in (-1.0, 1.0):
            end_r = rows if direction < 0 else rows[::-1]
            end_p = pos if direction < 0 else pos[::-1]
            ends.append([i, direction, end_r[:_EXTEND_FIT_SAMPLES],
                         end_p[:_EXTEND_FIT_SAMPLES], [], []])
    active = list(range(len(ends)))
    for _ in range(64):
        batch = []
        for j in active:
            i, direction, fit_r, fit_p = ends[j][:4]
            border = lo_row if direction < 0 else hi_row
            last = float(fit_r[0])
            nxt = last + direction * step_px * np.arange(1.0, _EXTEND_CHUNK + 1.0)
            inside = (nxt >= lo_row) & (nxt <= hi_row)
            at_border = not bool(inside.all())
            nxt = nxt[inside]
            if at_border and last != border and (len(nxt) == 0 or nxt[-1] != border):
                nxt = np.append(nxt, border)
            if len(nxt) == 0:
                continue
            # The line through the last samples (least squares; the nearest sample alone
            # when they all share one scan line).
            r_mean, p_mean, slope = _line_fit(fit_r, fit_p)
            pred = p_mean + slope * (nxt - r_mean)
            if pred[0] < 0.0 or pred[0] > across - 1.0:
                continue
            batch.append((j, nxt, pred, slope, last, at_border))
        if not batch:
            break
        ref, _ = _refine_core(
            img, prior.vertical, prior.weights,
            np.concatenate([b[1] for b in batch]),
            np.concatenate([b[2] for b in batch]),
            np.concatenate([np.full(len(b[1]), edges[ends[b[0]][0]][2]) for b in batch]),
            _EXTEND_HALF_WINDOW_PX, noise * _EXTEND_NOISE_SCALE, _EXTEND_CLEAR,
            _EXTEND_HALF_LINES, np.concatenate([np.full(len(b[1]), b[3]) for b in batch]),
        )
        active = []
        k = 0
        for j, nxt, pred, _, last, at_border in batch:
            got = ref[k : k + len(nxt)]
            k += len(nxt)
            tol = _EXTEND_TOL_PX + _EXTEND_TOL_PER_PX * np.abs(nxt - last)
            good = np.abs(got - pred) <= tol  # NaN compares False
            bad = ~good
            two = np.flatnonzero(bad[:-1] & bad[1:])
            cut = int(two[0]) if len(two) else len(good)
            take = good[:cut]
            if not take.any():
                continue
            new_r, new_p = nxt[:cut][take], got[:cut][take]
            end = ends[j]
            end[4].append(new_r)
            end[5].append(new_p)
            # The next prediction: from the newest samples, nearest the unexplored part.
            end[2] = np.concatenate([new_r[::-1], end[2]])[:_EXTEND_FIT_SAMPLES]
            end[3] = np.concatenate([new_p[::-1], end[3]])[:_EXTEND_FIT_SAMPLES]
            if cut == len(good) and not at_border:
                active.append(j)
        if not active:
            break
    out: list[Track] = []
    for i, (rows, pos, _) in enumerate(edges):
        parts_r, parts_p = [rows], [pos]
        for end in ends:
            if end[0] != i or not end[4]:
                continue
            r_ext, p_ext = np.concatenate(end[4]), np.concatenate(end[5])
            if end[1] < 0:
                parts_r.insert(0, r_ext[::-1])
                parts_p.insert(0, p_ext[::-1])
            else:
                parts_r.append(r_ext)
                parts_p.append(p_ext)
        out.append((np.concatenate(parts_r), np.concatenate(parts_p)) if len(parts_r) > 1
                   else (rows, pos))
    return out


def _long_enough(lo: Track, hi: Track, min_extent: float) -> bool:
    """Whether two edges' samples span at least ``min_extent`` times the edges' median
    separation along the scan-line axis (an elongated pipe, not a compact blob)."""
    span = max(float(lo[0][-1]), float(hi[0][-1])) - min(float(lo[0][0]), float(hi[0][0]))
    r0, r1 = max(float(lo[0][0]), float(hi[0][0])), min(float(lo[0][-1]), float(hi[0][-1]))
    if r1 <= r0:
        return False
    rows = np.linspace(r0, r1, 16)
    width = float(_median(np.abs(np.interp(rows, hi[0], hi[1]) - np.interp(rows, lo[0], lo[1]))))
    return span >= min_extent * max(width, 1.0)


def _trim_caps(
    lo: Points, hi: Points, rows: Points, across: float, last_row: float | None = None
) -> tuple[Points, Points, Points]:
    """The blob's boundary samples (:func:`_scan`) without its end caps: where the blob ends
    inside the image (its first scan line after row 0, and with ``last_row`` given, its last
    before ``last_row``; None leaves the last end as it is), the scan lines cross its rounded or
    tapering end, whose boundary is where the segmentation faded, not the pipe's edges.
    From each such end, samples are dropped while the blob is narrower than the width a
    straight fit of width against scan line predicts there (less :data:`_CAP_WIDTH_SHARE`),
    so that the edges are refined on their sides and followed past the end (:func:`_extend`).
    A sample where the blob meets the side borders (column 0 or ``across - 1``) is narrow
    because the border cuts the pipe, not a cap: trimming stops there (the edge that is not
    on the border is still an edge).
    """
    n = len(rows)
    if n < 8:
        return lo, hi, rows
    width = hi - lo
    med = float(_median(width))
    ok = width >= 0.5 * med
    if np.count_nonzero(ok) < 5:
        return lo, hi, rows
    r_mean, w_mean, slope = _line_fit(rows[ok], width[ok])
    narrow = width < (1.0 - _CAP_WIDTH_SHARE) * (w_mean + slope * (rows - r_mean)) - 1.0
    narrow &= (lo > 0.0) & (hi < across - 1.0)
    start, stop = 0, n
    if rows[0] > 0.0:
        while start < n // 3 and narrow[start]:
            start += 1
    if last_row is not None and rows[-1] < last_row:
        while stop > n - n // 3 and narrow[stop - 1]:
            stop -= 1
    return lo[start:stop], hi[start:stop], rows[start:stop]


def _valid(rows: Points, ref: Points, min_valid: float) -> Track | None:
    """The refined samples with a clear step (finite ``ref``), sorted by scan line; None when
    fewer than five, or fewer than ``min_valid`` of ``rows``."""
    ok = np.isfinite(ref)
    if int(np.count_nonzero(ok)) < max(5, min_valid * len(rows)):
        return None
    r, p = rows[ok], ref[ok]
    order = np.argsort(r, kind="stable")
    return r[order], p[order]


def _clean(rows: Points, pos: Points) -> Track:
    """An edge's samples without the isolated ones off its course: a sample further than
    :data:`_POLYLINE_TOL_PX` from the median of itself and its two neighbours on each side
    (a speck of marine snow on the edge, a step on the floor next to it)."""
    n = len(rows)
    if n < 5:
        return rows, pos
    padded = np.concatenate([pos[:1], pos[:1], pos, pos[-1:], pos[-1:]])
    # A view of the five-sample windows (stacking five copies, or sliding_window_view's
    # checks, cost more than the median at these sizes).
    step = padded.strides[0]
    windows = np.ndarray((n, 5), padded.dtype, padded, 0, (step, step))  # (n, 5)
    med = np.partition(windows, 2, axis=1)[:, 2]
    keep = np.abs(pos - med) <= _POLYLINE_TOL_PX
    return rows[keep], pos[keep]


def _median(a: NDArray[Any]) -> Any:
    """Median along axis 0 (upper median for even lengths): ``np.median`` without its
    per-call overhead, which matters at a few dozen calls per frame. A float for 1-D input,
    an array of column medians otherwise."""
    k = len(a) // 2
    m = np.partition(a, k, axis=0)[k]
    return float(m) if np.ndim(m) == 0 else m


def _centre(a: EdgeLine, b: EdgeLine) -> EdgeLine:
    """The image midline between two edges (for display and pixel metrics)."""
    (a0u, a0v), (a1u, a1v) = a.p0_px, a.p1_px
    (b0u, b0v), (b1u, b1v) = b.p0_px, b.p1_px
    # Pair each end of one edge with the nearer end of the other.
    if math.hypot(a0u - b0u, a0v - b0v) + math.hypot(a1u - b1u, a1v - b1v) > math.hypot(
        a0u - b1u, a0v - b1v
    ) + math.hypot(a1u - b0u, a1v - b0v):
        (b0u, b0v), (b1u, b1v) = (b1u, b1v), (b0u, b0v)
    c0 = (0.5 * (a0u + b0u), 0.5 * (a0v + b0v))
    c1 = (0.5 * (a1u + b1u), 0.5 * (a1v + b1v))
    return EdgeLine(np.array([c0, c1]), c0, c1)


def _image_xy(vertical: bool, samples: tuple[NDArray[np.float64], NDArray[np.float64]]) -> (
    NDArray[np.float64]
):
    """Edge samples (along, across) as image (u, v) points: ``vertical`` edges run along v."""
    a, b = samples
    return np.column_stack([b, a]) if vertical else np.column_stack([a, b])
