"""Rotation helpers on top of scipy (quaternions scalar-last, as scipy, NatNet and Vicon)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

FloatArray = NDArray[np.float64]

# Y-up (x right, y up, z towards the viewer) to the canonical Z-up frame: +90 degrees about X,
# a proper rotation, so handedness is kept: (x, y, z) -> (x, -z, y).
Y_UP_TO_Z_UP = Rotation.from_euler("x", 90, degrees=True)


def as_quat(rotation: Rotation, shape: tuple[int, ...]) -> FloatArray:
    """Quaternions of ``rotation`` reshaped to ``shape + (4,)``."""
    return np.asarray(rotation.as_quat(), dtype=np.float64).reshape(*shape, 4)


def rotations(quat: FloatArray) -> Rotation:
    """A flat scipy Rotation over every quaternion of an ``(..., 4)`` array."""
    return Rotation.from_quat(np.asarray(quat, dtype=np.float64).reshape(-1, 4))


def conjugate_by(quat: FloatArray, change: Rotation) -> FloatArray:
    """Express rotations in another frame: ``C q C^-1`` for every quaternion of ``quat``."""
    c = np.asarray(change.as_quat(), dtype=np.float64)
    return quat_multiply(quat_multiply(c, quat), quat_conjugate(c))


def make_continuous(quat: FloatArray) -> FloatArray:
    """Flip signs along axis 0 so consecutive quaternions lie in the same hemisphere.

    q and -q are the same rotation; a sign jump would look like a huge change to anything
    that treats quaternion components as numbers (PCA, entropy, interpolation).
    """
    out = np.array(quat, dtype=np.float64, copy=True)
    if len(out) < 2:
        return out
    dots = np.einsum("t...i,t...i->t...", out[1:], out[:-1])
    flips = np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)
    out[1:] *= flips[..., None]
    return out


# -- vectorised quaternion kernels ------------------------------------------------------------
# scipy's Rotation is the reference for every rotation here (tests compare against it), but
# its per-call overhead and its composition speed dominate reading a large BVH file; these
# numpy kernels do the two hot operations (compose, rotate a vector) 5-10x faster on long
# arrays (benchmarks/bvh.py). They take and return plain (..., 4) arrays, scalar-last.


def quat_multiply(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product ``a * b`` (``b`` applied first), broadcasting over leading axes."""
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.float64)
    out[..., 0] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 1] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 2] = aw * bz + ax * by - ay * bx + az * bw
    out[..., 3] = aw * bw - ax * bx - ay * by - az * bz
    return out


def quat_conjugate(q: FloatArray) -> FloatArray:
    """The inverse of unit quaternions."""
    out = np.array(q, dtype=np.float64, copy=True)
    out[..., :3] *= -1.0
    return out


def quat_apply(q: FloatArray, v: FloatArray) -> FloatArray:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4)."""
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    # np.cross spends most of its time on argument handling for short last axes
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.float64)
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}


def euler_to_quat(order: str, angles_deg: FloatArray) -> FloatArray:
    """Quaternions of Euler angles (..., len(order)) in degrees, scipy's convention:
    upper-case ``order`` is intrinsic (``"ZXY"``: R = Rz Rx Ry), lower-case extrinsic."""
    half = np.radians(np.asarray(angles_deg, dtype=np.float64)) / 2.0
    out = np.zeros((*half.shape[:-1], 4))
    out[..., 3] = 1.0
    intrinsic = order.isupper()
    for k, axis in enumerate(order.lower()):
        elementary = np.zeros_like(out)
        elementary[..., _AXIS_INDEX[axis]] = np.sin(half[..., k])
        elementary[..., 3] = np.cos(half[..., k])
        out = quat_multiply(out, elementary) if intrinsic else quat_multiply(elementary, out)
    return out
