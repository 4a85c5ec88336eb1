"""DTrack joints <-> Frames: units, column-wise matrices, validity, body descriptions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from dtrack_motion import swinging_frames
from scipy.spatial.transform import Rotation

from mocapbench.adapters.mocap.dtrack.body import BodyDescriptionError, load_body
from mocapbench.adapters.mocap.dtrack.codec import DTrackFrame, Human, HumanJoint, decode, encode
from mocapbench.adapters.mocap.dtrack.frames import frame_to_human, human_to_frame

BODY = load_body()
IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


def joint(
    joint_id: int, rotation: tuple[float, ...] = IDENTITY, quality: float = 1.0
) -> HumanJoint:
    return HumanJoint(joint_id, quality, (100.0, -250.0, 1000.0), (0.0, 0.0, 0.0), rotation)  # type: ignore[arg-type]


def test_shipped_art_human_body_is_a_tree_with_one_id_per_joint() -> None:
    assert BODY.skeleton.n_joints == len(BODY.joint_ids) >= 15
    assert BODY.skeleton.parents[0] == -1
    assert sorted(BODY.joint_ids) == list(range(len(BODY.joint_ids)))


def test_rotation_blocks_are_column_wise_and_millimetres_become_metres() -> None:
    # +90 degrees about Z maps x to y: its first column is (0, 1, 0)
    quarter_turn_columns = (0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    human = Human(0, (joint(0, quarter_turn_columns),))
    frame = human_to_frame(human, BODY, frame_number=5, source_time=1.5, host_time_ns=7)
    assert frame.valid[0] and not frame.valid[1:].any()
    np.testing.assert_allclose(frame.position[0], [0.1, -0.25, 1.0])
    expected = Rotation.from_euler("z", 90, degrees=True)
    assert Rotation.from_quat(frame.orientation[0]).approx_equal(expected, atol=1e-9)
    assert np.isnan(frame.position[1]).all()  # absent joints are not made up


def test_untracked_and_unknown_joints_are_invalid_or_ignored() -> None:
    human = Human(0, (joint(0, quality=-1.0), joint(1), joint(999)))
    frame = human_to_frame(human, BODY, 1, 0.0, 0)
    assert frame.valid.tolist()[:3] == [False, True, False]


def test_frame_survives_the_wire_at_dtrack_precision() -> None:
    original = next(swinging_frames(BODY.skeleton))
    human = frame_to_human(original, BODY)
    message = DTrackFrame(frame_counter=1, humans_calibrated=1, humans=(human,))
    (received,) = decode(encode(message)).humans or ()
    back = human_to_frame(received, BODY, 1, 0.0, 0)
    assert back.valid.all()
    np.testing.assert_allclose(back.position, original.position, atol=1e-6)  # 3 decimals of mm
    angle = Rotation.from_quat(back.orientation).inv() * Rotation.from_quat(original.orientation)
    assert np.max(angle.magnitude()) < 1e-5


def test_invalid_joints_go_out_with_quality_minus_one() -> None:
    original = next(swinging_frames(BODY.skeleton))
    valid = original.valid.copy()
    valid[3] = False
    human = frame_to_human(
        type(original)(1, 0.0, 0, original.position, original.orientation, valid), BODY
    )
    assert human.joints[3].quality == -1.0 and human.joints[2].quality == 1.0


def test_body_description_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        '[[joints]]\nid = 0\nname = "a"\n[[joints]]\nid = 1\nname = "b"\nparent = "zz"\n'
    )
    with pytest.raises(BodyDescriptionError, match=r"bad\.toml"):
        load_body(bad)
    with pytest.raises(BodyDescriptionError, match="no body description"):
        load_body("no_such_body")


def test_values_that_are_not_a_pose_make_the_joint_invalid() -> None:
    not_a_rotation = (0.09, 0.39, 0.92, 1.0, 0.0, -0.33, 0.64, 0.37, 9e4)  # found by the fuzzer
    mirrored = (-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)  # det -1
    nan_position = HumanJoint(3, 1.0, (float("nan"), 0.0, 0.0), (0.0, 0.0, 0.0), IDENTITY)  # type: ignore[arg-type]
    human = Human(0, (joint(0, not_a_rotation), joint(1, mirrored), joint(2), nan_position))
    frame = human_to_frame(human, BODY, 1, 0.0, 0)
    assert frame.valid.tolist()[:4] == [False, False, True, False]


def test_matrix_to_quaternion_agrees_with_scipy_on_every_branch() -> None:
    from mocapbench.adapters.mocap.dtrack.frames import quaternions_from_rotations

    rotations = Rotation.concatenate(
        [
            Rotation.random(2000, random_state=5),
            Rotation.from_euler("x", [[180], [179.9], [-180]], degrees=True),  # x largest
            Rotation.from_euler("y", [[180], [179.9]], degrees=True),  # y largest
            Rotation.from_euler("z", [[180], [-179.9]], degrees=True),  # z largest
            Rotation.from_quat([[0, 0, 0, 1], [0, 0, 0, 1]]),  # w largest
        ]
    )
    matrices = np.round(rotations.as_matrix(), 6)  # as DTrack prints them
    ours = quaternions_from_rotations(matrices)
    reference = Rotation.from_matrix(matrices).as_quat()
    assert np.allclose(np.linalg.norm(ours, axis=1), 1.0)
    assert np.abs(np.sum(ours * reference, axis=1)).min() > 1 - 1e-10
