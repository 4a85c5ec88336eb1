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
    shape = quat.shape[:-1]
    flat = rotations(quat)
    return as_quat(change * flat * change.inv(), shape)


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
