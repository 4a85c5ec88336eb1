"""QTM skeleton and 6D components <-> canonical Frames.

Mapping: QTM's global coordinate system is right-handed and, as a QTM project sets it up by
default, Z up — our canonical frame — so only units change (mm on the wire, metres here).
Skeleton quaternions are scalar-last (x, y, z, w) on the wire as in our model. A segment or
body that QTM could not solve is sent as NaN; it is not valid in the Frame and keeps NaN.

``Skeleton`` (local) data gives each segment relative to its parent segment (the root
relative to the lab); ``Skeleton:global`` gives lab coordinates. Clients ask for global data,
the emulator serves both.
"""

from __future__ import annotations

import numpy as np

from mocapbench.motion import Frame, Skeleton
from mocapbench.motion.rotations import quat_apply, quat_conjugate, quat_multiply

from .codec import SixDComponent, SkeletonSegments
from .parameters import MM_PER_M, SkeletonDefinition

# float32 on the wire: a unit quaternion's norm is 1 within ~1e-7; this is lenient
UNIT_TOLERANCE = 1e-3


class SegmentIndex:
    """Where each wire segment id goes in the Skeleton built from one definition."""

    def __init__(self, definition: SkeletonDefinition) -> None:
        self.definition = definition
        self.skeleton = definition.to_skeleton()
        self.row_of_id = {segment.id: row for row, segment in enumerate(definition.segments)}
        self.ids = np.array([segment.id for segment in definition.segments], dtype=np.int64)

    def rows(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows in the skeleton of the wire ``ids`` that it knows, and which wire entries."""
        if len(ids) == len(self.ids) and np.array_equal(ids, self.ids):
            return np.arange(len(ids)), np.arange(len(ids))  # the usual case: same order
        known = [(self.row_of_id[int(i)], k) for k, i in enumerate(ids) if int(i) in self.row_of_id]
        if not known:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        rows, entries = zip(*known, strict=True)
        return np.array(rows), np.array(entries)


def segments_to_frame(
    segments: SkeletonSegments,
    index: SegmentIndex,
    frame_number: int,
    source_time: float,
    host_time_ns: int,
) -> Frame:
    """One skeleton of a ``Skeleton:global`` component as a Frame of ``index.skeleton``."""
    n_joints = index.skeleton.n_joints
    position = np.full((n_joints, 3), np.nan)
    orientation = np.full((n_joints, 4), np.nan)
    valid = np.zeros(n_joints, dtype=bool)
    rows, entries = index.rows(segments.ids)
    where = segments.positions[entries]
    quat = segments.rotations[entries]
    norm = np.linalg.norm(quat, axis=1)
    usable = np.isfinite(where).all(axis=1) & np.isfinite(norm)
    usable &= np.abs(norm - 1.0) < UNIT_TOLERANCE
    rows, where, quat, norm = rows[usable], where[usable], quat[usable], norm[usable]
    position[rows] = where / MM_PER_M
    orientation[rows] = quat / norm[:, None]
    valid[rows] = True
    return Frame(frame_number, source_time, host_time_ns, position, orientation, valid)


def _usable(frame: Frame) -> np.ndarray:
    quat = np.asarray(frame.orientation, dtype=np.float64)
    usable = np.asarray(frame.valid, dtype=bool) & np.isfinite(quat).all(axis=1)
    usable &= np.isfinite(frame.position).all(axis=1)
    return usable & (np.linalg.norm(np.where(usable[:, None], quat, 1.0), axis=1) > 0)


def frame_to_segments(
    frame: Frame, skeleton: Skeleton, ids: np.ndarray, *, local: bool = False
) -> SkeletonSegments:
    """The segments QTM would send for ``frame``: global, or each relative to its parent."""
    usable = _usable(frame)
    position = np.where(usable[:, None], frame.position, np.nan) * MM_PER_M
    quat = np.where(usable[:, None], frame.orientation, np.nan)
    if local:
        parents = np.array(skeleton.parents)
        child = np.flatnonzero(parents >= 0)
        parent_quat_inv = quat_conjugate(quat[parents[child]])
        local_position = position.copy()
        local_quat = quat.copy()
        local_position[child] = quat_apply(
            parent_quat_inv, position[child] - position[parents[child]]
        )
        local_quat[child] = quat_multiply(parent_quat_inv, quat[child])
        position, quat = local_position, local_quat
    return SkeletonSegments(np.asarray(ids, dtype=np.int64), position, quat)


def frame_to_six_d(frame: Frame, *, residual_mm: float | None = None) -> SixDComponent:
    """Every joint of ``frame`` as a 6DOF body (in joint order), as a lab that tracks one
    rigid body per segment would stream them; untracked bodies are NaN."""
    from scipy.spatial.transform import Rotation  # heavy: only for 6D

    usable = _usable(frame)
    quat = np.where(usable[:, None], frame.orientation, (0.0, 0.0, 0.0, 1.0))
    rotations = Rotation.from_quat(quat).as_matrix()
    rotations[~usable] = np.nan
    positions = np.where(usable[:, None], frame.position, np.nan) * MM_PER_M
    residuals = None
    if residual_mm is not None:
        residuals = np.where(usable, residual_mm, np.nan)
    return SixDComponent(positions, rotations, residuals)


def _shepperd_tables() -> tuple[np.ndarray, np.ndarray]:
    """Each candidate quaternion (times 4 times its largest component) is linear in the nine
    matrix entries: ``candidates = m.reshape(N, 9) @ LINEAR + CONSTANT``, shape (N, 4 * 4)."""
    linear = np.zeros((9, 16))
    constant = np.zeros(16)

    def entry(candidate: int, component: int, terms: dict[tuple[int, int], float]) -> None:
        column = 4 * candidate + component
        for (row, col), sign in terms.items():
            linear[3 * row + col, column] = sign

    diagonal_signs = [(1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)]  # 4w², 4x², 4y², 4z²
    squared_component = [3, 0, 1, 2]  # where w, x, y, z sit in (x, y, z, w)
    for candidate, signs in enumerate(diagonal_signs):
        terms = {(axis, axis): float(sign) for axis, sign in enumerate(signs)}
        entry(candidate, squared_component[candidate], terms)
        constant[4 * candidate + squared_component[candidate]] = 1.0
    differences = {0: ((2, 1), (1, 2)), 1: ((0, 2), (2, 0)), 2: ((1, 0), (0, 1))}  # 4w·(x,y,z)
    sums = {(0, 1): ((0, 1), (1, 0)), (0, 2): ((0, 2), (2, 0)), (1, 2): ((1, 2), (2, 1))}
    for component, (plus, minus) in differences.items():
        entry(0, component, {plus: 1.0, minus: -1.0})  # w largest: x, y, z
        entry(component + 1, 3, {plus: 1.0, minus: -1.0})  # x/y/z largest: w
    for (a, b), (plus, other) in sums.items():
        entry(a + 1, b, {plus: 1.0, other: 1.0})
        entry(b + 1, a, {plus: 1.0, other: 1.0})
    return linear, constant


_SHEPPERD_LINEAR, _SHEPPERD_CONSTANT = _shepperd_tables()


def quaternions_of_matrices(matrices: np.ndarray) -> np.ndarray:
    """Scalar-last unit quaternions of ``(N, 3, 3)`` rotation matrices.

    Shepperd's method: per matrix the largest of 4w², 4x², 4y², 4z² comes from the diagonal
    and the other components from sums and differences of off-diagonal pairs, so nothing is
    divided by a small number. scipy's ``Rotation.from_matrix`` gives the same result (the
    tests compare) but orthogonalises every matrix first, which cost several times the rest of
    decoding a 24-body packet; QTM's float32 matrices are orthonormal to ~1e-7 already.
    """
    n = len(matrices)
    candidates = (matrices.reshape(n, 9) @ _SHEPPERD_LINEAR + _SHEPPERD_CONSTANT).reshape(n, 4, 4)
    squares = candidates[:, [0, 1, 2, 3], [3, 0, 1, 2]]
    quat = candidates[np.arange(n), np.argmax(squares, axis=1)]
    return quat / np.linalg.norm(quat, axis=1, keepdims=True)


def six_d_poses(component: SixDComponent) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Body positions (N, 3) in metres, quaternions (N, 4) scalar-last and validity (N,)."""
    matrices = component.rotations
    valid = np.isfinite(matrices).all(axis=(1, 2)) & np.isfinite(component.positions).all(axis=1)
    quat = np.full((len(matrices), 4), np.nan)
    if valid.any():
        quat[valid] = quaternions_of_matrices(matrices[valid])
    position = np.where(valid[:, None], component.positions / MM_PER_M, np.nan)
    return position, quat, valid
