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


def six_d_poses(component: SixDComponent) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Body positions (N, 3) in metres, quaternions (N, 4) scalar-last and validity (N,)."""
    from scipy.spatial.transform import Rotation

    matrices = component.rotations
    valid = np.isfinite(matrices).all(axis=(1, 2)) & np.isfinite(component.positions).all(axis=1)
    quat = np.full((len(matrices), 4), np.nan)
    if valid.any():
        quat[valid] = Rotation.from_matrix(matrices[valid]).as_quat()
    position = np.where(valid[:, None], component.positions / MM_PER_M, np.nan)
    return position, quat, valid
