"""The gait engine's parts: two-link IK, the belt track, and bounded memory when streaming."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocapbench.motion.skeletons import template
from mocapbench.motion.walker.gait import BeltTrack, GaitEngine, stance_fraction, two_link_ik


def test_two_link_ik_reaches_the_target_with_the_knee_forward() -> None:
    rng = np.random.default_rng(0)
    hip = np.tile([0.0, 0.1, 0.9], (200, 1))
    ankle = hip + rng.uniform([-0.4, -0.1, -0.85], [0.4, 0.1, -0.5], size=(200, 3))
    forward = np.tile([1.0, 0.0, 0.0], (200, 1))
    thigh, shank = two_link_ik(hip, ankle, 0.43, 0.43, forward)
    knee = hip + thigh.apply([0.0, 0.0, -0.43])
    reached = knee + shank.apply([0.0, 0.0, -0.43])
    reachable = np.linalg.norm(ankle - hip, axis=1) < 0.86
    assert np.allclose(reached[reachable], ankle[reachable], atol=1e-9)
    # the knee sits in front of the hip-ankle line, and the hinge is the +Y axis of both
    middle = 0.5 * (hip + ankle)
    assert np.all(knee[reachable, 0] >= middle[reachable, 0] - 1e-9)
    hinge_thigh, hinge_shank = thigh.apply([0, 1.0, 0]), shank.apply([0, 1.0, 0])
    assert np.allclose(hinge_thigh, hinge_shank, atol=1e-9)


def test_straight_leg_at_rest_is_the_identity() -> None:
    hip = np.array([[0.0, 0.0, 1.0]])
    thigh, shank = two_link_ik(hip, hip - [0, 0, 0.86 * 0.999], 0.43, 0.43, np.array([[1.0, 0, 0]]))
    assert thigh.magnitude()[0] < 0.1 and (thigh.inv() * shank).magnitude()[0] < 0.2
    assert isinstance(thigh, Rotation)


def test_belt_track_integrates_speed_and_reads_each_time_once() -> None:
    reads: list[float] = []

    def speed(t: float) -> float:
        reads.append(t)
        return 1.0 + 0.1 * t

    belt = BeltTrack(speed, 0.01, 0.0)
    assert belt.distance(2.0)[0] == pytest.approx(2.0 + 0.05 * 4.0, abs=1e-6)
    count = len(reads)
    belt.distance(np.array([0.5, 1.0]))
    assert len(reads) == count  # the past is kept, not re-read
    assert belt.speed(1.0)[0] == pytest.approx(1.1)


def test_stance_share_falls_with_speed() -> None:
    assert stance_fraction(4 / 3.6) == pytest.approx(0.627, abs=0.005)
    assert stance_fraction(6 / 3.6) < stance_fraction(4 / 3.6)


def test_streaming_engine_forgets_the_past_without_changing_the_motion() -> None:
    chosen = template("optitrack")

    def engine(forget: bool) -> GaitEngine:
        return GaitEngine(chosen, chosen.skeleton, lambda t: 1.2, 50.0, 9, forget=forget)

    keeping, forgetting = engine(False), engine(True)
    for k in range(60):  # a minute in one-second chunks
        times = (np.arange(50) + 50 * k) / 50.0
        a, b = keeping.pose(times), forgetting.pose(times)
        assert np.allclose(a.rotation, b.rotation, atol=1e-12)
        assert np.allclose(a.root_position, b.root_position, atol=1e-12)
    assert len(forgetting.plan.toe_offs) < 20 < len(keeping.plan.toe_offs)
    assert max(len(c) for c in forgetting.plan.contacts) < 10
    assert len(forgetting.belt._v) < 600
