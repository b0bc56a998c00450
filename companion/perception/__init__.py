"""Pipe detection in camera images."""

from companion.perception.base import Detection, Detector, EdgeLine, Expectation, ExpectedEdges
from companion.perception.pipetrack import PipetrackDetector

__all__ = ["Detection", "Detector", "EdgeLine", "Expectation", "ExpectedEdges", "PipetrackDetector"]
