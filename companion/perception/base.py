"""The detector interface: an image in, the pipe's two edges and centre line out (or None)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

#: Where a tracker predicts the pipe's two silhouette edges in an image: two (n, 2) arrays of
#: raw pixels (u, v), each ordered along the pipe
#: (:func:`companion.tracking.projection.expected_edges_px`).
ExpectedEdges = tuple[NDArray[np.float64], NDArray[np.float64]]
#: The same, or a function that computes them when the detector asks (one that finds the pipe
#: by itself never does, and the projection is not computed).
Expectation = ExpectedEdges | Callable[[], ExpectedEdges | None]


@dataclass(frozen=True, slots=True)
class EdgeLine:
    """A detected straight image line, in raw (distorted) pixels.

    :param points_px: the edge samples it was fitted to, shape (n, 2), (u, v) in pixels; the
        localizer undistorts these, so lens distortion does not bend the fitted plane.
    :param p0_px, p1_px: the end points of the fitted segment, pixels.
    :param points_norm: the same samples undistorted to normalized coordinates (x/z, y/z) by
        the camera model the detector was given, or None; saves the localizer undistorting
        them a second time.
    :param polyline_px: the edge as it was seen, (m, 2) pixels in order along the pipe, or
        None: the detector's samples over the whole visible length of the edge, which follow
        a bend or the lens distortion where the straight segment cannot (the fitted segment
        may cover only the nearest part of a bending pipe). Pixel metrics use it; the
        localizer uses the straight fit.
    """

    points_px: NDArray[np.float64]
    p0_px: tuple[float, float]
    p1_px: tuple[float, float]
    points_norm: NDArray[np.float64] | None = None
    polyline_px: NDArray[np.float64] | None = None


@dataclass(frozen=True, slots=True)
class Detection:
    """The two silhouette edges of the pipe, its image centre line and a confidence in [0, 1].

    :param expected: found only where a tracker expected the pipe (the ``expected`` of
        :meth:`Detector.detect`), not by the detector alone: such a detection confirms the
        track only beside another camera's own (:func:`companion.tracking.projection.confirmed`).
    """

    edges: tuple[EdgeLine, EdgeLine]
    centre: EdgeLine
    confidence: float
    expected: bool = False


class Detector(ABC):
    """Finds the pipe in one image."""

    @abstractmethod
    def detect(
        self, image: NDArray[np.uint8], *, expected: Expectation | None = None
    ) -> Detection | None:
        """Detect the pipe in a BGR or grey ``image``; None when there is no pipe.

        :param expected: where a tracker predicts the pipe's two edges in this image (raw
            pixels), or None; a detector that cannot use it ignores it (the seeds').
        """
