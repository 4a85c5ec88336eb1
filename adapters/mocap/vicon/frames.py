"""Vicon objects <-> the data model (pure): subjects as Skeletons, segment poses as Frames.

Axes: Vicon's world is right-handed and Z up, as our canonical frame, and the SDK's default
axis mapping (forward, left, up) hands it through unchanged, so only units change:
millimetres on the wire, metres in a Frame. Rotation matrices (row-major, segment -> world)
become scalar-last quaternions. Segment ids are 1-based on our emulator (parent 0 = root, the
SDK's convention); a real server's ids are used as they come.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from mocapbench.motion import Frame, Skeleton

from .codec import (
    LABELED_DTYPE,
    GlobalSegments,
    LabeledRecons,
    LocalSegments,
    SubjectInfo,
    SubjectMarker,
    SubjectSegment,
    SubjectTopology,
    ViconDecodeError,
)

MM_PER_M = 1000.0


@dataclass(frozen=True)
class SubjectModel:
    """A subject's skeleton and how its segment ids map onto joint indices."""

    subject_id: int
    name: str
    skeleton: Skeleton
    segment_ids: tuple[int, ...]  # joint index -> segment id

    @cached_property
    def _sorted_ids(self) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.intp]]:
        ids = np.asarray(self.segment_ids, dtype=np.int64)
        order = np.argsort(ids)
        return ids[order], order

    def joint_rows(self, segment_ids: npt.NDArray[np.uint32]) -> npt.NDArray[np.intp]:
        """The joint index of each of ``segment_ids``; -1 where the subject has no such id
        (a sorted search: ids are arbitrary 32-bit numbers on a real server)."""
        sorted_ids, order = self._sorted_ids
        if not len(sorted_ids):
            return np.full(len(segment_ids), -1, dtype=np.intp)
        wanted = segment_ids.astype(np.int64)
        at = np.minimum(np.searchsorted(sorted_ids, wanted), len(sorted_ids) - 1)
        return np.where(sorted_ids[at] == wanted, order[at], -1)


def subject_model(info: SubjectInfo, topology: SubjectTopology | None) -> SubjectModel:
    """The skeleton of a subject (parents before children); offsets from its topology, in m.

    Raises ViconDecodeError when the segment tree is not a tree with one root.
    """
    by_id = {seg.segment_id: seg for seg in info.segments}
    children: dict[int, list[SubjectSegment]] = {}
    for seg in info.segments:
        children.setdefault(seg.parent_id, []).append(seg)
    roots = [seg for seg in info.segments if seg.parent_id not in by_id]
    if len(roots) != 1:
        raise ViconDecodeError(
            f"subject {info.name!r}: expected one root segment, found {len(roots)}"
        )
    if len(by_id) != len(info.segments):
        raise ViconDecodeError(f"subject {info.name!r}: duplicate segment ids")
    order: list[SubjectSegment] = []
    stack = [roots[0]]
    while stack and len(order) <= len(info.segments):  # depth-first, in the server's order
        seg = stack.pop()
        order.append(seg)
        stack.extend(reversed(children.get(seg.segment_id, [])))
    if len(order) != len(info.segments):
        raise ViconDecodeError(f"subject {info.name!r}: segment tree has cycles or duplicates")
    index = {seg.segment_id: j for j, seg in enumerate(order)}
    offsets = np.zeros((len(order), 3))
    if topology is not None:
        for seg_id, translation in zip(topology.segment_ids, topology.translation, strict=True):
            if int(seg_id) in index:
                offsets[index[int(seg_id)]] = translation / MM_PER_M
    skeleton = Skeleton(
        names=tuple(seg.name for seg in order),
        parents=tuple(-1 if j == 0 else index[seg.parent_id] for j, seg in enumerate(order)),
        offsets=offsets,
    )
    return SubjectModel(info.subject_id, info.name, skeleton, tuple(s.segment_id for s in order))


def subject_objects(
    skeleton: Skeleton, subject_id: int, name: str, *, markers: bool = False
) -> tuple[SubjectInfo, SubjectTopology]:
    """The SubjectInfo and SubjectTopology a Vicon server would send for ``skeleton``; with
    ``markers`` one marker per segment (``<segment>_M``, id = segment id) attached to it."""
    segments = tuple(
        SubjectSegment(parent + 1 if parent >= 0 else 0, j + 1, joint)
        for j, (joint, parent) in enumerate(zip(skeleton.names, skeleton.parents, strict=True))
    )
    n = skeleton.n_joints
    topology = SubjectTopology.from_arrays(
        subject_id,
        np.arange(1, n + 1),
        skeleton.offsets * MM_PER_M,
        np.broadcast_to(np.eye(3), (n, 3, 3)),
    )
    marker_list: tuple[SubjectMarker, ...] = ()
    attachments: tuple[tuple[int, int], ...] = ()
    if markers:
        marker_list = tuple(
            SubjectMarker(j + 1, f"{joint}_M") for j, joint in enumerate(skeleton.names)
        )
        attachments = tuple((j + 1, j + 1) for j in range(n))
    info = SubjectInfo(subject_id, name, segments, marker_list, attachments)
    return info, topology  # type: ignore[return-value]


def frame_to_labeled_markers(frame: Frame, subject_id: int) -> LabeledRecons:
    """One labelled marker per valid joint, at the joint (mm), ids as in subject_objects."""
    usable = np.asarray(frame.valid, dtype=bool) & np.all(np.isfinite(frame.position), axis=1)
    rows = np.flatnonzero(usable)
    records = np.zeros(len(rows), LABELED_DTYPE)
    records["subject_id"] = subject_id
    records["marker_id"] = rows + 1
    records["radius"] = 7.0  # a 14 mm marker
    records["position"] = np.asarray(frame.position)[rows] * MM_PER_M
    records["trajectory_id"] = rows + 1
    return LabeledRecons(records)


def segments_to_frame(
    segments: GlobalSegments | None,
    model: SubjectModel,
    frame_number: int,
    source_time: float,
    host_time_ns: int,
) -> Frame:
    """A Frame from one subject's global segments; absent segments are occluded (NaN)."""
    n = model.skeleton.n_joints
    position = np.full((n, 3), np.nan)
    orientation = np.full((n, 4), np.nan)
    valid = np.zeros(n, dtype=bool)
    if segments is not None and len(segments.segment_ids):
        rows = model.joint_rows(segments.segment_ids)
        known = rows >= 0
        finite = np.all(np.isfinite(segments.translation), axis=1) & np.all(
            np.isfinite(segments.rotation.reshape(-1, 9)), axis=1
        )
        use = known & finite
        if use.any():
            rows = rows[use]
            position[rows] = segments.translation[use] / MM_PER_M
            # from_matrix orthonormalises; a degenerate matrix would raise, so check first
            mats = segments.rotation[use]
            with np.errstate(over="ignore", invalid="ignore"):  # garbage values: not valid
                good = np.abs(np.linalg.det(mats) - 1.0) < 1e-3
            orientation[rows[good]] = Rotation.from_matrix(mats[good]).as_quat()
            position[rows[~good]] = np.nan
            valid[rows[good]] = True
    return Frame(frame_number, source_time, host_time_ns, position, orientation, valid)


def frame_to_segments(
    frame: Frame, skeleton: Skeleton, subject_id: int
) -> tuple[GlobalSegments, LocalSegments]:
    """Global and local segment poses (mm, row-major matrices) of the valid joints of
    ``frame``; a local pose needs its parent valid too, as a server could not compute it
    otherwise."""
    position = np.asarray(frame.position, dtype=np.float64)
    usable = (
        np.asarray(frame.valid, dtype=bool)
        & np.all(np.isfinite(position), axis=1)
        & np.all(np.isfinite(frame.orientation), axis=1)
    )
    ids = np.flatnonzero(usable)
    mats = np.zeros((skeleton.n_joints, 3, 3))
    if len(ids):
        mats[ids] = Rotation.from_quat(np.asarray(frame.orientation)[ids]).as_matrix()
    glob = GlobalSegments.from_arrays(subject_id, ids + 1, position[ids] * MM_PER_M, mats[ids])
    parents = np.asarray(skeleton.parents)
    has_parent = parents >= 0
    local_ok = usable & (~has_parent | usable[np.where(has_parent, parents, 0)])
    lids = np.flatnonzero(local_ok)
    parent = parents[lids]
    is_root = parent < 0
    safe_parent = np.where(is_root, 0, parent)
    parent_r = np.where(is_root[:, None, None], np.eye(3), mats[safe_parent])
    parent_p = np.where(is_root[:, None], 0.0, position[safe_parent])
    local_r = np.transpose(parent_r, (0, 2, 1)) @ mats[lids]
    local_t = np.einsum("nji,nj->ni", parent_r, position[lids] - parent_p) * MM_PER_M
    local = LocalSegments.from_arrays(subject_id, lids + 1, local_t, local_r)
    return glob, local  # type: ignore[return-value]
