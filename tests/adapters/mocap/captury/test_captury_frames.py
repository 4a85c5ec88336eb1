"""CapturyLive's axes, units and Euler convention <-> the canonical frame."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from mocapbench.adapters.mocap.captury.codec import Pose
from mocapbench.adapters.mocap.captury.frames import (
    actor_from_skeleton,
    canonical_quat_to_euler,
    euler_to_canonical_quat,
    points_from_canonical,
    points_to_canonical,
    pose_to_frame,
    skeleton_from_actor,
)
from mocapbench.motion import Skeleton

C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # Y up -> Z up


def remotecaptury_matrix(euler_deg: np.ndarray) -> np.ndarray:
    """RemoteCaptury.cpp transformationMatrix(), transcribed: angles[0]=x, [1]=y, [2]=z."""
    c3, s3 = math.cos(math.radians(euler_deg[0])), math.sin(math.radians(euler_deg[0]))
    c2, s2 = math.cos(math.radians(euler_deg[1])), math.sin(math.radians(euler_deg[1]))
    c1, s1 = math.cos(math.radians(euler_deg[2])), math.sin(math.radians(euler_deg[2]))
    return np.array(
        [
            [c1 * c2, c1 * s2 * s3 - c3 * s1, s1 * s3 + c1 * c3 * s2],
            [c2 * s1, c1 * c3 + s1 * s2 * s3, c3 * s1 * s2 - c1 * s3],
            [-s2, c2 * s3, c2 * c3],
        ]
    )


def test_points_mm_y_up_become_metres_z_up() -> None:
    # 1 m in front (Captury +z, towards the viewer), 1.7 m up, 0.2 m to the right
    np.testing.assert_allclose(points_to_canonical([200.0, 1700.0, 1000.0]), [0.2, -1.0, 1.7])
    np.testing.assert_allclose(points_from_canonical([0.2, -1.0, 1.7]), [200.0, 1700.0, 1000.0])


def test_euler_angles_follow_remotecapturys_matrix_and_the_axis_change() -> None:
    rng = np.random.default_rng(3)
    euler = rng.uniform(-170, 170, size=(20, 3))
    euler[:, 1] = rng.uniform(-80, 80, size=20)  # away from gimbal lock
    quats = euler_to_canonical_quat(euler)
    for angles, quat in zip(euler, quats, strict=True):
        expected = C @ remotecaptury_matrix(angles) @ C.T
        np.testing.assert_allclose(Rotation.from_quat(quat).as_matrix(), expected, atol=1e-12)
    np.testing.assert_allclose(canonical_quat_to_euler(quats), euler, atol=1e-9)


def test_a_pose_becomes_a_canonical_frame() -> None:
    values = (0.0, 1000.0, 0.0, 0.0, 90.0, 0.0, 100.0, 1000.0, -50.0, 0.0, 0.0, 0.0)
    frame = pose_to_frame(Pose(1, 2_500_000, values), 2, 250, 7)
    assert (frame.frame_number, frame.source_time, frame.host_time_ns) == (250, 2.5, 7)
    np.testing.assert_allclose(frame.position, [[0.0, 0.0, 1.0], [0.1, 0.05, 1.0]])
    # 90 degrees about Captury's vertical (y) is 90 degrees about the canonical z
    yaw = Rotation.from_quat(frame.orientation[0]).as_rotvec()
    np.testing.assert_allclose(yaw, [0.0, 0.0, math.pi / 2], atol=1e-12)
    assert frame.valid.all()


def test_actor_and_skeleton_round_trip() -> None:
    skeleton = Skeleton(
        names=("Hips", "LeftUpLeg", "LeftLeg"),
        parents=(-1, 0, 1),
        offsets=np.array([[0.0, 0.0, 0.95], [0.1, 0.0, -0.05], [0.0, 0.0, -0.45]]),
    )
    actor = actor_from_skeleton(skeleton, 5, "bob", version=2)
    assert actor.joints[2].offset == (0.0, -450.0, 0.0)  # mm, Y up
    back = skeleton_from_actor(actor)
    assert back.names == skeleton.names and back.parents == skeleton.parents
    np.testing.assert_allclose(back.offsets, skeleton.offsets, atol=1e-12)
