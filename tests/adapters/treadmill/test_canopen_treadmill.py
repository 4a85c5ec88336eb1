"""The CANopen driver against an emulated CiA 402 drive on python-can's virtual bus."""

from __future__ import annotations

import asyncio
import time
import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import canopen
import pytest
from treadmill_helpers import SpeedSampler, max_acceleration_mps2, wait_for

from mocapbench.adapters.treadmill.belt_model import BeltModel
from mocapbench.adapters.treadmill.canopen import (
    CW_ENABLE_OPERATION,
    CW_QUICK_STOP,
    CanopenTreadmill,
    Cia402State,
)
from mocapbench.adapters.treadmill.canopen_emulator import Cia402DriveEmulator
from mocapbench.adapters.treadmill.contract import BeltState
from mocapbench.adapters.treadmill.registry import load_profile, open_treadmill
from mocapbench.adapters.treadmill.safety import BeltLatched, SafeTreadmill, SafetyLimits

PROFILE = load_profile("canopen-vl")
FAST = SafetyLimits(accel_mps2=8.0, ramp_tick_s=0.02)


@asynccontextmanager
async def emulated_drive(
    mode: str = "velocity",
) -> AsyncIterator[tuple[Cia402DriveEmulator, CanopenTreadmill]]:
    channel = f"tm-{uuid.uuid4().hex[:8]}"  # a bus of our own per test
    drive_network = canopen.Network()
    drive_network.NOTIFIER_CYCLE = 0.05  # quick shutdown
    drive_network.connect(interface="virtual", channel=channel)
    emulator = Cia402DriveEmulator(5, rpm_per_kmh=300.0, belt=BeltModel(accel_mps2=8.0))
    emulator.attach(drive_network)
    driver = open_treadmill("canopen", PROFILE, can_interface="virtual", can_channel=channel)
    assert isinstance(driver, CanopenTreadmill)
    if mode != "velocity":
        from mocapbench.adapters.treadmill.canopen import VelocityMode

        driver.mode = VelocityMode.named(mode)
    try:
        yield emulator, driver
    finally:
        await driver.close()
        emulator.detach()
        drive_network.disconnect()


@pytest.mark.parametrize("mode", ["velocity", "profile-velocity"])
def test_connect_arms_heartbeat_consumer_and_quick_stop_without_enabling(mode: str) -> None:
    async def scenario() -> None:
        async with emulated_drive(mode) as (emulator, driver):
            async with SafeTreadmill(driver, FAST) as belt:
                await asyncio.sleep(0.2)
                assert (await belt.status()).state is BeltState.STOPPED
                assert emulator.consumer_of == 127 and emulator.consumer_ms == 500
                assert emulator.abort_option == 3
                assert emulator.state is Cia402State.READY_TO_SWITCH_ON
                assert CW_ENABLE_OPERATION not in emulator.controlwords
                await belt.start()
                commanded = await belt.set_speed(4.0)
                assert commanded == pytest.approx(4.0, abs=1 / 300)
                await wait_for(lambda: emulator.belt.actual_kmh >= commanded - 1e-9, 1.5)
                assert (await belt.status()).actual_kmh == pytest.approx(4.0, abs=0.01)
            assert emulator.state is Cia402State.READY_TO_SWITCH_ON
            assert not emulator.belt.running

    asyncio.run(scenario())


def test_master_silence_quick_stops_the_drive_within_its_consumer_time() -> None:
    async def scenario() -> float:
        async with emulated_drive() as (emulator, driver):
            belt = SafeTreadmill(driver, FAST)
            await belt.connect()
            await belt.start()
            await belt.set_speed(4.0)
            await asyncio.sleep(0.7)  # heartbeats keep it enabled beyond one consumer period
            assert emulator.state is Cia402State.OPERATION_ENABLED
            assert belt._heartbeat_task is not None
            belt._heartbeat_task.cancel()  # the master falls silent
            silent_at = time.monotonic()
            await wait_for(lambda: not emulator.belt.running, timeout_s=2.0)
            assert emulator.heartbeat_lost
            assert emulator.state in (Cia402State.QUICK_STOP_ACTIVE, Cia402State.SWITCH_ON_DISABLED)
            return time.monotonic() - silent_at

    assert asyncio.run(scenario()) <= 0.5 + 0.05


def test_a_read_only_look_sends_nothing_that_keeps_a_dead_masters_belt_enabled() -> None:
    """After the master dies, ``treadmill status`` in a loop (its own bus connection each
    time): no heartbeat, no NMT, no SDO write, so the drive still quick-stops in its consumer
    time. (While a master runs, a second SDO client would share its SDO channel: a CANopen
    look belongs to a bus the master has left.)"""

    async def scenario() -> tuple[float, list[str], int]:
        async with emulated_drive() as (emulator, driver):
            belt = SafeTreadmill(driver, FAST)
            await belt.connect()
            await belt.start()
            await belt.set_speed(4.0)
            await wait_for(lambda: emulator.belt.actual_kmh > 3.9, timeout_s=2.0)
            # the consumer counts from the first heartbeat heard after it was configured
            await wait_for(lambda: emulator.last_master_heartbeat is not None, timeout_s=2.0)
            assert belt._heartbeat_task is not None
            belt._heartbeat_task.cancel()  # the master falls silent
            silent_at = time.monotonic()
            controlwords = len(emulator.controlwords)
            seen: list[str] = []
            while True:
                look = open_treadmill(
                    "canopen",
                    PROFILE,
                    can_interface=driver.bus_options["interface"],
                    can_channel=driver.bus_options["channel"],
                )
                await look.connect_read_only()
                try:
                    status = await look.status()
                finally:
                    await look.close()
                seen.append(status.state.value)
                if status.state is not BeltState.RUNNING:
                    break
                assert time.monotonic() - silent_at < 3.0, "the looks kept the belt enabled"
                await asyncio.sleep(0.05)
            return time.monotonic() - silent_at, seen, len(emulator.controlwords) - controlwords

    stopped_after, seen, written = asyncio.run(scenario())
    assert seen[0] == "running" and seen[-1] != "running"
    assert stopped_after <= 0.5 + 0.3
    assert written == 0


def test_drive_fault_latches_until_reset_and_stop_false_is_a_quick_stop() -> None:
    async def scenario() -> None:
        async with (
            emulated_drive() as (emulator, driver),
            SafeTreadmill(driver, FAST) as belt,
        ):
            await belt.start()
            await belt.set_speed(2.0)
            emulator.fault()
            await wait_for(lambda: belt.latched is not None, timeout_s=1.0)
            with pytest.raises(BeltLatched):
                await belt.start()
            await belt.reset()
            assert emulator.state is Cia402State.SWITCH_ON_DISABLED
            await belt.start()
            await belt.set_speed(2.0)
            await belt.stop(success=False)
            assert emulator.controlwords[-1] == CW_QUICK_STOP
            assert not emulator.belt.running

    asyncio.run(scenario())


def test_a_gentler_ramp_than_the_drives_is_stepped_by_software() -> None:
    """The drive ramps at the limit by itself; a protocol asking for less gets setpoints
    stepped along its own line."""

    async def scenario() -> tuple[float, list[tuple[float, float]]]:
        async with emulated_drive() as (emulator, driver):
            limits = SafetyLimits(accel_mps2=2.0, ramp_tick_s=0.02)
            async with SafeTreadmill(driver, limits) as belt:
                await belt.start()
                async with SpeedSampler(lambda: emulator.belt.actual_kmh) as sampler:
                    t0 = time.monotonic()
                    await belt.set_speed(6.0, accel_mps2=0.5)
                    ramp_s = time.monotonic() - t0
                    await wait_for(lambda: emulator.belt.actual_kmh >= 6.0, 2.0)
            return ramp_s, sampler.samples

    ramp_s, samples = asyncio.run(scenario())
    assert 3.2 < ramp_s < 4.0  # 0 -> 6 km/h at 0.5 m/s²; the drive alone takes 0.83 s
    assert max_acceleration_mps2(samples, window_s=0.5) <= 0.5 * 1.2


def test_vl_mode_hands_the_acceleration_limit_to_the_drive_ramp() -> None:
    async def scenario() -> list[tuple[float, float]]:
        async with emulated_drive() as (emulator, driver):
            limits = SafetyLimits(accel_mps2=2.0, ramp_tick_s=0.02)
            async with SafeTreadmill(driver, limits) as belt:
                await belt.start()
                # 0x6048: 2 m/s² = 7.2 km/h/s = 2160 rpm per 1 s at 300 rpm per km/h
                assert emulator.belt.accel_mps2 == pytest.approx(2.0, rel=1e-3)
                async with SpeedSampler(lambda: emulator.belt.actual_kmh) as sampler:
                    await belt.set_speed(6.0)
                    await wait_for(lambda: emulator.belt.actual_kmh >= 6.0, 2.0)
            return sampler.samples

    samples = asyncio.run(scenario())
    # sampled from another thread's model: allow a few ms of staleness per window
    assert max_acceleration_mps2(samples, window_s=0.25) <= 2.0 * 1.1
