"""A camera's detector in a child process, so that a stereo pair's two detections run at once.

A stereo pair is detected camera by camera, and detection is most of a frame's work. On a
computer with two or more cores, :class:`DetectorWorker` moves one camera's detector (with its
frame-to-frame state) into a forked child: :func:`detect_all` hands each worker its image
first, detects the in-process cameras meanwhile, then collects. The result is the same as
detecting one camera after the other (the same detector objects see the same images in the
same order); only the wall time changes.

Transport: the image goes through an anonymous shared memory block (one copy, ~0.1 ms for
640 x 480 BGR), the detection comes back pickled over a pipe (a few kB). The child is forked
(``multiprocessing``'s fork context), so it starts with the parent's detector as it was;
from then on only the child's copy is used. Fork the workers before starting threads.
"""

from __future__ import annotations

import mmap
import multiprocessing
import signal
import traceback
import weakref
from collections.abc import Mapping
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.perception.base import Detection, Detector

__all__ = ["DetectorWorker", "detect_all"]

#: How long :meth:`DetectorWorker.result` waits for the child, s: a detection takes
#: milliseconds; this only bounds a hung or dead child.
RESULT_TIMEOUT_S = 30.0


class DetectorWorker(Detector):
    """``detector`` run in a forked child process, for images of up to ``max_shape``.

    Use it as the detector itself (:meth:`detect`), or split a detection into :meth:`submit`
    and :meth:`result` to do other work meanwhile (:func:`detect_all`).

    :param detector: the detector to run; the child gets it as it is now (forked).
    :param max_shape: the largest image (height, width, channels) it will be given.
    :param name: shown in the child's process title and in errors.
    :raises OSError: if the process or its shared memory cannot be created.
    """

    def __init__(
        self, detector: Detector, max_shape: tuple[int, int, int], *, name: str = "detector"
    ) -> None:
        self.name = name
        self._max_bytes = int(np.prod(max_shape))
        self._mem = mmap.mmap(-1, max(1, self._max_bytes))
        ctx = multiprocessing.get_context("fork")
        ours, theirs = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve, args=(detector, theirs, self._mem), name=f"pipetrack-{name}",
            daemon=True,
        )
        self._proc.start()
        theirs.close()
        self._conn: Connection | None = ours
        self._pending = False
        self._finalizer = weakref.finalize(self, _stop, ours, self._proc)

    def submit(self, image: NDArray[np.uint8]) -> None:
        """Start detecting in ``image`` (copied: the caller may reuse it at once).

        :raises ValueError: if the image is larger than ``max_shape`` or not uint8.
        :raises RuntimeError: if the worker is closed or already has an image.
        """
        if self._conn is None:
            raise RuntimeError(f"{self.name} worker is closed")
        if self._pending:
            raise RuntimeError(f"{self.name} worker already has an image pending")
        img = np.ascontiguousarray(image)
        if img.dtype != np.uint8:
            raise ValueError(f"{self.name}: images must be uint8, got {img.dtype}")
        if img.nbytes > self._max_bytes:
            raise ValueError(
                f"{self.name}: image {img.shape} is larger than the worker's "
                f"{self._max_bytes} bytes"
            )
        np.frombuffer(self._mem, np.uint8, img.nbytes)[:] = img.reshape(-1)
        self._conn.send(("detect", img.shape))
        self._pending = True

    def result(self) -> Detection | None:
        """The detection :meth:`submit` started.

        :raises RuntimeError: if none is pending, the child failed (its traceback is in the
            message), exited, or sent nothing within :data:`RESULT_TIMEOUT_S`.
        """
        if self._conn is None or not self._pending:
            raise RuntimeError(f"{self.name} worker has no image pending")
        self._pending = False
        reply = self._receive()
        if reply[0] == "error":
            raise RuntimeError(f"{self.name} worker failed:\n{reply[1]}")
        out: Detection | None = reply[1]
        return out

    def detect(self, image: NDArray[np.uint8]) -> Detection | None:
        """Detect in ``image`` and wait for the result (:meth:`submit` + :meth:`result`)."""
        self.submit(image)
        return self.result()

    def reset(self) -> None:
        """Forget the previous frame, as the detector's own ``reset`` (if it has one).

        :raises RuntimeError: if the worker is closed or has an image pending.
        """
        if self._conn is None or self._pending:
            raise RuntimeError(f"{self.name} worker is closed or busy")
        self._conn.send(("reset", None))
        reply = self._receive()
        if reply[0] == "error":
            raise RuntimeError(f"{self.name} worker failed:\n{reply[1]}")

    def close(self) -> None:
        """Stop the child and wait for it (idempotent)."""
        self._conn = None
        self._pending = False
        self._finalizer()

    @property
    def alive(self) -> bool:
        """Whether the child process is running."""
        return self._conn is not None and self._proc.is_alive()

    def _receive(self) -> tuple[str, Any]:
        assert self._conn is not None
        try:
            if not self._conn.poll(RESULT_TIMEOUT_S):
                raise RuntimeError(f"{self.name} worker sent nothing in {RESULT_TIMEOUT_S:g} s")
            reply: tuple[str, Any] = self._conn.recv()
        except (EOFError, OSError) as err:
            raise RuntimeError(f"{self.name} worker exited") from err
        return reply

    def __enter__(self) -> DetectorWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def detect_all(
    detectors: Mapping[str, Detector], images: Mapping[str, NDArray[np.uint8]]
) -> dict[str, Detection | None]:
    """Detect in every image with its camera's detector, the workers' cameras concurrently.

    Workers are handed their images first; the in-process detectors run meanwhile.
    Returns detections by camera name, in the order of ``images``.

    :raises KeyError: if an image has no detector.
    :raises RuntimeError: if a worker fails (see :meth:`DetectorWorker.result`).
    """
    remote = [n for n in images if isinstance(detectors[n], DetectorWorker)]
    for n in remote:
        worker = detectors[n]
        assert isinstance(worker, DetectorWorker)
        worker.submit(images[n])
    out: dict[str, Detection | None] = {}
    try:
        for n, img in images.items():
            if n not in remote:
                out[n] = detectors[n].detect(img)
    finally:  # collect even when a local detector fails, so the workers stay in step
        results = {}
        for n in remote:
            worker = detectors[n]
            assert isinstance(worker, DetectorWorker)
            results[n] = worker.result()
    out.update(results)
    return {n: out[n] for n in images}


def _serve(detector: Detector, conn: Connection, mem: mmap.mmap) -> None:
    """The child: detect in each image the parent puts in ``mem`` until the pipe closes or
    the parent sends None. Ctrl-C and a service stop reach the whole process group: the
    parent decides when the child stops."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        kind, shape = msg
        try:
            if kind == "detect":
                n = int(np.prod(shape))
                image = np.frombuffer(mem, np.uint8, n).reshape(shape).copy()
                conn.send(("ok", detector.detect(image)))
            else:
                reset = getattr(detector, "reset", None)
                if reset is not None:
                    reset()
                conn.send(("ok", None))
        except Exception:  # sent back: the parent raises it with the child's traceback
            conn.send(("error", traceback.format_exc()))


def _stop(conn: Connection, proc: multiprocessing.process.BaseProcess) -> None:
    """Ask the child to stop, then make sure it has (no zombie)."""
    try:
        conn.send(None)
    except (OSError, ValueError):
        pass
    conn.close()
    proc.join(timeout=2.0)
    if proc.is_alive():  # pragma: no cover - a child stuck in a detection
        proc.terminate()
        proc.join(timeout=2.0)
