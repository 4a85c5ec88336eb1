"""Forward kinematics, vectorised over frames (one pass over joints, parents first)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .rotations import quat_apply, quat_conjugate, quat_multiply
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
    positions = np.empty((n_frames, n_joints, 3))
    positions[:, 0] = root_position
    orientations = np.empty((n_frames, n_joints, 4))
    # normalised once so every composed rotation stays unit length
    local = rotation / np.linalg.norm(rotation, axis=-1, keepdims=True)
    orientations[:, 0] = local[:, 0]
    for j in range(1, n_joints):
        parent = skeleton.parents[j]
        offset = skeleton.offsets[j] if local_translation is None else local_translation[:, j]
        parent_rotation = orientations[:, parent]
        positions[:, j] = positions[:, parent] + quat_apply(
            parent_rotation, np.broadcast_to(offset, (n_frames, 3))
        )
        orientations[:, j] = quat_multiply(parent_rotation, local[:, j])
    return positions, orientations


def end_site_positions(
    skeleton: Skeleton, positions: FloatArray, orientations: FloatArray
) -> FloatArray:
    """Global positions ``(T, E, 3)`` of the skeleton's end sites."""
    n_frames = positions.shape[0]
    out = np.empty((n_frames, len(skeleton.end_site_parents), 3))
    for e, joint in enumerate(skeleton.end_site_parents):
        offset = np.broadcast_to(skeleton.end_site_offsets[e], (n_frames, 3))
        out[:, e] = positions[:, joint] + quat_apply(orientations[:, joint], offset)
    return out


def local_rotations(skeleton: Skeleton, orientations: FloatArray) -> FloatArray:
    """Local joint rotations from global ones: ``q_local = q_parent^-1 * q_global``."""
    out = np.empty_like(orientations, dtype=np.float64)
    out[..., 0, :] = orientations[..., 0, :]
    parents = np.asarray(skeleton.parents[1:])
    out[..., 1:, :] = quat_multiply(
        quat_conjugate(orientations[..., parents, :]), orientations[..., 1:, :]
    )
    return out
