"""Subjects <-> Skeletons and Frames <-> segment poses: units, hierarchy, occlusion."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocapbench.adapters.mocap.vicon.codec import (
    SubjectInfo,
    SubjectSegment,
    ViconDecodeError,
    decode,
    encode,
)
from mocapbench.adapters.mocap.vicon.frames import (
    frame_to_segments,
    segments_to_frame,
    subject_model,
    subject_objects,
)
from mocapbench.motion import Frame


@pytest.fixture(scope="module")
def walker_frame() -> tuple[object, Frame]:
    from mocapbench.motion.walker import skeleton_template, stream_frames

    skeleton = skeleton_template("vicon")
    frames = stream_frames(4.0, skeleton="vicon", rate_hz=100.0, seed=3)
    for _ in range(37):
        frame = next(frames)
    return skeleton, frame


def test_the_subject_description_rebuilds_the_skeleton_in_metres(walker_frame) -> None:  # type: ignore[no-untyped-def]
    skeleton, _ = walker_frame
    info, topology = subject_objects(skeleton, 1, "Walker")
    assert topology.translation[1] == pytest.approx(skeleton.offsets[1] * 1000)  # mm on the wire
    info2, topology2 = decode(encode([info, topology]))
    model = subject_model(info2, topology2)  # type: ignore[arg-type]
    assert model.skeleton.names == skeleton.names
    assert model.skeleton.parents == skeleton.parents
    np.testing.assert_allclose(model.skeleton.offsets, skeleton.offsets, atol=1e-12)
    assert model.segment_ids == tuple(range(1, skeleton.n_joints + 1))


def test_segments_listed_children_first_are_reordered_parents_first() -> None:
    info = SubjectInfo(
        4,
        "Body",
        (
            SubjectSegment(20, 30, "Foot"),
            SubjectSegment(0, 10, "Pelvis"),
            SubjectSegment(10, 20, "Thigh"),
        ),
    )
    model = subject_model(info, None)
    assert model.skeleton.names == ("Pelvis", "Thigh", "Foot")
    assert model.skeleton.parents == (-1, 0, 1)
    assert model.segment_ids == (10, 20, 30)


def test_a_segment_tree_with_two_roots_is_refused() -> None:
    info = SubjectInfo(1, "x", (SubjectSegment(0, 1, "a"), SubjectSegment(0, 2, "b")))
    with pytest.raises(ViconDecodeError, match="one root"):
        subject_model(info, None)


def test_global_segments_carry_the_frame_through_the_wire(walker_frame) -> None:  # type: ignore[no-untyped-def]
    skeleton, frame = walker_frame
    info, topology = subject_objects(skeleton, 1, "Walker")
    glob, _ = frame_to_segments(frame, skeleton, 1)
    (glob2,) = decode(encode([glob]))
    got = segments_to_frame(glob2, subject_model(info, topology), 42, 0.42, 7)  # type: ignore[arg-type]
    assert (got.frame_number, got.source_time, got.host_time_ns) == (42, 0.42, 7)
    np.testing.assert_allclose(got.position, frame.position, atol=1e-12)
    dots = np.abs(np.sum(got.orientation * frame.orientation, axis=1))  # q and -q are one rotation
    np.testing.assert_allclose(dots, 1.0, atol=1e-9)
    assert got.valid.all()


def test_local_segments_compose_to_the_global_ones(walker_frame) -> None:  # type: ignore[no-untyped-def]
    skeleton, frame = walker_frame
    glob, local = frame_to_segments(frame, skeleton, 1)
    rebuilt_r = np.zeros_like(glob.rotation)
    rebuilt_t = np.zeros_like(glob.translation)
    for j, parent in enumerate(skeleton.parents):
        if parent < 0:
            rebuilt_r[j], rebuilt_t[j] = local.rotation[j], local.translation[j]
        else:
            rebuilt_r[j] = rebuilt_r[parent] @ local.rotation[j]
            rebuilt_t[j] = rebuilt_t[parent] + rebuilt_r[parent] @ local.translation[j]
    np.testing.assert_allclose(rebuilt_r, glob.rotation, atol=1e-9)
    np.testing.assert_allclose(rebuilt_t, glob.translation, atol=1e-6)


def test_an_occluded_segment_is_left_out_and_comes_back_invalid(walker_frame) -> None:  # type: ignore[no-untyped-def]
    skeleton, frame = walker_frame
    valid = frame.valid.copy()
    valid[[0, 5]] = False
    hidden = Frame(frame.frame_number, 0.0, 0, frame.position, frame.orientation, valid)
    glob, local = frame_to_segments(hidden, skeleton, 1)
    assert 1 not in glob.segment_ids and 6 not in glob.segment_ids
    children_of_5 = [j for j, p in enumerate(skeleton.parents) if p == 5]
    for j in (0, 5, *children_of_5):
        assert j + 1 not in local.segment_ids  # no local pose without its parent
    info, topology = subject_objects(skeleton, 1, "Walker")
    got = segments_to_frame(glob, subject_model(info, topology), 1, 0.0, 0)
    assert not got.valid[0] and not got.valid[5] and got.valid[1]
    assert np.isnan(got.position[5]).all() and np.isnan(got.orientation[0]).all()


def test_a_degenerate_rotation_matrix_marks_the_segment_invalid(walker_frame) -> None:  # type: ignore[no-untyped-def]
    skeleton, frame = walker_frame
    glob, _ = frame_to_segments(frame, skeleton, 1)
    glob.rotation[2] = 0.0
    info, topology = subject_objects(skeleton, 1, "Walker")
    got = segments_to_frame(glob, subject_model(info, topology), 1, 0.0, 0)
    assert not got.valid[2] and np.isnan(got.position[2]).all()
    assert got.valid.sum() == skeleton.n_joints - 1
    expected = Rotation.from_quat(frame.orientation[3]).as_matrix()
    np.testing.assert_allclose(Rotation.from_quat(got.orientation[3]).as_matrix(), expected)


@pytest.mark.parametrize(
    ("segments", "cause"),
    [
        ((SubjectSegment(0, 1, "a"), SubjectSegment(1, 1, "b")), "duplicate segment ids"),
        (
            (SubjectSegment(0, 1, "a"), SubjectSegment(3, 2, "b"), SubjectSegment(2, 3, "c")),
            "cycles",
        ),
    ],
)
def test_a_broken_segment_tree_is_refused_not_looped_over(segments, cause) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ViconDecodeError, match=cause):
        subject_model(SubjectInfo(1, "x", segments), None)
