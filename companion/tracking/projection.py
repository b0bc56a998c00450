"""Where the tracked pipe should appear in each camera's image (issue 5, item 4).

The track is the pipe's axis in the level frame; the pipe is a cylinder of known radius
around it. Seen from a camera's optical centre, the cylinder's silhouette edges lie in the
two planes through the centre that contain the axis direction and touch the cylinder: the
tangent planes the localizer intersects (docs/localization.md), run backwards. Each plane
touches the cylinder along a line parallel to the axis; that line, projected through the
camera's lens model (distortion included), is where the detector should find the edge.

The follower projects its predicted track into every camera before detection, and the
detector searches there when its own frame-to-frame prior and its whole-image segmentation
find nothing, or only a weak detection: a faint pipe that one camera loses in turbid water
while the other camera and the echo sounder keep the track (docs/perception.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import numpy as np
from numpy.typing import NDArray

from companion.geometry.camera import MountedCamera
from companion.geometry.frames import cross3
from companion.geometry.lines import PipeLine
from companion.geometry.rig import Rig
from companion.perception.base import Detection, ExpectedEdges
from companion.tracking.kalman import PipeTracker, TrackStatus

Points = NDArray[np.float64]

#: Points sampled along each silhouette line, evenly in viewing angle from the camera
#: (dense where the line is near, where it covers the most pixels).
_SAMPLES = 241
#: The lens model is trusted this far outside the image's own field of view (a share of its
#: extent in normalized coordinates): beyond it a plumb_bob polynomial folds back.
_FOV_MARGIN = 0.05
_TAN_ANGLES = np.tan(np.linspace(-0.5 * math.pi, 0.5 * math.pi, _SAMPLES)[1:-1])
#: :func:`_fov_box` per camera model and image size (the camera kept to check identity).
_FOV_BOXES: dict[tuple[int, int, int], tuple[object, tuple[Points, Points]]] = {}


def expected_edges_px(
    camera: MountedCamera,
    line_level: PipeLine,
    radius_m: float,
    R_level_body: NDArray[np.float64],
    width_px: int,
    height_px: int,
) -> ExpectedEdges | None:
    """The pipe's two silhouette edges in ``camera``'s raw image, as seen from where the
    track ``line_level`` (level frame) puts the pipe.

    :param radius_m: the pipe's radius, m (> 0).
    :param R_level_body: the vehicle's attitude at capture (roll and pitch,
        :func:`companion.geometry.frames.R_level_body`).
    :param width_px, height_px: the image size; points outside it are dropped.
    :returns: two (n, 2) arrays of raw pixels (u, v), each ordered along the pipe, or None
        when the camera is inside the cylinder, or either edge has fewer than two points in
        the image (out of view, or behind the camera).
    :raises ValueError: if ``radius_m`` is not positive.
    """
    if not radius_m > 0.0:
        raise ValueError(f"radius_m must be > 0, got {radius_m!r}")
    R_opt = np.asarray(R_level_body, dtype=np.float64) @ camera.R_body_optical  # optical->level
    centre_level = R_level_body @ camera.centre_body
    # The axis in the camera's optical frame: a point and the unit direction.
    p = (line_level.point_m - centre_level) @ R_opt
    d = line_level.direction @ R_opt
    d = d / math.sqrt(float(d @ d))
    q = p - float(p @ d) * d  # from the optical centre to the axis, across it
    dist_m = math.sqrt(float(q @ q))
    if dist_m <= radius_m:
        return None
    m = q / dist_m
    n0 = cross3(d, m)  # normal of the plane through the centre and the axis
    sin_b = radius_m / dist_m
    cos_b = math.sqrt(1.0 - sin_b * sin_b)
    # The two tangent planes' unit normals (rows), and where each touches the cylinder: the
    # axis moved across to the plane; then that touching line's point nearest the centre.
    normals = cos_b * n0[None, :] + np.array([[sin_b], [-sin_b]]) * m[None, :]
    touch = q[None, :] - (normals @ q)[:, None] * normals
    near = touch - (touch @ d)[:, None] * d[None, :]
    reach = np.sqrt(np.einsum("ij,ij->i", near, near))
    # Both lines sampled at once: (2, n, 3) points in the optical frame.
    pts = near[:, None, :] + (reach[:, None] * _TAN_ANGLES[None, :])[..., None] * d
    z = pts[..., 2]
    xy = pts[..., :2] / np.where(z > 1e-3, z, np.nan)[..., None]
    lo_xy, hi_xy = _fov_box(camera, width_px, height_px)
    with np.errstate(invalid="ignore"):  # behind the camera: NaN, never in the box
        in_fov = np.all((xy >= lo_xy) & (xy <= hi_xy), axis=2)
    n_a = int(np.count_nonzero(in_fov[0]))
    if n_a < 2 or np.count_nonzero(in_fov[1]) < 2:
        return None
    uv = camera.camera.normalized_to_pixels(xy[in_fov])  # both lines through the lens at once
    inside = (
        (uv[:, 0] >= 0.0) & (uv[:, 0] <= width_px - 1.0)
        & (uv[:, 1] >= 0.0) & (uv[:, 1] <= height_px - 1.0)
    )
    a, b = uv[:n_a][inside[:n_a]], uv[n_a:][inside[n_a:]]
    if len(a) < 2 or len(b) < 2:
        return None
    return a, b


def expectations(
    rig: Rig,
    line_level: PipeLine,
    R_level_body: NDArray[np.float64],
    sizes_px: Mapping[str, tuple[int, int]],
) -> dict[str, Callable[[], ExpectedEdges | None]]:
    """For each camera of ``rig`` named in ``sizes_px`` ((width, height) of its image), a
    function that gives :func:`expected_edges_px` with the rig's pipe radius: computed only
    if the camera's detector asks (it does not when it finds the pipe by itself)."""

    def project(name: str, width_px: int, height_px: int) -> Callable[[], ExpectedEdges | None]:
        return lambda: expected_edges_px(
            rig.cameras[name], line_level, rig.pipe_radius_m, R_level_body, width_px, height_px
        )

    return {n: project(n, w, h) for n, (w, h) in sizes_px.items() if n in rig.cameras}


#: Track states whose prediction is given to the detectors as where to look (a lost track's
#: is not: it has drifted for longer than ``[tracking] lost_after_s``).
HINTING = frozenset({TrackStatus.TRACKING, TrackStatus.COASTING})


def track_expectations(
    tracker: PipeTracker,
    t_s: float,
    rig: Rig,
    R_level_body: NDArray[np.float64],
    sizes_px: Mapping[str, tuple[int, int]],
) -> dict[str, Callable[[], ExpectedEdges | None]]:
    """:func:`expectations` of ``tracker``'s line (already carried to ``t_s``), or none while
    the track is not :data:`HINTING` at ``t_s``."""
    line = tracker.line
    if line is None or tracker.status(t_s) not in HINTING:
        return {}
    return expectations(rig, line, R_level_body, sizes_px)


def confirmed(detections: Mapping[str, Detection | None]) -> dict[str, Detection | None]:
    """``detections`` (by camera) without those found only where the track expected the pipe,
    unless another camera found it by itself: the track's own prediction, confirmed by
    nothing else, would otherwise keep a wrong track alive (it puts the search windows where
    the track is, and whatever step lies there updates it)."""
    if any(d is not None and not d.expected for d in detections.values()):
        return dict(detections)
    return {n: None for n in detections}


def _fov_box(camera: MountedCamera, width_px: int, height_px: int) -> tuple[Points, Points]:
    """The undistorted normalized coordinates the image's border spans, widened by
    :data:`_FOV_MARGIN`: (low corner, high corner); computed once per camera and size."""
    key = (id(camera.camera), width_px, height_px)
    hit = _FOV_BOXES.get(key)
    if hit is not None and hit[0] is camera.camera:
        return hit[1]
    u = np.linspace(0.0, width_px - 1.0, 33)
    v = np.linspace(0.0, height_px - 1.0, 25)
    border = np.vstack([
        np.column_stack([u, np.zeros_like(u)]),
        np.column_stack([u, np.full_like(u, height_px - 1.0)]),
        np.column_stack([np.zeros_like(v), v]),
        np.column_stack([np.full_like(v, width_px - 1.0), v]),
    ])
    xy = camera.camera.pixels_to_normalized(border)
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    pad = _FOV_MARGIN * (hi - lo)
    box = (lo - pad, hi + pad)
    _FOV_BOXES[key] = (camera.camera, box)
    return box
