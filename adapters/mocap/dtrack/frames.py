"""DTrack ART-Human joints <-> canonical Frames (millimetres to metres, matrices to quaternions).

DTrack's room frame is right-handed with Z up, as ours, so only units and rotation form change.
A joint that is absent from the datagram, has quality -1, or whose values are not a pose (a
non-finite number, a matrix that is not a rotation) is not valid in the Frame; its position and
orientation are NaN rather than a made-up value.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mocapbench.motion import Frame

from .body import BodyDescription
from .codec import Human, HumanJoint, Matrix9

MM_PER_M = 1000.0
# DTrack prints 6 decimals: a true rotation matrix is orthonormal to ~1e-6 on the wire.
ORTHONORMAL_TOLERANCE = 1e-3


def are_rotations(matrices: np.ndarray) -> np.ndarray:
    """Per ``(N, 3, 3)`` matrix: finite, orthonormal within DTrack's print precision, and
    right-handed."""
    finite = np.isfinite(matrices).all(axis=(1, 2))
    safe = np.where(finite[:, None, None], matrices, 0.0)
    gram = np.einsum("nki,nkj->nij", safe, safe)
    orthonormal = np.abs(gram - np.eye(3)).max(axis=(1, 2)) < ORTHONORMAL_TOLERANCE
    return finite & orthonormal & (np.linalg.det(safe) > 0)


def quaternions_from_rotations(matrices: np.ndarray) -> np.ndarray:
    """Scalar-last unit quaternions of ``(N, 3, 3)`` rotation matrices.

    The algorithm scipy's ``Rotation.from_matrix`` uses for orthonormal input (per matrix, the
    best-conditioned of four formulas), without its per-call orthogonalisation, which cost
    ~80 % of a frame's conversion; input is checked by ``are_rotations`` first, and the tests
    compare the result with scipy.
    """
    m = matrices
    diagonal = np.stack(
        [
            m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2],
            m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2],
            -m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2],
            -m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2],
        ],
        axis=1,
    )
    xy, yx = m[:, 0, 1] + m[:, 1, 0], m[:, 2, 1] - m[:, 1, 2]
    xz, zx = m[:, 0, 2] + m[:, 2, 0], m[:, 0, 2] - m[:, 2, 0]
    yz, zy = m[:, 1, 2] + m[:, 2, 1], m[:, 1, 0] - m[:, 0, 1]
    one = 1.0 + diagonal
    candidates = np.stack(
        [
            np.stack([yx, zx, zy, one[:, 0]], axis=1),  # w largest
            np.stack([one[:, 1], xy, xz, yx], axis=1),  # x largest
            np.stack([xy, one[:, 2], yz, zx], axis=1),  # y largest
            np.stack([xz, yz, one[:, 3], zy], axis=1),  # z largest
        ],
        axis=1,
    )
    quat = candidates[np.arange(len(m)), np.argmax(diagonal, axis=1)]
    return quat / np.linalg.norm(quat, axis=1, keepdims=True)


def matrix_from_columns(values: Matrix9 | np.ndarray) -> np.ndarray:
    """The 3x3 matrix of DTrack's column-wise ``b0..b8`` (``b0 b1 b2`` is the first column)."""
    return np.asarray(values, dtype=np.float64).reshape(3, 3).T


def human_to_frame(
    human: Human,
    body: BodyDescription,
    frame_number: int,
    source_time: float,
    host_time_ns: int,
) -> Frame:
    """One 6dj human as a Frame of ``body.skeleton`` (joints it does not know are ignored)."""
    n_joints = body.skeleton.n_joints
    position = np.full((n_joints, 3), np.nan)
    orientation = np.full((n_joints, 4), np.nan)
    valid = np.zeros(n_joints, dtype=bool)
    index_of = body.index_of_id
    known = [(index_of[j.id], j) for j in human.joints if j.id in index_of]
    if not known:
        return Frame(frame_number, source_time, host_time_ns, position, orientation, valid)
    rows = np.array([index for index, _ in known])
    quality = np.array([j.quality for _, j in known])
    where = np.array([j.position for _, j in known], dtype=np.float64)
    # column-wise b0..b8: reshaped row-wise it is the transpose
    matrices = np.array([j.rotation for _, j in known], dtype=np.float64).reshape(-1, 3, 3)
    matrices = matrices.transpose(0, 2, 1)
    usable = (quality >= 0) & np.isfinite(where).all(axis=1) & are_rotations(matrices)
    rows, where, matrices = rows[usable], where[usable], matrices[usable]
    if len(rows):
        position[rows] = where / MM_PER_M
        orientation[rows] = quaternions_from_rotations(matrices)
        valid[rows] = True
    return Frame(frame_number, source_time, host_time_ns, position, orientation, valid)


def frame_to_human(frame: Frame, body: BodyDescription, human_id: int = 0) -> Human:
    """The 6dj human DTrack would send for ``frame`` (invalid joints with quality -1)."""
    quat = np.array(frame.orientation, dtype=np.float64)
    usable = np.all(np.isfinite(quat), axis=1) & (np.linalg.norm(quat, axis=1) > 0)
    usable &= np.all(np.isfinite(frame.position), axis=1) & np.asarray(frame.valid, dtype=bool)
    quat[~usable] = (0.0, 0.0, 0.0, 1.0)
    # column-wise b0..b8 of each matrix is its transpose read row by row
    columns = Rotation.from_quat(quat).as_matrix().transpose(0, 2, 1).reshape(-1, 9).tolist()
    positions = (np.where(usable[:, None], frame.position, 0.0) * MM_PER_M).tolist()
    qualities = np.where(usable, 1.0, -1.0).tolist()
    joints = tuple(
        HumanJoint(
            joint_id,
            quality,
            tuple(position),
            (0.0, 0.0, 0.0),  # deprecated joint angles: not computed
            tuple(rotation),
        )
        for joint_id, quality, position, rotation in zip(
            body.joint_ids, qualities, positions, columns, strict=True
        )
    )
    return Human(human_id, joints)
