"""The Trackmaster/Woodway serial drivers against an emulated controller on a pty pair."""

from __future__ import annotations

import asyncio
import os
import time
import tty
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import pytest
from treadmill_helpers import wait_for

from mocapbench.adapters.treadmill import trackmaster_codec as codec
from mocapbench.adapters.treadmill.belt_model import BeltModel
from mocapbench.adapters.treadmill.contract import BeltState, TreadmillNoAnswer
from mocapbench.adapters.treadmill.registry import load_profile, open_treadmill
from mocapbench.adapters.treadmill.safety import (
    BeltLatched,
    ContactLost,
    SafeTreadmill,
    SafetyLimits,
)
from mocapbench.adapters.treadmill.trackmaster import TrackmasterTreadmill
from mocapbench.adapters.treadmill.trackmaster_emulator import TrackmasterEmulator

FAST = SafetyLimits(accel_mps2=8.0, ramp_tick_s=0.02)


@asynccontextmanager
async def emulated_trackmaster(
    driver_name: str = "trackmaster",
) -> AsyncIterator[tuple[TrackmasterEmulator, TrackmasterTreadmill]]:
    device_end, host_end = os.openpty()
    tty.setraw(device_end)
    tty.setraw(host_end)  # or the line discipline mangles 0x0D and high-bit bytes
    emulator = TrackmasterEmulator(BeltModel(accel_mps2=8.0))
    emulator.attach(device_end)
    driver = open_treadmill(driver_name, load_profile(driver_name), serial=os.ttyname(host_end))
    assert isinstance(driver, TrackmasterTreadmill)
    try:
        yield emulator, driver
    finally:
        await driver.close()
        await emulator.detach()
        os.close(device_end)
        os.close(host_end)


def test_codec_speeds_are_tenths_of_a_mph() -> None:
    assert codec.encode_speed(4.0) == b"0025"
    assert codec.encode_speed(6.0) == b"0037"
    assert codec.decode_speed(b"0025") == pytest.approx(4.023, abs=1e-3)
    assert codec.decode_speed(b"3025", direction_digit=True) == pytest.approx(-4.023, abs=1e-3)
    with pytest.raises(codec.TrackmasterCodecError):
        codec.decode_speed(b"00x5")
    with pytest.raises(codec.TrackmasterCodecError, match="out of range"):
        codec.decode_reply(codec.SET_SPEED, bytes([codec.ERROR_OUT_OF_RANGE]))
    with pytest.raises(codec.TrackmasterCodecError, match="expected 0xb3"):
        codec.decode_reply(codec.SET_SPEED, bytes([0xB2]))


def test_start_uses_the_watchdog_opcode_and_speed_is_quantised() -> None:
    async def scenario() -> None:
        async with emulated_trackmaster() as (emulator, driver):
            async with SafeTreadmill(driver, FAST) as belt:
                await asyncio.sleep(0.3)
                assert (await belt.status()).state is BeltState.STOPPED  # connect never starts
                assert codec.START_WITH_WATCHDOG not in emulator.requests
                await belt.start()
                commanded = await belt.set_speed(4.0)
                assert commanded == pytest.approx(4.023, abs=1e-3)
                await wait_for(lambda: emulator.belt.actual_kmh >= commanded - 1e-9, 1.0)
                status = await belt.status()
                assert status.watchdog_armed is True
                assert status.actual_kmh == pytest.approx(4.023, abs=1e-3)
            assert codec.START_WITHOUT_WATCHDOG not in emulator.requests
            assert emulator.requests.count(codec.START_WITH_WATCHDOG) == 1
            assert not emulator.belt.running

    asyncio.run(scenario())


def test_silence_stops_the_belt_within_the_half_second_watchdog() -> None:
    async def scenario() -> float:
        async with emulated_trackmaster() as (emulator, driver):
            belt = SafeTreadmill(driver, FAST)
            await belt.connect()
            await belt.start()
            await belt.set_speed(4.0)
            await asyncio.sleep(0.7)  # heartbeats keep it running beyond one watchdog period
            assert emulator.belt.running
            assert belt._heartbeat_task is not None
            belt._heartbeat_task.cancel()  # the host falls silent without a stop
            silent_at = time.monotonic()
            await wait_for(lambda: not emulator.belt.running, timeout_s=2.0)
            assert emulator.belt.watchdog_tripped
            return time.monotonic() - silent_at

    assert asyncio.run(scenario()) <= codec.WATCHDOG_S + 0.05


def test_a_belt_running_without_its_watchdog_is_stopped_and_held() -> None:
    async def scenario() -> None:
        async with emulated_trackmaster() as (emulator, driver):
            emulator.belt.start(time.monotonic())  # started by someone else with A1
            emulator.belt.watchdog_s = 0.0
            async with SafeTreadmill(driver, FAST) as belt:
                assert "watchdog" in (belt.latched or "")
                await wait_for(lambda: not emulator.belt.running, timeout_s=0.5)
                with pytest.raises(BeltLatched):
                    await belt.start()

    asyncio.run(scenario())


def test_estop_power_loss_is_contact_lost_and_never_restarts() -> None:
    async def scenario() -> None:
        async with (
            emulated_trackmaster() as (emulator, driver),
            SafeTreadmill(driver, FAST) as belt,
        ):
            await belt.start()
            await belt.set_speed(4.0)
            emulator.power_off()
            await wait_for(lambda: belt._contact_lost is not None, timeout_s=2.0)
            emulator.power_on()
            with pytest.raises(ContactLost):
                await belt.start()
            await asyncio.sleep(0.1)
            assert not emulator.belt.running

    asyncio.run(scenario())


def test_woodway_profile_reads_state_from_acknowledgements() -> None:
    async def scenario() -> None:
        async with emulated_trackmaster("woodway") as (emulator, driver):
            async with SafeTreadmill(driver, FAST) as belt:
                assert (await belt.status()).state is BeltState.STOPPED
                await belt.start()
                assert await belt.set_speed(6.0) == pytest.approx(5.955, abs=1e-3)
                await wait_for(lambda: emulator.belt.actual_kmh > 5.9, 1.0)
                assert (await belt.status()).actual_kmh == pytest.approx(5.955, abs=1e-3)
            assert not emulator.belt.running

    asyncio.run(scenario())


def test_a_silent_port_is_a_clear_error() -> None:
    async def scenario() -> None:
        device_end, host_end = os.openpty()
        tty.setraw(host_end)
        try:
            driver = open_treadmill(
                "trackmaster", load_profile("trackmaster"), serial=os.ttyname(host_end)
            )
            with pytest.raises(TreadmillNoAnswer, match="no answer"):
                await driver.connect()
        finally:
            os.close(device_end)
            os.close(host_end)

    asyncio.run(scenario())
