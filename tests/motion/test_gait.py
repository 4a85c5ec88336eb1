"""The gait engine's parts: two-link IK, the belt track, and bounded memory when streaming."""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocapbench.motion.skeletons import template
from mocapbench.motion.walker.gait import (
    BeltTrack,
    FloatArray,
    GaitEngine,
    foot_path,
    stance_fraction,
    two_link_ik,
)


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


def _walk_on_a_live_belt(
    belt_ms: Callable[[float], float], follow: bool, seconds: float = 24.0, rate: float = 250.0
) -> tuple[list[float], FloatArray, FloatArray]:
    """Toe-off times, ankle positions (frame, side, xyz) and frame times of a walker posed in
    half-second chunks, as a live stream is; ``belt_ms(now)`` is the belt when a chunk starts."""
    chosen = template("optitrack")
    live = {"speed": belt_ms(0.0)}
    engine = GaitEngine(
        chosen,
        chosen.skeleton,
        lambda _t: live["speed"],  # a live belt: read now, whatever time the plan asks for
        rate,
        3,
        forget=True,
        follow_live_belt=follow,
    )
    toe_offs: set[float] = set()
    ankles, times = [], []
    chunk = round(0.5 * rate)
    for start in range(0, round(seconds * rate), chunk):
        t = np.arange(start, start + chunk) / rate
        live["speed"] = belt_ms(float(t[0]))
        engine.pose(t)
        feet = [foot_path(engine.body, engine.plan, s, t, engine.belt.distance) for s in (0, 1)]
        ankles.append(np.stack([f.ankle for f in feet], axis=1))
        times.append(t)
        toe_offs.update(x for x in engine.plan.toe_offs if x <= t[-1])
    return sorted(toe_offs), np.concatenate(ankles), np.concatenate(times)


def _ramp(start_s: float, from_kmh: float, to_kmh: float, accel_ms2: float = 0.2) -> Callable:
    def speed(now: float) -> float:
        v = from_kmh / 3.6 + accel_ms2 * max(0.0, now - start_s)
        return min(v, to_kmh / 3.6)

    return speed


@pytest.mark.parametrize(("from_kmh", "to_kmh"), [(0.6, 4.0), (4.0, 6.0)])
def test_a_walker_on_a_live_belt_adapts_within_a_step_of_the_belt_reaching_speed(
    from_kmh: float, to_kmh: float
) -> None:
    # a live belt answers with its speed now, while the plan asks up to two steps ahead: the
    # walker must re-plan when the belt changed, as a person does, not walk on at the old
    # cadence for seconds (from a standing shuffle that was 3.4 s after the belt was steady)
    ramp_start = 10.0
    ramp_end = ramp_start + (to_kmh - from_kmh) / 3.6 / 0.2
    steady, _, _ = _walk_on_a_live_belt(lambda _now: to_kmh / 3.6, follow=True, seconds=20.0)
    reference = float(np.median(np.diff(steady[5:])))
    for follow, adapts in ((False, from_kmh < 1.0), (True, True)):
        toe_offs, _, _ = _walk_on_a_live_belt(_ramp(ramp_start, from_kmh, to_kmh), follow)
        after = [b - a for a, b in itertools.pairwise(toe_offs) if a >= ramp_end + 1.0]
        off = max(abs(d - reference) / reference for d in after[:6])
        if follow:
            assert off < 0.08, (follow, after[:6], reference)
        elif adapts:  # the old behaviour, shown to be what this test catches
            assert off > 0.5, (after[:6], reference)


def test_re_planning_keeps_the_feet_smooth() -> None:
    # the landing a swinging foot aims at, and the belt under it, stay as planned: no foot
    # jumps when the plan changes (ankle accelerations no larger than at a steady 4 km/h)
    _, steady, _ = _walk_on_a_live_belt(lambda _now: 4.0 / 3.6, follow=True, seconds=20.0)
    _, ramped, times = _walk_on_a_live_belt(_ramp(10.0, 0.6, 4.0), follow=True)
    rate = 250.0
    steady_peak = np.abs(np.diff(steady, 2, axis=0)).max() * rate**2
    accel = np.abs(np.diff(ramped, 2, axis=0)).max(axis=(1, 2)) * rate**2
    during = accel[(times[2:] >= 10.0) & (times[2:] < 20.0)]
    assert during.max() < 1.3 * steady_peak
