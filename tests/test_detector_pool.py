"""Detectors in child processes give what the same detectors give in-process."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from companion.evaluation.scenes import render_straight_pairs
from companion.geometry.rig import DEFAULT_RIG_PATH, load_rig
from companion.perception import Detection, Detector, PipetrackDetector
from companion.perception.pool import DetectorWorker, detect_all

SHAPE = (480, 640, 3)
Pairs = list[dict[str, NDArray[np.uint8]]]


@pytest.fixture(scope="module")
def pairs() -> Pairs:
    return [s.images for s in render_straight_pairs(6, 0)]


def _same(a: Detection | None, b: Detection | None) -> bool:
    if a is None or b is None:
        return a is b
    return all(
        ea.p0_px == eb.p0_px and ea.p1_px == eb.p1_px
        for ea, eb in zip((*a.edges, a.centre), (*b.edges, b.centre), strict=True)
    ) and a.confidence == b.confidence


def test_a_worker_detects_as_the_detector_does_over_a_sequence(pairs: Pairs) -> None:
    rig = load_rig(DEFAULT_RIG_PATH)
    cam = rig.cameras["right"].camera
    local = PipetrackDetector(cam)
    with DetectorWorker(PipetrackDetector(cam), SHAPE, name="right") as worker:
        got = [worker.detect(p["right"]) for p in pairs]
    want = [local.detect(p["right"]) for p in pairs]
    assert sum(d is not None for d in want) >= 4  # the frames do show the pipe
    assert all(_same(g, w) for g, w in zip(got, want, strict=True))


def test_detect_all_equals_detecting_camera_by_camera(pairs: Pairs) -> None:
    rig = load_rig(DEFAULT_RIG_PATH)
    cams = {n: rig.cameras[n].camera for n in ("left", "right")}
    sequential = {n: PipetrackDetector(c) for n, c in cams.items()}
    mixed: dict[str, Detector] = {
        "left": PipetrackDetector(cams["left"]),
        "right": DetectorWorker(PipetrackDetector(cams["right"]), SHAPE, name="right"),
    }
    try:
        for images in pairs:
            got = detect_all(mixed, images)
            want = {n: sequential[n].detect(img) for n, img in images.items()}
            assert list(got) == list(images)
            assert all(_same(got[n], want[n]) for n in images)
    finally:
        worker = mixed["right"]
        assert isinstance(worker, DetectorWorker)
        worker.close()


class _Failing(Detector):
    def detect(self, image: NDArray[np.uint8]) -> Detection | None:
        raise ZeroDivisionError("boom in the child")


class _Counting(Detector):
    """Returns None, and counts resets (in whichever process it lives)."""

    def __init__(self) -> None:
        self.resets = 0

    def detect(self, image: NDArray[np.uint8]) -> Detection | None:
        if self.resets:
            raise ValueError(f"reset {self.resets} times")
        return None

    def reset(self) -> None:
        self.resets += 1


def test_a_failure_in_the_child_is_raised_with_its_traceback() -> None:
    with DetectorWorker(_Failing(), (4, 4, 3)) as worker:
        with pytest.raises(RuntimeError, match="ZeroDivisionError: boom in the child"):
            worker.detect(np.zeros((4, 4, 3), np.uint8))
        # The worker stays usable: the next frame gets its own answer.
        with pytest.raises(RuntimeError, match="boom"):
            worker.detect(np.zeros((4, 4, 3), np.uint8))


def test_reset_reaches_the_child_detector() -> None:
    with DetectorWorker(_Counting(), (4, 4, 3)) as worker:
        assert worker.detect(np.zeros((4, 4, 3), np.uint8)) is None
        worker.reset()
        with pytest.raises(RuntimeError, match="reset 1 times"):
            worker.detect(np.zeros((4, 4, 3), np.uint8))


def test_bad_images_and_a_closed_worker_are_clear_errors() -> None:
    worker = DetectorWorker(_Counting(), (4, 4, 3), name="left")
    with pytest.raises(ValueError, match="larger than"):
        worker.submit(np.zeros((5, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        worker.submit(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(RuntimeError, match="no image pending"):
        worker.result()
    assert worker.alive
    worker.close()
    worker.close()  # idempotent
    assert not worker.alive
    with pytest.raises(RuntimeError, match="closed"):
        worker.submit(np.zeros((4, 4, 3), np.uint8))
