"""Independent PyPI clients (``trackmaster``, ``pyWoodway``) as oracles for our emulated controller.

If they agree with it, our driver and our emulator are not merely agreeing with each other.
Both libraries use blocking pyserial, so they run in a worker thread beside the emulator's loop.
"""

from __future__ import annotations

import asyncio
import os
import time
import tty
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from treadmill_helpers import wait_for

from mocapbench.adapters.treadmill.belt_model import BeltModel
from mocapbench.adapters.treadmill.contract import KMH_PER_MPH
from mocapbench.adapters.treadmill.registry import load_profile, open_treadmill
from mocapbench.adapters.treadmill.safety import SafeTreadmill, SafetyLimits
from mocapbench.adapters.treadmill.trackmaster_emulator import TrackmasterEmulator

trackmaster = pytest.importorskip("trackmaster.treadmill", reason="test oracle not installed")
pywoodway = pytest.importorskip("pywoodway.treadmill", reason="test oracle not installed")


@contextmanager
def pty_pair() -> Iterator[tuple[int, str]]:
    device_end, host_end = os.openpty()
    tty.setraw(device_end)
    tty.setraw(host_end)
    try:
        yield device_end, os.ttyname(host_end)
    finally:
        os.close(device_end)
        os.close(host_end)


def test_the_trackmaster_package_drives_our_emulator_and_we_refuse_its_unwatched_start() -> None:
    async def scenario() -> None:
        with pty_pair() as (device_end, path):
            emulator = TrackmasterEmulator(BeltModel(accel_mps2=8.0))
            emulator.attach(device_end)
            try:
                oracle = await asyncio.to_thread(trackmaster.Treadmill, path)
                await asyncio.to_thread(setattr, oracle, "speed", 2.5)  # mph; it starts the belt
                assert emulator.belt.target_kmh == pytest.approx(2.5 * KMH_PER_MPH)
                await wait_for(lambda: emulator.belt.actual_kmh >= 2.5 * KMH_PER_MPH - 1e-9, 1.0)
                assert await asyncio.to_thread(oracle.get_actual_speed) == pytest.approx(2.5)
                assert await asyncio.to_thread(oracle.get_set_speed) == pytest.approx(2.5)
                assert await asyncio.to_thread(lambda: oracle.belt_running)
                # that library starts with A1 (comm-loss stop off), as the research warned
                assert emulator.belt.watchdog_s == 0.0
                oracle.device.close()
                driver = open_treadmill("trackmaster", load_profile("trackmaster"), serial=path)
                async with SafeTreadmill(driver, SafetyLimits(accel_mps2=8.0)) as belt:
                    assert "without" in (belt.latched or "")
                    await wait_for(lambda: not emulator.belt.running, 1.0)
            finally:
                await emulator.detach()

    asyncio.run(scenario())


def test_the_pywoodway_package_agrees_on_speed_digits_and_the_start_timer() -> None:
    async def scenario() -> None:
        with pty_pair() as (device_end, path):
            emulator = TrackmasterEmulator(BeltModel(accel_mps2=8.0))
            emulator.attach(device_end)
            try:
                oracle = await asyncio.to_thread(pywoodway.Treadmill, path)  # tests comms, stops
                assert await asyncio.to_thread(oracle.start_belt, True)  # with timer: A0
                assert await asyncio.to_thread(oracle.set_speed, 2.5)
                await wait_for(lambda: emulator.belt.actual_kmh >= 2.5 * KMH_PER_MPH - 1e-9, 0.3)
                assert await asyncio.to_thread(oracle.get_speed) == pytest.approx(2.5)
                silent_at = time.monotonic()  # the oracle now says nothing
                await wait_for(lambda: not emulator.belt.running, 1.0)
                assert time.monotonic() - silent_at <= 0.5 + 0.05
                assert emulator.belt.watchdog_tripped
                await asyncio.to_thread(oracle.close)
            finally:
                await emulator.detach()

    asyncio.run(scenario())
