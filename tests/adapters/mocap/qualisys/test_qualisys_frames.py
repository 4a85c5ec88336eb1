"""Skeleton and 6D components <-> canonical Frames (units, local/global, validity)."""

from __future__ import annotations

import numpy as np
from qualisys_testing import known_frames, toy_skeleton
from scipy.spatial.transform import Rotation

from mocapbench.adapters.mocap.qualisys.codec import SkeletonSegments
from mocapbench.adapters.mocap.qualisys.frames import (
    SegmentIndex,
    frame_to_segments,
    frame_to_six_d,
    quaternions_of_matrices,
    segments_to_frame,
    six_d_poses,
)
from mocapbench.adapters.mocap.qualisys.parameters import SkeletonDefinition


def index() -> SegmentIndex:
    return SegmentIndex(SkeletonDefinition.from_skeleton("walker", toy_skeleton()))


def assert_same_pose(frame, back):
    np.testing.assert_array_equal(back.valid, frame.valid)
    valid = frame.valid
    np.testing.assert_allclose(back.position[valid], frame.position[valid], atol=1e-12)
    dots = np.abs(np.sum(back.orientation[valid] * frame.orientation[valid], axis=1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-12)
    assert np.isnan(back.position[~valid]).all() and np.isnan(back.orientation[~valid]).all()


def test_global_segments_are_millimetres_and_read_back_as_the_frame():
    segment_index = index()
    for frame in known_frames(15):
        segments = frame_to_segments(frame, segment_index.skeleton, segment_index.ids)
        valid = frame.valid
        np.testing.assert_allclose(segments.positions[valid], frame.position[valid] * 1000.0)
        back = segments_to_frame(segments, segment_index, frame.frame_number, 1.5, 7)
        assert (back.frame_number, back.source_time, back.host_time_ns) == (
            frame.frame_number,
            1.5,
            7,
        )
        assert_same_pose(frame, back)


def test_local_segments_compose_to_the_global_pose():
    segment_index = index()
    skeleton = segment_index.skeleton
    (frame,) = [f for f in known_frames(3) if f.valid.all()][:1]
    local = frame_to_segments(frame, skeleton, segment_index.ids, local=True)
    for joint, parent in enumerate(skeleton.parents):
        if parent < 0:
            np.testing.assert_allclose(local.positions[joint], frame.position[joint] * 1000.0)
            continue
        parent_rotation = Rotation.from_quat(frame.orientation[parent])
        composed = parent_rotation * Rotation.from_quat(local.rotations[joint])
        assert composed.approx_equal(Rotation.from_quat(frame.orientation[joint]), atol=1e-9)
        lab = frame.position[parent] * 1000.0 + parent_rotation.apply(local.positions[joint])
        np.testing.assert_allclose(lab, frame.position[joint] * 1000.0, atol=1e-9)


def test_segments_are_matched_by_id_not_by_order():
    segment_index = index()
    frame = known_frames(2)[1]
    segments = frame_to_segments(frame, segment_index.skeleton, segment_index.ids)
    order = np.array([5, 3, 6, 0, 1, 4, 2])  # shuffled; entry 6 is an id QTM did not describe
    shuffled = SkeletonSegments(
        np.append(segments.ids, 42)[order],
        np.vstack([segments.positions, [[0.0, 0.0, 0.0]]])[order],
        np.vstack([segments.rotations, [[0.0, 0.0, 0.0, 1.0]]])[order],
    )
    back = segments_to_frame(shuffled, segment_index, 1, 0.0, 0)
    assert_same_pose(frame, back)


def test_a_quaternion_that_is_not_a_rotation_is_not_valid():
    segment_index = index()
    frame = next(f for f in known_frames(10) if f.valid.all())
    segments = frame_to_segments(frame, segment_index.skeleton, segment_index.ids)
    segments.rotations[2] = (0.0, 0.0, 0.0, 0.0)
    segments.rotations[3] = (0.0, 0.0, 0.0, 1.5)
    back = segments_to_frame(segments, segment_index, 1, 0.0, 0)
    assert back.valid.tolist() == [True, True, False, False, True, True]


def test_six_d_bodies_carry_the_segment_poses():
    for frame in known_frames(8):
        component = frame_to_six_d(frame, residual_mm=0.5)
        position, orientation, valid = six_d_poses(component)
        np.testing.assert_array_equal(valid, frame.valid)
        np.testing.assert_allclose(position[valid], frame.position[valid], atol=1e-12)
        dots = np.abs(np.sum(orientation[valid] * frame.orientation[valid], axis=1))
        np.testing.assert_allclose(dots, 1.0, atol=1e-12)
        assert component.residuals is not None
        assert np.isnan(component.residuals[~valid]).all()
        assert (component.residuals[valid] == 0.5).all()


def test_quaternions_of_matrices_agree_with_scipy_including_half_turns():
    rotations = Rotation.concatenate(
        [
            Rotation.random(2000, random_state=3),
            Rotation.from_rotvec(np.pi * np.eye(3)),  # w = 0: the other branches
            Rotation.from_rotvec([[0.0, 0.0, 1e-9]]),
            Rotation.identity(1),
        ]
    )
    quat = quaternions_of_matrices(rotations.as_matrix())
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-12)
    dots = np.abs(np.sum(quat * rotations.as_quat(), axis=1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-12)
