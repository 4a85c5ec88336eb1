"""Forward kinematics, vectorised over frames (one pass over joints, parents first)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from .rotations import as_quat, rotations
from .skeleton import Skeleton

FloatArray = NDArray[np.float64]


def forward_kinematics(
    skeleton: Skeleton,
    root_position: FloatArray,
    rotation: FloatArray,
    local_translation: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Global joint positions ``(T, J, 3)`` and rotations ``(T, J, 4)`` of every frame.

    ``root_position`` is the root joint's global position per frame; ``rotation`` holds local
    joint rotations ``(T, J, 4)``; ``local_translation`` optionally animates the offsets of
    non-root joints (BVH position channels), otherwise the skeleton's rest offsets are used.
    """
    n_frames, n_joints = rotation.shape[0], skeleton.n_joints
    local = [rotations(rotation[:, j]) for j in range(n_joints)]
    global_rot: list[Rotation] = [local[0]]
    positions = np.empty((n_frames, n_joints, 3))
    positions[:, 0] = root_position
    orientations = np.empty((n_frames, n_joints, 4))
    orientations[:, 0] = as_quat(local[0], (n_frames,))
    for j in range(1, n_joints):
        parent = skeleton.parents[j]
        # scipy wants writable buffers; the skeleton keeps its offsets read-only
        offset = (
            skeleton.offsets[j].copy() if local_translation is None else local_translation[:, j]
        )
        # a single (3,) offset is applied by every rotation of the (T,) stack
        positions[:, j] = positions[:, parent] + global_rot[parent].apply(offset)
        global_rot.append(global_rot[parent] * local[j])
        orientations[:, j] = as_quat(global_rot[j], (n_frames,))
    return positions, orientations


def end_site_positions(
    skeleton: Skeleton, positions: FloatArray, orientations: FloatArray
) -> FloatArray:
    """Global positions ``(T, E, 3)`` of the skeleton's end sites."""
    n_frames = positions.shape[0]
    out = np.empty((n_frames, len(skeleton.end_site_parents), 3))
    for e, joint in enumerate(skeleton.end_site_parents):
        rot = rotations(orientations[:, joint])
        out[:, e] = positions[:, joint] + rot.apply(skeleton.end_site_offsets[e].copy())
    return out


def local_rotations(skeleton: Skeleton, orientations: FloatArray) -> FloatArray:
    """Local joint rotations from global ones: ``q_local = q_parent^-1 * q_global``."""
    shape = orientations.shape[:-1]
    out = np.empty_like(orientations, dtype=np.float64)
    out[..., 0, :] = orientations[..., 0, :]
    for j in range(1, skeleton.n_joints):
        parent = rotations(orientations[..., skeleton.parents[j], :])
        out[..., j, :] = as_quat(parent.inv() * rotations(orientations[..., j, :]), shape[:-1])
    return out
