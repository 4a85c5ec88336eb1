"""Motive's Y-up axes <-> the canonical Z-up frame.

Motive streams Y up by default (x right, y up, z towards the viewer). The canonical frame is
reached by +90 degrees about X (``mocapbench.motion.rotations.Y_UP_TO_Z_UP``), a proper
rotation, so handedness is kept: a point ``(x, y, z)`` becomes ``(x, -z, y)``. A quaternion is
conjugated by that rotation, which for ``(qx, qy, qz, qw)`` rotates the vector part the same
way: ``(qx, -qz, qy, qw)``. Done by index and sign here, because it runs on every frame.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_POINT_TO_Z_UP = (np.array([0, 2, 1]), np.array([1.0, -1.0, 1.0]))
_QUAT_TO_Z_UP = (np.array([0, 2, 1, 3]), np.array([1.0, -1.0, 1.0, 1.0]))
_POINT_TO_Y_UP = (np.array([0, 2, 1]), np.array([1.0, 1.0, -1.0]))
_QUAT_TO_Y_UP = (np.array([0, 2, 1, 3]), np.array([1.0, 1.0, -1.0, 1.0]))


def points_y_up_to_z_up(points: NDArray[np.floating]) -> FloatArray:
    order, sign = _POINT_TO_Z_UP
    return np.asarray(points, dtype=np.float64)[..., order] * sign


def quats_y_up_to_z_up(quats: NDArray[np.floating]) -> FloatArray:
    order, sign = _QUAT_TO_Z_UP
    return np.asarray(quats, dtype=np.float64)[..., order] * sign


def points_z_up_to_y_up(points: NDArray[np.floating]) -> FloatArray:
    order, sign = _POINT_TO_Y_UP
    return np.asarray(points, dtype=np.float64)[..., order] * sign


def quats_z_up_to_y_up(quats: NDArray[np.floating]) -> FloatArray:
    order, sign = _QUAT_TO_Y_UP
    return np.asarray(quats, dtype=np.float64)[..., order] * sign
