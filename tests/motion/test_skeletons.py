"""Skeleton templates: the vendors' joint names and the fixture skeleton's shape."""

from __future__ import annotations

import numpy as np
import pytest
from fixture_paths import BANDAI, bandai_files, require_fixtures

from mocapbench.motion import Skeleton, forward_kinematics
from mocapbench.motion.bvh import read_bvh
from mocapbench.motion.skeletons import (
    WalkerError,
    gait_joints,
    skeleton_names,
    skeleton_template,
    template_for,
)


def _rest_positions(skeleton: Skeleton) -> np.ndarray:
    identity = np.zeros((1, skeleton.n_joints, 4))
    identity[..., 3] = 1.0
    return forward_kinematics(skeleton, skeleton.offsets[:1], identity)[0][0]


@pytest.mark.parametrize(
    ("name", "joints", "some"),
    [
        ("vicon", 24, ["Hips", "Spine3", "LeftUpLeg", "LeftToeBase", "RightForeArm"]),
        ("art", 20, ["pelvis", "upper_leg_left", "foot_right", "hand_left"]),
        ("optitrack", 21, ["Hip", "Ab", "Chest", "LThigh", "LShin", "LFoot", "LToe", "RUArm"]),
        ("captury", 29, ["Hips", "Spine4", "HeadEE", "LeftFootEE", "RightHandEE"]),
        ("bandai", 22, ["joint_Root", "Hips", "Toes_L", "UpperLeg_R", "LowerArm_L"]),
    ],
)
def test_templates_use_the_systems_joint_names(name: str, joints: int, some: list[str]) -> None:
    skeleton = skeleton_template(name)
    assert skeleton.n_joints == joints
    for joint in some:
        skeleton.index(joint)
    found = gait_joints(name)
    for joint in found.values():
        skeleton.index(joint)
    assert template_for(skeleton).name == name


@pytest.mark.parametrize("name", skeleton_names())
def test_rest_pose_stands_on_the_floor_facing_plus_x(name: str) -> None:
    skeleton = skeleton_template(name)
    rest = _rest_positions(skeleton)
    names = gait_joints(name)
    toe = rest[skeleton.index(names["left_toe"])]
    ankle = rest[skeleton.index(names["left_foot"])]
    assert 0.0 <= toe[2] < 0.04 and 0.05 < ankle[2] < 0.13
    assert toe[0] > ankle[0]  # toes point to +X
    assert ankle[1] > 0 > rest[skeleton.index(names["right_foot"])][1]  # left is +Y
    assert 1.3 < rest[:, 2].max() < 1.9  # an adult


def test_optitrack_lists_the_toes_after_both_legs() -> None:
    names = skeleton_template("optitrack").names
    assert names[-2:] == ("LToe", "RToe")


@pytest.mark.fixtures
def test_bandai_template_has_the_fixture_skeleton() -> None:
    require_fixtures(BANDAI / "dataset-2")
    fixture = read_bvh(bandai_files()[0]).skeleton
    template = skeleton_template("bandai")
    assert fixture.same_structure(template)
    lengths = np.linalg.norm(fixture.offsets, axis=1)
    ours = np.linalg.norm(template.offsets, axis=1)
    for joint in ("LowerLeg_L", "Foot_L", "Toes_L", "Spine", "Chest", "Neck", "Head", "LowerArm_R"):
        j = template.index(joint)
        assert ours[j] == pytest.approx(lengths[j], abs=0.002), joint
    # the fixture's hips stand at the same height above its floor-level root
    assert template.offsets[template.index("Hips"), 2] == pytest.approx(lengths[1], abs=0.005)


def test_unknown_shapes_are_refused() -> None:
    with pytest.raises(WalkerError):
        skeleton_template("kinect")
    odd = Skeleton(("a", "b"), (-1, 0), np.array([[0, 0, 1.0], [0, 0, -0.5]]))
    with pytest.raises(WalkerError):
        template_for(odd)
