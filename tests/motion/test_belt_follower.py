"""``belt_follower``: the streaming walker walks at the speed of a live (emulated) belt."""

from __future__ import annotations

import asyncio
import itertools

import numpy as np
import pytest

from mocapbench.adapters.treadmill.sim import SimTreadmill
from mocapbench.motion.skeletons import gait_joints
from mocapbench.motion.walker import (
    MAX_WALKING_KMH,
    WalkerError,
    belt_follower,
    skeleton_template,
    stream_frames,
)

RATE = 100.0
K = 4.0


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def running_sim(clock: FakeClock) -> SimTreadmill:
    sim = SimTreadmill(accel_mps2=1.0, watchdog_s=0, clock=clock, time_scale=K)

    async def start() -> None:
        await sim.connect()
        await sim.start()

    asyncio.run(start())
    return sim


def test_the_speed_is_the_belt_clamped_to_walking_speeds() -> None:
    clock = FakeClock()
    sim = running_sim(clock)
    follow = belt_follower(sim.actual_kmh)
    assert follow(0.0) == 0.6  # a stopped belt: the walker cannot stand still
    asyncio.run(sim.set_speed(4.0))
    clock.now += 0.1  # 0.4 s of belt time at k = 4: 0.4 m/s² ... 1.44 km/h
    assert follow(123.0) == pytest.approx(1.44)  # the stream time is not used
    asyncio.run(sim.set_speed(15.0))
    clock.now += 10.0
    assert follow(0.0) == MAX_WALKING_KMH  # the walker walks; it does not run
    assert belt_follower(lambda: 0.0, standing_kmh=1.0)(0.0) == 1.0
    for bad in (0.0, -1.0, MAX_WALKING_KMH + 1, float("nan")):
        with pytest.raises(WalkerError, match="standing_kmh"):
            belt_follower(sim.actual_kmh, standing_kmh=bad)
    with pytest.raises(WalkerError, match="NaN"):
        belt_follower(lambda: float("nan"))(0.0)


def test_the_stream_follows_a_sim_treadmill_from_standing_to_4_kmh() -> None:
    clock = FakeClock()
    sim = running_sim(clock)
    skeleton = skeleton_template("optitrack")
    names = gait_joints("optitrack")
    toes = [skeleton.index(names["left_toe"]), skeleton.index(names["right_toe"])]
    frames = stream_frames(belt_follower(sim.actual_kmh), skeleton="optitrack", rate_hz=RATE)
    toe_x = []
    for i, frame in enumerate(itertools.islice(frames, 1400)):
        clock.now = frame.source_time / K  # the belt runs k times faster than this clock
        if i == 300:
            asyncio.run(sim.set_speed(4.0))
        toe_x.append(frame.position[toes, 0])
    # the stance toe rides the belt backwards; the swinging one moves forwards
    backwards_kmh = -np.diff(np.array(toe_x), axis=0).min(axis=1) * RATE * 3.6
    assert np.median(backwards_kmh[:300]) == pytest.approx(0.6, rel=0.15)
    # the gait plans its next steps ahead (seconds at a slow walk), so it catches up later
    assert np.median(backwards_kmh[1100:]) == pytest.approx(4.0, rel=0.1)


def test_a_stream_can_start_at_a_standing_speed() -> None:
    # regression: the live plan forgot the contact in progress when it held fewer than three
    frames = list(itertools.islice(stream_frames(0.6, rate_hz=RATE), 1500))
    assert [f.frame_number for f in frames] == list(range(1500))
