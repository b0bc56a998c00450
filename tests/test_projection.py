"""The track's pipe projected into the cameras, against the SITL renderer's own truth.

The SITL computes its silhouette edges independently (sitl/camera.py, from the cylinder and
its own lens model), so agreement to a small fraction of a pixel checks the tangent-plane
geometry, the mount and attitude conventions and the distortion at once.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.evaluation.scenes import render_straight_pairs
from companion.geometry.frames import R_level_body
from companion.geometry.lines import PipeLine
from companion.geometry.rig import DEFAULT_RIG_PATH, load_rig
from companion.tracking.projection import expected_edges_px


def _distance_to_polyline_px(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    a, b = poly[:-1], poly[1:]
    ab = b - a
    length2 = np.maximum((ab**2).sum(axis=1), 1e-12)
    t = np.clip(((points[:, None, :] - a[None]) * ab[None]).sum(axis=2) / length2[None], 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    out: np.ndarray = np.sqrt(((points[:, None, :] - closest) ** 2).sum(axis=2)).min(axis=1)
    return out


@pytest.fixture(scope="module")
def rendered():
    return load_rig(DEFAULT_RIG_PATH), render_straight_pairs(4, seed=3)


def test_projected_edges_lie_on_the_rendered_silhouette(rendered) -> None:
    rig, samples = rendered
    checked = 0
    for s in samples:  # roll and pitch oscillate along the pass
        line = PipeLine.make(s.truth_point_level_m, s.truth_direction_level)
        R = R_level_body(s.roll_rad, s.pitch_rad)
        for name, cam in rig.cameras.items():
            h, w = s.images[name].shape[:2]
            got = expected_edges_px(cam, line, rig.pipe_radius_m, R, w, h)
            assert got is not None
            truth = [np.asarray(t) for t in s.edges_px[name] if t is not None]
            assert len(truth) == 2
            for edge in got:
                assert np.all((edge >= 0.0) & (edge <= [w - 1.0, h - 1.0]))
                # Each projected edge lies on one true edge; away from where the renderer's
                # polyline ends (its last sample may stop short of the border).
                d = [_distance_to_polyline_px(edge, t) for t in truth]
                best = truth[int(np.argmin([np.median(x) for x in d]))]
                ends = np.minimum(
                    np.linalg.norm(edge - best[0], axis=1), np.linalg.norm(edge - best[-1], axis=1)
                )
                interior = edge[ends > 3.0]
                assert len(interior) >= 10
                assert _distance_to_polyline_px(interior, best).max() < 0.05
                checked += 1
            # The two projected edges are the two true edges, not one twice.
            mids = [np.median(e[:, 0]) for e in got]
            assert abs(mids[0] - mids[1]) > 5.0
    assert checked == 2 * len(rig.cameras) * len(samples)


def test_no_edges_inside_the_pipe_or_behind_the_camera(rendered) -> None:
    rig, _ = rendered
    cam = rig.cameras["left"]
    level = np.eye(3)
    # The pipe's axis through the camera itself: the camera is inside the cylinder.
    inside = PipeLine.make(cam.centre_body, np.array([1.0, 0.0, 0.0]))
    assert expected_edges_px(cam, inside, 0.1, level, 640, 480) is None
    # A pipe 5 m above the vehicle, across its heading: nowhere in a down-looking camera.
    above = PipeLine.make(np.array([0.0, 0.0, -5.0]), np.array([0.0, 1.0, 0.0]))
    assert expected_edges_px(cam, above, 0.1, level, 640, 480) is None
    with pytest.raises(ValueError, match="radius_m"):
        expected_edges_px(cam, above, 0.0, level, 640, 480)


def test_a_detection_only_where_the_track_expected_it_needs_another_cameras_own() -> None:
    from companion.perception.base import Detection, EdgeLine
    from companion.tracking.projection import confirmed

    line = EdgeLine(np.zeros((2, 2)), (0.0, 0.0), (0.0, 1.0))
    own = Detection((line, line), line, 0.9)
    hinted = Detection((line, line), line, 0.9, expected=True)
    assert confirmed({"left": hinted, "right": own}) == {"left": hinted, "right": own}
    assert confirmed({"left": hinted, "right": None}) == {"left": None, "right": None}
    assert confirmed({"left": hinted, "right": hinted}) == {"left": None, "right": None}
    assert confirmed({"left": None, "right": own}) == {"left": None, "right": own}
