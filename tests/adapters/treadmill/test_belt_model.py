"""The belt physics behind every emulator (pure: time is passed in)."""

from __future__ import annotations

import pytest

from mocapbench.adapters.treadmill.belt_model import BeltModel
from mocapbench.adapters.treadmill.contract import BeltState


def test_the_belt_follows_its_target_at_its_own_acceleration() -> None:
    belt = BeltModel(accel_mps2=1.0)
    belt.start(0.0)
    belt.set_target(7.2, 0.0)
    belt.advance(1.0)
    assert belt.actual_kmh == pytest.approx(3.6)  # 1 m/s² for 1 s
    belt.advance(10.0)
    assert belt.actual_kmh == pytest.approx(7.2)


def test_watchdog_stops_the_belt_from_the_moment_it_fired() -> None:
    belt = BeltModel(accel_mps2=10.0, stop_decel_mps2=0.5, watchdog_s=0.5)
    belt.start(0.0)
    belt.set_target(3.6, 0.0)
    belt.contact(0.4)  # at speed (after 0.1 s); last word from the host
    belt.advance(2.4)  # nobody looked for 2 s; the watchdog fired at 0.9 s
    assert belt.watchdog_tripped and not belt.running
    assert belt.actual_kmh == pytest.approx(3.6 - 1.8 * 1.5)  # 1.5 s of braking at 0.5 m/s²
    belt.contact(2.5)  # a late heartbeat does not restart it
    assert not belt.running


def test_fault_and_estop_hold_the_belt_until_reset() -> None:
    belt = BeltModel()
    belt.start(0.0)
    belt.trip(0.1, estop=True)
    assert belt.state is BeltState.ESTOP
    assert not belt.start(0.2)
    belt.reset(0.3)
    assert belt.state is BeltState.STOPPED
    assert belt.start(0.4)
