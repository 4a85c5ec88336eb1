"""Skeleton/Take/Frame invariants and forward kinematics against an independent per-frame loop."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mocapbench.motion import (
    DataModelError,
    Frame,
    Skeleton,
    Take,
    TakeMeta,
    end_site_positions,
    forward_kinematics,
)


def chain_skeleton() -> Skeleton:
    return Skeleton.from_edges(
        [
            ("Hips", None, (0, 0, 0)),
            ("Spine", "Hips", (0, 0, 0.2)),
            ("LeftUpLeg", "Hips", (0.1, 0, 0)),
            ("LeftLeg", "LeftUpLeg", (0, 0, -0.45)),
        ]
    )


def naive_fk(skeleton: Skeleton, root: np.ndarray, quats: np.ndarray) -> np.ndarray:
    """One frame at a time with 4x4 matrices: an independent reference."""
    out = np.zeros((len(root), skeleton.n_joints, 3))
    for t in range(len(root)):
        world = []
        for j, parent in enumerate(skeleton.parents):
            local = np.eye(4)
            local[:3, :3] = Rotation.from_quat(quats[t, j]).as_matrix()
            local[:3, 3] = root[t] if parent < 0 else skeleton.offsets[j]
            world.append(local if parent < 0 else world[parent] @ local)
            out[t, j] = world[-1][:3, 3]
    return out


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 6))
def test_forward_kinematics_matches_matrix_loop(seed: int, n_frames: int) -> None:
    skeleton = chain_skeleton()
    rng = np.random.default_rng(seed)
    root = rng.normal(size=(n_frames, 3))
    quats = Rotation.random(n_frames * 4, random_state=seed).as_quat().reshape(n_frames, 4, 4)
    positions, orientations = forward_kinematics(skeleton, root, quats)
    assert np.allclose(positions, naive_fk(skeleton, root, quats), atol=1e-12)
    # global rotation of a child = parent global * local
    expected = Rotation.from_quat(orientations[:, 2]) * Rotation.from_quat(quats[:, 3])
    assert np.allclose(
        (Rotation.from_quat(orientations[:, 3]) * expected.inv()).magnitude(), 0, atol=1e-12
    )


def test_end_sites_hang_from_their_joint() -> None:
    skeleton = Skeleton(
        ("root", "toe"), (-1, 0), np.array([[0, 0, 0], [0.1, 0, 0]]), (1,), np.array([[0.05, 0, 0]])
    )
    quats = np.tile(Rotation.from_euler("z", 90, degrees=True).as_quat(), (1, 2, 1))
    positions, orientations = forward_kinematics(skeleton, np.zeros((1, 3)), quats)
    ends = end_site_positions(skeleton, positions, orientations)
    # two 90-degree turns about z: the end site points along -x from the toe
    assert np.allclose(positions[0, 1], [0, 0.1, 0])
    assert np.allclose(ends[0, 0], [-0.05, 0.1, 0])


def test_frames_to_take_is_lossless() -> None:
    skeleton = chain_skeleton()
    rng = np.random.default_rng(3)
    frames = []
    for k in range(5):
        frames.append(
            Frame(
                frame_number=100 + k + (k > 2),  # one dropped frame
                source_time=0.01 * k,
                host_time_ns=1_000_000 * k + 17,
                position=rng.normal(size=(4, 3)),
                orientation=Rotation.random(4, random_state=k).as_quat(),
                valid=np.array([True, True, k != 2, True]),
            )
        )
    take = Take.from_frames(skeleton, frames, TakeMeta(system="test", rate_hz=100.0))
    assert take.dropped_frames == 1
    assert take.n_frames == 5
    for original, again in zip(frames, take.frames(), strict=True):
        assert again.frame_number == original.frame_number
        assert again.source_time == original.source_time
        assert again.host_time_ns == original.host_time_ns
        assert np.array_equal(again.position, original.position)
        assert np.array_equal(again.orientation, original.orientation)
        assert np.array_equal(again.valid, original.valid)
    # local rotations compose back into the sent global ones
    _, derived = forward_kinematics(skeleton, take.root_position, take.rotation)
    dots = np.abs(np.einsum("tji,tji->tj", derived, take.orientation))
    assert np.allclose(dots, 1.0)


@pytest.mark.parametrize(
    ("names", "parents", "cause"),
    [
        (("a", "b"), (-1, 1), "parents must come first"),
        (("a", "a"), (-1, 0), "duplicate joint name"),
        (("a", "b"), (0, 0), "must be the root"),
    ],
)
def test_bad_skeletons_are_refused(
    names: tuple[str, ...], parents: tuple[int, ...], cause: str
) -> None:
    with pytest.raises(DataModelError, match=cause):
        Skeleton(names, parents, np.zeros((len(names), 3)))


def test_take_refuses_mismatched_arrays() -> None:
    skeleton = chain_skeleton()
    with pytest.raises(DataModelError, match="rotation must have shape"):
        Take(
            skeleton=skeleton,
            time=np.arange(3.0),
            frame=np.arange(3),
            root_position=np.zeros((3, 3)),
            rotation=np.zeros((3, 3, 4)),
            valid=np.ones((3, 4), bool),
        )
    with pytest.raises(DataModelError, match="strictly increasing"):
        Take(
            skeleton=skeleton,
            time=np.array([0.0, 0.0, 1.0]),
            frame=np.arange(3),
            root_position=np.zeros((3, 3)),
            rotation=np.tile([0.0, 0, 0, 1], (3, 4, 1)),
            valid=np.ones((3, 4), bool),
        )


def test_a_skeleton_survives_its_dict_through_json_exactly_and_bad_documents_are_named() -> None:
    import json

    from mocapbench.motion import DataModelError, Skeleton

    skeleton = Skeleton(
        names=("Hips", "LeftUpLeg", "LeftLeg"),
        parents=(-1, 0, 1),
        offsets=np.array([[0.0, 0.0, 0.0], [0.1, 0.0, -0.05], [0.0, 0.0, -0.4123456789]]),
        end_site_parents=(2,),
        end_site_offsets=np.array([[0.0, 0.1, -0.4]]),
    )
    again = Skeleton.from_dict(json.loads(json.dumps(skeleton.to_dict())))
    assert again == skeleton
    bare = Skeleton.from_dict({"names": ["Hips", "Spine"], "parents": [-1, 0]})
    assert bare.offsets.shape == (2, 3) and not bare.offsets.any() and not bare.end_site_parents
    with pytest.raises(DataModelError, match="2 joint names but 1 parent"):
        Skeleton.from_dict({"names": ["Hips", "Spine"], "parents": [-1]})
    with pytest.raises(DataModelError, match="not a skeleton document"):
        Skeleton.from_dict({"names": ["Hips"], "parents": ["root"]})
