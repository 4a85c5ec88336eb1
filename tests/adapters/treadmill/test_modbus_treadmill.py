"""The Modbus drivers against a real pymodbus server playing the drive (TCP and RTU framing)."""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import pytest
from treadmill_helpers import SpeedSampler, free_tcp_port, max_acceleration_mps2, wait_for

from mocapbench.adapters.treadmill.belt_model import BeltModel
from mocapbench.adapters.treadmill.contract import (
    BeltState,
    TreadmillError,
    TreadmillNoAnswer,
    TreadmillRefused,
    TreadmillStatus,
)
from mocapbench.adapters.treadmill.modbus import ModbusTreadmill
from mocapbench.adapters.treadmill.modbus_emulator import ModbusDriveEmulator
from mocapbench.adapters.treadmill.modbus_map import ModbusRegisterMap
from mocapbench.adapters.treadmill.registry import TreadmillProfile, load_profile, open_treadmill
from mocapbench.adapters.treadmill.safety import BeltLatched, SafeTreadmill, SafetyLimits

FAST = SafetyLimits(accel_mps2=8.0, ramp_tick_s=0.02)
GENERIC = load_profile("generic-kmh")


@asynccontextmanager
async def emulated_drive(
    profile: TreadmillProfile = GENERIC,
    *,
    watchdog_s: float = 0.3,
    rtu: bool = False,
    **emulator_options: float,
) -> AsyncIterator[tuple[ModbusDriveEmulator, ModbusTreadmill]]:
    """An emulated drive on loopback and a driver for it (watchdog shortened for tests)."""
    port = free_tcp_port()
    register_map = dataclasses.replace(
        ModbusRegisterMap.from_profile(profile), watchdog_s=watchdog_s
    )
    emulator = ModbusDriveEmulator(register_map, BeltModel(accel_mps2=8.0), **emulator_options)
    if rtu:
        await emulator.start_rtu(f"socket://127.0.0.1:{port}")
        driver = open_treadmill("modbus-rtu", profile, serial=f"socket://127.0.0.1:{port}")
    else:
        await emulator.start_tcp("127.0.0.1", port)
        driver = open_treadmill("modbus-tcp", profile, host="127.0.0.1", port=port)
    assert isinstance(driver, ModbusTreadmill)
    driver.map = register_map
    driver.watchdog_s = watchdog_s
    try:
        yield emulator, driver
    finally:
        await driver.close()
        await emulator.stop()


@pytest.mark.parametrize("rtu", [False, True], ids=["tcp", "rtu-socket"])
def test_connect_arms_the_watchdog_and_never_starts_the_belt(rtu: bool) -> None:
    async def scenario() -> None:
        async with emulated_drive(rtu=rtu) as (emulator, driver):
            emulator.belt.target_kmh = 6.0  # a setpoint left from an earlier session
            async with SafeTreadmill(driver, FAST) as belt:
                await asyncio.sleep(0.3)
                assert (await belt.status()).state is BeltState.STOPPED
            assert (2, 300) in emulator.writes  # generic-kmh: holding 2 = timeout in ms
            assert emulator.belt.watchdog_s == pytest.approx(0.3)
            assert all(address != 0 or value == 0 for address, value in emulator.writes)
            assert emulator.belt.actual_kmh == 0.0

    asyncio.run(scenario())


@pytest.mark.parametrize("rtu", [False, True], ids=["tcp", "rtu-socket"])
def test_start_ramp_and_read_back_reach_the_target(rtu: bool) -> None:
    async def scenario() -> None:
        async with emulated_drive(rtu=rtu) as (emulator, driver):
            async with SafeTreadmill(driver, FAST) as belt:
                await belt.start()
                assert await belt.set_speed(4.0) == pytest.approx(4.0)
                await wait_for(lambda: emulator.belt.actual_kmh >= 4.0, timeout_s=1.0)
                status = await belt.status()
                assert status.state is BeltState.RUNNING
                assert status.actual_kmh == pytest.approx(4.0)
                assert status.target_kmh == pytest.approx(4.0)
            assert not emulator.belt.running  # leaving the context stopped it

    asyncio.run(scenario())


@pytest.mark.parametrize("name", ["delta-vfd", "invertek-optidrive"])
def test_vendor_profiles_drive_the_belt_through_their_register_maps(name: str) -> None:
    async def scenario() -> None:
        async with (
            emulated_drive(load_profile(name)) as (emulator, driver),
            SafeTreadmill(driver, FAST) as belt,
        ):
            await belt.start()
            commanded = await belt.set_speed(6.0)
            assert commanded == pytest.approx(6.0, abs=driver.resolution_kmh)
            await wait_for(lambda: emulator.belt.actual_kmh >= commanded, timeout_s=1.0)
            assert (await belt.status()).actual_kmh == pytest.approx(commanded, abs=0.02)
            emulator.belt.trip(time.monotonic())
            await wait_for(lambda: belt.latched is not None, timeout_s=1.0)
            assert "fault" in (belt.latched or "")

    asyncio.run(scenario())


def test_comm_loss_lets_the_drive_stop_the_belt_within_its_watchdog() -> None:
    async def scenario() -> float:
        async with emulated_drive(watchdog_s=0.3) as (emulator, driver):
            belt = SafeTreadmill(driver, FAST)
            await belt.connect()
            await belt.start()
            await belt.set_speed(4.0)
            await asyncio.sleep(0.5)  # heartbeats keep it running beyond one watchdog period
            assert emulator.belt.running
            # the controller goes silent (cable pulled): no stop command, no heartbeat
            assert belt._heartbeat_task is not None
            belt._heartbeat_task.cancel()
            silent_at = time.monotonic()
            await wait_for(lambda: not emulator.belt.running, timeout_s=2.0)
            stopped_after = time.monotonic() - silent_at
            assert emulator.belt.watchdog_tripped
            await driver.close()
            return stopped_after

    stopped_after = asyncio.run(scenario())
    # watchdog 0.3 s, counted from the last heartbeat (at most one period before silence)
    assert stopped_after <= 0.3 + 0.05


def test_a_read_only_monitor_never_keeps_a_belt_alive_whose_master_went_silent() -> None:
    """``treadmill status`` run in a loop at 20 Hz beside a master that dies: the drive's
    watchdog still trips (a look that armed the watchdog on connect would feed it forever)."""

    async def look(where: dict[str, object]) -> TreadmillStatus:
        monitor = open_treadmill("modbus-tcp", GENERIC, **where)
        await monitor.connect_read_only()
        try:
            return await monitor.status()
        finally:
            await monitor.close()

    async def scenario() -> tuple[float, list[float], str]:
        async with emulated_drive(watchdog_s=0.3) as (emulator, driver):
            belt = SafeTreadmill(driver, FAST)
            await belt.connect()
            await belt.start()
            await belt.set_speed(4.0)
            await wait_for(lambda: emulator.belt.actual_kmh > 3.9, timeout_s=2.0)
            writes_before = len(emulator.writes)
            assert belt._heartbeat_task is not None
            belt._heartbeat_task.cancel()  # the master dies
            silent_at = time.monotonic()
            seen: list[float] = []
            while (status := await look(_where(driver))).state is BeltState.RUNNING:
                seen.append(status.actual_kmh)
                assert time.monotonic() - silent_at < 3.0, "the monitor kept the belt alive"
                await asyncio.sleep(0.05)
            stopped_after = time.monotonic() - silent_at
            monitor = open_treadmill("modbus-tcp", GENERIC, **_where(driver))
            await monitor.connect_read_only()
            with pytest.raises(TreadmillError) as refused:
                await monitor.set_speed(1.0)
            await monitor.close()
            assert len(emulator.writes) == writes_before  # the monitor wrote nothing
            return stopped_after, seen, str(refused.value)

    stopped_after, seen, refusal = asyncio.run(scenario())
    assert seen and min(seen) > 3.9  # it saw the belt running before the trip
    assert stopped_after <= 0.3 + 0.1
    assert "read-only" in refusal


def _where(driver: ModbusTreadmill) -> dict[str, object]:
    host, port = driver.where.rsplit(":", 1)
    return {"host": host, "port": int(port)}


def test_device_refusal_during_a_ramp_ends_in_stop_success_false() -> None:
    async def scenario() -> None:
        async with (
            emulated_drive(refuse_setpoint_above_kmh=2.0) as (emulator, driver),
            SafeTreadmill(driver, FAST) as belt,
        ):
            await belt.start()
            with pytest.raises(TreadmillRefused, match="refused"):
                await belt.set_speed(4.0)
            # the last command the drive saw is the stop, and the belt is stopping
            commands = [value for address, value in emulator.writes if address == 0]
            assert commands[-1] == 0
            assert not emulator.belt.running

    asyncio.run(scenario())


def test_estop_latches_and_the_run_command_is_withdrawn() -> None:
    async def scenario() -> None:
        async with (
            emulated_drive() as (emulator, driver),
            SafeTreadmill(driver, FAST) as belt,
        ):
            await belt.start()
            await belt.set_speed(4.0)
            emulator.belt.trip(time.monotonic(), estop=True)
            await wait_for(lambda: belt.latched is not None, timeout_s=1.0)
            assert "estop" in (belt.latched or "")
            # the run command is taken away, so releasing the e-stop cannot restart it
            await wait_for(lambda: emulator.writes[-1] == (0, 0), timeout_s=1.0)
            emulator.belt.reset(time.monotonic())  # e-stop released at the device
            with pytest.raises(BeltLatched):
                await belt.start()
            assert not emulator.belt.running
            await belt.reset()
            await belt.start()
            assert emulator.belt.running

    asyncio.run(scenario())


def test_a_drive_that_does_not_answer_is_a_clear_error() -> None:
    async def scenario() -> None:
        driver = open_treadmill("modbus-tcp", GENERIC, host="127.0.0.1", port=free_tcp_port())
        with pytest.raises(TreadmillNoAnswer, match="cannot connect"):
            await SafeTreadmill(driver).connect()

    asyncio.run(scenario())


def test_a_bad_register_map_names_the_cause(tmp_path: object) -> None:
    from pathlib import Path

    path = Path(str(tmp_path)) / "broken.toml"
    path.write_text('protocol = "modbus"\n[modbus.command]\naddress = 0\n', encoding="utf-8")
    with pytest.raises(TreadmillError, match="broken"):
        open_treadmill("modbus-tcp", load_profile(path))  # fails before any socket
    with pytest.raises(TreadmillError, match="protocol"):
        open_treadmill("trackmaster", GENERIC)


def test_measured_belt_acceleration_stays_within_the_limit_over_the_wire() -> None:
    async def scenario() -> list[tuple[float, float]]:
        async with emulated_drive() as (emulator, driver):
            limits = SafetyLimits(accel_mps2=2.0, ramp_tick_s=0.02)
            async with SafeTreadmill(driver, limits) as belt:
                await belt.start()
                async with SpeedSampler(lambda: emulator.belt.actual_kmh) as sampler:
                    await belt.set_speed(6.0)
                    await wait_for(lambda: emulator.belt.actual_kmh >= 6.0, 1.0)
                    await belt.set_speed(4.0)
                    await belt.stop()
            return sampler.samples

    samples = asyncio.run(scenario())
    assert max(v for _, v in samples) == pytest.approx(6.0)
    # the drive could do 8 m/s²; the setpoint ramp holds it to 2 (over a few ramp steps)
    assert max_acceleration_mps2(samples, window_s=0.25) <= 2.0 * 1.1


def test_a_drive_that_loses_its_comm_loss_timeout_is_stopped_and_held() -> None:
    async def scenario() -> None:
        async with (
            emulated_drive() as (emulator, driver),
            SafeTreadmill(driver, FAST) as belt,
        ):
            await belt.start()
            await belt.set_speed(4.0)
            await emulator.write_holding(2, [0])  # e.g. reset from the drive's keypad
            await wait_for(lambda: belt.latched is not None, timeout_s=1.0)
            assert "watchdog" in (belt.latched or "")
            await wait_for(lambda: not emulator.belt.running, timeout_s=1.0)

    asyncio.run(scenario())


def test_generic_kmh_emulator_matches_the_profile_definition_for_a_plain_client() -> None:
    """hr0 command, hr1 0.01 km/h, hr2 timeout ms, ir0 actual 0.01 km/h, ir1 status bits."""
    from pymodbus.client import AsyncModbusTcpClient

    async def scenario() -> None:
        port = free_tcp_port()
        emulator = ModbusDriveEmulator(
            ModbusRegisterMap.from_profile(GENERIC), BeltModel(accel_mps2=8.0)
        )
        await emulator.start_tcp("127.0.0.1", port)
        client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)
        await client.connect()

        async def inputs() -> list[int]:
            return list((await client.read_input_registers(0, count=2, device_id=1)).registers)

        try:
            assert await inputs() == [0, 0]
            await client.write_registers(0, [1, 400, 300], device_id=1)  # run, 4 km/h, 300 ms
            await asyncio.sleep(0.2)
            assert await inputs() == [400, 0b001]
            await asyncio.sleep(0.3)  # silence (reads do not count): the timeout stops the belt
            actual, status = await inputs()
            assert status & 0b001 == 0 and actual < 400
            await client.write_registers(0, [1], device_id=1)
            emulator.belt.trip(time.monotonic(), estop=True)
            assert (await inputs())[1] == 0b100
            emulator.belt.reset(time.monotonic())
            emulator.belt.trip(time.monotonic())
            assert (await inputs())[1] == 0b010
            reply = await client.read_holding_registers(0, count=3, device_id=1)
            assert list(reply.registers) == [1, 400, 300]
        finally:
            client.close()
            await emulator.stop()

    asyncio.run(scenario())
