"""Every shipped profile and every registered driver fit together."""

from __future__ import annotations

import asyncio

import pytest

from mocapbench.adapters.treadmill import (
    SafeTreadmill,
    TreadmillError,
    load_profile,
    open_treadmill,
    shipped_profile_names,
    treadmill_names,
)
from mocapbench.adapters.treadmill.registry import driver_class

PROFILE_OF_DRIVER = {
    "sim": "sim",
    "modbus-tcp": "generic-kmh",
    "modbus-rtu": "generic-kmh",
    "trackmaster": "trackmaster",
    "woodway": "woodway",
    "canopen": "canopen-vl",
}


def test_all_drivers_are_registered_by_entry_point() -> None:
    assert set(PROFILE_OF_DRIVER) <= set(treadmill_names())
    for name in PROFILE_OF_DRIVER:
        assert driver_class(name).protocol == load_profile(PROFILE_OF_DRIVER[name]).protocol


@pytest.mark.parametrize("name", shipped_profile_names())
def test_every_shipped_profile_is_served_by_a_driver(name: str) -> None:
    profile = load_profile(name)
    assert any(driver_class(d).protocol == profile.protocol for d in treadmill_names())
    assert profile.description


def test_an_unknown_driver_names_the_known_ones() -> None:
    with pytest.raises(TreadmillError, match="modbus-tcp"):
        open_treadmill("bertec", load_profile("sim"))


def test_the_sim_belt_through_the_registry() -> None:
    async def scenario() -> None:
        async with SafeTreadmill(open_treadmill("sim", load_profile("sim"))) as belt:
            await belt.start()
            assert belt.heartbeat_period_s == pytest.approx(1.0 / 3.0)

    asyncio.run(scenario())
