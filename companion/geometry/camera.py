"""Pinhole camera with the ROS ``plumb_bob`` distortion model.

Pixel coordinates are (u, v) with u to the right and v down, in the distorted (raw) image.
Normalized coordinates are (x, y) = (X/Z, Y/Z) of a point in the optical frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.geometry.frames import Mat3, Mount, Vec3, unit_rows

#: Identity camera matrix / rectification: undistortPoints then works in normalized units.
_EYE3 = np.eye(3)

Points = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class PinholeCamera:
    """Intrinsics of one camera (from a ROS camera_info file).

    :param width_px, height_px: image size in pixels.
    :param K: 3x3 camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixels.
    :param D: plumb_bob coefficients (k1, k2, p1, p2, k3).
    """

    name: str
    width_px: int
    height_px: int
    K: NDArray[np.float64]
    D: NDArray[np.float64]

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view of the undistorted pinhole, degrees."""
        return float(np.degrees(2.0 * np.arctan(self.width_px / (2.0 * self.fx))))

    def distort(self, xy: Points) -> Points:
        """Apply plumb_bob distortion to normalized coordinates, shape (n, 2)."""
        k1, k2, p1, p2, k3 = (float(c) for c in self.D)
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def undistort(self, xy_distorted: Points, iterations: int = 30, tol: float = 1e-14) -> Points:
        """Invert :meth:`distort`: OpenCV's ``undistortPoints`` fixed-point iteration on
        normalized coordinates, run until the reprojection error is below ``tol``
        (normalized units) or for ``iterations`` steps (OpenCV's default of 5 leaves ~1e-5
        in the corners of a wide lens; these defaults reach ~1e-14)."""
        pts = np.ascontiguousarray(xy_distorted, dtype=np.float64)
        if len(pts) == 0 or not self.D.any():
            return np.array(pts, dtype=np.float64, copy=True)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, tol)
        out = cv2.undistortPoints(
            pts.reshape(-1, 1, 2), _EYE3, self.D, R=_EYE3, P=_EYE3, criteria=criteria
        )
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def pixels_to_normalized(self, uv: Points) -> Points:
        """Raw pixels (n, 2) to undistorted normalized coordinates (n, 2)."""
        # ((u - cx) / fx, (v - cy) / fy) for every row at once.
        return self.undistort((uv - self.K[:2, 2]) / self.K.diagonal()[:2])

    def normalized_to_pixels(self, xy: Points) -> Points:
        """Undistorted normalized coordinates (n, 2) to raw pixels (n, 2)."""
        d = self.distort(xy)
        return np.stack([self.fx * d[:, 0] + self.cx, self.fy * d[:, 1] + self.cy], axis=1)

    def project_optical(self, p_opt: Points) -> Points:
        """Project optical-frame points (n, 3) with z > 0 to raw pixels (n, 2)."""
        xy = p_opt[:, :2] / p_opt[:, 2:3]
        return self.normalized_to_pixels(xy)


@dataclass(frozen=True, slots=True)
class MountedCamera:
    """A camera and where it sits on the vehicle."""

    camera: PinholeCamera
    mount: Mount

    @property
    def centre_body(self) -> Vec3:
        """Optical centre in body, metres."""
        return self.mount.position

    @property
    def R_body_optical(self) -> Mat3:
        return self.mount.R_body_optical

    def project_body(self, p_body: Points) -> Points:
        """Project body-frame points (n, 3) to raw pixels; points must be in front."""
        p_opt = (p_body - self.centre_body) @ self.R_body_optical  # R^T applied row-wise
        return self.camera.project_optical(p_opt)

    def ray_body(self, uv: Points) -> Points:
        """Unit rays in body (n, 3) through raw pixels (n, 2)."""
        return self.ray_body_normalized(self.camera.pixels_to_normalized(uv))

    def ray_body_normalized(self, xy: Points) -> Points:
        """Unit rays in body (n, 3) through undistorted normalized coordinates (n, 2)."""
        # (x, y, 1) rotated to body: the optical z column is added rather than a column of
        # ones stacked (one array fewer per call).
        R = self.R_body_optical
        return unit_rows(xy @ R[:, :2].T + R[:, 2])
