"""Rotations between the frames of DESIGN.md.

Frames
------
``body``
    FRD: x forward, y starboard, z down; origin at the vehicle reference point.
``level``
    Same origin; z down along gravity, x horizontal along the heading, y = z × x.
    ``R_level_body = Ry(pitch) Rx(roll)``.
``world``
    Local NED, origin where the mission starts. ``R_world_body = Rz(yaw) Ry(pitch) Rx(roll)``.
``forward`` (of a mount)
    x along the optical axis or acoustic beam, y to the image right, z to the image bottom.
    Its orientation relative to body is the mount's ``rpy_deg`` (ZYX, as for attitude).
``optical``
    x right in the image, y down, z along the optical axis (REP 103 ``_optical``):
    ``x_opt = y_fwd, y_opt = z_fwd, z_opt = x_fwd``.

A rotation named ``R_a_b`` maps vectors expressed in frame *b* to frame *a*:
``v_a = R_a_b @ v_b``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

Vec3 = NDArray[np.float64]
Mat3 = NDArray[np.float64]

#: Columns are the optical axes expressed in the forward frame.
R_FORWARD_OPTICAL: Mat3 = np.array(
    [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=np.float64
)


def unit_rows(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """The rows of ``v`` (n, 3) scaled to unit length. For the few rows of the localizer's
    rays and normals this is several times cheaper than ``v / np.linalg.norm(v, axis=1)``."""
    out: NDArray[np.float64] = v / np.sqrt(np.einsum("ij,ij->i", v, v))[:, None]
    return out


def cross3(a: Vec3, b: Vec3) -> Vec3:
    """``np.cross(a, b)`` of two 3-vectors, by hand: np.cross's generic broadcasting costs
    ten times the arithmetic for one pair."""
    ax, ay, az = a.tolist()
    bx, by, bz = b.tolist()
    return np.array([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx])


def rot_x(angle_rad: float) -> Mat3:
    """Right-handed rotation about x by ``angle_rad``."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=np.float64)


def rot_y(angle_rad: float) -> Mat3:
    """Right-handed rotation about y by ``angle_rad``."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=np.float64)


def rot_z(angle_rad: float) -> Mat3:
    """Right-handed rotation about z by ``angle_rad``."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float64)


def rotation_from_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Mat3:
    """Aerospace ZYX rotation ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    return rot_z(yaw_rad) @ rot_y(pitch_rad) @ rot_x(roll_rad)


def rpy_from_rotation(R: Mat3) -> tuple[float, float, float]:
    """Inverse of :func:`rotation_from_rpy`; pitch in [-pi/2, pi/2]."""
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(R[2, 1], R[2, 2]))
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    return roll, pitch, yaw


def R_level_body(roll_rad: float, pitch_rad: float) -> Mat3:
    """Body to level: ``Ry(pitch) Rx(roll)`` (yaw kept, so it is not applied)."""
    return rot_y(pitch_rad) @ rot_x(roll_rad)


def R_world_level(yaw_rad: float) -> Mat3:
    """Level to world NED: a pure heading rotation ``Rz(yaw)``."""
    return rot_z(yaw_rad)


@lru_cache(maxsize=64)
def _mount_rotation(rpy_deg: tuple[float, ...], *, optical: bool) -> Mat3:
    """A mount's rotation, computed once per orientation: the localizer asks for it several
    times per frame. Returned read-only, as every caller shares the one array."""
    r, p, y = np.radians(rpy_deg)
    R = rotation_from_rpy(float(r), float(p), float(y))
    if optical:
        R = R @ R_FORWARD_OPTICAL
    R.setflags(write=False)
    return R


@dataclass(frozen=True, slots=True)
class Mount:
    """Where a device sits on the vehicle.

    :param position_m: origin of the device (optical centre, transducer) in body, metres.
    :param rpy_deg: roll, pitch, yaw of the device's forward frame relative to body, degrees,
        ZYX. ``[0, -35, 0]`` looks 35° down; a down-looking echo sounder is ``[0, -90, 0]``.
    """

    position_m: tuple[float, float, float]
    rpy_deg: tuple[float, float, float]

    @property
    def position(self) -> Vec3:
        """Position in body as an array, metres."""
        return np.asarray(self.position_m, dtype=np.float64)

    @property
    def R_body_forward(self) -> Mat3:
        """Rotation from the device's forward frame to body (read-only: shared)."""
        return _mount_rotation(tuple(self.rpy_deg), optical=False)

    @property
    def R_body_optical(self) -> Mat3:
        """Rotation from the camera optical frame to body (read-only: shared)."""
        return _mount_rotation(tuple(self.rpy_deg), optical=True)

    @property
    def axis_body(self) -> Vec3:
        """Unit vector of the forward axis (optical axis / beam) in body."""
        return self.R_body_forward[:, 0].copy()
