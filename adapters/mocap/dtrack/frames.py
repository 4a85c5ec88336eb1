"""DTrack ART-Human joints <-> canonical Frames (millimetres to metres, matrices to quaternions).

DTrack's room frame is right-handed with Z up, as ours, so only units and rotation form change.
A joint that is absent from the datagram, has quality -1, or whose values are not a pose (a
non-finite number, a matrix that is not a rotation) is not valid in the Frame; its position and
orientation are NaN rather than a made-up value.
"""

from __future__ import annotations

from itertools import chain

import numpy as np
from scipy.spatial.transform import Rotation

from mocapbench.motion import Frame

from .body import BodyDescription
from .codec import Human, HumanJoint

MM_PER_M = 1000.0
# DTrack prints 6 decimals: a true rotation matrix is orthonormal to ~1e-6 on the wire.
ORTHONORMAL_TOLERANCE = 1e-3


def are_rotations(matrices: np.ndarray) -> np.ndarray:
    """Per ``(N, 3, 3)`` matrix: finite, orthonormal within DTrack's print precision, and
    right-handed."""
    finite = np.isfinite(matrices).all(axis=(1, 2))
    safe = matrices if finite.all() else np.where(finite[:, None, None], matrices, 0.0)
    gram = np.einsum("nki,nkj->nij", safe, safe)
    orthonormal = np.abs(gram - _IDENTITY).max(axis=(1, 2)) < ORTHONORMAL_TOLERANCE
    return finite & orthonormal & (np.linalg.det(safe) > 0)


_IDENTITY = np.eye(3)
# Rows of the table quaternions_from_rotations builds: 1 + each of the four diagonal sums,
# then xy, yx, xz, zx, yz, zy. Per branch (w, x, y, z largest) the rows of (x, y, z, w).
_BRANCH_ROWS = np.array([[5, 7, 9, 0], [1, 4, 6, 5], [4, 2, 8, 7], [6, 8, 3, 9]])


def quaternions_from_rotations(matrices: np.ndarray) -> np.ndarray:
    """Scalar-last unit quaternions of ``(N, 3, 3)`` rotation matrices.

    The algorithm scipy's ``Rotation.from_matrix`` uses for orthonormal input (per matrix, the
    best-conditioned of four formulas), without its per-call orthogonalisation, which cost
    ~80 % of a frame's conversion; input is checked by ``are_rotations`` first, and the tests
    compare the result with scipy. All matrices at once: one table of the ten sums the four
    formulas use, one gather of each matrix's formula.
    """
    n = len(matrices)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = matrices.reshape(n, 9).T
    table = np.empty((10, n))
    both = m00 + m11
    np.add(both, m22, out=table[0])  # trace
    np.subtract(m00, m11, out=table[1])
    table[1] -= m22
    np.subtract(m11, m00, out=table[2])
    table[2] -= m22
    np.subtract(m22, both, out=table[3])
    branch = np.argmax(table[:4], axis=0)
    table[:4] += 1.0
    np.add(m01, m10, out=table[4])
    np.subtract(m21, m12, out=table[5])
    np.add(m02, m20, out=table[6])
    np.subtract(m02, m20, out=table[7])
    np.add(m12, m21, out=table[8])
    np.subtract(m10, m01, out=table[9])
    quat = table[_BRANCH_ROWS[branch], np.arange(n)[:, None]]
    return quat / np.linalg.norm(quat, axis=1, keepdims=True)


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
    known = [j for j in human.joints if j.id in index_of]
    if not known:
        return Frame(frame_number, source_time, host_time_ns, position, orientation, valid)
    n = len(known)
    rows = np.fromiter([index_of[j.id] for j in known], np.intp, n)
    quality = np.fromiter([j.quality for j in known], np.float64, n)
    where = np.fromiter(chain.from_iterable([j.position for j in known]), np.float64, 3 * n)
    where = where.reshape(n, 3)
    # column-wise b0..b8: reshaped row-wise it is the transpose
    matrices = np.fromiter(chain.from_iterable([j.rotation for j in known]), np.float64, 9 * n)
    matrices = matrices.reshape(n, 3, 3)
    matrices = matrices.transpose(0, 2, 1)
    usable = (quality >= 0) & np.isfinite(where).all(axis=1) & are_rotations(matrices)
    if not usable.all():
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
