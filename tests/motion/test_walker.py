"""The synthetic walker: determinism, cadence, belt-speed stance, floor, gait events, streams."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.signal import find_peaks

from mocapbench.motion import Take, end_site_positions
from mocapbench.motion.skeletons import gait_joints
from mocapbench.motion.walker import (
    BeltSchedule,
    Stage,
    WalkerError,
    skeleton_names,
    skeleton_template,
    stream_frames,
    synthesize,
)
from mocapbench.motion.walker.gait import WALK_RATIO, cadence_steps_per_min

RATE = 120.0
SCHEDULE = BeltSchedule.of((4, 30), (6, 30))


@pytest.fixture(scope="module")
def walk() -> Take:
    return synthesize(SCHEDULE, skeleton="optitrack", rate_hz=RATE, seed=1)


@pytest.fixture(scope="module", params=skeleton_names())
def walk_of_each_skeleton(request: pytest.FixtureRequest) -> Take:
    return synthesize(BeltSchedule.of((4, 12), (6, 12)), skeleton=request.param, seed=2)


def _joint(take: Take, role: str, side: str = "") -> np.ndarray:
    names = gait_joints(take.meta.extra["skeleton"])
    key = role if not side else f"{side}_{role}"
    return take.global_positions()[:, take.skeleton.index(names[key])]


def test_same_seed_same_walk_other_seed_other_walk() -> None:
    schedule = BeltSchedule.of((4, 8))
    a = synthesize(schedule, seed=7)
    b = synthesize(schedule, seed=7)
    c = synthesize(schedule, seed=8)
    assert np.array_equal(a.rotation, b.rotation)
    assert np.array_equal(a.root_position, b.root_position)
    assert a.meta.extra["toe_off_s"] == b.meta.extra["toe_off_s"]
    n = min(a.n_frames, c.n_frames)
    assert np.abs(a.rotation[:n] - c.rotation[:n]).max() > 0.01


def test_cadence_of_each_stage_is_within_3_percent_of_the_target(walk: Take) -> None:
    for stage in walk.meta.extra["stages"]:
        measured = 60.0 * stage["steps"] / (stage["end_s"] - stage["start_s"])
        assert measured == pytest.approx(stage["cadence_spm"], rel=0.03)
        # the target is the walk-ratio relation at the skeleton's leg length
        assert 95 < stage["cadence_spm"] < 140


def test_cadence_relation_follows_the_walk_ratio() -> None:
    v = 4 / 3.6
    cadence = cadence_steps_per_min(v)
    step_length = v * 60 / cadence
    assert step_length / cadence == pytest.approx(WALK_RATIO)
    assert cadence_steps_per_min(6 / 3.6) > cadence
    assert cadence_steps_per_min(v, leg_length=0.75) > cadence  # shorter legs, quicker steps
    with pytest.raises(WalkerError):
        cadence_steps_per_min(0.0)


def test_counted_steps_are_toe_off_to_contralateral_toe_off(walk: Take) -> None:
    events = sorted(
        (t, side) for side, times in walk.meta.extra["toe_off_s"].items() for t in times
    )
    for stage in walk.meta.extra["stages"]:
        inside = [
            (t, s) for t, s in events if stage["start_s"] - 1e-9 <= t <= stage["end_s"] + 1e-9
        ]
        assert len(inside) == stage["steps"] + 1
        sides = [s for _, s in inside]
        assert all(a != b for a, b in itertools.pairwise(sides))


def _stance_windows(take: Take, side: str, lo: float, hi: float) -> list[np.ndarray]:
    strikes = np.array(take.meta.extra["heel_strike_s"][side])
    toe_offs = np.array(take.meta.extra["toe_off_s"][side])
    windows = []
    for strike in strikes:
        later = toe_offs[toe_offs > strike]
        if not len(later):
            continue
        end = later[0]
        a, b = strike + lo * (end - strike), strike + hi * (end - strike)
        windows.append(np.flatnonzero((take.time >= a) & (take.time <= b)))
    return windows


@pytest.mark.parametrize("side", ["left", "right"])
def test_stance_foot_moves_back_at_belt_speed_within_5_percent(walk: Take, side: str) -> None:
    ankle = _joint(walk, "foot", side)
    toe = _joint(walk, "toe", side)
    belt = walk.meta.extra["belt_speed_kmh"] / 3.6
    checked = 0
    # flat foot: the ankle rides the belt; heel rise: the toe joint (the pivot) rides it,
    # until the foot rolls onto the tips of the toes (from 80-92 % of stance)
    for point, lo, hi in ((ankle, 0.25, 0.45), (toe, 0.25, 0.78)):
        for idx in _stance_windows(walk, side, lo, hi):
            if len(idx) < 3:
                continue
            dt = walk.time[idx[-1]] - walk.time[idx[0]]
            speed = -(point[idx[-1], 0] - point[idx[0], 0]) / dt
            assert speed == pytest.approx(belt[idx].mean(), rel=0.05)
            assert np.abs(np.diff(point[idx, 1])).max() < 1e-6  # no sideways slip
            checked += 1
    assert checked > 60


def test_toe_tip_rides_the_belt_while_the_foot_rolls_over_it(walk: Take) -> None:
    positions, orientations = walk.global_poses()
    tips = end_site_positions(walk.skeleton, positions, orientations)
    toe = walk.skeleton.index("LToe")
    tip = tips[:, walk.skeleton.end_site_parents.index(toe)]
    belt = walk.meta.extra["belt_speed_kmh"] / 3.6
    for idx in _stance_windows(walk, "left", 0.93, 0.99):
        if len(idx) < 3:
            continue
        speed = -(tip[idx[-1], 0] - tip[idx[0], 0]) / (walk.time[idx[-1]] - walk.time[idx[0]])
        assert speed == pytest.approx(belt[idx].mean(), rel=0.05)
        assert np.ptp(tip[idx, 2]) < 1e-6  # and stays on it


def test_feet_never_go_more_than_1_cm_below_the_floor(walk_of_each_skeleton: Take) -> None:
    take = walk_of_each_skeleton
    positions, orientations = take.global_poses()
    tips = end_site_positions(take.skeleton, positions, orientations)
    assert positions[..., 2].min() > -0.01
    if tips.size:
        assert tips[..., 2].min() > -0.01
    # and they do touch it: the heel strikes and the toes push off at floor level
    for side in ("left", "right"):
        assert _joint(take, "toe", side)[:, 2].min() < 0.04


def test_feet_leave_the_floor_in_swing(walk: Take) -> None:
    toe = _joint(walk, "toe", "left")
    swing = _stance_windows(walk, "left", 0.0, 1.0)
    in_stance = np.zeros(walk.n_frames, dtype=bool)
    for idx in swing:
        in_stance[idx] = True
    resting = toe[in_stance, 2].min()
    assert toe[~in_stance, 2].max() > resting + 0.05


@pytest.mark.parametrize("side", ["left", "right"])
def test_zeni_toe_off_is_a_clear_event_near_the_true_one(walk: Take, side: str) -> None:
    """Zeni et al. 2008: toe-off at local minima of toe AP position minus pelvis AP."""
    signal = _joint(walk, "toe", side)[:, 0] - _joint(walk, "pelvis")[:, 0]
    minima, _ = find_peaks(-signal, distance=int(0.6 * RATE), prominence=0.2)
    detected = walk.time[minima]
    true = np.array(walk.meta.extra["toe_off_s"][side])
    true = true[(true > walk.time[0] + 0.3) & (true < walk.time[-1] - 0.3)]
    assert len(detected) >= len(true)
    errors = np.array([detected[np.argmin(np.abs(detected - t))] - t for t in true])
    assert np.all(np.abs(errors) < 0.04)
    assert errors.std() < 0.008  # the same event every step


def test_oconnor_foot_vertical_velocity_peaks_once_per_stride(walk: Take) -> None:
    centre = 0.5 * (_joint(walk, "foot", "left") + _joint(walk, "toe", "left"))
    vz = np.gradient(centre[:, 2], walk.time)
    peaks, _ = find_peaks(vz, distance=int(0.6 * RATE), height=0.2)
    true = np.array(walk.meta.extra["toe_off_s"]["left"])
    assert abs(len(peaks) - len(true)) <= 1
    lag = np.array([walk.time[p] - true[np.argmin(np.abs(true - walk.time[p]))] for p in peaks])
    assert np.all(np.abs(lag) < 0.03)  # O'Connor and Zeni bracket the true toe-off


def test_belt_speed_meta_and_ramps(walk: Take) -> None:
    extra = walk.meta.extra
    speed = extra["belt_speed_kmh"]
    assert speed.shape == (walk.n_frames,)
    stages = extra["stages"]
    assert [s["speed_kmh"] for s in stages] == [4.0, 6.0]
    for stage in stages:
        inside = (walk.time >= stage["start_s"]) & (walk.time <= stage["end_s"])
        assert np.allclose(speed[inside], stage["speed_kmh"])
    accel = np.diff(speed / 3.6) / np.diff(walk.time)
    assert np.abs(accel).max() <= 0.2 + 1e-6
    ramp = (walk.time > stages[0]["end_s"]) & (walk.time < stages[1]["start_s"])
    assert ramp.any() and np.ptp(speed[ramp]) > 1.5
    assert stages[0]["start_s"] > 1.5  # a lead-in before the first counted step
    assert walk.time[-1] > stages[-1]["end_s"] + 1.0  # and a tail after the last
    assert extra["seed"] == 1 and extra["profile"] == "ideal"
    assert walk.meta.source == "synthetic walker" and walk.meta.rate_hz == RATE


def test_subject_stays_on_the_treadmill(walk: Take) -> None:
    pelvis = _joint(walk, "pelvis")
    assert np.ptp(pelvis[:, 0]) < 0.3 and np.ptp(pelvis[:, 1]) < 0.15
    assert abs(pelvis[:, 0].mean()) < 0.05


def test_stride_to_stride_variability_is_natural(walk: Take) -> None:
    toe_offs = np.array(walk.meta.extra["toe_off_s"]["left"])
    stage = walk.meta.extra["stages"][0]
    strides = np.diff(toe_offs[(toe_offs > stage["start_s"]) & (toe_offs < stage["end_s"])])
    cv = strides.std() / strides.mean()
    assert 0.005 < cv < 0.04  # healthy adults: about 1.5-2.5 %


def test_walking_direction_is_plus_x_and_left_is_plus_y(walk: Take) -> None:
    head = _joint(walk, "pelvis")
    toe = _joint(walk, "toe", "left")
    ankle = _joint(walk, "foot", "left")
    assert (toe[:, 0] - ankle[:, 0]).mean() > 0.05  # toes point forward (+X)
    assert (ankle[:, 1] - _joint(walk, "foot", "right")[:, 1]).mean() > 0.05
    assert head[:, 2].min() > 0.8


def test_stream_matches_synthesize_frame_for_frame() -> None:
    take = synthesize(BeltSchedule.of((5, 20)), skeleton="captury", rate_hz=100.0, seed=4)
    frames = list(
        itertools.islice(stream_frames(5.0, skeleton="captury", rate_hz=100.0, seed=4), 900)
    )
    positions = np.stack([f.position for f in frames])
    assert [f.frame_number for f in frames] == list(range(900))
    assert np.allclose(positions, take.global_positions()[:900], atol=1e-9)
    assert all(f.valid.all() for f in frames)


def test_stream_follows_a_changing_speed() -> None:
    def speed(t: float) -> float:
        return 3.0 if t < 6.0 else 6.0

    frames = list(itertools.islice(stream_frames(speed, rate_hz=100.0, seed=5), 1400))
    toe = np.stack([f.position[skeleton_template("optitrack").index("LToe")] for f in frames])
    vx = np.gradient(toe[:, 0], 0.01)
    slow, fast = vx[200:550], vx[900:1400]
    # the stance toe rides the belt: its most negative speed is the belt's
    assert np.percentile(slow, 5) == pytest.approx(-3 / 3.6, rel=0.1)
    assert np.percentile(fast, 5) == pytest.approx(-6 / 3.6, rel=0.1)


def test_bad_requests_raise_walker_errors() -> None:
    with pytest.raises(WalkerError):
        Stage(-1.0, 10)
    with pytest.raises(WalkerError):
        Stage(4.0, 0)
    with pytest.raises(WalkerError):
        Stage(15.0, 10)  # running
    with pytest.raises(WalkerError):
        BeltSchedule(())
    with pytest.raises(WalkerError):
        synthesize(BeltSchedule.of((4, 5)), skeleton="kinect")
    with pytest.raises(WalkerError):
        synthesize(BeltSchedule.of((4, 5)), profile="blurry")
    with pytest.raises(WalkerError):
        synthesize(BeltSchedule.of((4, 5)), rate_hz=1.0)
    with pytest.raises(WalkerError):
        next(stream_frames(lambda t: math.nan))


def test_a_scaled_template_walks_with_its_own_leg_length() -> None:
    tall = skeleton_template("vicon").scaled(1.1)
    take = synthesize(BeltSchedule.of((4, 10)), skeleton=tall, seed=3)
    stage = take.meta.extra["stages"][0]
    short = synthesize(BeltSchedule.of((4, 10)), skeleton="vicon", seed=3).meta.extra["stages"][0]
    assert stage["cadence_spm"] < short["cadence_spm"]
    assert take.global_positions()[..., 2].min() > -0.01


def test_every_rotating_joint_varies_from_stride_to_stride(walk: Take) -> None:
    """At the same gait event, every channel of every joint with a rotation of its own
    differs between strides (a PCA over steps sees structure everywhere, not just noise)."""
    events = np.array(walk.meta.extra["toe_off_s"]["left"])
    stage = walk.meta.extra["stages"][0]
    events = events[(events > stage["start_s"]) & (events < stage["end_s"])]
    frames = np.searchsorted(walk.time, events)
    vectors = walk.rotation[frames, :, :3]  # w = cos(angle / 2) barely moves for small angles
    for j, name in enumerate(walk.skeleton.names):
        spread = vectors[:, j].std(axis=0)
        big = np.abs(vectors[:, j]).mean(axis=0) > 1e-3  # components not zero by design
        assert np.all(spread[big] > 1e-4), (name, spread)
        if name not in ("LToe", "RToe"):  # toes: a hinge plus a small roll
            assert big.sum() >= 3, name
